"""The Fast DDS writer profile the node runs with, chosen before `rclpy.init`.

A reliable Fast DDS writer resends a lost fragment of a large image only at its next heartbeat,
every 3 s by default, so with several image outputs subscribed about one answer in ten arrives
seconds late. The package ships profiles that only shorten the writers' heartbeat to 100 ms
(config/fastdds_v2.xml for Fast DDS 2, Jazzy; fastdds_v3.xml for Fast DDS 3, Kilted). Unless the
deployment configured Fast DDS itself, the node points its own process at them; each Fast DDS
major version reads only its own variable, so both are set. Other processes are not touched.
"""

from __future__ import annotations

from collections.abc import MutableMapping
from pathlib import Path

# The variable each Fast DDS major version reads (2.x only the first, 3.x only the second) and the
# shipped profile written in that version's spelling.
PROFILE_VARIABLES = {
    "FASTRTPS_DEFAULT_PROFILES_FILE": "fastdds_v2.xml",
    "FASTDDS_DEFAULT_PROFILES_FILE": "fastdds_v3.xml",
}
WORKING_DIRECTORY_PROFILES = ("DEFAULT_FASTRTPS_PROFILES.xml", "DEFAULT_FASTDDS_PROFILES.xml")  # read by Fast DDS too
OPT_OUT_VARIABLE = "THREEDOI_FASTDDS_PROFILE"  # "off": keep Fast DDS's defaults
DEFAULT_RMW = "rmw_fastrtps_cpp"  # Jazzy's default middleware


def choose_profile(environ: MutableMapping[str, str], config_dir: Path | None, cwd: Path) -> str:
    """Set the profile variables in `environ` unless the deployment chose; one line for the log.

    Left alone: another middleware than Fast DDS, `THREEDOI_FASTDDS_PROFILE=off`, a profile
    variable already set (even to another file), a default profile file in the working directory,
    or no installed config directory (`config_dir` None or without the files).
    """
    rmw = environ.get("RMW_IMPLEMENTATION") or DEFAULT_RMW
    if not rmw.startswith("rmw_fastrtps"):
        return f"middleware {rmw}: no Fast DDS profile applies"
    if environ.get(OPT_OUT_VARIABLE, "").strip().lower() == "off":
        return f"Fast DDS defaults ({OPT_OUT_VARIABLE}=off)"
    for variable in PROFILE_VARIABLES:
        if environ.get(variable):
            return f"Fast DDS profile of the deployment ({variable}={environ[variable]})"
    for name in WORKING_DIRECTORY_PROFILES:
        if (cwd / name).is_file():
            return f"Fast DDS profile of the deployment ({cwd / name})"
    files = {variable: config_dir / name for variable, name in PROFILE_VARIABLES.items()} if config_dir else {}
    if not files or not all(path.is_file() for path in files.values()):
        return f"Fast DDS defaults (no shipped profile found in {config_dir})"
    environ.update({variable: str(path) for variable, path in files.items()})
    return (
        f"Fast DDS profile {files['FASTRTPS_DEFAULT_PROFILES_FILE']} (Fast DDS 3: fastdds_v3.xml): "
        f"reliable writers' heartbeat 100 ms; {OPT_OUT_VARIABLE}=off keeps the defaults"
    )
