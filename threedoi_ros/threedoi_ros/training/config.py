"""A training run's configuration: every choice the loop makes, with the authors' values as defaults
(docs/training.md, "The recipe"), written to RUN_DIR/config.yaml and into every checkpoint."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields

import yaml

from ..evaluation.scoring import COLUMNS
from ..io.files import write_text_atomic
from .losses import PRESETS

MODES = ("full", "decoders", "heads")
PRECISIONS = ("fp32", "fp16", "bf16")
# Gradient clipping (quirk Q1). "unscaled": the true gradient norm (the evident intent);
# "scaled": the authors' order, on fp16 loss-scaled gradients before the scaler unscales them;
# "fixed-scale": that rule for a constant scale 2^16 (the scaler's initial one), on any device;
# "none": no clipping.
CLIPS = ("unscaled", "scaled", "fixed-scale", "none")
FIXED_LOSS_SCALE = 2.0**16
# Which validation column keeps best.pth: higher is better except for the KL divergence.
LOWER_IS_BETTER = ("affordance_kl",)


@dataclass(frozen=True)
class TrainConfig:
    """What a run trains on, how, and from what. `init` is a 3DOI checkpoint path (loaded strictly) or
    `synthetic:<config>[:seed]`. Batches: `batch_size` images per loss group (the authors' 2 per
    GPU), `groups` groups per process per step; a step of P processes trains on
    P x groups x batch_size images, each group's loss normalised over its own images (quirk Q8)."""

    root: str
    dataset: str
    init: str
    mode: str
    split: str = "train"
    val_split: str | None = "val"
    depth_root: str | None = None
    epochs: int = 200
    batch_size: int = 2
    groups: int = 1
    lr: float = 1e-4
    lr_image_encoder: float | None = None  # a second group for the encoder (quirk Q2); None: one group at `lr`
    weight_decay: float = 1e-4
    lr_step: int = 500  # StepLR: the rate times lr_gamma every lr_step epochs (never, in 200 epochs)
    lr_gamma: float = 0.1
    loss_weights: str = "sam"
    clip: str = "unscaled"
    clip_norm: float = 0.1
    precision: str = "fp32"
    device: str = "cpu"
    val_every: int = 5
    select: str = "mask"
    seed: int = 3
    skip_bad: bool = False

    def __post_init__(self) -> None:
        choices = (
            ("mode", MODES),
            ("precision", PRECISIONS),
            ("clip", CLIPS),
            ("loss_weights", PRESETS),
            ("select", COLUMNS),
        )
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: expected one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        for name in ("epochs", "batch_size", "groups", "val_every", "lr_step"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive number, got {getattr(self, name)}")
        for name in ("lr", "clip_norm", "lr_gamma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive number, got {getattr(self, name)}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay: expected a number >= 0, got {self.weight_decay}")
        if self.precision != "fp32" and not self.device.startswith("cuda"):
            raise ValueError(f"precision {self.precision}: autocast training runs on CUDA only; the CPU trains in fp32")
        if self.clip == "scaled" and self.precision != "fp16":
            raise ValueError(
                "clip scaled: the authors' rule clips fp16 loss-scaled gradients; it needs --precision fp16"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"config: unknown settings {', '.join(unknown)}")
        return cls(**values)

    def differences(self, other: TrainConfig, ignore: tuple[str, ...] = ()) -> list[str]:
        """`name: ours != theirs` for each setting that differs, except those in `ignore`."""
        return [
            f"{f.name}: {getattr(self, f.name)!r} != {getattr(other, f.name)!r}"
            for f in fields(self)
            if f.name not in ignore and getattr(self, f.name) != getattr(other, f.name)
        ]


def write_config(path: str | os.PathLike, config: TrainConfig) -> None:
    write_text_atomic(path, yaml.safe_dump(config.to_dict(), sort_keys=False))
