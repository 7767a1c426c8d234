"""Measuring the predictor: the exact (fp32) and fast path side by side, their agreement, and how
close the fast path comes to what the hardware allows. `threedoi bench` prints the tables."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode, register_flop_formula

from ..evaluation.metrics import affordance_sim, ea_score, mask_iou
from ..heads import HEADS, box_centers, decode_axis_head
from .predictor import Predictor
from .preprocess import image_to_input
from .results import QueryResult


def cpu_model() -> str:
    """The CPU's model name as lscpu prints it (from /proc/cpuinfo), or the architecture."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def peak_rss_mib() -> float:
    """High-water resident set of this process so far (Linux reports KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def format_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table (it reads as plain text too)."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"

    return "\n".join([line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *(line(r) for r in rows)])


def query_points(rgb: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n reproducible query points spread over the image."""
    h, w = rgb.shape[:2]
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], axis=1)


def seconds(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


@dataclass(frozen=True)
class PathTimes:
    """Median seconds of one path on one photo."""

    encode: float
    decode_per_query: float
    postprocess: float  # for the 5-query call
    five_queries: float  # predict(5 points) on an encoded image
    predict_1: float
    predict_15: float

    @property
    def whole_five(self) -> float:
        return self.encode + self.five_queries


def time_paths(predictors: Sequence[Predictor], rgb: np.ndarray, repeats: int) -> list[PathTimes]:
    """Median seconds of each predictor on one photo.

    The predictors take turns within every repeat, so a machine whose speed drifts (a shared VM)
    slows them alike and their ratios hold.
    """
    points = {n: query_points(rgb, n, seed=n) for n in (1, 5, 15)}
    for predictor in predictors:  # warm-up: first-call allocations and kernel selection
        predictor.set_image(rgb)
        predictor.predict(points[5])
    samples: list[dict[str, list[float]]] = [defaultdict(list) for _ in predictors]
    for _ in range(repeats):
        for predictor, sample in zip(predictors, samples):
            sample["encode"].append(seconds(lambda: predictor.set_image(rgb)))
            sample["five_queries"].append(seconds(lambda: predictor.predict(points[5])))
            sample["decode_per_query"].append(predictor.timings.decode / 5)
            sample["postprocess"].append(predictor.timings.postprocess)
            sample["predict_1"].append(seconds(lambda: predictor.predict(points[1])))
            sample["predict_15"].append(seconds(lambda: predictor.predict(points[15])))
    return [PathTimes(**{name: statistics.median(values) for name, values in sample.items()}) for sample in samples]


@dataclass(frozen=True)
class Fidelity:
    """Agreement of the fast path with the exact path over many queries on several photos."""

    queries: int
    mask_iou_mean: float
    mask_iou_min: float
    argmax_agreement: dict[str, float]  # head -> fraction of queries with the same class
    affordance_sim_mean: float
    axis_ea_mean: float
    depth_relative_error: float  # mean over images of |fast - exact|_1 / |exact|_1 (raw depth)

    def checks(self) -> list[tuple[str, str, str, bool]]:
        """(figure, value, bound, met) for each fidelity bound of the fast path
        (docs/design/fast-path.md#fidelity-bounds)."""
        rows = [
            ("mask IoU, mean", f"{self.mask_iou_mean:.4f}", ">= 0.98", self.mask_iou_mean >= 0.98),
            ("mask IoU, min", f"{self.mask_iou_min:.4f}", ">= 0.95", self.mask_iou_min >= 0.95),
        ]
        rows += [
            (f"same {head} class", f"{100 * v:.1f}%", ">= 98%", v >= 0.98) for head, v in self.argmax_agreement.items()
        ]
        return rows + [
            ("affordance SIM, mean", f"{self.affordance_sim_mean:.4f}", ">= 0.95", self.affordance_sim_mean >= 0.95),
            ("axis EA-score, mean", f"{self.axis_ea_mean:.4f}", ">= 0.95", self.axis_ea_mean >= 0.95),
            (
                "depth relative error",
                f"{100 * self.depth_relative_error:.2f}%",
                "<= 2%",
                self.depth_relative_error <= 0.02,
            ),
        ]

    def within_bounds(self) -> bool:
        return all(met for *_, met in self.checks())


def compare(exact: Sequence[QueryResult], fast: Sequence[QueryResult]) -> dict[str, np.ndarray]:
    """Per-query agreement figures of two answers to the same queries."""
    both_empty = np.array([not (e.model_mask.any() or f.model_mask.any()) for e, f in zip(exact, fast)])
    iou = np.where(
        both_empty,
        1.0,
        np.nan_to_num(mask_iou(np.stack([f.model_mask for f in fast]), np.stack([e.model_mask for e in exact]))),
    )
    seg_exact = decode_axis_head(
        np.stack([e.axis.params for e in exact]), box_centers(np.stack([e.box_normalized for e in exact]))
    )
    seg_fast = decode_axis_head(
        np.stack([f.axis.params for f in fast]), box_centers(np.stack([f.box_normalized for f in fast]))
    )
    figures = {
        "iou": iou,
        "sim": affordance_sim(np.stack([f.affordance for f in fast]), np.stack([e.affordance for e in exact])),
        "ea": ea_score(seg_fast, seg_exact).ea,
    }
    for head in HEADS:
        figures[head] = np.array([getattr(e, head).index == getattr(f, head).index for e, f in zip(exact, fast)])
    return figures


def fidelity(exact: Predictor, fast: Predictor, photos: Sequence[np.ndarray], points_per_photo: int) -> Fidelity:
    per_query: dict[str, list[np.ndarray]] = {}
    depth_errors = []
    for i, rgb in enumerate(photos):
        points = query_points(rgb, points_per_photo, seed=100 + i)
        answers_exact = exact.predict_image(rgb, points)
        answers_fast = fast.predict_image(rgb, points)
        depth_errors.append(float(np.abs(fast.depth - exact.depth).sum() / max(np.abs(exact.depth).sum(), 1e-12)))
        for key, values in compare(answers_exact, answers_fast).items():
            per_query.setdefault(key, []).append(values)
    joined = {k: np.concatenate(v) for k, v in per_query.items()}
    return Fidelity(
        queries=len(joined["iou"]),
        mask_iou_mean=float(joined["iou"].mean()),
        mask_iou_min=float(joined["iou"].min()),
        argmax_agreement={head: float(joined[head].mean()) for head in HEADS},
        affordance_sim_mean=float(joined["sim"].mean()),
        axis_ea_mean=float(joined["ea"].mean()),
        depth_relative_error=float(np.mean(depth_errors)),
    )


@register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu)
def _cpu_attention_flops(
    query_shape: torch.Size, key_shape: torch.Size, value_shape: torch.Size, *args: object, **kwargs: object
) -> int:
    """torch's counter knows the CUDA attention kernels only: q k^T and attn v for the CPU one."""
    batch, heads, length, dim = query_shape
    return 2 * batch * heads * length * key_shape[-2] * (dim + value_shape[-1])


def encoder_flops(predictor: Predictor, rgb: np.ndarray) -> float:
    """Matrix-product FLOPs (matmul, linear, conv, attention) of one `set_image`, counted by torch."""
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        context = predictor.net.encode(image_to_input(rgb, predictor.device))
        predictor.net.decode_depth(context)
    return float(counter.get_total_flops())


# The encoder's linear layers as (tokens, in, out): the shapes whose rate sets its floor.
ENCODER_SHAPES = ((4096, 768, 2304), (4096, 768, 768), (4096, 768, 3072), (4096, 3072, 768))

# What `threedoi bench --emulate` sets before torch is imported, to cap this CPU to another class.
EMULATIONS = {"avx2": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}}
# Variables that cap the instruction set torch, oneDNN or MKL use (reported by the bench).
ISA_VARIABLES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS")


def gemm_rate(
    dtype: torch.dtype,
    device: torch.device,
    shapes: Sequence[tuple[int, int, int]] = ENCODER_SHAPES,
    repeats: int = 10,
) -> float:
    """GFLOP/s of matrix products of `shapes` = (tokens, in, out) in `dtype` on `device`, now.

    The fastest of the repeats: a floor is what the hardware reaches, and on a shared VM the
    median moved by a third between runs."""
    total_flop, total_s = 0.0, 0.0

    def product() -> None:
        torch.nn.functional.linear(a, w)
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    with torch.inference_mode():
        for m, k, n in shapes:
            a = torch.randn(m, k, device=device).to(dtype)
            w = torch.randn(n, k, device=device).to(dtype)
            product()
            total_s += min(seconds(product) for _ in range(repeats))
            total_flop += 2.0 * m * k * n
    return total_flop / total_s / 1e9


def low_precision_candidate(device: torch.device, bf16_unit: str | None) -> str | None:
    """The low-precision path to time beside the exact one where `auto` picks the exact one: on
    CUDA what `auto` would pick there; on a CPU with a native bf16 unit (`bf16_unit`, which
    measured too little faster than float32 to be picked), bf16; on any other CPU none: bf16 and
    fp16 products run in reference code there, minutes per encoding."""
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if bf16_unit is not None else None


def isa_caps() -> str:
    """The instruction-set caps set in this process's environment, or 'none'."""
    return " ".join(f"{name}={os.environ[name]}" for name in ISA_VARIABLES if name in os.environ) or "none"


# Where a stage's time goes, by the profiler's name for each kernel (self time, calling thread).
ATTENTION_KERNELS = frozenset(
    {
        "threedoi::biased_attention",  # the package's kernels (network/attention/cpu_kernels.py)
        "threedoi_avx512::biased_attention",
        "aten::_scaled_dot_product_flash_attention_for_cpu",
        "aten::_scaled_dot_product_flash_attention",
        "aten::_scaled_dot_product_efficient_attention",
        "aten::_scaled_dot_product_cudnn_attention",
    }
)
PRODUCT_KERNELS = frozenset(
    {
        "aten::mm",
        "aten::addmm",
        "aten::bmm",
        "aten::baddbmm",
        "aten::mv",
        "aten::addmv",
        "mkldnn::_linear_pointwise",
        "aten::mkldnn_convolution",
    }
)


@contextlib.contextmanager
def _stderr_silenced() -> Iterator[None]:
    """File descriptor 2 to /dev/null: the profiler's C++ side prints a line to it at every start
    and stop, in the middle of the bench's table."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


@dataclass(frozen=True)
class TimeShares:
    """Seconds of one profiled run of a stage: fused attention, other matrix products, the rest."""

    attention: float
    products: float
    other: float

    @property
    def total(self) -> float:
        return self.attention + self.products + self.other


def time_shares(fn: Callable[[], object]) -> TimeShares:
    """Profile one call of `fn` on the CPU and split its operators' self time into the kernels
    that do the arithmetic and everything else (norms, activations, copies, Python glue).

    It bounds what trimming the rest could gain: the kernels' share stays whatever else is done.
    The profiler adds a few microseconds to every operator, so the rest reads slightly high.
    """
    from torch.profiler import ProfilerActivity, profile

    with _stderr_silenced(), profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    spent: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        kind = (
            "attention" if event.key in ATTENTION_KERNELS else "products" if event.key in PRODUCT_KERNELS else "other"
        )
        spent[kind] += event.self_cpu_time_total / 1e6
    return TimeShares(attention=spent["attention"], products=spent["products"], other=spent["other"])


def stage_time_shares(predictors: Sequence[Predictor], rgb: np.ndarray) -> list[tuple[str, str, TimeShares]]:
    """(stage, precision, shares) for the encoding and 5 queries of each predictor, in turn."""
    points = query_points(rgb, 5, seed=5)
    rows = []
    for predictor in predictors:
        rows.append(("image encoding", predictor.precision, time_shares(lambda p=predictor: p.set_image(rgb))))
        rows.append(("5 queries", predictor.precision, time_shares(lambda p=predictor: p.predict(points))))
    return rows


def peak_memory_of_path(checkpoint: Path, precision: str, image: Path, device: str) -> float:
    """Peak resident MiB of a fresh process that loads one predictor, encodes and answers 15 queries.

    A child process, so that the other path's model and buffers in this one do not count.
    """
    code = (
        "import json, sys\n"
        "from threedoi_ros.inference.benchmark import peak_rss_mib, query_points\n"
        "from threedoi_ros.io.images import read_rgb\n"
        "from threedoi_ros.inference.predictor import Predictor\n"
        f"p = Predictor.from_checkpoint({str(checkpoint)!r}, device={device!r}, precision={precision!r})\n"
        f"rgb = read_rgb({str(image)!r})\n"
        "p.predict_image(rgb, query_points(rgb, 15))\n"
        "p.predict_image(rgb, query_points(rgb, 15))\n"
        "print(json.dumps(peak_rss_mib()))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(json.loads(proc.stdout.strip().splitlines()[-1]))
