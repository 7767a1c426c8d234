"""`threedoi bench`: the exact (fp32) and the fast path side by side on the same photos.

Prints what the capability probe found and which path `auto` picks and why; per-stage times with
the fast/exact ratio; the peak memory of each path; how closely the fast path agrees with the
exact one; where each stage's time goes; and each path's encoding against the arithmetic floor of
every product precision, measured on the spot. Where `auto` picks the exact path, the fast column
is the best low-precision candidate, for comparison. Synthetic weights cost exactly what the real
ones do; `--synthetic` uses them only when asked (timings are then real, agreement figures are
indicative only).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from ..inference.capability import CpuProbe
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
        "--fast",
        default="auto",
        choices=("auto", "bf16", "fp16"),
        help="the fast path's precision (default: auto's, or the best low-precision candidate where auto picks fp32)",
    )
    p.add_argument("--points", type=int, default=5, help="query points per photo for the agreement figures (default 5)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per stage (default 3)")
    p.add_argument(
        "--skip-memory", action="store_true", help="do not start the two child processes that measure peak memory"
    )
    p.add_argument(
        "--emulate",
        choices=("avx2",),
        help="run again in a process whose instruction set is capped to that CPU class (ATEN_CPU_CAPABILITY, "
        "ONEDNN_MAX_CPU_ISA and MKL_ENABLE_INSTRUCTIONS must be set before torch is imported)",
    )
    p.set_defaults(run=run)


def _emulated(args: argparse.Namespace) -> int:
    """Run this bench in a fresh process with the instruction-set caps of `args.emulate`."""
    from ..inference.benchmark import EMULATIONS

    argv = ["bench", "--images", args.images, "--device", args.device, "--fast", args.fast]
    argv += ["--points", str(args.points), "--repeats", str(args.repeats)]
    argv += ["--checkpoint", args.checkpoint] if args.checkpoint else ["--synthetic"]
    argv += ["--skip-memory"] if args.skip_memory else []
    sys.stdout.flush()
    os.execve(sys.executable, [sys.executable, "-m", "threedoi_ros.cli", *argv], os.environ | EMULATIONS[args.emulate])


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
    from ..inference.capability import probe_cpu
    from ..inference.predictor import Predictor
    from ..inference.runtime import resolve_device, resolve_precision

    if args.emulate:
        return _emulated(args)
    paths = _photos(Path(args.images))
    photos = [read_rgb(p) for p in paths]
    device = resolve_device(args.device)
    probe = probe_cpu() if device.type == "cpu" else None
    auto, why = resolve_precision("auto", device)
    if args.fast != "auto":
        fast_precision = args.fast
    elif auto != "fp32":
        fast_precision = auto
    else:
        fast_precision = bm.low_precision_candidate(device, probe.bf16_unit if probe else None)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = (
            Path(args.checkpoint) if args.checkpoint else make_test_checkpoint(Path(tmp) / "synthetic_vit_b.pth")
        )
        start = time.perf_counter()
        exact = Predictor.from_checkpoint(checkpoint, device=args.device, precision="fp32")
        load_s = time.perf_counter() - start
        fast = (
            Predictor.from_checkpoint(checkpoint, device=args.device, precision=fast_precision)
            if fast_precision
            else None
        )
        predictors = [exact, fast] if fast else [exact]
        memory = (
            {}
            if args.skip_memory
            else {
                p.precision: bm.peak_memory_of_path(checkpoint, p.precision, paths[0], args.device) for p in predictors
            }
        )

        timed = photos[0]
        times = bm.time_paths(predictors, timed, args.repeats)
        shares = bm.stage_time_shares(predictors, timed) if device.type == "cpu" else None
        agreement = bm.fidelity(exact, fast, photos, args.points) if fast else None
        flops = bm.encoder_flops(exact, timed)  # the model's arithmetic, not the fast path's folded attention
        rates = _floor_rates(device, fast_precision, probe)

    print(f"machine: {bm.cpu_model()}; torch {torch.__version__}; instruction-set caps: {bm.isa_caps()}")
    if probe is not None:
        print(f"probe: {probe.findings()}")
    print(f"auto picks: {auto} ({why})")
    if fast is None:
        print("no fast column: bf16 and fp16 products have no native unit here (their rates are among the floors)")
    elif args.fast == "auto" and auto == "fp32":
        print(f"the fast column is {fast.precision}, the best low-precision candidate here, for comparison")
    print("\n".join(f"{name}: {p.describe()}" for name, p in zip(("exact", "fast"), predictors)))
    print(
        f"photo timed: {paths[0].name} ({timed.shape[1]}x{timed.shape[0]}); checkpoint load {load_s:.2f} s; "
        f"median of {args.repeats} runs{', the two paths taking turns' if fast else ''}\n"
    )
    header = ["stage (seconds)", "exact fp32", *([f"fast {fast.precision}", "fast/exact"] if fast else [])]
    rows = []
    for name, attr in (
        ("image encoding (set_image)", "encode"),
        ("decode, per query", "decode_per_query"),
        ("postprocess, 5 queries", "postprocess"),
        ("5 queries on an encoded image", "five_queries"),
        ("whole predict, 5 queries", "whole_five"),
        ("predict, 1 query", "predict_1"),
        ("predict, 15 queries", "predict_15"),
    ):
        rows.append([name, *_columns([getattr(t, attr) for t in times], "{:.3f}")])
    if memory:
        rows.append(["peak RSS MiB (own process)", *_columns(list(memory.values()), "{:.0f}")])
    print(bm.format_table(header, rows))

    if agreement is not None:
        print(f"\nfast vs exact on {agreement.queries} queries ({args.points} per photo, {len(photos)} photos):")
        checks = agreement.checks()
        rows = [[figure, value, bound, "yes" if met else "NO"] for figure, value, bound, met in checks]
        print(bm.format_table(["agreement", "value", "bound", "met"], rows))
        print(f"within the fidelity bounds: {'yes' if agreement.within_bounds() else 'NO'}")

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

    print(f"\nfloors: {flops / 1e9:.0f} GFLOP of matrix products per encoding over each precision's product rate now")
    floor_rows = []
    for precision, (rate, shapes) in rates.items():
        floor = flops / (rate * 1e9)
        floor_rows.append(
            [precision, f"{rate:.0f} ({shapes})", f"{floor:.3f}", *(f"{t.encode / floor:.2f}x" for t in times)]
        )
    encodings = ["exact encoding / floor", *([f"fast {fast.precision} encoding / floor"] if fast else [])]
    print(bm.format_table(["products in", "GFLOP/s", "floor s", *encodings], floor_rows))
    best = max(rates, key=lambda p: rates[p][0])
    best_floor = flops / (rates[best][0] * 1e9)
    auto_times = next((t for p, t in zip(predictors, times) if p.precision == auto), None)
    if auto_times is not None:
        encode = auto_times.encode
        print(
            f"best floor: {best} products, {best_floor:.3f} s; auto's path ({auto}) encodes in {encode:.3f} s: "
            f"{encode / best_floor:.2f}x that floor ({100 * best_floor / encode:.0f}% of the floor)"
        )
    return 0


def _columns(values: list[float], form: str) -> list[str]:
    """The exact path's value, then the fast path's and its ratio to the exact one, if timed."""
    cells = [form.format(v) for v in values]
    return cells + [f"{values[1] / values[0]:.2f}"] if len(values) == 2 else cells


def _floor_rates(device: torch.device, fast: str | None, probe: CpuProbe | None) -> dict[str, tuple[float, str]]:
    """(GFLOP/s, which shapes) per product precision for the floors: float32 and the fast path's,
    on the encoder's shapes; on a CPU where bf16 has no native unit, bf16 and fp16 (or the fast
    one) on one smaller shape only (their products run in reference code there, seconds each)."""
    from ..inference import benchmark as bm
    from ..inference.runtime import DTYPES

    rates = {"fp32": (bm.gemm_rate(torch.float32, device, repeats=5), "encoder shapes")}
    native = device.type == "cuda" or (probe is not None and probe.bf16_unit is not None and fast != "fp16")
    for precision in [fast] if fast else ["bf16", "fp16"]:
        if native:
            rates[precision] = (bm.gemm_rate(DTYPES[precision], device), "encoder shapes")
        else:
            small = [(1024, 768, 768)]
            rates[precision] = (bm.gemm_rate(DTYPES[precision], device, small, repeats=2), "1024x768x768 only")
    return rates
