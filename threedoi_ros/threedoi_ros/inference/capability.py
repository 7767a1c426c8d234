"""What this CPU can do for the fast path, and which precision `auto` picks from it.

The decision reads the instruction set as torch and oneDNN will use it, never a vendor or model
name: the CPU's flags (/proc/cpuinfo), capped by `ONEDNN_MAX_CPU_ISA` (oneDNN's products) and
`ATEN_CPU_CAPABILITY` (torch's own kernels and the package's attention kernels), then confirms
with a short measurement of a bf16 and a float32 matrix product. bf16 is picked only where
oneDNN has native bf16 dot products (AMX or AVX512-BF16) and they measure clearly faster than
float32: elsewhere bf16 products run in reference code, about a hundred times slower.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass

import torch

# The /proc/cpuinfo flags that decide which products and kernels run fast here.
FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16", "avx512_fp16")

# oneDNN's CPU ISAs in increasing order (dnnl_cpu_isa_t), as ONEDNN_MAX_CPU_ISA names them; aliases
# share a rank.
_ONEDNN_RANK = {
    "SSE41": 0,
    "AVX": 1,
    "AVX2": 2,
    "AVX2_VNNI": 3,
    "AVX2_VNNI_2": 4,
    "AVX512_CORE": 5,
    "AVX512_CORE_VNNI": 6,
    "AVX512_CORE_BF16": 7,
    "AVX512_CORE_FP16": 8,
    "AVX10_1_512": 8,
    "AVX512_CORE_AMX": 9,
    "AVX10_1_512_AMX": 9,
    "AVX512_CORE_AMX_FP16": 10,
    "AVX10_1_512_AMX_FP16": 10,
}
# The lowest ISA with each native bf16 unit, and the flags the CPU needs for it (best first).
_BF16_UNITS = (
    ("AMX", "AVX512_CORE_AMX", ("amx_tile", "amx_bf16")),
    ("AVX512-BF16", "AVX512_CORE_BF16", ("avx512_bf16",)),
)

# bf16 must measure at least this much faster than float32 to be picked: a margin wide enough that
# a shared machine's noise cannot flip the decision (native units measured 4 to 10 times faster).
BF16_MIN_SPEEDUP = 1.5
# The measured product: the shape of an encoder layer, cut to a few milliseconds in float32.
_PROBE_SHAPE = (1024, 768, 768)


def cpu_flags() -> frozenset[str]:
    """The CPU's flags among `FLAGS`, from /proc/cpuinfo (none where it is unreadable)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split()) & frozenset(FLAGS)
    except OSError:
        pass
    return frozenset()


def onednn_isa_cap() -> str | None:
    """The ISA oneDNN is capped to (`ONEDNN_MAX_CPU_ISA`, or its older name `DNNL_MAX_CPU_ISA`),
    upper-cased; None where unset or not a cap (ALL, DEFAULT)."""
    value = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").strip().upper()
    return value if value in _ONEDNN_RANK else None


def gemm_gflops(dtype: torch.dtype, shape: tuple[int, int, int] = _PROBE_SHAPE, repeats: int = 3) -> float:
    """GFLOP/s of one (m, k) x (k, n) product in `dtype` through torch's linear, the fastest of
    `repeats` after a warm-up call."""
    m, k, n = shape
    with torch.inference_mode():
        a, w = torch.randn(m, k).to(dtype), torch.randn(n, k).to(dtype)
        torch.nn.functional.linear(a, w)
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            torch.nn.functional.linear(a, w)
            best = min(best, time.perf_counter() - start)
    return 2.0 * m * k * n / best / 1e9


@dataclass(frozen=True)
class CpuProbe:
    """The findings: torch's and oneDNN's view of the instruction set and, where bf16 has a native
    unit, the measured rates of the two candidate precisions' products."""

    torch_isa: str  # torch.backends.cpu.get_cpu_capability(), after ATEN_CPU_CAPABILITY
    flags: frozenset[str]
    onednn_cap: str | None
    onednn_bf16: bool  # oneDNN takes bf16 at all (native or emulated), after its cap
    bf16_unit: str | None  # "AMX" or "AVX512-BF16": native bf16 dot products oneDNN may use
    fp32_gflops: float | None = None  # measured only where bf16_unit is set
    bf16_gflops: float | None = None

    @property
    def bf16_speedup(self) -> float | None:
        if self.fp32_gflops is None or self.bf16_gflops is None:
            return None
        return self.bf16_gflops / self.fp32_gflops

    def pick(self) -> tuple[str, str]:
        """(precision, why) for `precision="auto"` on this CPU."""
        if self.bf16_unit is None:
            missing = "no native bf16 dot products for oneDNN"
            if self.onednn_cap is not None and any(set(flags) <= self.flags for _, _, flags in _BF16_UNITS):
                missing += f" (capped to {self.onednn_cap})"
            return "fp32", f"{missing}: bf16 products would run in reference code, so the exact path is the fastest"
        speedup = self.bf16_speedup
        if speedup is None:
            return "fp32", f"bf16 on {self.bf16_unit} not measured"
        if speedup < BF16_MIN_SPEEDUP:
            return "fp32", f"bf16 products on {self.bf16_unit} measured only {speedup:.1f}x float32's"
        return "bf16", f"bf16 products on {self.bf16_unit} measured {speedup:.1f}x float32's"

    def findings(self) -> str:
        """One line: the instruction set as torch and oneDNN see it, and the measured rates."""
        flags = " ".join(flag for flag in FLAGS if flag in self.flags) or "none of " + " ".join(FLAGS)
        text = f"torch ISA {self.torch_isa}; CPU flags {flags}; oneDNN cap {self.onednn_cap or 'none'}"
        text += f", bf16 in oneDNN {'native on ' + self.bf16_unit if self.bf16_unit else 'not native'}"
        if self.bf16_speedup is not None:
            m, k, n = _PROBE_SHAPE
            text += (
                f"; {m}x{k}x{n} product {self.fp32_gflops:.0f} GFLOP/s fp32, {self.bf16_gflops:.0f} GFLOP/s bf16 "
                f"({self.bf16_speedup:.1f}x)"
            )
        return text


def native_bf16_unit(flags: frozenset[str], onednn_cap: str | None, onednn_bf16: bool) -> str | None:
    """The best native bf16 unit that the CPU has and oneDNN may use under its cap."""
    if not onednn_bf16:
        return None
    cap = _ONEDNN_RANK[onednn_cap] if onednn_cap is not None else max(_ONEDNN_RANK.values())
    for unit, isa, needs in _BF16_UNITS:
        if set(needs) <= flags and _ONEDNN_RANK[isa] <= cap:
            return unit
    return None


@functools.cache
def probe_cpu(measure: bool = True) -> CpuProbe:
    """The findings for this process (the environment caps are read once, as torch reads them at
    import). `measure`: time the two products where bf16 has a native unit (tens of ms)."""
    flags, cap = cpu_flags(), onednn_isa_cap()
    bf16_check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    onednn_bf16 = bool(torch.backends.mkldnn.is_available() and bf16_check is not None and bf16_check())
    unit = native_bf16_unit(flags, cap, onednn_bf16)
    rates = {}
    if measure and unit is not None:
        rates = {"fp32_gflops": gemm_gflops(torch.float32), "bf16_gflops": gemm_gflops(torch.bfloat16)}
    return CpuProbe(torch.backends.cpu.get_cpu_capability(), flags, cap, onednn_bf16, unit, **rates)
