"""The paper's metric functions: hand-computed values, edge cases, and agreement with the authors'
evaluation formulas (re-expressed below in PyTorch float32, as their train.py/axis_ops.py/utils.py
compute them) on random data."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from threedoi_ros.dataset import affordance_map, polygon_mask
from threedoi_ros.evaluation import metrics
from threedoi_ros.heads import encode_axis

# ---------------------------------------------------------------- box and mask IoU


def test_box_iou_of_known_boxes():
    pred = [[0.0, 0.0, 0.5, 0.5], [0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 0.2, 0.2], [0.0, 0.0, 1.0, 1.0]]
    gt = [[0.25, 0.25, 0.75, 0.75], [0.1, 0.2, 0.3, 0.4], [0.5, 0.5, 0.7, 0.7], [0.25, 0.25, 0.75, 0.75]]
    iou = metrics.box_iou(pred, gt)
    assert iou.dtype == np.float32
    np.testing.assert_allclose(iou, [0.0625 / 0.4375, 1.0, 0.0, 0.25], rtol=1e-6)


def test_box_iou_nan_counts_as_zero():
    # Two identical zero-area boxes: 0 / 0.
    assert metrics.box_iou([[0.3, 0.3, 0.3, 0.3]], [[0.3, 0.3, 0.3, 0.3]]).tolist() == [0.0]
    with pytest.raises(ValueError, match=r"pred_boxes: expected shape \(N, 4\)"):
        metrics.box_iou([0.1, 0.2, 0.3, 0.4], [[0.1, 0.2, 0.3, 0.4]])


def test_mask_iou_of_rasterised_polygons():
    # Two squares 256 x 192 pixels, overlapping by half their width: IoU = 1/3.
    a = polygon_mask(((0.25, 0.25), (0.5, 0.25), (0.5, 0.5), (0.25, 0.5)))
    b = polygon_mask(((0.375, 0.25), (0.625, 0.25), (0.625, 0.5), (0.375, 0.5)))
    assert a.sum() == b.sum() == 256 * 192
    iou = metrics.mask_iou(np.stack([a, a, a]), np.stack([b, a, ~a]))
    np.testing.assert_allclose(iou, [128 * 192 / (384 * 192), 1.0, 0.0], rtol=1e-6)


# ---------------------------------------------------------------- EA-score


def ea(pred, gt) -> float:
    return float(metrics.ea_score([pred], [gt]).ea[0])


def test_ea_of_identical_lines_is_one():
    assert ea([0.0, 0.3, 1.0, 0.7], [0.0, 0.3, 1.0, 0.7]) == pytest.approx(1.0)


def test_ea_of_parallel_offset_lines_is_the_squared_midpoint_term():
    # Horizontal lines at y = 0.25 and y = 0.75: midpoints 0.5 apart, same angle -> (0.5 * 1)^2.
    score = metrics.ea_score([[0.0, 0.25, 1.0, 0.25]], [[0.0, 0.75, 1.0, 0.75]])
    assert float(score.se[0]) == pytest.approx(0.5) and float(score.sa[0]) == pytest.approx(1.0)
    assert float(score.ea[0]) == pytest.approx(0.25)
    # Midpoints more than 1 apart clamp S_E at 0.
    assert ea([0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]) == 0.0


def test_ea_of_perpendicular_lines_through_one_midpoint_is_zero():
    score = metrics.ea_score([[0.0, 0.5, 1.0, 0.5]], [[0.5, 0.0, 0.5, 1.0]])
    assert float(score.se[0]) == pytest.approx(1.0)
    # atan(-1 / 1e-5) = -(pi/2 - atan(1e-5)), so S_A = atan(1e-5) / (pi/2): essentially 0.
    assert float(score.sa[0]) == pytest.approx(math.atan(1e-5) / (math.pi / 2), abs=1e-6)
    assert float(score.ea[0]) < 1e-9


def test_ea_of_offset_diagonal_lines():
    # Both at 45 degrees, midpoints (0.5, 0.5) and (0.6, 0.5): S_E = 0.9.
    pred, gt = [0.2, 0.2, 0.8, 0.8], [0.3, 0.2, 0.9, 0.8]
    assert ea(pred, gt) == pytest.approx(0.81, rel=1e-5)


def test_ea_of_near_vertical_lines_wraps_the_angle_difference():
    # A vertical line and one tilted by dx = 0.02 over the full height land on opposite sides of
    # +-pi/2 after atan; min(d, pi - d) brings the difference back to the small tilt.
    vertical, tilted = [0.5, 0.0, 0.5, 1.0], [0.49, 0.0, 0.51, 1.0]
    tilt = math.atan(1e-5) + math.atan(0.02 - 1e-5)
    expected = (1 - tilt / (math.pi / 2)) ** 2
    assert ea(vertical, tilted) == pytest.approx(expected, rel=1e-5)
    assert ea(tilted, vertical) == pytest.approx(expected, rel=1e-5)


def test_ea_nan_counts_as_zero():
    # dx + 1e-5 == 0 exactly and dy == 0: atan(0 / 0) is NaN.
    x2 = float(np.float32(1e-5))
    assert ea([0.0, 0.5, x2, 0.5], [0.0, 0.5, 1.0, 0.5]) == 0.0


# ---------------------------------------------------------------- the axis pipeline


def test_axis_prediction_equal_to_the_encoded_ground_truth_scores_one():
    gt = np.array([[0.3, 0.1, 0.35, 0.9], [0.2, 0.6, 0.9, 0.62], [0.45, 0.0, 0.45, 1.0]])
    boxes = np.array([[0.2, 0.1, 0.6, 0.9], [0.1, 0.5, 0.9, 0.7], [0.4, 0.2, 0.8, 0.6]], dtype=np.float32)
    centers = metrics.box_centers(boxes)
    params = encode_axis(gt, centers)
    result = metrics.axis_ea_score(params, boxes, gt)
    np.testing.assert_allclose(result.score.ea, 1.0, atol=1e-5)
    np.testing.assert_allclose(result.pred_segments, result.gt_segments, atol=1e-6)
    # Both are border to border.
    for seg in result.gt_segments:
        on_border = [v for v in seg if abs(v) < 1e-6 or abs(v - 1) < 1e-6]
        assert len(on_border) >= 2


def test_axis_head_direction_is_normalised_before_decoding_and_r_is_kept():
    gt = np.array([[0.3, 0.1, 0.35, 0.9]])
    boxes = np.array([[0.1, 0.1, 0.7, 0.9]], dtype=np.float32)
    params = encode_axis(gt, metrics.box_centers(boxes))
    assert abs(params[0, 2]) > 0.05  # the line does not pass through the centre
    scaled = params * np.array([[4.0, 4.0, 1.0]])  # the head's raw (a, b) need not be unit length
    assert float(metrics.axis_ea_score(scaled, boxes, gt).score.ea[0]) == pytest.approx(1.0, abs=1e-5)
    # Dividing r by |(a, b)| as well would move the line: a real difference.
    divided = params * np.array([[4.0, 4.0, 0.25]])
    assert float(metrics.axis_ea_score(divided, boxes, gt).score.ea[0]) < 0.9


def test_axis_is_decoded_about_the_predicted_box_centre():
    gt = np.array([[0.3, 0.1, 0.35, 0.9]])
    box_a = np.array([[0.1, 0.1, 0.7, 0.9]], dtype=np.float32)
    box_b = np.array([[0.5, 0.1, 0.9, 0.9]], dtype=np.float32)
    params = encode_axis(gt, metrics.box_centers(box_a))
    assert float(metrics.axis_ea_score(params, box_a, gt).score.ea[0]) == pytest.approx(1.0, abs=1e-5)
    # The same head output about another predicted box is another line; the ground truth is
    # re-encoded about that box, so it stays the same line.
    other = metrics.axis_ea_score(params, box_b, gt)
    assert float(other.score.ea[0]) < 0.9
    np.testing.assert_allclose(other.gt_segments, metrics.axis_ea_score(params, box_a, gt).gt_segments, atol=1e-5)
    with pytest.raises(ValueError, match="axis: 1 predictions, 2 boxes"):
        metrics.axis_ea_score(params, np.concatenate([box_a, box_b]), gt)


# ---------------------------------------------------------------- affordance


def test_sim_of_known_maps():
    p = np.zeros((1, 4, 4), np.float32)
    g = np.zeros((1, 4, 4), np.float32)
    p[0, 0, 0] = p[0, 0, 1] = 3.0  # scale does not matter: each map is normalised to sum 1
    g[0, 0, 1] = g[0, 0, 2] = 0.2
    assert float(metrics.affordance_sim(p, g)[0]) == pytest.approx(0.5, rel=1e-6)
    assert float(metrics.affordance_sim(g, g)[0]) == pytest.approx(1.0, rel=1e-6)
    disjoint = np.zeros_like(p)
    disjoint[0, 3, 3] = 1.0
    assert float(metrics.affordance_sim(disjoint, g)[0]) == 0.0
    assert float(metrics.affordance_sim(np.zeros_like(p), g)[0]) == 0.0  # 0 / (0 + 1e-12)


def test_sim_of_a_shifted_gaussian_bump():
    gt = affordance_map((0.5, 0.5))[None]
    shifted = affordance_map((0.5 + 1 / 256, 0.5))[None]
    far = affordance_map((0.1, 0.1))[None]
    near = float(metrics.affordance_sim(shifted, gt)[0])
    assert 0.5 < near < 1.0
    assert float(metrics.affordance_sim(far, gt)[0]) == 0.0


def test_kl_of_known_maps():
    g = np.zeros((1, 2, 2), np.float32)
    g[0, 0, 0] = 1.0
    p = np.array([[[0.4, 0.4], [0.1, 0.1]]], np.float32)
    assert float(metrics.affordance_kl(p, g)[0]) == pytest.approx(math.log(1 / 0.4), rel=1e-5)
    assert float(metrics.affordance_kl(p, p)[0]) == pytest.approx(0.0, abs=1e-6)
    # F.kl_div semantics: no mass where g > 0 is infinite; a zero prediction where g == 0 gives
    # 0 * log 0 = NaN (the scorer leaves non-finite values out of the KL column).
    miss = np.array([[[0.0, 0.4], [0.3, 0.3]]], np.float32)
    assert math.isinf(float(metrics.affordance_kl(miss, g)[0]))
    assert math.isnan(float(metrics.affordance_kl(np.array([[[0.5, 0.5], [0.0, 0.0]]], np.float32), g)[0]))


# ---------------------------------------------------------------- depth


def test_depth_fit_recovers_a_known_scale_and_shift():
    rng = np.random.default_rng(3)
    pred = rng.uniform(0.05, 0.95, size=(768, 1024)).astype(np.float32)
    gt = (2.0 * pred + 0.5).astype(np.float32)
    gt[:10] = -1.0  # invalid pixels take no part
    result = metrics.depth_alignment(pred, gt)
    assert result.scale == pytest.approx(2.0, rel=1e-4) and result.shift == pytest.approx(0.5, abs=1e-4)
    assert result.within == (1.0, 1.0, 1.0) and result.pixels == 758 * 1024


def test_depth_thresholds_count_pixels_excluded_from_the_fit_but_scored():
    pred = np.full((768, 1024), 0.5, dtype=np.float32)
    pred[:, 512:] = 0.25
    gt = (4.0 * pred + 1.0).astype(np.float32)
    # 0 < g <= 1e-8: scored (g > 0) but not fitted (g > 1e-8): their ratio is huge.
    gt[:192] = 5e-9
    # The prediction is clamped to [1e-5, 1] first, so a value above 1 acts as 1.
    pred[-1, :] = 7.0
    gt[-1, :] = 5.0
    result = metrics.depth_alignment(pred, gt)
    assert result.scale == pytest.approx(4.0, rel=1e-4) and result.shift == pytest.approx(1.0, rel=1e-4)
    assert result.within == pytest.approx((576 / 768,) * 3, rel=1e-6)


def test_depth_threshold_levels():
    pred = np.linspace(0.1, 1.0, 768 * 1024, dtype=np.float32).reshape(768, 1024)
    gt = pred.copy()
    band = slice(0, 100)  # rows whose ground truth is off by factors between the levels
    gt_off = gt.copy()
    gt_off[band, :341] *= 1.3  # fails 1.25, passes 1.5625
    gt_off[band, 341:682] *= 1.8  # fails 1.5625, passes 1.953125
    gt_off[band, 682:] *= 2.5  # fails all three
    fit_only = metrics.depth_alignment(pred[100:], gt[100:])
    assert fit_only.within == (1.0, 1.0, 1.0)
    result = metrics.depth_alignment(pred, gt_off)
    # The fit moves a little towards the outliers, so compare to counts on the fitted prediction.
    metric = (result.scale * np.clip(pred, 1e-5, 1) + result.shift).astype(np.float32)
    ratio = np.maximum(metric / gt_off, gt_off / metric)
    assert result.within == pytest.approx(tuple((ratio < t).mean() for t in (1.25, 1.5625, 1.953125)), rel=1e-6)
    assert result.within[0] < result.within[1] < result.within[2] < 1.0


def test_depth_prediction_is_resized_to_the_ground_truth():
    pred = np.full((768, 1024), 0.4, dtype=np.float32)
    pred[:, 512:] = 0.8
    gt = np.where(np.arange(512)[None, :] < 256, 2.0, 3.0).repeat(384, axis=0).astype(np.float32)
    result = metrics.depth_alignment(pred, gt)
    assert result.pixels == 384 * 512
    assert result.scale == pytest.approx(2.5, rel=1e-3) and result.shift == pytest.approx(1.0, rel=1e-3)


def test_a_constant_depth_prediction_is_scored_without_a_warning():
    """An untrained model's depth saturates at the clamp: numpy's least-squares fit of a constant, as
    the authors' np.polyfit gives it, and no RankWarning on the user's console."""
    gt = np.linspace(1.0, 3.0, 64 * 64, dtype=np.float32).reshape(64, 64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = metrics.depth_alignment(np.full((64, 64), 5.0, dtype=np.float32), gt)
    assert result.scale * 1.0 + result.shift == pytest.approx(gt.mean(), rel=1e-4)
    assert 0 < result.within[0] < 1


def test_depth_without_usable_ground_truth_is_none():
    pred = np.full((768, 1024), 0.5, dtype=np.float32)
    assert metrics.depth_alignment(pred, np.full((768, 1024), -1.0, np.float32)) is None
    assert metrics.depth_alignment(pred, np.full((768, 1024), np.nan, np.float32)) is None


# ---------------------------------------------------------------- against the authors' formulas


def _t_sine_to_angle(sin, cos, r, scale):
    sin, cos = sin + 1e-5, cos + 1e-5
    mag = torch.sqrt(sin**2 + cos**2)
    sin, cos, r = sin / mag, cos / mag, r / mag
    theta = torch.atan2(sin, cos)
    if scale:
        r[theta < 0] = -r[theta < 0]
        theta[theta < 0] += torch.pi
    else:
        theta[theta < 0] += torch.pi * 2
    return theta, r


def _t_xyxy_to_angle(line, center):
    line = (line - center).clamp(min=-1.0, max=1.0)
    x1, y1, x2, y2 = line[:, :1], line[:, 1:2], line[:, 2:3], line[:, 3:4]
    theta, r = _t_sine_to_angle(x2 - x1, y1 - y2, x2 * y1 - x1 * y2, scale=True)
    return torch.cat((torch.sin(theta * 2), torch.cos(theta * 2), r), dim=1)


def _t_angle_to_xyxy(angle, center):
    cw, ch = center[:, 0:1], center[:, 1:2]
    theta, r = _t_sine_to_angle(angle[:, :1], angle[:, 1:2], angle[:, 2:], scale=False)
    sin, cos = torch.sin(theta / 2), torch.cos(theta / 2)
    r = r.clamp(min=-np.sqrt(2) / 2, max=np.sqrt(2) / 2)
    ys = [(r - cos * (0.0 - cw)) / sin + ch, (r - cos * (1.0 - cw)) / sin + ch]
    xs = [(r - sin * (0.0 - ch)) / cos + cw, (r - sin * (1.0 - ch)) / cos + cw]
    out = []
    for i in range(angle.shape[0]):
        pts = []
        for k, y in enumerate(ys):
            if -1e-5 < y[i] < 1 + 1e-5:
                pts.append([float(k), float(y[i])])
        for k, x in enumerate(xs):
            if len(pts) < 2 and -1e-5 < x[i] < 1 + 1e-5:
                pts.append([float(x[i]), float(k)])
        if len(pts) != 2:
            pts = [[0.0, float(ys[0][i])], [float(xs[0][i]), 0.0]]
        line = torch.tensor(pts)
        out.append(line[torch.sort(line[:, 0])[1]].flatten())
    return torch.stack(out)


def _t_ea(src, tgt):
    se = 1 - torch.sqrt(
        ((src[:, 0] + src[:, 2]) / 2 - (tgt[:, 0] + tgt[:, 2]) / 2) ** 2
        + ((src[:, 1] + src[:, 3]) / 2 - (tgt[:, 1] + tgt[:, 3]) / 2) ** 2
    )
    se = se.clamp(min=0)
    a1 = torch.atan((src[:, 1] - src[:, 3]) / (src[:, 0] - src[:, 2] + 1e-5))
    a2 = torch.atan((tgt[:, 1] - tgt[:, 3]) / (tgt[:, 0] - tgt[:, 2] + 1e-5))
    d = torch.abs(a1 - a2)
    d = torch.min(d, torch.pi - d)
    score = (se * (1 - d / (torch.pi / 2))) ** 2
    score[torch.isnan(score)] = 0.0
    return score


def test_axis_pipeline_matches_the_authors_formulas_on_random_lines():
    rng = np.random.default_rng(7)
    n = 600
    params = (rng.normal(size=(n, 3)) * [2.0, 2.0, 0.4]).astype(np.float32)
    lo = rng.uniform(0, 0.7, size=(n, 2))
    boxes = np.concatenate([lo, lo + rng.uniform(0, 0.3, size=(n, 2))], axis=1).astype(np.float32)
    gt = rng.uniform(0.01, 1, size=(n, 4)).astype(np.float32)
    gt[:60, 2] = gt[:60, 0]  # vertical
    gt[60:120, 3] = gt[60:120, 1]  # horizontal
    ours = metrics.axis_ea_score(params, boxes, gt).score.ea
    tb, tp = torch.from_numpy(boxes), torch.from_numpy(params)
    center = torch.stack([(tb[:, 0] + tb[:, 2]) / 2, (tb[:, 1] + tb[:, 3]) / 2] * 2, dim=1)
    src = _t_angle_to_xyxy(torch.cat((F.normalize(tp[:, :2]), tp[:, 2:]), dim=-1), center)
    tgt = _t_angle_to_xyxy(_t_xyxy_to_angle(torch.from_numpy(gt), center), center)
    np.testing.assert_allclose(ours, _t_ea(src, tgt).numpy(), atol=5e-6)


def test_box_sim_kl_match_the_authors_formulas_on_random_data():
    rng = np.random.default_rng(11)
    lo = rng.uniform(0, 0.8, size=(300, 2, 2))
    boxes = np.concatenate([lo, lo + rng.uniform(0, 0.4, size=(300, 2, 2))], axis=2).astype(np.float32)
    p, g = torch.from_numpy(boxes[:, 0]), torch.from_numpy(boxes[:, 1])
    area = lambda b: (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])  # noqa: E731
    wh = (torch.min(p[:, None, 2:], g[:, 2:]) - torch.max(p[:, None, :2], g[:, :2])).clamp(min=0)
    inter = wh[:, :, 0] * wh[:, :, 1]
    iou = torch.diag(inter / (area(p)[:, None] + area(g) - inter))
    iou[torch.isnan(iou)] = 0
    np.testing.assert_allclose(metrics.box_iou(boxes[:, 0], boxes[:, 1]), iou.numpy(), rtol=1e-6, atol=1e-7)

    src = torch.sigmoid(torch.from_numpy((rng.normal(size=(12, 192, 256)) * 4).astype(np.float32)))
    tgt = torch.from_numpy(np.stack([affordance_map(tuple(rng.uniform(0, 1, 2))) for _ in range(12)]))
    norm = lambda a: a / (a.sum(dim=-1).sum(dim=-1).unsqueeze(-1).unsqueeze(-1) + 1e-12)  # noqa: E731
    sim = torch.minimum(norm(src), norm(tgt)).sum(dim=-1).sum(dim=-1)
    kld = F.kl_div(norm(src).log(), norm(tgt), reduction="none").sum(dim=-1).sum(dim=-1)
    np.testing.assert_allclose(metrics.affordance_sim(src.numpy(), tgt.numpy()), sim.numpy(), rtol=1e-5)
    np.testing.assert_allclose(metrics.affordance_kl(src.numpy(), tgt.numpy()), kld.numpy(), rtol=1e-5)


def test_depth_matches_the_authors_formulas_on_random_data():
    rng = np.random.default_rng(5)
    pred = torch.from_numpy(rng.uniform(-0.2, 1.3, size=(1, 1, 768, 1024)).astype(np.float32))
    gt = torch.from_numpy(rng.uniform(0.3, 6.0, size=(768, 1024)).astype(np.float32))
    gt[:50] = -1.0
    gt[50:60] = 0.0
    clamped = F.interpolate(pred.clamp(min=1e-5, max=1.0), size=gt.shape, mode="bilinear", align_corners=False)[
        0, 0
    ].numpy()
    fit = (gt.numpy() > 1e-8) & (clamped > 1e-8)
    a, b = np.polyfit(clamped[fit], gt.numpy()[fit], deg=1)
    valid = gt > 0
    metric = torch.as_tensor(a * clamped + b)[valid]
    thres = torch.max(metric / gt[valid], gt[valid] / metric)
    expected = [((thres < t).sum() / valid.sum()).item() for t in (1.25, 1.25**2, 1.25**3)]
    result = metrics.depth_alignment(pred[0, 0].numpy(), gt.numpy())
    assert result.within == pytest.approx(tuple(expected), abs=1e-7)
    assert (result.scale, result.shift) == pytest.approx((a, b))
