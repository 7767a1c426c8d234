"""The torch network against the independent float64 numpy implementation in `reference.py`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from threedoi_ros.checkpoint import read_state_dict, synthetic_state_dict
from threedoi_ros.network.config import TINY, VIT_B
from threedoi_ros.network.image_encoder import Block
from threedoi_ros.network.model import ThreeDOINet

import reference as ref


@pytest.fixture(scope="module")
def tiny_reference(tiny_predictor, tiny_checkpoint, photos):
    """The tiny model and the numpy reference on one photo (not 1024x768, so resizing is covered)."""
    rgb = photos["taskonomy_bonfield_point_42_view_6_domain_rgb.png"]
    points = np.array([[256.0, 256.0], [100.0, 400.0], [511.0, 0.0]])
    results = tiny_predictor.predict_image(rgb, points)
    sd = {k: v.double().numpy() for k, v in read_state_dict(tiny_checkpoint).items()}
    model_points = np.array([r.model_point for r in results])
    expected = ref.forward(rgb, model_points, sd, heads=TINY.num_heads, global_blocks=TINY.global_attn_indexes)
    return tiny_predictor, results, expected


def test_image_embedding_matches_reference(tiny_reference):
    predictor, _, expected = tiny_reference
    got = predictor._context.embedding[0].numpy()
    np.testing.assert_allclose(got, expected["embedding"], atol=2e-4, rtol=1e-4)


def test_depth_matches_reference(tiny_reference):
    predictor, _, expected = tiny_reference
    np.testing.assert_allclose(predictor.depth, expected["depth"], atol=1e-4, rtol=1e-3)


@pytest.mark.parametrize(
    "head,attr",
    [
        ("movable_embed", "movable"),
        ("rigid_embed", "rigid"),
        ("kinematic_embed", "articulation"),
        ("action_embed", "action"),
    ],
)
def test_property_logits_match_reference(tiny_reference, head, attr):
    _, results, expected = tiny_reference
    for r, q in zip(results, expected["queries"]):
        np.testing.assert_allclose(getattr(r, attr).logits, q[head], atol=1e-4)


def test_axis_head_matches_reference(tiny_reference):
    _, results, expected = tiny_reference
    for r, q in zip(results, expected["queries"]):
        np.testing.assert_allclose(r.axis.params, q["axis_embed"], atol=1e-4)


def test_masks_and_affordance_match_reference(tiny_reference):
    _, results, expected = tiny_reference
    for r, q in zip(results, expected["queries"]):
        ref_mask = q["mask_logits"] > 0
        inter = np.logical_and(r.model_mask, ref_mask).sum()
        union = np.logical_or(r.model_mask, ref_mask).sum()
        assert union == 0 or inter / union >= 0.999
        np.testing.assert_allclose(r.affordance, q["affordance"], atol=1e-4)


def _block_pair(config, index: int, seed: int):
    """A torch encoder block with synthetic ViT-B-sized weights, and the same weights as numpy."""
    sd = synthetic_state_dict(config, seed)
    prefix = f"image_encoder.blocks.{index}."
    window = 0 if index in config.global_attn_indexes else config.window_size
    block = Block(config.embed_dim, config.num_heads, config.mlp_ratio, window, config.grid_size)
    block.load_state_dict({k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)})
    numpy_sd = {k: v.double().numpy() for k, v in sd.items() if k.startswith(prefix)}
    return block.eval(), numpy_sd, window


@pytest.mark.parametrize("index", [0, 2], ids=["windowed", "global"])
def test_vit_b_block_matches_reference(index):
    """Full-width ViT-B blocks (768 wide, 12 heads): windowed with padding 64 -> 70, and global."""
    block, sd, window = _block_pair(VIT_B, index, seed=3)
    x = torch.randn(1, 64, 64, 768, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        got = block(x)[0].numpy()
    expected = ref.vit_block(x[0].double().numpy(), sd, f"image_encoder.blocks.{index}", VIT_B.num_heads, window)
    np.testing.assert_allclose(got, expected, atol=2e-4, rtol=1e-4)


def test_vit_b_module_tree_equals_released_key_list(vit_b_keys):
    net = ThreeDOINet(VIT_B)
    got = [(k, tuple(v.shape)) for k, v in net.state_dict().items()]
    assert got == vit_b_keys
    assert sum(v.numel() for v in net.state_dict().values()) == 102_514_438
