"""Each block of the pipeline against hand-computed values or independent arithmetic."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from threedoi_ros.checkpoint import synthetic_state_dict
from threedoi_ros.heads import ARTICULATION, Classification, decode_axis, encode_axis
from threedoi_ros.inference.postprocess import box_from_mask, low_res_to_model_frame, resize_maps
from threedoi_ros.inference.preprocess import image_to_input, points_to_model
from threedoi_ros.network import attention
from threedoi_ros.network.attention.bias import rel_pos_terms
from threedoi_ros.network.attention.folded import folded_attention
from threedoi_ros.network.attention.masked import masked_attention, spare_keys
from threedoi_ros.network.config import TINY
from threedoi_ros.network.image_encoder import (
    Attention,
    ImageEncoderViT,
    PatchEmbed,
    filled_tokens,
    window_partition,
    window_unpartition,
)
from threedoi_ros.network.prompt_encoder import PromptEncoder

import reference as ref


def _prompt_encoder_with_known_matrix() -> PromptEncoder:
    enc = PromptEncoder(256, (64, 64), (1024, 1024))
    with torch.no_grad():
        g = torch.zeros(2, 128)
        g[0, 0] = 1.0  # feature 0 sees x only
        g[1, 1] = 1.0  # feature 1 sees y only
        g[0, 2], g[1, 2] = 0.25, 0.5
        enc.pe_layer.positional_encoding_gaussian_matrix.copy_(g)
        enc.point_embeddings[1].weight.zero_()
        enc.not_a_point_embed.weight.fill_(7.0)
    return enc


def test_fourier_point_encoding_by_hand():
    enc = _prompt_encoder_with_known_matrix()
    # Pixel (511, 255) -> centre (511.5, 255.5) -> /1024 -> (0.4995117, 0.2495117) -> 2c - 1.
    with torch.no_grad():
        out = enc.embed_points(torch.tensor([[511.0, 255.0]]))[0]
    u, v = 2 * 511.5 / 1024 - 1, 2 * 255.5 / 1024 - 1
    expected = [2 * math.pi * u, 2 * math.pi * v, 2 * math.pi * (0.25 * u + 0.5 * v)]
    np.testing.assert_allclose(out[0, :3].numpy(), np.sin(expected), atol=1e-5)
    np.testing.assert_allclose(out[0, 128:131].numpy(), np.cos(expected), atol=1e-5)
    assert torch.all(out[0, 3:128] == 0) and torch.all(out[0, 131:] == 1)  # zero frequency: sin 0, cos 0
    assert torch.all(out[1] == 7.0)  # the padding point is replaced by not_a_point_embed


def test_dense_positional_encoding_uses_cell_centres():
    enc = _prompt_encoder_with_known_matrix()
    with torch.no_grad():
        pe = enc.dense_pe()[0]  # (256, 64, 64)
    for row, col in [(0, 0), (10, 63), (63, 5)]:
        u, v = 2 * (col + 0.5) / 64 - 1, 2 * (row + 0.5) / 64 - 1
        assert pe[0, row, col].item() == pytest.approx(math.sin(2 * math.pi * u), abs=1e-5)
        assert pe[129, row, col].item() == pytest.approx(math.cos(2 * math.pi * v), abs=1e-5)


@pytest.mark.parametrize(
    "batch, size, keys",
    [(2, (5, 7), None), (1, (14, 14), None), (2, (8, 14), (14, 14)), (1, (14, 8), (14, 14)), (1, (3, 2), (5, 7))],
)
def test_rel_pos_terms_dot_each_query_with_its_offsets_row(batch, size, keys):
    """rel_h[i, r] = q_i . R_h[row(i) - r + h - 1] and rel_w[i, c] = q_i . R_w[col(i) - c + w - 1],
    written out query by query, for a strided q like the projection's, with the queries on the
    whole key grid or on its top-left part."""
    rows, cols = size
    h, w = keys or size
    torch.manual_seed(0)
    qkv = torch.randn(batch, rows * cols, 3, 2, 8, dtype=torch.float64)
    q = qkv.permute(2, 0, 3, 1, 4)[0]  # (B, heads, rows*cols, C) as the encoder's view
    table_h, table_w = torch.randn(2 * h - 1, 8, dtype=torch.float64), torch.randn(2 * w - 1, 8, dtype=torch.float64)
    rel_h, rel_w = rel_pos_terms(q, table_h, table_w, size, keys)
    assert rel_h.shape == (batch, 2, rows, cols, h) and rel_w.shape == (batch, 2, rows, cols, w)
    for i in range(rows * cols):
        row, col = divmod(i, cols)
        expected_h = q[:, :, i] @ table_h[row - torch.arange(h) + h - 1].T
        expected_w = q[:, :, i] @ table_w[col - torch.arange(w) + w - 1].T
        torch.testing.assert_close(rel_h[:, :, row, col], expected_h, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(rel_w[:, :, row, col], expected_w, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=f"rel_pos_w has {2 * w - 3} rows, expected {2 * w - 1}"):
        rel_pos_terms(q, table_h, table_w[:-2], size, keys)


def test_window_partition_groups_windows_by_how_the_grid_fills_them_and_round_trips():
    x = torch.randn(1, 64, 64, 3)
    groups = window_partition(x, 14)
    assert [(tuple(windows.shape), filled) for windows, filled in groups] == [
        ((16, 196, 3), (14, 14)),
        ((4, 196, 3), (14, 8)),
        ((4, 196, 3), (8, 14)),
        ((1, 196, 3), (8, 8)),
    ]
    assert torch.all(groups[1][0].view(4, 14, 14, 3)[:, :, 8:] == 0)  # right edge: columns 64..69 are padding
    assert torch.all(groups[2][0].view(4, 14, 14, 3)[:, 8:] == 0)
    assert torch.equal(groups[3][0].view(14, 14, 3)[:8, :8], x[0, 56:, 56:])
    assert torch.equal(
        window_unpartition([filled_tokens(windows, (14, 14), filled) for windows, filled in groups], 14, (64, 64)), x
    )


@pytest.mark.parametrize("batch, h, w, window", [(2, 28, 28, 14), (1, 30, 17, 7), (3, 5, 9, 4), (1, 13, 13, 14)])
def test_window_partition_matches_padding_then_permuting(batch, h, w, window):
    """Against the plain recipe (pad the grid with the fill, cut it into windows), for grids that
    divide evenly, leave a partial last window, or fit in a single one: each group holds the
    windows it names, in order; spare rows after each window are zeros."""
    x, fill = torch.randn(batch, h, w, 5), torch.randn(5)
    hp, wp = -(-h // window) * window, -(-w // window) * window
    grid = fill.expand(batch, hp, wp, 5).clone()
    grid[:, :h, :w] = x
    expected = (
        grid.view(batch, hp // window, window, wp // window, window, 5)
        .permute(0, 1, 3, 2, 4, 5)
        .reshape(batch, hp // window, wp // window, window * window, 5)
    )

    def blocks(size: int, filled: int) -> slice:
        return slice(0, size // window) if filled == window else slice(size // window, size // window + 1)

    groups = window_partition(x, window, fill=fill)
    assert sum(windows.shape[0] for windows, _ in groups) == batch * (hp // window) * (wp // window)
    for windows, (rows, cols) in groups:
        assert torch.equal(windows, expected[:, blocks(h, rows), blocks(w, cols)].reshape(-1, window * window, 5))
    back = window_unpartition(
        [filled_tokens(windows, (window, window), filled) for windows, filled in groups], window, (h, w)
    )
    assert back.is_contiguous() and torch.equal(back, x)
    for (with_spare, _), (windows, _) in zip(window_partition(x, window, fill=fill, spare=3), groups):
        assert with_spare.shape == (windows.shape[0], window * window + 3, 5)
        assert torch.equal(with_spare[:, : window * window], windows) and torch.all(
            with_spare[:, window * window :] == 0
        )


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_windows_attend_from_their_filled_part_only(dtype):
    """A window's queries on its filled top-left part give those rows of the whole window's
    attention (every key, padded or not, still attended): the float64 exact path and the bf16
    one, whose mask is a product and whose keys include spare ones."""
    torch.manual_seed(4)
    layer = Attention(32, 2, (7, 7), window=7).to(dtype)
    with torch.no_grad():
        for table in (layer.rel_pos_h, layer.rel_pos_w):
            table.normal_()
    backend = attention.select(dtype, torch.device("cpu"), 16, (7, 7), 49)
    assert backend.name == "masked" and backend.spare_keys == spare_keys(49, dtype)
    qkv = torch.randn(3, 49 + backend.spare_keys, 96, dtype=dtype)
    with torch.inference_mode():
        whole = layer._attend(backend, qkv, (7, 7))
        for filled in ((7, 3), (2, 7), (2, 3)):
            expected = filled_tokens(whole, (7, 7), filled)
            tolerance = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {}
            torch.testing.assert_close(layer._attend(backend, qkv, (7, 7), filled), expected, **tolerance)


@pytest.mark.parametrize(
    "params,center,expected",
    [
        # vertical line x = 0.3 about the centre (0.5, 0.5): t = 0, r = -0.2
        ((0.0, 1.0, -0.2), (0.5, 0.5), (0.3, 0.0, 0.3, 1.0)),
        # horizontal line y = 0.6: t = pi/2, 2t = pi -> (sin, cos) = (0, -1), r = 0.1
        ((0.0, -1.0, 0.1), (0.5, 0.5), (0.0, 0.6, 1.0, 0.6)),
        # the diagonal through (0, 0) and (1, 1): t = 3pi/4, 2t = 3pi/2 -> (-1, 0), r = 0
        ((-1.0, 0.0, 0.0), (0.5, 0.5), (0.0, 0.0, 1.0, 1.0)),
        # centre of an off-centre box (0.25, 0.75): vertical line through x = 0.25 + 0.1
        ((0.0, 1.0, 0.1), (0.25, 0.75), (0.35, 0.0, 0.35, 1.0)),
    ],
)
def test_axis_decode_known_lines(params, center, expected):
    seg = decode_axis(np.array([params]), np.array([center]))[0]
    got = sorted([(seg[0], seg[1]), (seg[2], seg[3])], key=lambda p: (round(p[0], 3), p[1]))
    want = sorted([(expected[0], expected[1]), (expected[2], expected[3])], key=lambda p: (round(p[0], 3), p[1]))
    np.testing.assert_allclose(np.array(got), np.array(want), atol=1e-4)
    assert seg[0] <= seg[2]


def test_axis_head_output_is_normalised_before_decoding():
    """The head's (a, b) is scaled to unit length first, r is not: (0, 3, -0.2) is x = 0.3."""
    from threedoi_ros.heads import decode_axis_head

    seg = decode_axis_head(np.array([[0.0, 3.0, -0.2], [0.0, 0.001, 0.1]]), np.array([[0.5, 0.5], [0.25, 0.75]]))
    np.testing.assert_allclose(seg[0][[0, 2]], [0.3, 0.3], atol=1e-4)
    np.testing.assert_allclose(seg[1][[0, 2]], [0.35, 0.35], atol=1e-3)


def test_axis_offset_is_clamped():
    # r = 5 is clamped to sqrt(2)/2: the vertical line x = 0.5 + 0.7071 leaves the unit square,
    # so the authors' fallback (0, y at x=0), (x at y=0, 0) is returned.
    seg = decode_axis(np.array([[0.0, 1.0, 5.0]]), np.array([[0.5, 0.5]]))[0]
    assert seg[2] == pytest.approx(0.5 + math.sqrt(2) / 2, abs=1e-4) and seg[3] == 0.0


def test_axis_encode_decode_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(200):
        center = rng.uniform(0.2, 0.8, size=2)
        # a random line through a random point of the box, as border-to-border segment
        angle = rng.uniform(0, math.pi)
        through = center + rng.uniform(-0.15, 0.15, size=2)
        direction = np.array([math.cos(angle), math.sin(angle)])
        line = decode_axis(
            encode_axis(np.concatenate([through - 0.05 * direction, through + 0.05 * direction])[None], center[None]),
            center[None],
        )[0]
        again = decode_axis(encode_axis(line[None], center[None]), center[None])[0]
        np.testing.assert_allclose(again, line, atol=2e-4)
        # the decoded segment lies on the original line: cross product with the direction is ~0
        for p in (line[:2], line[2:]):
            offset = p - through
            assert abs(offset[0] * direction[1] - offset[1] * direction[0]) < 2e-4


def test_axis_encode_matches_formula():
    # Segment from (0.3, 0) to (0.3, 1) about (0.5, 0.5): shifted (-0.2,-0.5,-0.2,0.5);
    # cos t = y1 - y2 = -1, sin t = x2 - x1 = 0, r = x2*y1 - x1*y2 = 0.2 -> t ~ pi, 2t ~ 2pi.
    sin2t, cos2t, r = encode_axis(np.array([[0.3, 0.0, 0.3, 1.0]]), np.array([[0.5, 0.5]]))[0]
    assert sin2t == pytest.approx(0.0, abs=1e-4) and cos2t == pytest.approx(1.0, abs=1e-6)
    assert r == pytest.approx(0.2, abs=1e-4)


def test_box_from_mask_by_hand():
    mask = np.zeros((768, 1024), bool)
    mask[100:201, 300:513] = True  # rows 100..200, cols 300..512 inclusive
    np.testing.assert_allclose(box_from_mask(mask), [300 / 1024, 100 / 768, 512 / 1024, 200 / 768], rtol=1e-6)
    np.testing.assert_allclose(box_from_mask(np.zeros((768, 1024), bool)), [0, 0, 1023 / 1024, 767 / 768], rtol=1e-6)


@pytest.mark.parametrize("size", [(768, 1024), (192, 256)])
def test_crop_and_resize_matches_independent_bilinear(size):
    low = np.random.default_rng(1).normal(size=(2, 256, 256))
    got = low_res_to_model_frame(torch.from_numpy(low).float(), size).numpy()
    expected = np.stack([ref.to_model_frame(m, size) for m in low])
    np.testing.assert_allclose(got, expected, atol=1e-5)


def test_crop_keeps_only_the_unpadded_rows():
    # Rows 192..255 of the low-res map cover the zero padding; changing them must not change the
    # model frame except in the last rows that bilinear interpolation mixes in.
    low = torch.zeros(1, 256, 256)
    changed = low.clone()
    changed[:, 193:] = 100.0
    a = low_res_to_model_frame(low, (768, 1024))
    b = low_res_to_model_frame(changed, (768, 1024))
    assert torch.equal(a[:, :766], b[:, :766])


def test_resize_maps_identity_and_shape():
    maps = np.random.default_rng(2).normal(size=(3, 768, 1024)).astype(np.float32)
    assert resize_maps(maps, (768, 1024)) is maps
    assert resize_maps(maps, (720, 1280)).shape == (3, 720, 1280)
    # strided, reversed and float64 inputs give what their contiguous float32 copy gives
    padded = np.random.default_rng(3).normal(size=(3, 772, 1024)).astype(np.float32)
    for other in (padded[:, :768], maps[:, ::-1], maps.astype(np.float64)):
        np.testing.assert_array_equal(
            resize_maps(other, (720, 1280)), resize_maps(np.ascontiguousarray(other, dtype=np.float32), (720, 1280))
        )


def test_preprocess_matches_reference(photos):
    rgb = photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]
    got = image_to_input(rgb, torch.device("cpu"))[0].numpy()
    np.testing.assert_allclose(got, ref.preprocess(rgb), atol=1e-5)
    assert np.all(got[:, 768:] == 0)


def test_preprocess_does_not_resample_model_sized_images():
    rgb = np.random.default_rng(3).integers(0, 256, size=(768, 1024, 3), dtype=np.uint8)
    got = image_to_input(rgb, torch.device("cpu"))[0, :, :768].numpy()
    expected = (rgb.transpose(2, 0, 1) / 255.0 - np.array([0.485, 0.456, 0.406])[:, None, None]) / np.array(
        [0.229, 0.224, 0.225]
    )[:, None, None]
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_points_are_scaled_and_truncated_to_model_pixels():
    pts = np.array([[640.0, 360.0], [1.9, 0.0], [1279.9, 719.9]])
    np.testing.assert_array_equal(points_to_model(pts, (720, 1280)), [[512, 384], [1, 0], [1023, 767]])
    # the authors' rule int(x_norm * 1024) for an annotated normalised point
    np.testing.assert_array_equal(
        points_to_model(np.array([[0.3337 * 500, 0.81 * 400]]), (400, 500)), [[int(0.3337 * 1024), int(0.81 * 768)]]
    )


def test_classification_label_and_probs():
    c = Classification(ARTICULATION, np.array([0.0, 2.0, 1.0], dtype=np.float32))
    assert c.label == "rotation" and c.index == 1
    assert sum(c.probs.values()) == pytest.approx(1.0)
    assert c.probs["rotation"] == pytest.approx(math.exp(2) / (1 + math.exp(2) + math.exp(1)))


def test_attention_reformulations_equal_plain_attention():
    from threedoi_ros.network.transformer import Attention

    torch.manual_seed(0)
    attn = Attention(256, 8, downsample_rate=2).double()
    tokens = torch.randn(3, 7, 256, dtype=torch.float64)
    image_k = torch.randn(3, 4096, 256, dtype=torch.float64)
    image_v = torch.randn(3, 4096, 256, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(
            attn.tokens_to_image(tokens, image_k, image_v), attn(tokens, image_k, image_v), rtol=1e-10, atol=1e-10
        )
        one = slice(0, 1)  # a single prompt takes the plain matrix product
        torch.testing.assert_close(
            attn.tokens_to_image(tokens[one], image_k[one], image_v[one]),
            attn(tokens[one], image_k[one], image_v[one]),
            rtol=1e-10,
            atol=1e-10,
        )
        torch.testing.assert_close(
            attn.image_to_tokens(image_k, tokens, tokens, residual=image_v),
            image_v + attn(image_k, tokens, tokens),
            rtol=1e-10,
            atol=1e-10,
        )
        shared = image_k[:1]  # image tokens shared by every prompt, before the first layer
        one_by_one = torch.cat([attn(tokens[i : i + 1], shared, image_v[:1]) for i in range(3)])
        torch.testing.assert_close(attn(tokens, shared, image_v[:1]), one_by_one, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(
            attn.image_to_tokens(shared, tokens, tokens, residual=shared),
            shared + attn(shared.expand(3, -1, -1), tokens, tokens),
            rtol=1e-10,
            atol=1e-10,
        )
        torch.testing.assert_close(
            attn.image_to_tokens(image_k[one], tokens[one], tokens[one], residual=image_v[one]),
            image_v[one] + attn(image_k[one], tokens[one], tokens[one]),
            rtol=1e-10,
            atol=1e-10,
        )
        positions = torch.randn(1, 4096, 256, dtype=torch.float64)  # the grid's, shared by every prompt
        for batch in (slice(None), one):
            expected = attn(tokens[batch], image_k[batch] + positions, image_v[batch])
            torch.testing.assert_close(
                attn.tokens_to_image(tokens[batch], image_k[batch], image_v[batch], positions),
                expected,
                rtol=1e-10,
                atol=1e-10,
            )


def test_transformer_reads_only_the_tokens_asked_for():
    """The final attention for the read tokens alone gives those tokens' rows of the whole output,
    and the image side shared by every prompt is stored in the layout its products read."""
    from threedoi_ros.network.transformer import TwoWayTransformer

    transformer = _synthetic(TwoWayTransformer(), "mask_decoder.transformer.", 2)
    torch.manual_seed(0)
    with torch.no_grad():
        image = transformer.image_tokens(
            torch.randn(1, 256, 16, 16, dtype=torch.float64), torch.randn(1, 256, 16, 16, dtype=torch.float64)
        )
        tokens = torch.randn(3, 7, 256, dtype=torch.float64)
        everything, keys = transformer(image, tokens)
        read, read_keys = transformer(image, tokens, read=slice(1, 2))
        k, v = transformer.layers[0].cross_attn_token_to_image.project(image.keys_with_positions, image.keys)
    assert everything.shape == (3, 7, 256) and read.shape == (3, 1, 256)
    torch.testing.assert_close(read, everything[:, 1:2], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(read_keys, keys, rtol=0, atol=0)
    stored_k, stored_v = image.first_projected
    assert stored_k.transpose(-2, -1).is_contiguous() and stored_v.is_contiguous()
    assert torch.equal(stored_k, k) and torch.equal(stored_v, v)


def _synthetic(module: torch.nn.Module, prefix: str, seed: int) -> torch.nn.Module:
    """`module` with the synthetic TINY checkpoint's weights under `prefix`, in float64."""
    weights = synthetic_state_dict(TINY, seed)
    module.load_state_dict({name: weights[prefix + name] for name in module.state_dict()})
    return module.double()


def test_channels_last_upscaling_equals_the_sequential():
    from threedoi_ros.network.mask_decoder import MaskDecoder

    decoder = _synthetic(MaskDecoder(256), "mask_decoder.", 1)
    x = torch.randn(2, 256, 16, 16, dtype=torch.float64)
    hyper = torch.randn(2, 32, dtype=torch.float64)
    with torch.no_grad():
        upscaled = decoder.output_upscaling(x)  # (2, 32, 64, 64)
        expected = torch.einsum("nchw,nc->nhw", upscaled, hyper)
        torch.testing.assert_close(decoder.mask_logits(x.permute(0, 2, 3, 1), hyper), expected, rtol=1e-10, atol=1e-10)


def test_window_padding_with_the_bias_equals_projecting_zero_tokens():
    qkv = torch.nn.Linear(8, 24).double()
    x = torch.randn(1, 64, 64, 8, dtype=torch.float64)
    with torch.no_grad():
        expected = [qkv(windows) for windows, _ in window_partition(x, 14)]
        got = [windows for windows, _ in window_partition(qkv(x), 14, fill=qkv.bias)]
    assert len(got) == len(expected) == 4
    for windows, projected in zip(got, expected):
        torch.testing.assert_close(windows, projected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("batch, grid", [(1, 40), (6, 14)], ids=["global", "windows"])
def test_every_form_of_biased_attention_equals_the_explicit_softmax(batch, grid):
    """The masked form (exact path), the folded form and the folded form by quadrants of the
    key grid (fast path) against softmax with the bias written out,
    rel_h[i, row(j)] + rel_w[i, col(j)], in float64."""
    torch.manual_seed(0)
    length = grid * grid
    q, k, v = (torch.randn(batch, 3, length, 16, dtype=torch.float64) for _ in range(3))
    rel_h, rel_w = (torch.randn(batch, 3, grid, grid, grid, dtype=torch.float64) for _ in range(2))
    rows, cols = torch.arange(length) // grid, torch.arange(length) % grid
    bias = rel_h.flatten(2, 3)[..., rows] + rel_w.flatten(2, 3)[..., cols]
    expected = torch.softmax(q @ k.transpose(-1, -2) / 4.0 + bias, dim=-1) @ v
    torch.testing.assert_close(masked_attention(q, k, v, rel_h, rel_w), expected, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(folded_attention(q, k, v, rel_h, rel_w), expected, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(
        folded_attention(q, k, v, rel_h, rel_w, quadrants=True), expected, rtol=1e-10, atol=1e-10
    )
    # bf16 builds the mask as a product with the one-hot position code instead of a broadcast sum
    low = [x.bfloat16() for x in (q, k, v, rel_h, rel_w)]
    bias = low[3].double().flatten(2, 3)[..., rows] + low[4].double().flatten(2, 3)[..., cols]
    expected = torch.softmax(low[0].double() @ low[1].double().transpose(-1, -2) / 4.0 + bias, dim=-1) @ low[2].double()
    for form in (masked_attention, folded_attention, functools.partial(folded_attention, quadrants=True)):
        torch.testing.assert_close(form(*low).double(), expected, rtol=0.0, atol=0.05)


@pytest.mark.parametrize("grid", [14, 40], ids=["one call", "chunks of query rows"])
def test_masked_attention_gives_spare_keys_no_weight(grid):
    """Keys after the grid's (`spare_keys`), however large, change nothing: float64 equals the
    softmax over the grid's keys, and bf16 its own result without them."""
    torch.manual_seed(2)
    length, spare = grid * grid, spare_keys(grid * grid, torch.bfloat16) or 16
    q = torch.randn(2, 3, length, 16, dtype=torch.float64)
    k, v = (torch.randn(2, 3, length + spare, 16, dtype=torch.float64) * 10 for _ in range(2))
    rel_h, rel_w = (torch.randn(2, 3, grid, grid, grid, dtype=torch.float64) for _ in range(2))
    expected = masked_attention(q, k[..., :length, :], v[..., :length, :], rel_h, rel_w)
    torch.testing.assert_close(masked_attention(q, k, v, rel_h, rel_w), expected, rtol=1e-10, atol=1e-10)
    low = [x.bfloat16() for x in (q, k, v, rel_h, rel_w)]
    without = masked_attention(low[0], low[1][..., :length, :], low[2][..., :length, :], *low[3:])
    torch.testing.assert_close(
        masked_attention(*low).double(), without.double(), rtol=0.01, atol=0.01
    )  # a rounding apart


def test_spare_keys_round_windows_up_to_a_multiple_of_16_where_the_mask_is_a_product():
    assert [spare_keys(n, torch.bfloat16) for n in (196, 192, 49, 1)] == [12, 0, 15, 15]
    assert spare_keys(196, torch.float16) == 12 and spare_keys(196, torch.float32) == 0


@pytest.mark.parametrize("grid, kernel_calls", [(40, 4), (39, 0)], ids=["even", "odd"])
def test_fast_global_attention_folds_by_quadrants_where_the_grid_halves(monkeypatch, grid, kernel_calls):
    """bf16 on the CPU, longer than a window: four calls of the CPU kernel, one per quadrant,
    where the grid's sides are even, else the whole fold through the generic entry point; the
    result equals the float64 softmax either way."""
    from threedoi_ros.network.attention import folded

    calls = []
    kernel = folded.FUSED_CPU_ATTENTION
    monkeypatch.setattr(
        folded,
        "FUSED_CPU_ATTENTION",
        lambda *args, **kwargs: calls.append(args[1].shape[-2]) or kernel(*args, **kwargs),
    )
    torch.manual_seed(1)
    length = grid * grid
    q, k, v = (torch.randn(1, 2, length, 16).bfloat16() for _ in range(3))
    rel_h, rel_w = (torch.randn(1, 2, grid, grid, grid).bfloat16() for _ in range(2))
    backend = attention.select(torch.bfloat16, torch.device("cpu"), 16, (grid, grid), length)
    got = backend.attend(q, k, v, rel_h, rel_w)
    assert calls == [length // 4] * kernel_calls  # each call sees one quadrant's keys
    rows, cols = torch.arange(length) // grid, torch.arange(length) % grid
    bias = rel_h.double().flatten(2, 3)[..., rows] + rel_w.double().flatten(2, 3)[..., cols]
    expected = torch.softmax(q.double() @ k.double().transpose(-1, -2) / 4.0 + bias, dim=-1) @ v.double()
    torch.testing.assert_close(got.double(), expected, rtol=0.0, atol=0.05)
    if kernel_calls:
        assert got.transpose(1, 2).is_contiguous()  # token-major: the heads' concatenation is a view


def test_patch_embedding_equals_the_strided_convolution():
    embed = PatchEmbed(16, 24).double()
    x = torch.randn(2, 3, 64, 48, dtype=torch.float64)
    with torch.no_grad():
        expected = embed.proj(x).permute(0, 2, 3, 1)
        got = embed(x)
    assert got.shape == (2, 4, 3, 24)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("act", [None, torch.nn.GELU(), torch.nn.ReLU()], ids=["none", "gelu", "relu"])
def test_bf16_linear_with_its_epilogue_equals_linear_then_activation(act):
    from threedoi_ros.network import layers

    # oneDNN's fused call where this CPU runs bf16 natively (AVX-512-BF16, AMX), torch's linear elsewhere
    assert layers._HAS_ONEDNN_LINEAR == bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    torch.manual_seed(0)
    layer = torch.nn.Linear(96, 200).bfloat16()
    x = torch.randn(2, 7, 96)
    with torch.no_grad():
        reference = torch.nn.functional.linear(x.bfloat16().double(), layer.weight.double(), layer.bias.double())
        reference = reference if act is None else act(reference)
        got = layers.linear(x, layer.weight, layer.bias, act)
    assert got.dtype == torch.bfloat16 and got.shape == (2, 7, 200)
    torch.testing.assert_close(got.double(), reference, rtol=0.02, atol=0.02)


@pytest.mark.parametrize("act", [None, torch.nn.GELU()], ids=["none", "gelu"])
def test_float32_linear_fused_on_request_equals_linear_then_activation(act):
    from threedoi_ros.network import layers

    torch.manual_seed(0)
    layer = torch.nn.Linear(64, 128)
    x = torch.randn(300, 64)
    with torch.no_grad():
        expected = layer(x) if act is None else act(layer(x))
        got = layers.linear(x, layer.weight, layer.bias, act, fuse_float32=True)
    assert got.dtype == torch.float32 and got.shape == (300, 128)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32], ids=["bf16", "fp32"])
def test_linear_adds_the_residual(dtype):
    """The residual sum in the product's epilogue (oneDNN, bf16) or after it (fp32, bitwise as
    before)."""
    from threedoi_ros.network import layers

    torch.manual_seed(0)
    layer = torch.nn.Linear(96, 64).to(dtype)
    x, residual = torch.randn(2, 7, 96).to(dtype), torch.randn(2, 7, 64).to(dtype)
    with torch.no_grad():
        got = layers.linear(x, layer.weight, layer.bias, residual=residual)
        if dtype == torch.float32:
            assert torch.equal(got, residual + layer(x))
        reference = (
            torch.nn.functional.linear(x.double(), layer.weight.double(), layer.bias.double()) + residual.double()
        )
    assert got.dtype == dtype and got.shape == (2, 7, 64)
    torch.testing.assert_close(got.double(), reference, rtol=0.02, atol=0.02)


def test_decoders_upscale_only_the_rows_the_model_frame_reads(tiny_predictor):
    from threedoi_ros.network.config import LOW_RES_ROWS_USED

    net = tiny_predictor.net
    torch.manual_seed(0)
    embedding, positions = torch.randn(1, 256, 64, 64), net.prompt_encoder.dense_pe()
    sparse = net.prompt_encoder.embed_points(torch.tensor([[100.0, 200.0], [900.0, 700.0]]))
    dense = net.prompt_encoder.dense_embedding()
    with torch.no_grad():
        image = net.affordance_decoder.image_tokens(embedding, positions, dense)
        full = net.affordance_decoder(image, sparse).low_res_logits
        top = net.affordance_decoder(image, sparse, rows=LOW_RES_ROWS_USED).low_res_logits
    assert full.shape == (2, 256, 256) and top.shape == (2, 196, 256)
    torch.testing.assert_close(top, full[:, :196], rtol=0, atol=0)
    for size in ((768, 1024), (192, 256)):
        torch.testing.assert_close(
            low_res_to_model_frame(top, size), low_res_to_model_frame(full, size), rtol=0, atol=0
        )
    with pytest.raises(ValueError, match="top 193 rows, got 192"):
        low_res_to_model_frame(full[:, :192], (768, 1024))


def test_encoder_takes_the_rows_of_padding_alone_from_an_input_of_zeros():
    """With `content_rows` the blocks before the first global one run only on the rows whose
    windows hold some of the image; the rows below come from an input of zeros, computed once
    and again after the weights change: the embedding equals the whole computation's."""
    encoder = _synthetic(ImageEncoderViT(TINY), "image_encoder.", 3)
    image = torch.zeros(1, 3, 1024, 1024, dtype=torch.float64)
    image[..., :768, :] = torch.randn(1, 3, 768, 1024, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(encoder(image, content_rows=768), encoder(image), rtol=1e-10, atol=1e-10)
        assert encoder._padding_cache[1].shape == (1, 8, 64, 64)  # token rows 56..63: windows of padding alone
        cached = encoder._padding_cache[1]
        encoder(image, content_rows=768)
        assert encoder._padding_cache[1] is cached
        encoder.blocks[0].mlp.lin2.bias.add_(0.5)
        torch.testing.assert_close(encoder(image, content_rows=768), encoder(image), rtol=1e-10, atol=1e-10)
        assert encoder._padding_cache[1] is not cached
    assert encoder._rows_with_content(1024) == 64 and encoder._rows_with_content(224) == 14
    with pytest.raises(ValueError, match="content_rows: expected 1 to 1024 pixel rows, got 0"):
        encoder(image, content_rows=0)


def test_the_selection_picks_one_back_end_per_block_and_says_what_keys_it_needs():
    """The exact path always masks; the fast path folds long (global) sequences, by quadrants on the
    CPU where the grid's sides are even, and masks windows with spare keys to a multiple of 16."""
    cpu, cuda = torch.device("cpu"), torch.device("cuda")  # a device name only: nothing runs on it
    exact = attention.select(torch.float32, cpu, 64, (64, 64), 4096)
    assert (exact.name, exact.spare_keys) == ("masked", 0)
    window = attention.select(torch.float16, cpu, 64, (14, 14), 196)
    assert (window.name, window.spare_keys) == ("masked", 12)
    assert attention.select(torch.float16, cpu, 64, (64, 64), 4096).name == "folded by quadrants"
    assert attention.select(torch.float16, cpu, 64, (63, 64), 4032).name == "folded"
    assert attention.select(torch.float16, cuda, 64, (64, 64), 4096).name == "folded"
