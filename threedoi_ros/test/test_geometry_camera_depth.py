"""Intrinsics (matrix, default, scaling, the camera_calibration YAML) and metric depth (sensor
encodings, the robust scale-and-shift fit, the prior), against known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from threedoi_ros.geometry import (
    Intrinsics,
    check_registered_size,
    fit_depth,
    metric_depth,
    prior_depth,
    sensor_depth_to_metres,
)

K_1280 = [[910.0, 0.0, 641.3], [0.0, 905.0, 362.7], [0.0, 0.0, 1.0]]

# What `ros2 run camera_calibration cameracalibrator` writes (ost.yaml), values of a real 1280x720 camera.
CALIBRATION_YAML = """\
image_width: 1280
image_height: 720
camera_name: head_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [910.0, 0.0, 641.3, 0.0, 905.0, 362.7, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.11, -0.25, 0.001, -0.0005, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [905.1, 0.0, 640.2, 0.0, 0.0, 901.4, 361.8, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


# --- intrinsics ---------------------------------------------------------------------------------


def test_default_is_the_authors_one_radian_horizontal_fov_centred():
    k = Intrinsics.default(1024, 768)
    assert k.fx == k.fy == pytest.approx(512 / math.tan(0.5))
    assert (k.cx, k.cy) == (511.5, 383.5)
    assert not k.calibrated
    # the image's left and right borders (pixel edges) are 0.5 rad either side of the axis
    left, right = k.rays(np.array([[-0.5, 383.5], [1023.5, 383.5]]))
    assert math.atan(right[0]) - math.atan(left[0]) == pytest.approx(1.0)


def test_from_matrix_accepts_3x3_and_camera_info_k_row_major():
    a = Intrinsics.from_matrix(K_1280, 1280, 720)
    b = Intrinsics.from_matrix(np.asarray(K_1280).ravel().tolist(), 1280, 720)
    assert a == b and a.calibrated
    assert (a.fx, a.fy, a.cx, a.cy, a.width, a.height) == (910.0, 905.0, 641.3, 362.7, 1280, 720)
    np.testing.assert_array_equal(a.matrix, K_1280)


@pytest.mark.parametrize(
    "k,needle",
    [
        ([[910, 2.0, 640], [0, 905, 360], [0, 0, 1]], "skew"),
        ([[910, 0, 640], [0, 905, 360], [0, 0, 2]], "not a pinhole"),
        ([[0, 0, 640], [0, 905, 360], [0, 0, 1]], "positive"),
        ([[float("nan"), 0, 640], [0, 905, 360], [0, 0, 1]], "non-finite"),
        ([1, 2, 3], "3x3"),
    ],
)
def test_from_matrix_rejects_what_is_not_a_pinhole_camera(k, needle):
    with pytest.raises(ValueError, match=needle):
        Intrinsics.from_matrix(k, 1280, 720)


def test_scaling_maps_a_3d_point_to_the_resized_pixel_both_ways():
    k = Intrinsics.from_matrix(K_1280, 1280, 720)
    model = k.scaled(1024, 768)  # the stretch the predictor applies for its model frame
    point = np.array([[0.31, -0.12, 1.7]])
    u, v = k.project(point)[0]
    expected = ((u + 0.5) * 1024 / 1280 - 0.5, (v + 0.5) * 768 / 720 - 0.5)
    np.testing.assert_allclose(model.project(point)[0], expected, atol=1e-9)
    assert model.fx == pytest.approx(910 * 0.8) and model.fy == pytest.approx(905 * 768 / 720)
    back = model.scaled(1280, 720)
    np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy], [k.fx, k.fy, k.cx, k.cy], atol=1e-9)
    assert Intrinsics.default(640, 480).scaled(1280, 960) == Intrinsics.default(1280, 960)


def test_project_and_back_project_are_inverse_and_refuse_points_behind():
    k = Intrinsics.from_matrix(K_1280, 1280, 720)
    pixels = np.array([[0.0, 0.0], [641.3, 362.7], [1279.0, 719.0]])
    points = k.back_project(pixels, np.array([0.5, 2.0, 7.5]))
    np.testing.assert_allclose(points[:, 2], [0.5, 2.0, 7.5])
    np.testing.assert_allclose(points[1], [0.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(k.project(points), pixels, atol=1e-9)
    with pytest.raises(ValueError, match="not in front"):
        k.project(np.array([[0.0, 0.0, -1.0]]))


def test_camera_calibration_yaml(tmp_path):
    path = tmp_path / "ost.yaml"
    path.write_text(CALIBRATION_YAML)
    k = Intrinsics.from_yaml(path)
    assert k == Intrinsics.from_matrix(K_1280, 1280, 720)


@pytest.mark.parametrize(
    "text,needle",
    [
        ("image_width: 1280\nimage_height: 720\n", "missing camera_matrix"),
        (
            CALIBRATION_YAML.replace("  rows: 3\n  cols: 3\n  data: [910.0", "  rows: 2\n  cols: 3\n  data: [910.0"),
            "rows: 3, cols: 3",
        ),
        (CALIBRATION_YAML.replace("0.0, 0.0, 1.0]\ndistortion", "0.0, 1.0]\ndistortion"), "9 numbers"),
        (CALIBRATION_YAML.replace("image_width: 1280", "image_width: wide"), "integers"),
        ("camera_matrix: [unclosed\n", "not valid YAML"),
        ("- just\n- a list\n", "mapping"),
        (CALIBRATION_YAML.replace("0.0, 0.0, 1.0]\ndistortion", "0.0, 0.0, 3.0]\ndistortion"), "not a pinhole"),
    ],
)
def test_camera_calibration_yaml_errors_name_the_file_and_the_problem(tmp_path, text, needle):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=needle) as info:
        Intrinsics.from_yaml(path)
    assert str(path) in str(info.value)


# --- sensor depth -------------------------------------------------------------------------------


def test_sensor_encodings_16uc1_millimetres_and_32fc1_metres_with_invalid_readings():
    mm = np.array([[0, 1000], [1234, 65535]], dtype=np.uint16)
    np.testing.assert_allclose(sensor_depth_to_metres(mm), [[0.0, 1.0], [1.234, 65.535]], rtol=1e-6)
    m = np.array([[np.nan, np.inf], [-1.0, 2.5], [0.0, -np.inf]], dtype=np.float32)
    out = sensor_depth_to_metres(m)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, [[0.0, 0.0], [0.0, 2.5], [0.0, 0.0]])
    with pytest.raises(ValueError, match="uint8"):
        sensor_depth_to_metres(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        sensor_depth_to_metres(np.zeros((4, 4, 3), np.float32))


def test_registered_size_allows_equal_or_exact_integer_scales_only():
    check_registered_size((480, 640), (480, 640))
    check_registered_size((240, 320), (480, 640))
    check_registered_size((960, 1280), (480, 640))
    for bad in ((480, 600), (200, 300), (240, 640), (720, 1280)):
        with pytest.raises(ValueError, match="integer scale"):
            check_registered_size(bad, (480, 640))


def _relative_depth(height: int = 120, width: int = 160) -> np.ndarray:
    """A smooth relative depth with a wide range, like the network's output; one continuous field
    sampled at pixel centres, so two sizes are the same scene at two resolutions."""
    ys, xs = np.mgrid[0:height, 0:width]
    x, y = (xs + 0.5) / width, (ys + 0.5) / height
    return (0.2 + 0.5 * y + 0.2 * np.sin(6 * x) + 0.1 * np.cos(9 * y)).astype(np.float32)


def test_fit_recovers_a_known_scale_and_shift():
    rel = _relative_depth()
    depth = fit_depth(rel, 1.7 * rel + 0.4)
    assert depth.metric and depth.source == "sensor fit"
    assert depth.scale == pytest.approx(1.7, abs=1e-4) and depth.shift_m == pytest.approx(0.4, abs=1e-4)
    assert depth.residual_m < 1e-4 and depth.valid_pixels == rel.size and depth.inlier_fraction > 0.99
    np.testing.assert_allclose(depth.metres, 1.7 * rel + 0.4, atol=1e-4)


def test_fit_is_robust_to_noise_outliers_and_invalid_pixels_in_millimetres():
    rng = np.random.default_rng(1)
    rel = _relative_depth()
    sensor = 2.3 * rel + 0.15 + rng.normal(0, 0.005, rel.shape)
    outliers = rng.random(rel.shape) < 0.3
    sensor[outliers] = rng.uniform(0.3, 6.0, int(outliers.sum()))  # reflections, edges, other objects
    invalid = rng.random(rel.shape) < 0.2
    sensor_mm = np.where(invalid, 0, np.round(sensor * 1000)).astype(np.uint16)  # 16UC1, 0 = no reading
    depth = fit_depth(rel, sensor_mm)
    assert depth.scale == pytest.approx(2.3, rel=0.01) and depth.shift_m == pytest.approx(0.15, abs=0.01)
    assert depth.valid_pixels == int((~invalid).sum())
    assert 0.6 < depth.inlier_fraction < 0.8  # about the 70 % that are not outliers
    assert 0.003 < depth.residual_m < 0.01  # the 5 mm noise, not the outliers


def test_fit_at_an_integer_scale_of_the_colour_image():
    rel = _relative_depth(240, 320)
    half = (1.2 * _relative_depth(120, 160) + 0.9).astype(np.float32)  # a half-resolution sensor
    depth = fit_depth(rel, half)
    assert depth.metres.shape == (240, 320)
    assert depth.scale == pytest.approx(1.2, rel=0.02) and depth.shift_m == pytest.approx(0.9, abs=0.02)
    with pytest.raises(ValueError, match="integer scale"):
        fit_depth(rel, np.ones((100, 160), np.float32))


def test_fit_refuses_too_few_valid_pixels_and_says_how_many():
    rel = _relative_depth()
    sensor = np.full(rel.shape, np.nan, np.float32)
    sensor[:5, :100] = 1.0 + rel[:5, :100]
    with pytest.raises(ValueError, match="only 500 valid depth pixels"):
        fit_depth(rel, sensor)
    assert fit_depth(rel, sensor, min_valid_pixels=400).scale == pytest.approx(1.0, abs=1e-3)


def test_fit_refuses_a_non_positive_scale_and_an_undetermined_one():
    rel = _relative_depth()
    with pytest.raises(ValueError, match="not positive"):
        fit_depth(rel, 5.0 - rel)
    with pytest.raises(ValueError, match="constant"):
        fit_depth(np.full((120, 160), 0.5, np.float32), 1.0 + _relative_depth())
    with pytest.raises(ValueError, match="NaN"):
        fit_depth(np.full((120, 160), np.nan, np.float32), 1.0 + _relative_depth())


def test_prior_is_the_authors_affine_map_on_the_unclamped_raw_depth():
    raw = np.array([[-0.5, 0.0], [0.5, 1.5]], dtype=np.float32)
    depth = prior_depth(raw)
    assert not depth.metric and depth.source == "prior"
    np.testing.assert_allclose(depth.metres, raw * 0.945 + 0.658, rtol=1e-6)
    assert depth.metres[0, 0] == pytest.approx(0.1855)  # the authors' demo does not clamp first
    assert not metric_depth(raw).metric and np.array_equal(metric_depth(raw).metres, depth.metres)
    assert metric_depth(_relative_depth(), 2.0 * _relative_depth() + 1.0).metric
