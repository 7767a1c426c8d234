"""Starting the interaction node as its own process, the way `ros2 run threedoi_ros
interaction_node` does: find `<prefix>/lib/threedoi_ros/interaction_node` through the ament index
and run it. Used by the bag harness and the tests (there is no launch system on PyPI)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Mapping
from pathlib import Path

PACKAGE = "threedoi_ros"
EXECUTABLE = "interaction_node"
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def executable_path(env: Mapping[str, str] | None = None, name: str = EXECUTABLE) -> Path:
    """`<prefix>/lib/threedoi_ros/<name>` of the package in the ament index of `env` (default: this
    process's environment), or FileNotFoundError saying how to make it exist.

    The lookup `ament_index_python.get_package_prefix` does, on a given environment: the first
    prefix of AMENT_PREFIX_PATH holding the package's marker in the resource index.
    """
    prefixes = (env if env is not None else os.environ).get("AMENT_PREFIX_PATH", "")
    for prefix in filter(None, prefixes.split(os.pathsep)):
        if (Path(prefix) / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file():
            path = Path(prefix) / "lib" / PACKAGE / name
            if not path.is_file():
                raise FileNotFoundError(f"{path} does not exist: rebuild the package with colcon")
            return path
    raise FileNotFoundError(
        f"package {PACKAGE} is not in the ament index (AMENT_PREFIX_PATH): build it with colcon and source "
        "install/setup.bash"
    )


def workspace_env(install: str | os.PathLike) -> dict[str, str]:
    """os.environ plus what `source <install>/setup.bash` sets (AMENT_PREFIX_PATH, PYTHONPATH, ...)."""
    setup = Path(install) / "setup.bash"
    if not setup.is_file():
        raise FileNotFoundError(f"{setup} is missing: build the workspace with colcon (scripts/setup does)")
    out = subprocess.run(["bash", "-c", f'source "{setup}" && env -0'], capture_output=True, check=True).stdout
    return dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)


def ros_arguments(
    parameters: Mapping[str, object], remappings: Mapping[str, str] | None = None, params_file: str | None = None
) -> list[str]:
    args = ["--ros-args"]
    if params_file:
        args += ["--params-file", params_file]
    for key, value in parameters.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        args += ["-p", f"{key}:={text}"]
    for src, dst in (remappings or {}).items():
        args += ["-r", f"{src}:={dst}"]
    return args


def _end_with_parent() -> None:
    """In the child before exec (Linux): SIGTERM when the parent dies, even by SIGKILL, so a
    killed harness never leaves a node running."""
    name = ctypes.util.find_library("c")
    if name:
        ctypes.CDLL(name).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


class NodeProcess:
    """The node in a child process; its output is kept (the last lines) for error reports."""

    def __init__(
        self,
        parameters: Mapping[str, object],
        remappings: Mapping[str, str] | None = None,
        env: Mapping[str, str] | None = None,
        params_file: str | None = None,
    ) -> None:
        env = dict(env if env is not None else os.environ)
        cmd = [str(executable_path(env)), *ros_arguments(parameters, remappings, params_file)]
        self.process = subprocess.Popen(
            cmd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            preexec_fn=_end_with_parent,
        )
        self._lines: deque[str] = deque(maxlen=2000)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self._lines.append(line.rstrip("\n"))

    @property
    def pid(self) -> int:
        return self.process.pid

    def output(self) -> str:
        return "\n".join(self._lines)

    def running(self) -> bool:
        return self.process.poll() is None

    def wait(self, timeout: float) -> int:
        code = self.process.wait(timeout)
        self._reader.join(5)
        return code

    def stop(self, timeout: float = 20.0) -> int:
        """SIGINT (a clean rclpy shutdown), then SIGKILL if it does not end in time; returns once
        the node has ended and been reaped, with its exit status.

        A SIGINT or SIGTERM to this process while it stops the node (say a SIGTERM whose handler
        raises SystemExit, arriving just after rclpy's own handler ended a spin) must not cut the
        wait short and leave the node running or unreaped: on the main thread both are blocked
        until the node is gone, and delivered then.
        """
        on_main = threading.current_thread() is threading.main_thread()
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM}) if on_main else None
        try:
            if self.running():
                self.process.send_signal(signal.SIGINT)
                try:
                    return self.wait(timeout)
                except subprocess.TimeoutExpired:
                    self.process.kill()
            return self.wait(timeout)
        finally:
            if previous is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, previous)

    def wait_for_output(self, text: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(text in line for line in list(self._lines)):
                return True
            if not self.running():
                return any(text in line for line in list(self._lines))
            time.sleep(0.05)
        return False
