"""Synthetic weights in the authors' exact format, for tests, demos and benchmarks only.

Nothing falls back to them: a caller asks for them by name (`synthetic:<config>[:seed]`,
`threedoi make-test-checkpoint`, `threedoi bench --synthetic`). Their answers are meaningless.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch
from torch import nn

from ..io.files import atomic_path
from ..network.config import CONFIGS, VIT_B, EncoderConfig
from ..network.model import ThreeDOINet

SYNTHETIC_PREFIX = "synthetic:"


def is_synthetic(spec: str) -> bool:
    """Whether a checkpoint argument names synthetic weights (`synthetic:<config>[:seed]`)."""
    return spec.startswith(SYNTHETIC_PREFIX)


def synthetic_config(spec: str) -> tuple[EncoderConfig, int]:
    """`synthetic:<vit_b|tiny>[:seed]` -> (configuration, seed), or ValueError."""
    name, _, seed = spec[len(SYNTHETIC_PREFIX) :].partition(":") if is_synthetic(spec) else ("", "", "")
    if name not in CONFIGS or (seed and not seed.isdigit()):
        raise ValueError(f"checkpoint: {spec!r} is not synthetic:<{'|'.join(CONFIGS)}>[:seed]")
    return CONFIGS[name], int(seed or 0)


def synthetic_network(spec: str) -> ThreeDOINet:
    """The float32 network with the synthetic weights `spec` names (`synthetic_config`)."""
    config, seed = synthetic_config(spec)
    net = ThreeDOINet(config)
    net.load_state_dict(synthetic_state_dict(config, seed))
    return net


def synthetic_state_dict(config: EncoderConfig, seed: int) -> dict[str, torch.Tensor]:
    """Deterministic random weights with the released key set, for tests and smoke runs only.

    Every tensor is non-trivial (norm gains near 1, small biases, non-zero position tables) so
    that tests exercise every parameter; weights are scaled by 1/sqrt(fan-in) so activations stay
    in a sensible range through all blocks.
    """
    generator = torch.Generator().manual_seed(seed)
    net = ThreeDOINet(config)
    modules = dict(net.named_modules())
    out: dict[str, torch.Tensor] = {}
    for name, tensor in net.state_dict().items():
        owner = modules[name.rpartition(".")[0]]
        noise = torch.randn(tensor.shape, generator=generator)
        if tensor.ndim == 1:
            out[name] = (1.0 if name.endswith(".weight") else 0.0) + 0.05 * noise
        elif isinstance(owner, nn.Embedding) or name.endswith("gaussian_matrix"):
            out[name] = noise  # learned tokens and the Fourier matrix are unit-scale in SAM
        elif "rel_pos" in name or name.endswith("pos_embed"):
            out[name] = 0.1 * noise
        else:
            # A stride-2, kernel-2 transposed conv feeds each output from one input pixel.
            fan_in = tensor.shape[0] if isinstance(owner, nn.ConvTranspose2d) else math.prod(tensor.shape[1:])
            out[name] = noise / math.sqrt(fan_in)
    return out


def make_test_checkpoint(out: str | os.PathLike, seed: int = 0, config: EncoderConfig = VIT_B) -> Path:
    """Write a synthetic checkpoint in the authors' format ({"model": state_dict}) atomically."""
    out = Path(out)
    state = {"model": synthetic_state_dict(config, seed)}
    with atomic_path(out) as tmp:
        if out.suffix == ".safetensors":
            from safetensors.torch import save_file

            save_file(state["model"], str(tmp))
        else:
            # Through a file object, so the archive's root folder is always "archive" and the
            # bytes do not depend on the (temporary) file name.
            with open(tmp, "wb") as f:
                torch.save(state, f)
    return out
