"""Shared fixtures: synthetic checkpoints written to disk once per session, and the test photos."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

TEST_DIR = Path(__file__).resolve().parent
DATA = TEST_DIR / "data"
PHOTOS = sorted((DATA / "images").iterdir())
REPO = TEST_DIR.parent

sys.path.insert(0, str(TEST_DIR))  # for `import reference`


def load_rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="session")
def photos() -> dict[str, np.ndarray]:
    return {p.name: load_rgb(p) for p in PHOTOS}


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    from threedoi_ros.checkpoint import make_test_checkpoint
    from threedoi_ros.network.config import TINY

    return make_test_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pth", seed=0, config=TINY)


@pytest.fixture(scope="session")
def vit_b_checkpoint(tmp_path_factory) -> Path:
    from threedoi_ros.checkpoint import make_test_checkpoint

    return make_test_checkpoint(tmp_path_factory.mktemp("ckpt") / "vit_b.pth", seed=0)


@pytest.fixture(scope="session")
def tiny_predictor(tiny_checkpoint):
    from threedoi_ros import Predictor

    return Predictor.from_checkpoint(tiny_checkpoint, precision="fp32")


@pytest.fixture(scope="session")
def vit_b_keys() -> list[tuple[str, tuple[int, ...]]]:
    """The released checkpoint's 585 keys and shapes (copied from the reference checkpoint_keys.tsv)."""
    rows = []
    for line in (DATA / "checkpoint_keys.tsv").read_text().splitlines():
        key, shape = line.split("\t")
        rows.append((key, tuple(int(s) for s in shape.strip("()").split(",") if s.strip())))
    return rows


@pytest.fixture
def subnormal_floats() -> None:
    """IEEE subnormals on this thread again: a Predictor flushes them to zero on the thread that
    configures it (faster CPU inference), and Hypothesis refuses to draw floats in that state."""
    import torch

    torch.set_flush_denormal(False)


def predict_with_checkpoint(checkpoint: Path, out: Path) -> subprocess.CompletedProcess:
    """`threedoi predict` of the first photo at one point with `checkpoint`, its output captured."""
    command = [sys.executable, "-m", "threedoi_ros.cli", "predict", str(PHOTOS[0]), "--point", "10,10"]
    return subprocess.run(
        [*command, "--checkpoint", str(checkpoint), "--out", str(out)], capture_output=True, text=True
    )
