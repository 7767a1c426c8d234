"""`threedoi bench`: checkpoint load, image encoding and query decoding times and peak memory.

Synthetic weights cost exactly what the real ones do; `--synthetic` uses them only when asked.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from .common import CommandError, read_rgb


def register(sub: argparse._SubParsersAction) -> None:
    from ..predictor import DEVICES, PRECISIONS

    p = sub.add_parser("bench", help="time the predictor on this machine", description=__doc__)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="3DOI checkpoint to time")
    source.add_argument("--synthetic", action="store_true", help="time a synthetic ViT-B checkpoint written to a temporary folder")
    p.add_argument("--image", default=None, help="photo to run on (default: the first test photo)")
    p.add_argument("--device", default="cpu", choices=DEVICES)
    p.add_argument("--precision", default="fp32", choices=PRECISIONS)
    p.add_argument("--repeats", type=int, default=3, help="timed runs per stage (default 3)")
    p.set_defaults(run=run)


def default_image() -> Path:
    return Path(__file__).resolve().parents[2] / "test" / "data" / "images" / "AR_0Mi_dDnmF2Y_6_2610_15.jpg"


def run(args: argparse.Namespace) -> int:
    from ..benchmark import Row, cpu_model, format_table, peak_rss_mib, query_points, timed
    from ..checkpoint import make_test_checkpoint
    from ..predictor import Predictor

    image = Path(args.image) if args.image else default_image()
    if not image.is_file():
        raise CommandError(f"{image}: no such image (pass --image)")
    rgb = read_rgb(image)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint or make_test_checkpoint(Path(tmp) / "synthetic_vit_b.pth")
        start = time.perf_counter()
        predictor = Predictor.from_checkpoint(checkpoint, device=args.device, precision=args.precision)
        rows = [Row("load checkpoint", [time.perf_counter() - start], peak_rss_mib())]
    predictor.set_image(rgb)  # warm-up
    rows.append(Row("set_image (encode + depth)", timed(lambda: predictor.set_image(rgb), args.repeats), peak_rss_mib()))
    for n in (1, 5, 15):
        points = query_points(rgb, n)
        predictor.predict(points)
        rows.append(Row(f"predict, {n} point{'s' if n > 1 else ''}", timed(lambda: predictor.predict(points), args.repeats), peak_rss_mib()))
    print(f"machine: {cpu_model()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"model: {predictor.net.encoder_config.name}, device {predictor.device}, precision {predictor.precision}, image {rgb.shape[1]}x{rgb.shape[0]}")
    print(format_table(["stage", "median s", "min s", "runs", "peak RSS MiB"], [r.cells() for r in rows]))
    return 0
