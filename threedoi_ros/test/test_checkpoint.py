"""Loading checkpoints strictly, safely, and with one-line reasons for every bad file."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch

from threedoi_ros import CheckpointError, Predictor
from threedoi_ros.checkpoint import load_network, make_test_checkpoint, read_state_dict
from threedoi_ros.io.files import sha256_file
from threedoi_ros.network.config import TINY

from conftest import PHOTOS, predict_with_checkpoint


def _tiny_state(tiny_checkpoint: Path) -> dict[str, torch.Tensor]:
    return torch.load(tiny_checkpoint, weights_only=True)["model"]


def _assert_one_line(exc: pytest.ExceptionInfo, path: Path) -> str:
    message = str(exc.value)
    assert "\n" not in message and str(path) in message
    return message


def test_full_size_synthetic_checkpoint_loads_strictly(vit_b_checkpoint, vit_b_keys):
    state = torch.load(vit_b_checkpoint, weights_only=True)
    assert list(state) == ["model"]
    assert [(k, tuple(v.shape)) for k, v in state["model"].items()] == vit_b_keys
    net = load_network(vit_b_checkpoint)
    assert net.encoder_config.name == "vit_b"
    for key, value in state["model"].items():
        assert torch.equal(net.state_dict()[key], value), key


def test_make_test_checkpoint_is_deterministic(tmp_path):
    a = make_test_checkpoint(tmp_path / "a.pth", seed=5, config=TINY)
    b = make_test_checkpoint(tmp_path / "b.pth", seed=5, config=TINY)
    c = make_test_checkpoint(tmp_path / "c.pth", seed=6, config=TINY)
    assert sha256_file(a) == sha256_file(b) != sha256_file(c)


def test_authors_dict_with_other_entries_loads(tmp_path, tiny_checkpoint):
    path = tmp_path / "with_optimizer.pth"
    torch.save(
        {"model": _tiny_state(tiny_checkpoint), "optimizer": {"state": {}, "lr": 1e-4}, "stats": {"epoch": 3}}, path
    )
    assert load_network(path).encoder_config.name == "tiny"


def test_bare_state_dict_and_safetensors_load(tmp_path, tiny_checkpoint):
    from safetensors.torch import save_file

    state = _tiny_state(tiny_checkpoint)
    torch.save(state, tmp_path / "bare.pth")
    save_file(state, str(tmp_path / "w.safetensors"))
    for path in (tmp_path / "bare.pth", tmp_path / "w.safetensors"):
        net = load_network(path)
        assert torch.equal(net.state_dict()["depth_query.weight"], state["depth_query.weight"])


def _save_modified(tmp_path: Path, state: dict, name: str) -> Path:
    path = tmp_path / name
    torch.save({"model": state}, path)
    return path


def test_missing_key_is_named(tmp_path, tiny_checkpoint):
    state = _tiny_state(tiny_checkpoint)
    del state["mask_decoder.axis_embed.layers.2.bias"]
    path = _save_modified(tmp_path, state, "missing.pth")
    with pytest.raises(CheckpointError) as exc:
        load_network(path)
    assert "1 missing (mask_decoder.axis_embed.layers.2.bias)" in _assert_one_line(exc, path)


def test_many_missing_keys_show_first_few_and_count(tmp_path, tiny_checkpoint):
    state = _tiny_state(tiny_checkpoint)
    dropped = [k for k in state if k.startswith("depth_decoder.")]
    for k in dropped:
        del state[k]
    path = _save_modified(tmp_path, state, "many.pth")
    with pytest.raises(CheckpointError) as exc:
        load_network(path)
    message = _assert_one_line(exc, path)
    assert f"{len(dropped)} missing ({dropped[0]}, {dropped[1]}, {dropped[2]}, ...)" in message


def test_unexpected_key_is_named(tmp_path, tiny_checkpoint):
    state = _tiny_state(tiny_checkpoint)
    state["mask_decoder.extra_head.weight"] = torch.zeros(3)
    path = _save_modified(tmp_path, state, "extra.pth")
    with pytest.raises(CheckpointError) as exc:
        load_network(path)
    assert "1 unexpected (mask_decoder.extra_head.weight)" in _assert_one_line(exc, path)


def test_wrong_shape_is_named_with_both_shapes(tmp_path, tiny_checkpoint):
    state = _tiny_state(tiny_checkpoint)
    state["depth_query.weight"] = torch.zeros(3, 256)
    path = _save_modified(tmp_path, state, "shape.pth")
    with pytest.raises(CheckpointError) as exc:
        load_network(path)
    assert "1 mis-shaped (depth_query.weight (3, 256) in file, (2, 256) expected)" in _assert_one_line(exc, path)


def test_vit_b_file_checked_against_vit_b(tmp_path, tiny_checkpoint):
    """A file with a wrong-width encoder is reported against ViT-B, the network real files use."""
    state = _tiny_state(tiny_checkpoint)
    state["image_encoder.pos_embed"] = torch.zeros(1, 64, 64, 100)
    path = _save_modified(tmp_path, state, "odd.pth")
    with pytest.raises(CheckpointError, match="does not match the 3DOI vit_b network"):
        load_network(path)


def test_truncated_file_is_rejected(tmp_path, tiny_checkpoint):
    data = tiny_checkpoint.read_bytes()
    path = tmp_path / "truncated.pth"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError) as exc:
        read_state_dict(path)
    assert "truncated or corrupt" in _assert_one_line(exc, path)


def test_truncated_safetensors_is_rejected(tmp_path, tiny_checkpoint):
    from safetensors.torch import save_file

    full = tmp_path / "full.safetensors"
    save_file(_tiny_state(tiny_checkpoint), str(full))
    path = tmp_path / "cut.safetensors"
    path.write_bytes(full.read_bytes()[:100_000])
    with pytest.raises(CheckpointError) as exc:
        read_state_dict(path)
    assert "truncated or corrupt" in _assert_one_line(exc, path)


class _Payload:
    def __reduce__(self):
        return (exec, ("open(__import__('os').environ['PWNED_MARKER'], 'w').write('x')",))


def test_pickle_with_code_payload_is_refused_and_not_run(tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("PWNED_MARKER", str(marker))
    path = tmp_path / "evil.pth"
    torch.save({"model": {"x": torch.zeros(1)}, "trap": _Payload()}, path)
    with pytest.raises(CheckpointError) as exc:
        read_state_dict(path)
    assert "arbitrary unpickling" in _assert_one_line(exc, path)
    assert not marker.exists()
    # the same payload as a plain (non-zip) pickle
    legacy = tmp_path / "evil_legacy.pth"
    legacy.write_bytes(pickle.dumps(_Payload()))
    with pytest.raises(CheckpointError):
        read_state_dict(legacy)
    assert not marker.exists()


@pytest.mark.parametrize("kind", ["jpeg", "text", "list", "empty", "dict_of_numbers", "missing"])
def test_files_that_are_not_checkpoints(tmp_path, kind):
    path = tmp_path / f"{kind}.pth"
    if kind == "jpeg":
        path.write_bytes(PHOTOS[0].read_bytes())
    elif kind == "text":
        path.write_text('{"model": "not really"}\n')
    elif kind == "list":
        torch.save([torch.zeros(1)], path)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "dict_of_numbers":
        torch.save({"a": 1, "b": 2}, path)
    with pytest.raises(CheckpointError) as exc:
        read_state_dict(path)
    _assert_one_line(exc, path)


def test_predictor_from_checkpoint_raises_value_error(tmp_path):
    with pytest.raises(ValueError, match="no such checkpoint file"):
        Predictor.from_checkpoint(tmp_path / "absent.pth")
    with pytest.raises(ValueError, match="config"):
        Predictor.from_checkpoint(tmp_path / "absent.pth", config="vit_h")


def test_cli_reports_bad_checkpoint_in_one_line(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"\x80\x04garbage")
    proc = predict_with_checkpoint(bad, tmp_path / "o")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()
