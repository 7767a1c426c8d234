"""The pure core imports no ROS: it must run where rclpy is absent."""

from __future__ import annotations

import subprocess
import sys


def test_importing_every_core_module_loads_no_ros():
    code = (
        "import pkgutil, sys, importlib, threedoi_ros\n"
        "for m in pkgutil.walk_packages(threedoi_ros.__path__, 'threedoi_ros.'):\n"
        "    importlib.import_module(m.name)\n"
        "bad = sorted(n for n in sys.modules if n.split('.')[0] in ('rclpy', 'rosbags', 'sensor_msgs', 'std_msgs', 'geometry_msgs', 'visualization_msgs'))\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
