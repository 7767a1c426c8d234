"""The shipped Fast DDS profiles: the one for Jazzy's Fast DDS 2 (the tested line: the wheels here)
loads without a parser error through the variable Fast DDS 2 reads, and the parser does reject the
profile written for Fast DDS 3 (so a file that is silently not read, or a silent fallback to the
3 s default, would be caught)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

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
