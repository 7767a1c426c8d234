"""The Python API on the real photos: shapes, ranges, determinism, independence, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from threedoi_ros import Predictor
from threedoi_ros.heads import HEADS

from conftest import PHOTOS


def _grid_points(rgb: np.ndarray, n: int = 5) -> np.ndarray:
    h, w = rgb.shape[:2]
    rng = np.random.default_rng(h * w)
    return np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], axis=1)


@pytest.mark.parametrize("name", [p.name for p in PHOTOS])
def test_results_have_documented_shapes_and_ranges(tiny_predictor, photos, name):
    rgb = photos[name]
    h, w = rgb.shape[:2]
    points = _grid_points(rgb)
    results = tiny_predictor.predict_image(rgb, points)
    assert len(results) == len(points)
    assert tiny_predictor.image_size == (h, w)
    assert tiny_predictor.depth.shape == (768, 1024) and tiny_predictor.depth.dtype == np.float32
    assert tiny_predictor.depth_at_input_resolution().shape == (h, w)
    for point, r in zip(points, results):
        assert r.point == pytest.approx(tuple(point))
        assert r.mask.shape == (h, w) and r.mask.dtype == bool
        assert r.mask_logits.shape == (h, w) and r.mask_logits.dtype == np.float32
        np.testing.assert_array_equal(r.mask, r.mask_logits > 0)
        assert r.model_mask.shape == (768, 1024)
        assert r.affordance.shape == (192, 256) and 0 <= r.affordance.min() and r.affordance.max() <= 1
        x0, y0, x1, y1 = r.box
        assert 0 <= x0 <= x1 < w and 0 <= y0 <= y1 < h
        assert np.all((0 <= r.box_normalized) & (r.box_normalized < 1))
        assert r.axis.params.shape == (3,) and r.axis.segment.shape == (4,)
        assert r.axis.segment[0] <= r.axis.segment[2]
        px, py = r.affordance_peak
        assert -0.5 <= px < w and -0.5 <= py < h
        for head, classes in HEADS.items():
            c = getattr(r, head)
            assert c.classes == classes and c.label in classes
            assert sum(c.probs.values()) == pytest.approx(1.0)
        for array in (r.mask_logits, r.affordance, r.axis.params, r.axis.segment, r.box):
            assert np.all(np.isfinite(array))


def test_box_and_affordance_peak_follow_the_model_frame(tiny_predictor, photos):
    rgb = photos["EK_0037_P28_101_frame_0000031096.jpg"]
    r = tiny_predictor.predict_image(rgb, [[960.0, 540.0]])[0]
    h, w = rgb.shape[:2]
    np.testing.assert_allclose(r.box, r.box_normalized * [w, h, w, h], rtol=1e-5)
    row, col = np.unravel_index(np.argmax(r.affordance), r.affordance.shape)
    assert r.affordance_peak == pytest.approx(((col + 0.5) * w / 256 - 0.5, (row + 0.5) * h / 192 - 0.5))


def test_predictions_are_deterministic(tiny_checkpoint, photos):
    rgb = photos["AR_4ftr44oANPU_34_900_35.jpg"]
    points = _grid_points(rgb, 3)
    a = Predictor.from_checkpoint(tiny_checkpoint).predict_image(rgb, points)
    b = Predictor.from_checkpoint(tiny_checkpoint).predict_image(rgb, points)
    for ra, rb in zip(a, b):
        np.testing.assert_array_equal(ra.mask_logits, rb.mask_logits)
        np.testing.assert_array_equal(ra.affordance, rb.affordance)
        np.testing.assert_array_equal(ra.movable.logits, rb.movable.logits)


def test_a_query_does_not_change_when_others_are_added(tiny_predictor, photos):
    rgb = photos["taskonomy_wando_point_156_view_3_domain_rgb.png"]
    tiny_predictor.set_image(rgb)
    alone = tiny_predictor.predict([[200.0, 300.0]])[0]
    crowd = tiny_predictor.predict([[10.0, 10.0], [200.0, 300.0], [500.0, 20.0], [33.0, 400.0]])[1]
    np.testing.assert_allclose(alone.mask_logits, crowd.mask_logits, atol=1e-4)
    np.testing.assert_allclose(alone.affordance, crowd.affordance, atol=1e-5)
    np.testing.assert_allclose(alone.axis.params, crowd.axis.params, atol=1e-5)
    assert alone.movable.label == crowd.movable.label
    np.testing.assert_array_equal(alone.box, crowd.box)


def test_many_clicks_reuse_one_encoding(tiny_predictor, photos, monkeypatch):
    """Clicks run only the prompt side: neither the encoder nor a decoder's image side again."""
    rgb = photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]
    net = tiny_predictor.net
    tiny_predictor.set_image(rgb)
    context = tiny_predictor._context
    calls = []
    for module in (net.image_encoder, net.mask_decoder.transformer, net.affordance_decoder.transformer):
        for name in ("forward", "image_tokens"):
            if hasattr(module, name):
                original = getattr(module, name)
                monkeypatch.setattr(module, name, lambda *a, _f=original, _n=name, **k: calls.append(_n) or _f(*a, **k))
    tiny_predictor.predict([[1.0, 1.0]])
    tiny_predictor.predict([[2.0, 2.0], [3.0, 3.0]])
    assert tiny_predictor._context is context
    assert calls.count("forward") == 4 and "image_tokens" not in calls  # the two decoders' transformers, twice
    tiny_predictor.set_image(rgb)
    assert calls.count("image_tokens") == 2


def test_different_points_give_different_answers(tiny_predictor, photos):
    results = tiny_predictor.predict_image(photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"], [[100.0, 100.0], [1100.0, 600.0]])
    assert not np.allclose(results[0].mask_logits, results[1].mask_logits)


@pytest.mark.parametrize(
    "image,match",
    [
        (np.zeros((10, 10, 3), np.float32), "dtype uint8"),
        (np.zeros((10, 10), np.uint8), r"shape \(H, W, 3\)"),
        (np.zeros((10, 10, 4), np.uint8), r"shape \(H, W, 3\)"),
        (np.zeros((0, 10, 3), np.uint8), "empty image"),
        ([[1, 2, 3]], "numpy array"),
    ],
)
def test_bad_images_raise_value_error(tiny_predictor, image, match):
    with pytest.raises(ValueError, match=f"rgb: .*{match}"):
        tiny_predictor.set_image(image)


@pytest.mark.parametrize(
    "points,match",
    [
        ([[float("nan"), 3.0]], "not finite"),
        ([[1.0, float("inf")]], "not finite"),
        ([[1280.0, 3.0]], "outside the 1280x720 image"),
        ([[-0.5, 3.0]], "outside"),
        ([[3.0, 720.0]], "outside"),
        ([], r"expected shape \(N, 2\)|no query points"),
        ([[1.0, 2.0, 3.0]], r"expected shape \(N, 2\)"),
        ("ab", "not a sequence"),
    ],
)
def test_bad_points_raise_value_error(tiny_predictor, photos, points, match):
    tiny_predictor.set_image(photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"])
    with pytest.raises(ValueError, match=f"points: .*{match}"):
        tiny_predictor.predict(points)


def test_predict_before_set_image_is_an_error(tiny_checkpoint):
    with pytest.raises(RuntimeError, match="set_image"):
        Predictor.from_checkpoint(tiny_checkpoint).predict([[1.0, 1.0]])


def test_device_and_precision_are_checked(tiny_checkpoint):
    with pytest.raises(ValueError, match="device"):
        Predictor.from_checkpoint(tiny_checkpoint, device="tpu")
    with pytest.raises(ValueError, match="precision"):
        Predictor.from_checkpoint(tiny_checkpoint, precision="int4")
    assert str(Predictor.from_checkpoint(tiny_checkpoint, device="auto").device) in ("cpu", "cuda")


def test_portrait_images_work(tiny_predictor, photos):
    rgb = np.ascontiguousarray(np.rot90(photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]))
    assert rgb.shape[:2] == (1280, 720)
    r = tiny_predictor.predict_image(rgb, [[700.0, 1200.0]])[0]
    assert r.mask.shape == (1280, 720)
    assert r.model_point == (int(700 * 1024 / 720), int(1200 * 768 / 1280))


@pytest.mark.slow
def test_vit_b_predicts_on_a_photo(vit_b_checkpoint, photos):
    predictor = Predictor.from_checkpoint(vit_b_checkpoint)
    results = predictor.predict_image(photos["EK_0056_P04_121_frame_0000018401.jpg"], [[960.0, 540.0], [300.0, 800.0]])
    assert [r.mask.shape for r in results] == [(1080, 1920)] * 2
    assert all(np.isfinite(r.mask_logits).all() for r in results)
