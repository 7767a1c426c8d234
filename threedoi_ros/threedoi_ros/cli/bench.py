"""`threedoi bench`: the exact (fp32) and the fast path side by side on the same photos.

Prints per-stage times with the fast/exact ratio, the peak memory of each path, how closely the
fast path agrees with the exact one, and the fraction of the bf16 arithmetic floor the fast
encoder reaches. Synthetic weights cost exactly what the real ones do; `--synthetic` uses them
only when asked (timings are then real, agreement figures are indicative only).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from ..io.images import read_rgb
from .common import CommandError

DEFAULT_IMAGES = Path(__file__).resolve().parents[2] / "test" / "data" / "images"


def register(sub: argparse._SubParsersAction) -> None:
    from ..inference.runtime import DEVICES

    p = sub.add_parser("bench", help="time and compare the exact and fast paths", description=__doc__)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="3DOI checkpoint to time")
    source.add_argument(
        "--synthetic", action="store_true", help="a synthetic ViT-B checkpoint written to a temporary folder"
    )
    p.add_argument(
        "--images", default=str(DEFAULT_IMAGES), help="folder of photos (default: the repository's test photos)"
    )
    p.add_argument("--device", default="cpu", choices=DEVICES)
    p.add_argument(
        "--fast", default="auto", choices=("auto", "bf16", "fp16"), help="the fast path's precision (default auto)"
    )
    p.add_argument("--points", type=int, default=5, help="query points per photo for the agreement figures (default 5)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per stage (default 3)")
    p.add_argument(
        "--skip-memory", action="store_true", help="do not start the two child processes that measure peak memory"
    )
    p.set_defaults(run=run)


def _photos(folder: Path) -> list[Path]:
    photos = (
        sorted(p for p in folder.glob("*") if p.suffix.lower() in {".jpg", ".jpeg", ".png"}) if folder.is_dir() else []
    )
    if not photos:
        raise CommandError(f"{folder}: no .jpg/.png photos (pass --images)")
    return photos


def run(args: argparse.Namespace) -> int:
    from ..checkpoint import make_test_checkpoint
    from ..inference import benchmark as bm
    from ..inference.predictor import Predictor

    paths = _photos(Path(args.images))
    photos = [read_rgb(p) for p in paths]
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = (
            Path(args.checkpoint) if args.checkpoint else make_test_checkpoint(Path(tmp) / "synthetic_vit_b.pth")
        )
        start = time.perf_counter()
        exact = Predictor.from_checkpoint(checkpoint, device=args.device, precision="fp32")
        load_s = time.perf_counter() - start
        fast = Predictor.from_checkpoint(checkpoint, device=args.device, precision=args.fast)
        if fast.precision == "fp32":
            raise CommandError("this device has no fast path (no AMX bf16, no CUDA): only fp32 runs here")
        memory = (
            {}
            if args.skip_memory
            else {p: bm.peak_memory_of_path(checkpoint, p, paths[0], args.device) for p in ("fp32", fast.precision)}
        )

        timed = photos[0]
        t_exact, t_fast = bm.time_paths([exact, fast], timed, args.repeats)
        shares = bm.stage_time_shares([exact, fast], timed) if args.device == "cpu" else None
        agreement = bm.fidelity(exact, fast, photos, args.points)
        flops = bm.encoder_flops(exact, timed)  # the model's arithmetic, not the fast path's folded attention
        rate = bm.bf16_gemm_rate()

    print(f"machine: {bm.cpu_model()}; torch {torch.__version__}; exact: {exact.describe()}; fast: {fast.describe()}")
    print(
        f"photo timed: {paths[0].name} ({timed.shape[1]}x{timed.shape[0]}); checkpoint load {load_s:.2f} s; "
        f"median of {args.repeats} runs, the two paths taking turns\n"
    )
    rows = []
    for name, attr, target_exact, target_fast in (
        ("image encoding (set_image)", "encode", "<= 5.0", "<= 1.0"),
        ("decode, per query", "decode_per_query", "", ""),
        ("postprocess, 5 queries", "postprocess", "", ""),
        ("5 queries on an encoded image", "five_queries", "<= 0.150", "<= 0.100"),
        ("whole predict, 5 queries", "whole_five", "<= 5.5", "<= 1.3"),
        ("predict, 1 query", "predict_1", "", ""),
        ("predict, 15 queries", "predict_15", "", ""),
    ):
        e, f = getattr(t_exact, attr), getattr(t_fast, attr)
        rows.append([name, f"{e:.3f}", f"{f:.3f}", f"{f / e:.2f}", target_exact, target_fast])
    if memory:
        rows.append(
            [
                "peak RSS MiB (own process)",
                f"{memory['fp32']:.0f}",
                f"{memory[fast.precision]:.0f}",
                f"{memory[fast.precision] / memory['fp32']:.2f}",
                "<= 2500",
                "<= 2500",
            ]
        )
    print(
        bm.format_table(
            ["stage (seconds)", "exact fp32", f"fast {fast.precision}", "fast/exact", "target exact", "target fast"],
            rows,
        )
    )

    print(f"\nfast vs exact on {agreement.queries} queries ({args.points} per photo, {len(photos)} photos):")
    fid_rows = [
        ["mask IoU, mean", f"{agreement.mask_iou_mean:.4f}", ">= 0.98"],
        ["mask IoU, min", f"{agreement.mask_iou_min:.4f}", ">= 0.95"],
        *[[f"same {head} class", f"{100 * v:.1f}%", ">= 98%"] for head, v in agreement.argmax_agreement.items()],
        ["affordance SIM, mean", f"{agreement.affordance_sim_mean:.4f}", ">= 0.95"],
        ["axis EA-score, mean", f"{agreement.axis_ea_mean:.4f}", ">= 0.95"],
        ["depth relative error", f"{100 * agreement.depth_relative_error:.2f}%", "<= 2%"],
    ]
    print(bm.format_table(["agreement", "value", "target"], fid_rows))

    if shares is not None:
        print("\nwhere the time goes (one profiled run per stage; operators' self time on the calling thread):")
        share_rows = []
        for stage, path, t in shares:
            share_rows.append(
                [
                    stage,
                    path,
                    *(f"{v:.3f} ({100 * v / t.total:.0f}%)" for v in (t.attention, t.products, t.other)),
                    f"{t.total:.3f}",
                ]
            )
        print(
            bm.format_table(
                ["stage", "path", "fused attention s", "other matrix products s", "everything else s", "total s"],
                share_rows,
            )
        )

    floor = flops / (rate * 1e9)
    print(
        f"\nbf16 floor: {flops / 1e9:.0f} GFLOP of matrix products per encoding / {rate:.0f} GFLOP/s "
        f"bf16 GEMM measured now = {floor:.3f} s; the fast encoding takes {t_fast.encode:.3f} s: "
        f"{100 * floor / t_fast.encode:.0f}% of the floor"
    )
    return 0
