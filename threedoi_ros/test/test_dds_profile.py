"""The shipped Fast DDS profiles: the one for Jazzy's Fast DDS 2 (the tested line: the wheels here)
loads without a parser error through the variable Fast DDS 2 reads, and the parser does reject the
profile written for Fast DDS 3 (so a file that is silently not read, or a silent fallback to the
3 s default, would be caught); and when the node applies them to its own process and when it
leaves the deployment's choice alone (test_node.py checks both in a running node)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from nodes.fastdds_profile import OPT_OUT_VARIABLE, PROFILE_VARIABLES, choose_profile

CONFIG = Path(__file__).resolve().parents[1] / "config"
CREATE_WRITER = (
    "import rclpy\n"
    "from std_msgs.msg import String\n"
    "rclpy.init()\n"
    "node = rclpy.create_node('profile_check')\n"
    "node.create_publisher(String, 'profile_check', 10)\n"
    "node.destroy_node()\n"
    "rclpy.shutdown()\n"
)


# Fast DDS 2.x (Jazzy) reads only this variable; 3.x renamed it FASTDDS_DEFAULT_PROFILES_FILE.
PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"


def _parser_errors(profile: Path) -> str:
    env = os.environ | {PROFILE_VARIABLE: str(profile), "ROS_DOMAIN_ID": "71"}
    proc = subprocess.run(
        [sys.executable, "-c", CREATE_WRITER], env=env, capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    # Fast DDS 2 logs parser errors on stdout, 3 on stderr
    return "\n".join(line for line in (proc.stdout + proc.stderr).splitlines() if "XMLPARSER" in line)


def test_both_profiles_say_the_same_in_their_own_spelling():
    def settings(name: str, tag: str) -> str:
        text = re.sub(r"<!--.*?-->", "", (CONFIG / name).read_text(), flags=re.DOTALL)
        return text.replace(tag, "HEARTBEAT")

    assert settings("fastdds_v2.xml", "heartbeatPeriod") == settings("fastdds_v3.xml", "heartbeat_period")
    assert (
        "<HEARTBEAT>" in settings("fastdds_v3.xml", "heartbeat_period")
        and "<nanosec>100000000</nanosec>" in (CONFIG / "fastdds_v3.xml").read_text()
    )


def test_the_jazzy_profile_loads_and_the_fast_dds_3_one_is_rejected():
    assert _parser_errors(CONFIG / "fastdds_v2.xml") == ""  # the wheels here are Jazzy's Fast DDS 2.14
    assert "heartbeat_period" in _parser_errors(CONFIG / "fastdds_v3.xml")


def test_the_node_points_its_process_at_both_shipped_profiles_when_nothing_is_configured(tmp_path):
    environ = {"ROS_DOMAIN_ID": "3"}
    line = choose_profile(environ, CONFIG, tmp_path)
    assert environ == {
        "ROS_DOMAIN_ID": "3",
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(CONFIG / "fastdds_v2.xml"),
        "FASTDDS_DEFAULT_PROFILES_FILE": str(CONFIG / "fastdds_v3.xml"),
    }
    assert line.startswith(f"Fast DDS profile {CONFIG / 'fastdds_v2.xml'} ") and OPT_OUT_VARIABLE in line
    assert choose_profile({"RMW_IMPLEMENTATION": "rmw_fastrtps_dynamic_cpp"}, CONFIG, tmp_path).startswith(
        "Fast DDS profile "
    )


@pytest.mark.parametrize(
    ("environ", "said"),
    [
        ({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}, "middleware rmw_cyclonedds_cpp: no Fast DDS profile applies"),
        ({OPT_OUT_VARIABLE: "OFF"}, f"Fast DDS defaults ({OPT_OUT_VARIABLE}=off)"),
        *(
            ({variable: "/etc/site.xml"}, f"Fast DDS profile of the deployment ({variable}=/etc/site.xml)")
            for variable in PROFILE_VARIABLES
        ),
    ],
)
def test_the_deployments_choice_is_left_alone(tmp_path, environ, said):
    before = dict(environ)
    assert choose_profile(environ, CONFIG, tmp_path) == said
    assert environ == before


@pytest.mark.parametrize("name", ["DEFAULT_FASTRTPS_PROFILES.xml", "DEFAULT_FASTDDS_PROFILES.xml"])
def test_a_profile_in_the_working_directory_is_left_alone(tmp_path, name):
    (tmp_path / name).write_text("<profiles/>")
    environ: dict[str, str] = {}
    assert choose_profile(environ, CONFIG, tmp_path) == f"Fast DDS profile of the deployment ({tmp_path / name})"
    assert environ == {}


def test_without_installed_profiles_fast_dds_keeps_its_defaults(tmp_path):
    environ: dict[str, str] = {}
    assert choose_profile(environ, None, tmp_path) == "Fast DDS defaults (no shipped profile found in None)"
    assert choose_profile(environ, tmp_path, tmp_path) == f"Fast DDS defaults (no shipped profile found in {tmp_path})"
    assert environ == {}
