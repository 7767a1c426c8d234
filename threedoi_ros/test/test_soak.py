"""The soak (scripts/soak.py) for one minute, as CI runs it: the node under a 30 Hz stream with
clicks, tracking switched, camera restarts at other resolutions, depth and subscribers coming and
going must stay alive, answer, fail no job and stay within the soak's memory bound."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import REPO
from ros_helpers import WORKSPACE, install_env, new_domain_id

pytestmark = pytest.mark.ros


def test_a_one_minute_soak_passes_its_checks():
    args = ["--minutes", "1", "--phase", "5", "--report", "10", "--domain", str(new_domain_id())]
    done = subprocess.run(
        [sys.executable, str(WORKSPACE / "scripts" / "soak.py"), *args],
        env=install_env(),
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert any(line.startswith("| min | answers | latency p50 s") for line in lines), done.stdout
    assert sum(line.startswith("ok   ") for line in lines) == 4, done.stdout
