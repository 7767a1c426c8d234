"""The pure core imports no ROS and nothing of the ROS side: it must run where rclpy is absent, and
the dependency goes one way (nodes, msg_adapters and bags use the core, never the reverse)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "threedoi_ros"
ROS_SIDE = ("bags", "nodes", "msg_adapters")
ROS = ("rclpy", "rosbags", "sensor_msgs", "std_msgs", "geometry_msgs", "visualization_msgs", "threedoi_msgs")


def test_importing_every_core_module_loads_no_ros():
    code = (
        "import pkgutil, sys, importlib, threedoi_ros\n"
        "for m in pkgutil.walk_packages(threedoi_ros.__path__, 'threedoi_ros.'):\n"
        "    if not m.name.endswith('__main__'):\n"
        "        importlib.import_module(m.name)\n"
        f"bad = sorted(n for n in sys.modules if n.split('.')[0] in {ROS + ROS_SIDE!r})\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_no_core_module_names_the_ros_side_even_lazily():
    """Imports inside functions too: the `threedoi bag` command joins through an entry point."""
    offenders = []
    for path in CORE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(CORE)}: {n}" for n in names if n.split(".")[0] in ROS + ROS_SIDE]
    assert not offenders
