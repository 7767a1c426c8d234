"""The package's attention kernels (threedoi_ros/network/attention/csrc), AMX and AVX-512-BF16, as
`scripts/setup` builds them: every test runs on each kernel this CPU loads."""

from __future__ import annotations

import pytest
import torch

from threedoi_ros import Predictor
from threedoi_ros.inference.capability import cpu_flags
from threedoi_ros.network import attention
from threedoi_ros.network.attention import cpu_kernels
from threedoi_ros.network.attention.bias import rel_pos_terms

LOADED = [kernel for kernel in cpu_kernels.KERNELS if kernel.available()]
kernels = pytest.mark.parametrize("kernel", LOADED, ids=[kernel.namespace for kernel in LOADED])
needs_kernel = pytest.mark.skipif(not LOADED, reason="; ".join(f"{k.name} {k.status()}" for k in cpu_kernels.KERNELS))


def test_kernels_are_built_and_loaded_where_the_cpu_has_their_units():
    """A set-up that skipped building a kernel fails here on a CPU with its units (CI's included);
    elsewhere the status says why not, and `describe()` names the attention that runs instead."""
    flags, avx512 = cpu_flags(), torch.backends.cpu.get_cpu_capability() == "AVX512"
    for kernel, needs in ((cpu_kernels.AMX, {"amx_tile", "amx_bf16"}), (cpu_kernels.AVX512_BF16, {"avx512_bf16"})):
        assert (kernel.status() == "loaded") == (avx512 and needs <= flags), kernel.status()
    described = Predictor.open("synthetic:tiny", precision="bf16").describe()
    if LOADED:
        assert f"attention: {LOADED[0].name} (windows and global blocks)" in described
    else:
        assert (
            "global blocks folded by quadrants (AMX kernel not " in described
            and "AVX-512-BF16 kernel not " in described
        )


def _inputs(
    batch: int, heads: int, dim: int, grid: tuple[int, int], queries: tuple[int, int], scale: float = 1.5, seed: int = 0
):
    """bf16 q, k, v as views of one projection (token-major, as the encoder has them), q on the
    top-left `queries` of the key grid, and their bias factors."""
    torch.manual_seed(seed)
    tokens = grid[0] * grid[1]
    qkv = (torch.randn(batch, tokens, 3 * heads * dim) * scale).bfloat16()
    q, k, v = qkv.view(batch, tokens, 3, heads, dim).permute(2, 0, 3, 1, 4).unbind(0)
    q = q.unflatten(-2, grid)[..., : queries[0], : queries[1], :].flatten(-3, -2)
    tables = (torch.randn(2 * grid[0] - 1, dim) * 0.3, torch.randn(2 * grid[1] - 1, dim) * 0.3)
    rel_h, rel_w = rel_pos_terms(q, *tables, queries, grid)
    return q, k, v, rel_h, rel_w


def _softmax_in_float64(q, k, v, rel_h, rel_w):
    bias = (rel_h.double()[..., :, None] + rel_w.double()[..., None, :]).flatten(-2).flatten(-3, -2)
    logits = q.double() @ k.double().transpose(-1, -2) * q.shape[-1] ** -0.5 + bias
    return torch.softmax(logits, dim=-1) @ v.double()


@kernels
@pytest.mark.parametrize(
    "batch, heads, dim, grid, queries",
    [
        (1, 12, 64, (64, 64), (64, 64)),
        (4, 3, 64, (14, 14), (14, 14)),
        (2, 2, 64, (14, 14), (8, 14)),
        (2, 3, 32, (6, 10), (5, 3)),
        (1, 2, 96, (4, 4), (4, 4)),
    ],
    ids=["global ViT-B", "windows", "filled part of windows", "key steps and query blocks cut short", "head of 96"],
)
def test_kernel_equals_the_softmax_with_the_bias_written_out(kernel, batch, heads, dim, grid, queries):
    """Within bf16's rounding: on average no worse than twice the error of rounding the exact
    result itself to bf16, at most a few units of bf16 on outputs of order 1 (torch's fused bf16
    kernel on the folded form is off by twice as much on the ViT-B case)."""
    q, k, v, rel_h, rel_w = _inputs(batch, heads, dim, grid, queries)
    with torch.inference_mode():
        got = kernel.attend(q, k, v, rel_h, rel_w)
    expected = _softmax_in_float64(q, k, v, rel_h, rel_w)
    assert got.shape == expected.shape and got.dtype == torch.bfloat16
    error = (got.double() - expected).abs()
    rounding = (expected.bfloat16().double() - expected).abs()
    assert error.max() < 0.04 and error.mean() < 2 * rounding.mean()
    assert got.transpose(1, 2).is_contiguous()  # token-major: the heads' concatenation is a view


@kernels
def test_kernel_rescales_when_a_later_key_raises_the_maximum(kernel):
    """Keys whose logits grow by far more than the kernel's slack (2^12) from step to step: the
    running reference is raised and the partial sums rescaled many times; the result is still
    the softmax."""
    q, k, v, rel_h, rel_w = _inputs(1, 2, 64, (16, 32), (16, 32), scale=1.0, seed=3)
    growth = torch.linspace(0.0, 6.0, k.shape[-2]).view(1, 1, -1, 1)
    k = (k.float() * (1.0 + growth)).bfloat16()
    q = (q.float() * 4.0).bfloat16()
    with torch.inference_mode():
        got = kernel.attend(q, k, v, rel_h, rel_w)
    expected = _softmax_in_float64(q, k, v, rel_h, rel_w)
    assert torch.isfinite(got).all()
    assert (got.double() - expected).abs().max() < 0.06


@kernels
@pytest.mark.parametrize(
    "start, jump",
    [(0.0, 50.0), (0.0, 100.0), (-200.0, 0.0)],
    ids=["reference raised after the step", "step exponentiated again", "far below 0"],
)
def test_kernel_follows_logits_that_jump_at_every_step(kernel, start, jump):
    """Logits that rise by `jump` nats (72 or 144 in log2 units) from one step of 128 keys to the
    next: beyond the kernel's slack (64), and for 100 beyond its overflow guard (100) too; or
    that all lie near -200 nats, where exponentials against the kernel's first reference, 0,
    would underflow."""
    torch.manual_seed(4)
    grid, dim = (16, 32), 64
    keys = grid[0] * grid[1]
    q = torch.zeros(1, 1, keys, dim)
    q[..., 0] = 8.0  # logit of key j = k[j, 0] at the scale 1/8
    k = torch.zeros(1, 1, keys, dim)
    k[..., 0] = start + jump * (torch.arange(keys) // 128) + 2.0 * torch.randn(keys)
    v = torch.randn(1, 1, keys, dim)
    rel_h, rel_w = torch.zeros(1, 1, *grid, grid[0]), torch.zeros(1, 1, *grid, grid[1])
    low = [x.bfloat16() for x in (q, k, v, rel_h, rel_w)]
    with torch.inference_mode():
        got = kernel.attend(*low)
    expected = _softmax_in_float64(*low)
    assert torch.isfinite(got).all()
    assert (got.double() - expected).abs().max() < 0.04


@needs_kernel
@pytest.mark.parametrize("grid", [40, 14], ids=["global", "window"])
def test_fast_attention_selects_the_kernel(grid):
    """bf16 on the CPU, heads of a multiple of 32: the selection picks the preferred loaded kernel,
    not torch's fused one, for global attention and for windows alike, with no spare keys to lay
    out; its result is the kernel's own."""
    kernel = LOADED[0]
    backend = attention.select(torch.bfloat16, torch.device("cpu"), 32, (grid, grid), grid * grid)
    assert (backend.name, backend.spare_keys) == (kernel.name, 0)
    q, k, v, rel_h, rel_w = _inputs(1, 2, 32, (grid, grid), (grid, grid))
    with torch.inference_mode():
        got = backend.attend(q, k, v, rel_h, rel_w)
        direct = kernel.attend(q, k, v, rel_h, rel_w)
    assert torch.equal(got, direct)


@kernels
@pytest.mark.parametrize(
    "change, message",
    [
        (lambda t: [t[0].float(), *t[1:]], "expected bf16 CPU tensors"),
        (lambda t: [t[0], t[1][..., :-2, :], *t[2:]], "q, k, v must be"),
        (lambda t: [*t[:3], t[3][..., :-1], t[4]], "even-sided grid"),
        (lambda t: [t[0].transpose(-1, -2).contiguous().transpose(-1, -2), *t[1:]], "last axis of every input"),
    ],
    ids=["float32", "k and v apart", "odd grid", "strided head axis"],
)
def test_kernel_names_what_is_wrong_with_its_inputs(kernel, change, message):
    inputs = change(list(_inputs(1, 2, 32, (6, 6), (6, 6))))
    with pytest.raises(RuntimeError, match=message):
        kernel.attend(*inputs)


@kernels
def test_bench_counts_the_kernel_as_fused_attention(kernel):
    from threedoi_ros.inference.benchmark import time_shares

    inputs = _inputs(1, 2, 64, (14, 14), (14, 14))
    with torch.inference_mode():
        shares = time_shares(lambda: kernel.attend(*inputs))
    assert shares.attention > 0 and shares.products == 0
