"""The capability probe and the precision `auto` picks from it, on the CPU's real findings and on
made-up ones for the machine classes this CPU is not (AVX2 only, AMX, bf16 without a native unit)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from threedoi_ros.inference.benchmark import low_precision_candidate
from threedoi_ros.inference.capability import (
    BF16_MIN_SPEEDUP,
    CpuProbe,
    native_bf16_unit,
    onednn_isa_cap,
    probe_cpu,
)
from threedoi_ros.inference.runtime import resolve_precision

AVX2_ONLY = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}


def _probe(flags: set[str], cap: str | None = None, rates: tuple[float, float] | None = None) -> CpuProbe:
    unit = native_bf16_unit(frozenset(flags), cap, onednn_bf16=True)
    fp32, bf16 = rates if rates is not None else (None, None)
    return CpuProbe("AVX512", frozenset(flags), cap, True, unit, fp32, bf16)


def test_native_bf16_units_follow_the_flags_and_onednns_cap():
    assert native_bf16_unit(frozenset({"avx2", "fma"}), None, True) is None
    assert native_bf16_unit(frozenset({"avx512f"}), None, True) is None  # AVX-512 without bf16 dot products
    assert native_bf16_unit(frozenset({"avx512f", "avx512_bf16"}), None, True) == "AVX512-BF16"
    amx = frozenset({"avx512f", "avx512_bf16", "amx_tile", "amx_bf16"})
    assert native_bf16_unit(amx, None, True) == "AMX"
    assert native_bf16_unit(amx, "AVX512_CORE_BF16", True) == "AVX512-BF16"
    assert native_bf16_unit(amx, "AVX10_1_512", True) == "AVX512-BF16"
    assert native_bf16_unit(amx, "AVX512_CORE", True) is None and native_bf16_unit(amx, "AVX2", True) is None
    assert native_bf16_unit(amx, None, onednn_bf16=False) is None


def test_onednn_cap_is_read_from_the_environment(monkeypatch):
    monkeypatch.delenv("DNNL_MAX_CPU_ISA", raising=False)
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "avx2")
    assert onednn_isa_cap() == "AVX2"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "ALL")
    assert onednn_isa_cap() is None
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    monkeypatch.setenv("DNNL_MAX_CPU_ISA", "AVX512_CORE_AMX")
    assert onednn_isa_cap() == "AVX512_CORE_AMX"


@pytest.mark.parametrize(
    "probe, precision, reason",
    [
        (_probe({"avx2", "fma"}), "fp32", "no native bf16 dot products"),
        (_probe({"avx2", "avx512f", "avx512_bf16"}, cap="AVX2"), "fp32", "(capped to AVX2)"),
        (_probe({"avx512f", "avx512_bf16"}, rates=(100.0, 120.0)), "fp32", "measured only 1.2x"),
        (_probe({"avx512f", "avx512_bf16"}, rates=(100.0, 700.0)), "bf16", "AVX512-BF16 measured 7.0x"),
        (_probe({"avx512f", "avx512_bf16", "amx_tile", "amx_bf16"}, rates=(250.0, 2400.0)), "bf16", "on AMX"),
    ],
    ids=["AVX2 only", "AVX-512-BF16 capped to AVX2", "bf16 not faster", "AVX-512-BF16", "AMX"],
)
def test_auto_picks_bf16_only_where_native_products_measure_faster(probe, precision, reason):
    picked, why = probe.pick()
    assert picked == precision and reason in why
    assert "oneDNN cap" in probe.findings()


def test_bench_compares_with_a_low_precision_path_only_where_its_products_are_native():
    """Where `auto` picks the exact path, the bench times bf16 beside it on a CPU with a native unit
    (measured too little faster to be picked), and nothing on an AVX2 CPU."""
    cpu = torch.device("cpu")
    assert low_precision_candidate(cpu, "AVX512-BF16") == "bf16" and low_precision_candidate(cpu, None) is None


def test_auto_precision_follows_this_cpus_probe():
    probe = probe_cpu()
    assert resolve_precision("auto", torch.device("cpu")) == probe.pick()
    native_and_faster = probe.bf16_unit is not None and probe.bf16_speedup >= BF16_MIN_SPEEDUP
    assert (probe.pick()[0] == "bf16") == native_and_faster
    assert resolve_precision("fp32", torch.device("cpu")) == ("fp32", "asked for")
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("int8", torch.device("cpu"))


def test_auto_picks_the_exact_path_with_the_instruction_set_capped_to_avx2():
    """The three variables must be set before torch is imported: a fresh process. bf16 is not
    even measured there (its products would run in reference code)."""
    code = (
        "import json, torch\n"
        "from threedoi_ros.inference.capability import probe_cpu\n"
        "from threedoi_ros.inference.runtime import resolve_precision\n"
        "p = probe_cpu()\n"
        "print(json.dumps([p.torch_isa, p.bf16_unit, p.bf16_gflops, resolve_precision('auto', torch.device('cpu'))]))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], env=os.environ | AVX2_ONLY, capture_output=True, text=True, check=True
    )
    torch_isa, unit, measured, (precision, why) = json.loads(proc.stdout.strip().splitlines()[-1])
    assert torch_isa in ("AVX2", "DEFAULT") and unit is None and measured is None
    assert precision == "fp32" and "no native bf16" in why
