"""`threedoi make-test-checkpoint`: deterministic synthetic weights in the authors' format.

For tests and smoke runs only: the answers are meaningless. The predictor never uses such
weights unless it is given this file.
"""

from __future__ import annotations

import argparse

from ..network.config import TINY, VIT_B


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("make-test-checkpoint", help="write a synthetic checkpoint for tests", description=__doc__)
    p.add_argument("out", help="output file (.pth, or .safetensors)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0); the same seed gives the same file")
    p.add_argument("--tiny", action="store_true", help="a tiny image encoder for fast tests instead of ViT-B")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..checkpoint import make_test_checkpoint
    from ..io.files import sha256_file

    config = TINY if args.tiny else VIT_B
    path = make_test_checkpoint(args.out, seed=args.seed, config=config)
    print(f"wrote synthetic {config.name} checkpoint {path} (seed {args.seed}) sha256 {sha256_file(path)}")
    return 0
