"""Pieces shared by several subcommands: argument types, the model options, the error type."""

from __future__ import annotations

import argparse


class CommandError(Exception):
    """A failure the user can act on; printed as one line, exit status 1."""


def point_arg(text: str) -> tuple[float, float]:
    """argparse type for `X,Y` in pixels."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in pixels, got {text!r}") from None
    return x, y


def add_model_args(parser: argparse.ArgumentParser) -> None:
    """--checkpoint, --device, --precision: how every model-running command chooses its model."""
    from ..inference.runtime import DEVICES, PRECISIONS

    parser.add_argument(
        "--checkpoint",
        required=True,
        help="3DOI checkpoint (.pth as released, state dict, or .safetensors); "
        "synthetic:tiny or synthetic:vit_b for test weights",
    )
    parser.add_argument("--device", default="cpu", choices=DEVICES, help="where to run (default: cpu)")
    parser.add_argument(
        "--precision",
        default="auto",
        choices=PRECISIONS,
        help="auto (default): bf16 where the CPU has native bf16 products that measure faster, or on CUDA; else fp32, "
        "the exact path",
    )
