"""Training with two processes (torchrun, gloo on the CPU): after a few steps their weights equal
one process that computes the two processes' batches as two loss groups and averages them."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from threedoi_ros.checkpoint import synthetic_network
from threedoi_ros.cli import main

from conftest import REPO
from training_data import DATASET, write_tiny_dataset


@pytest.mark.slow  # starts two Python processes
def test_two_processes_reach_the_weights_of_one_process_with_two_groups(tmp_path):
    root = write_tiny_dataset(tmp_path / "data")  # two training images: one each per step
    common = ["--dataset", DATASET, "--init", "synthetic:tiny", "--mode", "heads", "--val-split", "none"]
    common += ["--epochs", "3", "--batch-size", "1", "--lr", "1e-3"]
    assert main(["train", str(root), *common, "--groups", "2", "--out", str(tmp_path / "one")]) == 0
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    command = [*launcher, "-m", "threedoi_ros.cli", "train", str(root), *common, "--out", str(tmp_path / "two")]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    one = torch.load(tmp_path / "one" / "last.pth", weights_only=True)
    two = torch.load(tmp_path / "two" / "last.pth", weights_only=True)
    assert one["step"] == two["step"] == 3
    assert all(torch.equal(one["model"][k], two["model"][k]) for k in one["model"])
    init = synthetic_network("synthetic:tiny").state_dict()
    assert any(not torch.equal(init[k], one["model"][k]) for k in init)  # it trained
