"""Where and how the network runs: device, arithmetic, CPU threads and the allocator."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

import torch

from ..network.attention import amx

DEVICES = ("cpu", "cuda", "auto")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def resolve_device(device: str) -> torch.device:
    if device not in DEVICES:
        raise ValueError(f"device: expected one of {', '.join(DEVICES)}, got {device!r}")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device: 'cuda' requested but torch sees no CUDA device")
    return torch.device(device)


def cpu_has_amx_bf16() -> bool:
    """True where bf16 matrix products run on AMX tiles (Sapphire Rapids and later)."""
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    if probe is not None:
        return bool(probe())
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            return "amx_bf16" in f.read()
    except OSError:
        return False


def resolve_precision(precision: str, device: torch.device) -> str:
    """The arithmetic to run: `auto` picks the fast path where the hardware has it.

    auto: bf16 on a CPU with AMX, bf16 (or fp16 where bf16 is missing) on CUDA, fp32 otherwise.
    fp32 is the exact path that reproduces the authors' numbers.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if cpu_has_amx_bf16() else "fp32"


def physical_cores() -> int:
    """Cores this process may run on, counting each physical core once (SMT siblings share it)."""
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    cores = set()
    for cpu in allowed:
        try:
            with open(f"/sys/devices/system/cpu/cpu{cpu}/topology/thread_siblings_list", encoding="utf-8") as f:
                cores.add(f.read().strip())
        except OSError:
            cores.add(str(cpu))
    return max(1, len(cores))


def keep_freed_memory() -> bool:
    """Ask glibc to reuse freed memory instead of returning every large block to the OS.

    Each encoder activation is tens of MB; by default glibc maps and unmaps such blocks at every
    allocation, so every image pays the page faults again (about 20% of the encoding time here).
    Returns False where this is not glibc.
    """
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, (1 << 31) - 1))
    except (OSError, AttributeError):
        return False


@dataclass(frozen=True)
class Runtime:
    device: torch.device
    precision: str
    threads: int

    @property
    def dtype(self) -> torch.dtype:
        return DTYPES[self.precision]

    def describe(self) -> str:
        path = "exact" if self.precision == "fp32" else "fast"
        unit = " on AMX" if self.device.type == "cpu" and self.precision == "bf16" and cpu_has_amx_bf16() else ""
        text = f"{self.device.type}, {self.precision}{unit} ({path} path), {self.threads} threads"
        if self.device.type == "cpu" and self.precision == "bf16":
            kernel = amx.status()
            text += ", attention: " + (
                "the AMX kernel" if kernel == "loaded" else f"torch's fused kernel (AMX kernel {kernel})"
            )
        return text


def configure(device: str = "cpu", precision: str = "auto", threads: int | None = None) -> Runtime:
    """Resolve the options and set up torch for them (threads: one per physical core by default,
    so the node's executor threads do not oversubscribe the cores)."""
    dev = resolve_device(device)
    prec = resolve_precision(precision, dev)
    if threads is not None and threads < 1:
        raise ValueError(f"threads: expected a positive number, got {threads}")
    n = threads or physical_cores()
    if dev.type == "cpu":
        torch.set_num_threads(n)
        torch.set_flush_denormal(True)  # denormal floats are ~100x slower on x86 and never matter here
        keep_freed_memory()
    return Runtime(device=dev, precision=prec, threads=n)
