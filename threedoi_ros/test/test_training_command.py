"""`threedoi train` end to end on a one-image dataset in the authors' layout, tiny synthetic weights:
each mode trains, lowers the loss on its fixed batch, trains only what it should and writes
checkpoints the released-checkpoint loader reads; resume and Ctrl-C reach the uninterrupted run's
weights bit for bit; bad input stops with a one-line reason."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from threedoi_ros.checkpoint import load_network, synthetic_network
from threedoi_ros.cli import main
from threedoi_ros.training import trainer as trainer_module
from threedoi_ros.training.trainer import CHECKPOINT_KEYS, is_trainable

from training_data import DATASET, ONE_DOOR, write_tiny_dataset

INIT = "synthetic:tiny"


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("one_door"), entries=ONE_DOOR)


def train(root: Path, out: Path, mode: str, *extra: str) -> int:
    args = [str(root), "--dataset", DATASET, "--init", INIT, "--out", str(out), "--mode", mode, "--batch-size", "1"]
    return main(["train", *args, *extra])


def rows(out: Path, kind: str = "train") -> list[dict]:
    with open(out / "metrics.csv", newline="") as f:
        return [r for r in csv.DictReader(f) if r["kind"] == kind]


@pytest.mark.parametrize("mode", ["full", "decoders", "heads"])
def test_each_mode_lowers_the_loss_and_writes_loadable_checkpoints(root, tmp_path, mode):
    out = tmp_path / "run"
    epochs = 2 if mode == "full" else 3  # the full mode's steps are the slow ones
    assert train(root, out, mode, "--epochs", str(epochs), "--val-every", "10") == 0
    losses = [float(r["loss_total"]) for r in rows(out)]
    assert len(losses) == epochs and losses[-1] < losses[0]  # one image: the same batch every step
    validations = rows(out, "val")
    assert [int(r["epoch"]) for r in validations] == [0, epochs - 1] and validations[0]["val_mask"] != ""
    start = synthetic_network(INIT).state_dict()
    for name in ("last.pth", "best.pth"):
        state = torch.load(out / name, map_location="cpu", weights_only=True)
        assert set(CHECKPOINT_KEYS) <= set(state)
        assert set(state["model"]) == set(start)
        net = load_network(out / name)  # what the predictor, the node and bag eval load
        assert set(net.state_dict()) == set(start)
    trained = torch.load(out / "last.pth", map_location="cpu", weights_only=True)["model"]
    params = dict(synthetic_network(INIT).named_parameters())
    for key, value in trained.items():
        if key in params and not is_trainable(key, mode):
            assert torch.equal(value, start[key]), key
    changed = [k for k in params if is_trainable(k, mode) and not torch.equal(trained[k], start[k])]
    assert changed
    assert (out / "config.yaml").is_file() and (out / "curves.png").is_file()


@pytest.mark.parametrize("mode", ["decoders", "heads"])
def test_resume_reaches_the_uninterrupted_weights_bit_for_bit(root, tmp_path, mode):
    whole, split = tmp_path / "whole", tmp_path / "split"
    common = ("--val-split", "none", "--lr", "1e-3")
    assert train(root, whole, mode, "--epochs", "2", *common) == 0
    assert train(root, split, mode, "--epochs", "1", *common) == 0
    assert train(root, split, mode, "--epochs", "2", "--resume", *common) == 0
    a = torch.load(whole / "last.pth", weights_only=True)
    b = torch.load(split / "last.pth", weights_only=True)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert a["step"] == b["step"] == 2
    assert [r["loss_total"] for r in rows(whole)] == [r["loss_total"] for r in rows(split)]


def test_ctrl_c_saves_a_state_that_resumes_to_the_same_weights(root, tmp_path, monkeypatch):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    common = ("--val-split", "none", "--epochs", "3")
    assert train(root, whole, "heads", *common) == 0
    real_step = trainer_module.Trainer.train_step
    calls = []

    def interrupted(self, groups):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_step(self, groups)

    monkeypatch.setattr(trainer_module.Trainer, "train_step", interrupted)
    assert train(root, cut, "heads", *common) == 130
    assert torch.load(cut / "last.pth", weights_only=True)["step"] == 1
    monkeypatch.setattr(trainer_module.Trainer, "train_step", real_step)
    assert train(root, cut, "heads", *common, "--resume") == 0
    a = torch.load(whole / "last.pth", weights_only=True)["model"]
    b = torch.load(cut / "last.pth", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_bad_input_exits_with_a_one_line_reason(root, tmp_path, capsys):
    not_a_checkpoint = tmp_path / "notes.pth"
    not_a_checkpoint.write_text("not a checkpoint")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    cases = [
        ([str(tmp_path / "nowhere"), "--dataset", DATASET, "--init", INIT], "no such dataset root"),
        ([str(root), "--dataset", "no_such_set", "--init", INIT], "not found"),
        ([str(root), "--dataset", "../up", "--init", INIT], "dataset"),
        ([str(root), "--dataset", DATASET, "--init", str(not_a_checkpoint)], "notes.pth"),
        ([str(root), "--dataset", DATASET, "--init", INIT, "--epochs", "0"], "epochs"),
    ]
    for args, fragment in cases:
        out = tmp_path / f"run_{len(fragment)}"
        assert main(["train", *args, "--out", str(out), "--mode", "heads"]) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and fragment in err, err
    assert main(["train", str(root), "--dataset", DATASET, "--init", INIT, "--out", str(blocker / "run")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not writable" in err, err
