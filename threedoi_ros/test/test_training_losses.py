"""`threedoi_ros.training`'s loss terms: against an independent re-implementation of the authors'
forward pass and losses (training_reference.py) on a tiny synthetic checkpoint and dataset, and
against hand-made tensors with known answers (docs/training.md, "Losses")."""

from __future__ import annotations

import math

import pytest
import torch

from threedoi_ros.checkpoint import synthetic_network
from threedoi_ros.training import LossWeights, TrainingSet, collate, loss_terms
from threedoi_ros.training.losses import (
    TERMS,
    axis_targets,
    classification,
    depth_loss,
    depth_parts,
    dice,
    gradient_matching,
    sigmoid_focal,
)

import training_reference as reference
from training_data import DATASET, write_tiny_dataset

SLOT_KEYS = (
    "valid",
    "keypoints",
    "movable",
    "rigid",
    "articulation",
    "action",
    "bbox",
    "masks",
    "affordance",
    "affordance_map",
    "axis",
)
REFERENCE_SLOTS = 4  # the reference decodes padded slots as the authors do; 4 (3 real + 1 padded) keep it quick


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    root = write_tiny_dataset(tmp_path_factory.mktemp("tiny_set"))
    ds = TrainingSet(root, DATASET, "train")
    return collate([ds[0], ds[1]])


@pytest.fixture(scope="module")
def ours_and_theirs(batch):
    """(our terms, our gradients, their terms, their gradients) for the same weights and batch."""
    net = synthetic_network("synthetic:tiny:1")
    terms = loss_terms(net, batch, LossWeights())
    terms["total"].backward()
    ours = {name: torch.zeros_like(p) if p.grad is None else p.grad for name, p in net.named_parameters()}
    state = {k: v.detach().clone().requires_grad_(True) for k, v in net.state_dict().items()}
    theirs_batch = {k: v[:, :REFERENCE_SLOTS] if k in SLOT_KEYS else v for k, v in batch.items()}
    config = net.encoder_config
    out = reference.forward(state, theirs_batch, config.num_heads, config.global_attn_indexes)
    theirs = reference.losses(out, theirs_batch)
    theirs["total"].backward()
    detached = {k: v.detach() for k, v in terms.items()}
    return (
        detached,
        ours,
        {k: v.detach() for k, v in theirs.items()},
        {k: torch.zeros_like(v) if v.grad is None else v.grad for k, v in state.items()},
    )


@pytest.mark.slow  # the reference runs every padded slot too
def test_every_term_and_the_total_equal_the_authors(ours_and_theirs):
    terms, _, theirs, _ = ours_and_theirs
    assert set(terms) == {*TERMS, "total"}
    for name in (*TERMS, "total"):
        assert terms[name].shape == ()
        assert float(theirs[name]) != 0, name  # the tiny set selects something for every term
        assert float(terms[name]) == pytest.approx(float(theirs[name]), rel=1e-4), name


@pytest.mark.slow
def test_the_gradients_of_the_total_equal_the_authors(ours_and_theirs):
    _, ours, _, theirs = ours_and_theirs
    scale = math.sqrt(sum(float(g.square().sum()) for g in theirs.values()))
    for name, got in ours.items():  # the parameters (the Fourier matrix is a buffer)
        want = theirs[name]
        # Relative per tensor; the k_proj biases' true gradient is 0 (softmax ignores a shift of
        # every key alike), so both sides are rounding noise, bounded against the whole gradient.
        assert float((got - want).norm()) <= 1e-4 * float(want.norm()) + 1e-7 * scale, name


def test_paper_weights_differ_from_the_training_config_only_in_affordance_and_axis_angle():
    sam, paper = LossWeights(), LossWeights.paper()
    assert (sam.affordance, sam.axis_angle, paper.affordance, paper.axis_angle) == (400.0, 2.0, 100.0, 1.0)
    assert (sam.mask_focal, sam.mask_dice, sam.axis_offset, sam.depth, sam.movable) == (2.0, 2.0, 10.0, 1.0, 0.5)
    assert LossWeights.preset("paper") == paper and LossWeights.preset("sam") == sam
    with pytest.raises(ValueError):
        LossWeights.preset("detr")


# ---------------------------------------------------------------- hand-made tensors


def test_focal_loss_of_one_pixel_is_the_formula():
    x, t = torch.tensor([[0.3]]), torch.tensor([[1.0]])
    p = 1 / (1 + math.exp(-0.3))
    assert float(sigmoid_focal(x, t, 0.25)[0]) == pytest.approx(0.25 * (1 - p) ** 2 * -math.log(p), rel=1e-6)
    soft = torch.tensor([[0.4]])
    p_t, a_t = p * 0.4 + (1 - p) * 0.6, 0.95 * 0.4 + 0.05 * 0.6
    bce = -(0.4 * math.log(p) + 0.6 * math.log(1 - p))
    assert float(sigmoid_focal(x, soft, 0.95)[0]) == pytest.approx(a_t * (1 - p_t) ** 2 * bce, rel=1e-6)


def test_dice_has_plus_one_smoothing():
    logits = torch.full((1, 4), 50.0)  # p = 1 everywhere
    target = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    assert float(dice(logits, target)[0]) == pytest.approx(1 - (2 * 2 + 1) / (4 + 2 + 1), rel=1e-6)
    assert float(dice(torch.full((1, 4), -50.0), torch.zeros(1, 4))[0]) == pytest.approx(0.0, abs=1e-6)


def test_cross_entropy_with_every_label_ignored_is_zero_not_nan():
    loss = classification(torch.randn(3, 3, requires_grad=True), torch.full((3,), -100))
    assert float(loss) == 0.0


def test_axis_target_is_order_invariant_and_its_line_passes_through_both_endpoints():
    axis = torch.tensor([[0.3, 0.2, 0.35, 0.8], [0.2, 0.7, 0.9, 0.4]])
    box = torch.tensor([[0.25, 0.1, 0.55, 0.9], [0.1, 0.3, 0.95, 0.8]])
    target = axis_targets(axis, box)
    swapped = axis_targets(axis[:, [2, 3, 0, 1]], box)
    torch.testing.assert_close(target, swapped, atol=1e-4, rtol=0)
    two_t = torch.atan2(target[:, 0], target[:, 1])
    t = torch.where(two_t < 0, two_t + 2 * math.pi, two_t) / 2
    assert bool(((t >= 0) & (t < math.pi)).all())
    cx, cy = (box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2
    for x, y in ((axis[:, 0], axis[:, 1]), (axis[:, 2], axis[:, 3])):
        torch.testing.assert_close((x - cx) * torch.cos(t) + (y - cy) * torch.sin(t), target[:, 2], atol=1e-4, rtol=0)


def _depth_scene() -> tuple[torch.Tensor, torch.Tensor]:
    ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(48.0), indexing="ij")
    gt = 1.0 + 0.05 * xs + 0.02 * ys + 0.2 * torch.sin(xs / 3)
    gt[20:, 30:] = -1.0
    return gt, gt > 1e-8


def test_shift_and_scale_term_is_zero_for_a_prediction_affine_in_depth():
    gt, _ = _depth_scene()
    pred = torch.where(gt > 0, 0.1 * gt + 0.05, torch.zeros_like(gt))  # inside [0, 1]: no clamp
    parts = depth_parts(pred, gt)
    assert float(parts.abs_error) / parts.pixels < 1e-3  # the 1e-6 added to the scale: not exactly 0
    other = depth_parts(torch.where(gt > 0, 0.1 * gt**2, torch.zeros_like(gt)), gt)
    assert float(other.abs_error) / other.pixels > 1e-2
    assert float(parts.gradient) > 1e-3  # not affine in inverse depth: the gradient term sees it


def test_gradient_term_is_zero_for_a_prediction_affine_in_inverse_depth():
    gt, mask = _depth_scene()
    inv_gt = 1 / (gt + 1e-6)
    assert float(gradient_matching(inv_gt, inv_gt, mask)) == 0.0
    pred = 1 / (0.5 * inv_gt + 2.0)  # inverse depth 0.5 inv_gt + 2, in (0, 1)
    assert float(depth_parts(torch.where(mask, pred, torch.ones_like(pred)), gt).gradient) < 1e-4


def test_depth_of_no_image_is_a_constant_zero():
    assert float(depth_loss([], torch.zeros(()))) == 0.0
