"""Where and how the network runs: device, arithmetic, CPU threads and the allocator."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

import torch

from ..network.attention import cpu_kernels
from .capability import probe_cpu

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


def resolve_precision(precision: str, device: torch.device) -> tuple[str, str]:
    """(the arithmetic to run, why): `auto` picks the fast path where it is the faster one.

    auto: bf16 on a CPU whose bf16 products have a native unit and measure faster than float32's
    (`capability.probe_cpu`), bf16 (or fp16 where bf16 is missing) on CUDA, fp32 otherwise.
    fp32 is the exact path that reproduces the authors' numbers.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        if device.type == "cpu" and precision == "bf16" and probe_cpu(measure=False).bf16_unit is None:
            return precision, "asked for, though bf16 products have no native unit on this CPU"
        return precision, "asked for"
    if device.type == "cuda":
        if torch.cuda.is_bf16_supported():
            return "bf16", "CUDA with bf16"
        return "fp16", "CUDA without bf16"
    return probe_cpu().pick()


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
    why: str = "asked for"  # why this precision runs (`resolve_precision`)

    @property
    def dtype(self) -> torch.dtype:
        return DTYPES[self.precision]

    def describe(self) -> str:
        """Device, precision, exact or fast path and why, threads."""
        path = "exact" if self.precision == "fp32" else "fast"
        return f"{self.device.type}, {self.precision} ({path} path; {self.why}), {self.threads} threads"

    def kernel_note(self) -> str:
        """On the CPU in bf16 where none of the package's attention kernels loaded, why each did not;
        else nothing."""
        if self.device.type != "cpu" or self.precision != "bf16" or cpu_kernels.loaded() is not None:
            return ""
        return "; ".join(f"{kernel.name} {kernel.status()}" for kernel in cpu_kernels.KERNELS)


def configure(device: str = "cpu", precision: str = "auto", threads: int | None = None) -> Runtime:
    """Resolve the options and set up torch for them (threads: one per physical core by default,
    so the node's executor threads do not oversubscribe the cores)."""
    dev = resolve_device(device)
    if threads is not None and threads < 1:
        raise ValueError(f"threads: expected a positive number, got {threads}")
    n = threads or physical_cores()
    if dev.type == "cpu":
        torch.set_num_threads(n)
        torch.set_flush_denormal(True)  # denormal floats are ~100x slower on x86 and never matter here
        keep_freed_memory()
    prec, why = resolve_precision(precision, dev)  # after the threads: the probe measures with them
    return Runtime(device=dev, precision=prec, threads=n, why=why)
