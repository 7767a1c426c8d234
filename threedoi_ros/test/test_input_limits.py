"""Bounded work and any input (issue 24): the predictor's input checks either accept a value as
what it must be or refuse it with a one-line ValueError; one call can never ask for unbounded work."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from threedoi_ros.dataset.annotation import MAX_INSTANCES, MAX_POLYGON_POINTS, DatasetError, parse_entry
from threedoi_ros.inference.preprocess import InputLimits, validate_image, validate_points
from threedoi_ros.io.images import ImageFileError, read_rgb, write_image_file

from conftest import PHOTOS

pytestmark = pytest.mark.usefixtures("subnormal_floats")

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-(10**400), max_value=10**400), st.booleans()
)
anything = st.recursive(
    st.one_of(numbers, st.none(), st.text(max_size=4), st.binary(max_size=4)),
    lambda inner: st.one_of(
        st.lists(inner, max_size=6), st.tuples(inner, inner), st.dictionaries(st.text(max_size=2), inner, max_size=2)
    ),
    max_leaves=20,
)


def _one_line(exc: BaseException) -> bool:
    return "\n" not in str(exc) and bool(str(exc))


@settings(max_examples=400, deadline=None, derandomize=True)
@given(
    points=st.one_of(
        anything, hnp.arrays(hnp.floating_dtypes() | hnp.integer_dtypes(), hnp.array_shapes(max_dims=3, max_side=5))
    )
)
def test_any_points_are_valid_points_or_a_one_line_error(points):
    limits = InputLimits(max_queries=8)
    try:
        got = validate_points(points, (480, 640), limits=limits)
    except ValueError as exc:
        assert _one_line(exc), exc
        return
    assert got.dtype == np.float64 and got.ndim == 2 and got.shape[1] == 2 and 1 <= len(got) <= 8
    assert np.isfinite(got).all() and (got >= 0).all() and (got[:, 0] < 640).all() and (got[:, 1] < 480).all()


@settings(max_examples=200, deadline=None, derandomize=True)
@given(image=st.one_of(anything, hnp.arrays(hnp.scalar_dtypes(), hnp.array_shapes(min_dims=0, max_dims=4, max_side=6))))
def test_any_image_is_an_rgb_image_or_a_one_line_error(image):
    try:
        got = validate_image(image, limits=InputLimits(max_pixels=30))
    except ValueError as exc:
        assert _one_line(exc), exc
        return
    assert got.dtype == np.uint8 and got.ndim == 3 and got.shape[2] == 3 and 0 < got.shape[0] * got.shape[1] <= 30


def test_the_limits_refuse_large_images_and_many_queries(tiny_predictor):
    tiny_predictor.limits = InputLimits(max_pixels=640 * 480, max_queries=3)
    try:
        with pytest.raises(ValueError, match="rgb: 641x480 is more than the 307200 pixels allowed"):
            tiny_predictor.set_image(np.zeros((480, 641, 3), np.uint8))
        tiny_predictor.set_image(np.zeros((480, 640, 3), np.uint8))
        with pytest.raises(ValueError, match="points: 4 query points, more than the 3 allowed per call"):
            tiny_predictor.predict([[1, 1]] * 4)
        assert len(tiny_predictor.predict([[1, 1]] * 3)) == 3
    finally:
        tiny_predictor.limits = InputLimits()
    with pytest.raises(ValueError, match="max_queries in 1..255"):
        InputLimits(max_queries=256)


def test_the_command_line_refuses_more_points_than_allowed(tmp_path):
    points = [arg for i in range(InputLimits().max_queries + 1) for arg in ("--point", f"{i},{i}")]
    cmd = [sys.executable, "-m", "threedoi_ros.cli", "predict", str(PHOTOS[0]), *points]
    done = subprocess.run(
        [*cmd, "--checkpoint", "synthetic:tiny", "--out", str(tmp_path)], capture_output=True, text=True
    )
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert line == "threedoi predict: error: points: 33 query points, more than the 32 allowed per call"


def _entry(instances: list, polygon_points: int = 0) -> dict:
    ring = [
        [0.5 + 0.3 * np.cos(a), 0.5 + 0.3 * np.sin(a)]
        for a in np.linspace(0, 2 * np.pi, polygon_points, endpoint=False)
    ]
    return {"img_name": "a.jpg", "instances": [dict(i, mask=ring) if polygon_points else i for i in instances]}


def test_dataset_entries_with_too_many_instances_or_polygon_points_are_refused():
    fixture = {"keypoint": [0.5, 0.5], "movable": "fixture"}
    assert len(parse_entry(_entry([fixture] * MAX_INSTANCES), 0).instances) == MAX_INSTANCES
    with pytest.raises(DatasetError, match=r"a.jpg: instances: 2000, more than the model's 15 query slots"):
        parse_entry(_entry([fixture] * 2000), 0)
    assert parse_entry(_entry([fixture], MAX_POLYGON_POINTS), 0).instances[0].polygon
    with pytest.raises(
        DatasetError, match=f"a polygon of {MAX_POLYGON_POINTS + 1} points, more than {MAX_POLYGON_POINTS}"
    ):
        parse_entry(_entry([fixture], MAX_POLYGON_POINTS + 1), 0)


def test_an_image_file_declaring_more_pixels_than_allowed_is_refused_before_decoding(tmp_path):
    path = tmp_path / "wide.png"
    write_image_file(path, np.zeros((100, 120, 3), np.uint8))
    with pytest.raises(ImageFileError, match="120x100 image is more than the 5000 pixels allowed") as refused:
        read_rgb(path, max_pixels=5000)
    assert str(path) in str(refused.value)
    assert read_rgb(path).shape == (100, 120, 3)
