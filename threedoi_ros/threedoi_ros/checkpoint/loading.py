"""Reading and checking 3DOI checkpoints.

The authors' file is a `torch.save` of a dict whose "model" entry is the state dict (other entries
such as "optimizer" are ignored). A bare state dict and `.safetensors` load too. Files are never
unpickled beyond plain tensors and containers (`weights_only=True`), and the key set and shapes
must match the network exactly.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..io.torch_files import DataFileError, load_weights_only
from ..network.config import CONFIGS, VIT_B, EncoderConfig
from ..network.model import ThreeDOINet

SHOW_NAMES = 3


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message is one line naming the file and the reason."""


def _first(names: list[str]) -> str:
    shown = ", ".join(names[:SHOW_NAMES])
    return shown + (", ..." if len(names) > SHOW_NAMES else "")


def _load_torch(path: Path) -> object:
    try:
        return load_weights_only(path)
    except DataFileError as exc:
        raise CheckpointError(f"{path}: not a loadable checkpoint: {exc.reason}") from None


def _load_safetensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: truncated or corrupt safetensors file ({' '.join(str(exc).split())})") from None


def _is_safetensors(path: Path) -> bool:
    """Recognise safetensors by content (a little-endian header length, then a JSON object), so
    that a file is read by what it is, not by its name."""
    with open(path, "rb") as f:
        head = f.read(9)
    if len(head) < 9 or head[8:9] != b"{":
        return False
    return int.from_bytes(head[:8], "little") < path.stat().st_size


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The state dict stored in `path`, or CheckpointError saying why there is none."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if _is_safetensors(path):
        return _load_safetensors(path)
    obj = _load_torch(path)
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(f"{path}: not a checkpoint: expected a state dict or a dict with a 'model' entry")
    not_tensors = [str(k) for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise CheckpointError(
            f"{path}: not a state dict: {len(not_tensors)} entries are not tensors ({_first(not_tensors)}); "
            "expected a state dict or a dict with a 'model' entry"
        )
    return obj


def detect_config(state_dict: dict[str, torch.Tensor]) -> EncoderConfig:
    """ViT-B unless the file is one of our tiny test checkpoints (recognised by its width)."""
    pos = state_dict.get("image_encoder.pos_embed")
    for config in CONFIGS.values():
        if pos is not None and pos.shape[-1] == config.embed_dim:
            return config
    return VIT_B


def check_state_dict(
    state_dict: dict[str, torch.Tensor], expected: dict[str, torch.Size], source: str, config: EncoderConfig
) -> None:
    """Raise CheckpointError listing missing, unexpected and mis-shaped keys (first few, with counts)."""
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    misshaped = [
        f"{k} {tuple(state_dict[k].shape)} in file, {tuple(expected[k])} expected"
        for k in expected
        if k in state_dict and state_dict[k].shape != expected[k]
    ]
    problems = [
        f"{len(names)} {kind} ({_first(names)})"
        for kind, names in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped))
        if names
    ]
    if problems:
        raise CheckpointError(f"{source}: does not match the 3DOI {config.name} network: " + "; ".join(problems))


def load_network(path: str | os.PathLike, config: EncoderConfig | None = None) -> ThreeDOINet:
    """Build the network for `path` and load it strictly; the network is in eval mode on the CPU."""
    state_dict = read_state_dict(path)
    config = config or detect_config(state_dict)
    net = ThreeDOINet(config)
    expected = {k: v.shape for k, v in net.state_dict().items()}
    check_state_dict(state_dict, expected, str(path), config)
    bad = [k for k, v in state_dict.items() if not v.is_floating_point()]
    if bad:
        raise CheckpointError(f"{path}: {len(bad)} tensors are not floating point ({_first(bad)})")
    net.load_state_dict(state_dict, strict=True)
    return net.eval()
