"""The fast path (bf16, fp16) runs the same code as the exact one, on the CPU here and on CUDA."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from threedoi_ros import Predictor
from threedoi_ros.inference.benchmark import compare, encoder_flops, fidelity, time_shares
from threedoi_ros.inference.capability import probe_cpu
from threedoi_ros.inference.runtime import configure, keep_freed_memory, physical_cores
from threedoi_ros.network.transformer import Attention, reduced_precision_products

THREEDOI = str(Path(sys.executable).parent / "threedoi")


@pytest.fixture(scope="module")
def photo(photos):
    return photos["EK_0056_P04_121_frame_0000018401.jpg"]


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_low_precision_encoder_agrees_with_fp32(tiny_checkpoint, tiny_predictor, photo, precision):
    """fp16 on the CPU exercises the code CUDA runs (weights cast once; the residual stream in
    bf16 with bf16, float32 with fp16, whose range it could overflow). Only the global attention
    differs: the CPU folds it by quadrants, CUDA whole (both forms are tested in test_blocks)."""
    fast = Predictor.from_checkpoint(tiny_checkpoint, precision=precision)
    assert fast.precision == precision and "fast path" in fast.describe()
    encoder = fast.net.image_encoder
    assert encoder.blocks[0].attn.qkv.weight.dtype == encoder.neck[0].weight.dtype == fast.runtime.dtype
    residual = torch.bfloat16 if precision == "bf16" else torch.float32
    assert encoder.pos_embed.dtype == residual and {b.norm2.weight.dtype for b in encoder.blocks} == {residual}
    assert encoder.blocks[0].attn.rel_pos_h.dtype == encoder.neck[1].weight.dtype == torch.float32
    mask, affordance = fast.net.mask_decoder, fast.net.affordance_decoder
    assert mask.transformer.layers[0].self_attn.q_proj.weight.dtype == torch.float32  # the heads' tokens stay exact
    assert mask.output_upscaling[0].weight.dtype == fast.runtime.dtype  # the mask's upscaling is fast
    assert {p.dtype for p in affordance.parameters()} == {fast.runtime.dtype}  # no head reads the affordance tokens
    assert fast.net.depth_decoder.output_upscaling[0].weight.dtype == torch.float32
    layer = mask.transformer.layers[1]
    assert layer.cross_attn_token_to_image.reduced_precision and layer.cross_attn_image_to_token.reduced_precision
    assert mask.transformer.final_attn_token_to_image.reduced_precision
    assert not layer.self_attn.reduced_precision  # the tokens' own attention stays exact
    assert not any(
        getattr(m, "reduced_precision", False)
        for d in (tiny_predictor.net, fast.net.depth_decoder)
        for m in d.modules()
    )

    points = np.array([[100.0, 100.0], [960.0, 540.0], [1500.0, 900.0], [40.0, 1000.0]])
    exact_results = tiny_predictor.predict_image(photo, points)
    fast_results = fast.predict_image(photo, points)
    assert fast._context.embedding.dtype == torch.float32
    rel = np.abs(fast.depth - tiny_predictor.depth).sum() / np.abs(tiny_predictor.depth).sum()
    assert rel < 0.05
    figures = compare(exact_results, fast_results)
    assert figures["iou"].min() > 0.9 and figures["sim"].min() > 0.9
    for r in fast_results:
        assert np.isfinite(r.mask_logits).all() and np.isfinite(r.affordance).all()


NO_CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (scripts/cuda_check runs it)")


@pytest.mark.parametrize(
    "device, precision", [("cpu", "bf16"), ("cpu", "fp16"), pytest.param("cuda", "auto", marks=NO_CUDA)]
)
def test_fast_path_meets_its_fidelity_bounds_against_the_exact_path(
    tiny_checkpoint, tiny_predictor, photos, device, precision
):
    """The bounds of docs/design/fast-path.md, as `threedoi bench` checks them: 5 queries on a photo
    of each source (Internet, egocentric, Taskonomy; synthetic weights of the tiny model, the bench
    measures ViT-B), against the exact path on the CPU."""
    fast = Predictor.from_checkpoint(tiny_checkpoint, device=device, precision=precision)
    assert fast.precision != "fp32"
    one_per_source = [photos[name] for name in sorted(photos)[::2]]
    assert len({name[:2] for name in sorted(photos)[::2]}) == 3
    agreement = fidelity(tiny_predictor, fast, one_per_source, 5)
    assert agreement.queries == 5 * 3
    assert agreement.within_bounds(), [check for check in agreement.checks() if not check[-1]]


def test_exact_path_is_unchanged_by_the_fast_one(tiny_checkpoint, tiny_predictor, photo):
    """Loading a fast predictor does not touch another predictor's (exact) weights."""
    before = tiny_predictor.predict_image(photo, [[500.0, 500.0]])[0]
    Predictor.from_checkpoint(tiny_checkpoint, precision="bf16")
    after = tiny_predictor.predict_image(photo, [[500.0, 500.0]])[0]
    np.testing.assert_array_equal(before.mask_logits, after.mask_logits)
    assert tiny_predictor.precision == "fp32" and "exact path" in tiny_predictor.describe()


def test_threads_default_to_physical_cores():
    runtime = configure("cpu", "fp32")
    assert runtime.threads == physical_cores() == torch.get_num_threads()
    assert configure("cpu", "fp32", threads=1).threads == 1 and torch.get_num_threads() == 1
    configure("cpu", "fp32")
    with pytest.raises(ValueError, match="threads"):
        configure("cpu", "fp32", threads=0)


def test_allocator_tuning_applies_on_glibc():
    assert keep_freed_memory() is True


def test_stage_times_are_recorded(tiny_predictor, photo):
    tiny_predictor.set_image(photo)
    tiny_predictor.predict([[1.0, 2.0], [3.0, 4.0]])
    t = tiny_predictor.timings
    assert t.encode > 0 and t.decode > 0 and t.postprocess > 0 and t.queries == 2


def test_flop_count_includes_attention(tiny_predictor, photo):
    """ViT counts: the matrix products of the tiny encoder plus its attention (which torch's own
    counter misses on the CPU)."""
    flops = encoder_flops(tiny_predictor, photo)
    attention_global = 2 * 1 * 2 * 4096 * 4096 * (32 + 32)
    assert flops > attention_global


def test_time_shares_split_kernels_from_the_rest():
    """Attention, matrix products and elementwise work land in their own columns, and together
    they account for the profiled call."""
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    q = torch.randn(1, 2, 256, 32)

    def work():
        torch.nn.functional.scaled_dot_product_attention(q, q, q)
        c = a @ b
        for _ in range(20):
            c = torch.tanh(c)

    wall = []

    def timed_work():
        start = time.perf_counter()
        work()
        wall.append(time.perf_counter() - start)

    shares = time_shares(timed_work)
    assert shares.attention > 0 and shares.products > 0 and shares.other > 0
    assert shares.total <= wall[0]  # self times on the calling thread: nothing counted twice
    only_elementwise = time_shares(lambda: [torch.tanh(a) for _ in range(5)])
    assert only_elementwise.attention == 0 and only_elementwise.products == 0 and only_elementwise.other > 0


def _cross_attention() -> tuple[Attention, torch.Tensor, torch.Tensor]:
    """A decoder-sized cross-attention (not flagged) and its tokens and image tokens."""
    torch.manual_seed(0)
    return Attention(256, 8, downsample_rate=2).requires_grad_(False), torch.randn(3, 7, 256), torch.randn(3, 4096, 256)


def test_cross_attention_in_reduced_precision_rounds_only_inside_its_call():
    """The products of a flagged attention read rounded inputs (bf16 on AMX; on AVX512-BF16 oneDNN
    was measured to keep them float32), so its output moves by about bf16's resolution and no more;
    the process-wide switch is back to what it was afterwards, also when the call fails."""
    attn, tokens, image = _cross_attention()
    exact = attn.tokens_to_image(tokens, image, image)
    exact_update = attn.image_to_tokens(image, tokens, tokens, residual=image)
    attn.reduced_precision = True
    before = torch.backends.mkldnn.matmul.fp32_precision
    rounded = attn.tokens_to_image(tokens, image, image)
    rounded_update = attn.image_to_tokens(image, tokens, tokens, residual=image)
    assert torch.backends.mkldnn.matmul.fp32_precision == before
    assert rounded.dtype == rounded_update.dtype == torch.float32
    error = float((rounded - exact).abs().max() / exact.abs().max())
    assert error < 2e-2 and float((rounded_update - exact_update).abs().max() / exact_update.abs().max()) < 2e-2
    if probe_cpu(measure=False).bf16_unit == "AMX":
        assert error > 1e-5  # float32 products agree to ~1e-7: these really read bf16
    with pytest.raises(RuntimeError):
        attn.tokens_to_image(tokens, image[:, :, :100], image)
    assert torch.backends.mkldnn.matmul.fp32_precision == before


def test_reduced_precision_products_on_cuda_switch_cublas_to_tf32():
    """The CUDA branch, run here: it sets cuBLAS's switch (the CPU's stays) and restores it."""
    cuda, cpu = torch.backends.cuda.matmul, torch.backends.mkldnn.matmul
    before = (cuda.fp32_precision, cpu.fp32_precision)
    with reduced_precision_products(torch.device("cuda")):
        assert (cuda.fp32_precision, cpu.fp32_precision) == ("tf32", before[1])
    assert (cuda.fp32_precision, cpu.fp32_precision) == before


def test_reduced_precision_products_stay_exact_on_a_torch_without_the_switch(monkeypatch):
    """An older torch has no `torch.backends.mkldnn.matmul`: the flagged attention then computes
    exactly what the unflagged one does, instead of failing on the first query."""
    attn, tokens, image = _cross_attention()
    exact = attn.tokens_to_image(tokens, image, image)
    monkeypatch.delattr(type(torch.backends.mkldnn), "matmul")  # a module whose attributes live on its class
    attn.reduced_precision = True
    torch.testing.assert_close(attn.tokens_to_image(tokens, image, image), exact, rtol=0, atol=0)
