"""Lifting a prediction into 3D on synthetic scenes with known answers: a door at a known pose with a
known hinge, a drawer front with a known normal; with and without depth noise and outliers; and the
degenerate cases, which must give a reason and never NaN."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from threedoi_ros.geometry import (
    Intrinsics,
    LiftSettings,
    Plane,
    RotationAxis,
    fit_plane,
    lift_axis,
    lift_interaction,
    lift_result,
    metric_depth,
    rotation_motion,
    translation_motion,
)

from geometry_scenes import assert_finite, door, drawer_front, noisy, planar_part, rotate_about, with_depth

HANDLE = (0.42, 0.0)  # the door handle: near the free edge, half-way down


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = abs(float(a @ b)) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, cos)))


def distance_to_line(point: np.ndarray, line_point: np.ndarray, direction: np.ndarray) -> float:
    d = direction / np.linalg.norm(direction)
    v = point - line_point
    return float(np.linalg.norm(v - (v @ d) * d))


def opening_end(part, point_m: np.ndarray, angle_rad: float) -> np.ndarray:
    """Where `point_m` goes when the door opens by `angle_rad` towards the camera side of its surface."""
    hinge_point, hinge_dir = part.point(-0.5, 0.0), part.down
    if (rotate_about(point_m, hinge_point, hinge_dir, 0.01) - point_m) @ part.normal < 0:
        hinge_dir = -hinge_dir
    return rotate_about(point_m, hinge_point, hinge_dir, angle_rad)


def lift_door(part, **kwargs):
    handle_px = part.pixel(part.point(*HANDLE))
    return lift_interaction(
        part.mask,
        part.depth_m,
        part.intrinsics,
        "rotation",
        affordance=part.affordance_at(handle_px),
        axis_segment_px=part.hinge_segment_px(),
        movable="one_hand",
        **kwargs,
    )


# Tolerances: exact depth leaves only pixel quantisation (the 192x256 affordance grid is 2.5 px here,
# about 6 mm at 2.2 m); 1 cm noise plus 10 % gross outliers is a poor depth sensor.
CLEAN = dict(normal_deg=0.2, axis_deg=0.2, axis_m=0.005, grasp_m=0.01, end_m=0.015)
NOISY = dict(normal_deg=0.5, axis_deg=0.5, axis_m=0.01, grasp_m=0.015, end_m=0.02)


@pytest.mark.parametrize(
    "sigma,outliers,tol", [(0.0, 0.0, CLEAN), (0.01, 0.10, NOISY)], ids=["exact", "noise+outliers"]
)
def test_door_plane_hinge_grasp_and_path_end(sigma, outliers, tol):
    truth = door()
    part = noisy(truth, sigma, outliers) if sigma else truth
    result = lift_door(part)
    assert result.complete and result.reason is None
    assert_finite(result)

    assert angle_deg(result.plane.normal, truth.normal) < tol["normal_deg"]
    assert result.plane.normal @ truth.normal > 0  # towards the camera
    assert result.plane.distance_m == pytest.approx(float(-truth.normal @ truth.centre_m), abs=tol["axis_m"])

    hinge_top, hinge_bottom = truth.point(-0.5, -0.5), truth.point(-0.5, 0.5)
    assert angle_deg(result.axis.direction, truth.down) < tol["axis_deg"]
    assert np.linalg.norm(result.axis.direction) == pytest.approx(1.0)
    for hinge_point in (hinge_top, hinge_bottom):
        assert distance_to_line(hinge_point, result.axis.point_m, result.axis.direction) < tol["axis_m"]

    handle = truth.point(*HANDLE)
    assert result.grasp.source == "affordance"
    assert np.linalg.norm(result.grasp.point_m - handle) < tol["grasp_m"]

    motion = result.motion
    assert motion.kind == "rotation" and motion.unit == "rad"
    np.testing.assert_allclose(motion.amounts, np.linspace(0, 1.8, 10))
    assert np.linalg.norm(motion.grasp_path_m[-1] - opening_end(truth, handle, 1.8)) < tol["end_m"]
    assert motion.grasp_path_m[-1][2] < handle[2] - 0.3  # it swung out towards the camera


def test_door_motion_is_a_rigid_rotation_about_the_axis():
    result = lift_door(door())
    motion, axis = result.motion, result.axis
    points = result.points_m.astype(np.float64)
    np.testing.assert_allclose(motion.part_points_m[0], points, atol=1e-6)
    np.testing.assert_allclose(motion.grasp_path_m[0], result.grasp.point_m, atol=1e-12)
    for k, transform in enumerate(motion.transforms):
        rotation = transform[:3, :3]
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        np.testing.assert_allclose(rotation @ axis.direction, axis.direction, atol=1e-12)  # the axis stays put
        moved = motion.part_points_m[k].astype(np.float64)
        radius = np.linalg.norm(np.cross(points - axis.point_m, axis.direction), axis=1)
        np.testing.assert_allclose(
            np.linalg.norm(np.cross(moved - axis.point_m, axis.direction), axis=1), radius, atol=1e-5
        )
    free_edge = int(np.argmax(np.linalg.norm(np.cross(points - axis.point_m, axis.direction), axis=1)))
    assert result.plane.signed_distance_m(motion.part_points_m[1][free_edge])[0] > 0.05  # off the surface, camera side


def test_settings_choose_steps_and_maximum_opening():
    result = lift_door(door(), settings=LiftSettings(steps=4, max_rotation_rad=0.9))
    np.testing.assert_allclose(result.motion.amounts, [0.0, 0.3, 0.6, 0.9])
    assert result.motion.part_points_m.shape == (4, len(result.points_m), 3)
    handle = door().point(*HANDLE)
    assert np.linalg.norm(result.motion.grasp_path_m[-1] - opening_end(door(), handle, 0.9)) < 0.01
    with pytest.raises(ValueError, match="steps must be an integer >= 2"):
        LiftSettings(steps=1)
    with pytest.raises(ValueError, match="positive"):
        LiftSettings(max_translation_m=0.0)


@pytest.mark.parametrize(
    "sigma,outliers,normal_deg,end_m",
    [(0.0, 0.0, 0.2, 0.005), (0.01, 0.10, 1.5, 0.015)],
    ids=["exact", "noise+outliers"],
)
def test_drawer_slides_out_along_its_known_normal(sigma, outliers, normal_deg, end_m):
    truth = drawer_front()
    part = noisy(truth, sigma, outliers) if sigma else truth
    knob = truth.point(0.0, 0.0)
    result = lift_interaction(
        part.mask, part.depth_m, part.intrinsics, "translation", affordance=truth.affordance_at(truth.pixel(knob))
    )
    assert result.complete and result.axis is None
    assert_finite(result)
    assert angle_deg(result.direction, truth.normal) < normal_deg and result.direction @ truth.normal > 0
    np.testing.assert_array_equal(result.direction, result.plane.normal)
    assert result.direction[2] < 0  # out of the cabinet, towards the camera
    motion = result.motion
    assert motion.kind == "translation" and motion.unit == "m"
    np.testing.assert_allclose(motion.amounts, np.linspace(0, 0.40, 10))
    assert np.linalg.norm(result.grasp.point_m - knob) < end_m
    assert np.linalg.norm(motion.grasp_path_m[-1] - (knob + 0.40 * truth.normal)) < end_m
    np.testing.assert_allclose(
        motion.part_points_m[-1] - motion.part_points_m[0],
        np.broadcast_to(0.40 * result.direction, (len(result.points_m), 3)),
        atol=1e-5,
    )


def test_freeform_gives_the_grasp_point_only_and_fixture_no_motion():
    part = door()
    free = lift_interaction(part.mask, part.depth_m, part.intrinsics, "freeform")
    assert free.complete and free.grasp is not None and free.plane is not None
    assert free.axis is None and free.direction is None and free.motion is None
    fixture = lift_interaction(
        part.mask, part.depth_m, part.intrinsics, "rotation", axis_segment_px=part.hinge_segment_px(), movable="fixture"
    )
    assert fixture.complete and fixture.motion is None and fixture.axis is None
    assert_finite(free)
    assert_finite(fixture)


def test_flat_affordance_falls_back_to_the_mask_centroid_and_says_so():
    part = door()
    flat = np.full((192, 256), 0.3, np.float32)
    result = lift_interaction(part.mask, part.depth_m, part.intrinsics, "freeform", affordance=flat)
    ys, xs = np.nonzero(part.mask)
    assert result.grasp.source == "mask_centroid"
    assert result.grasp.pixel == pytest.approx((xs.mean(), ys.mean()))
    ray = part.intrinsics.rays(np.array([result.grasp.pixel]))[0]
    expected = ray * (part.normal @ part.centre_m) / (ray @ part.normal)  # the centroid's ray on the door
    np.testing.assert_allclose(result.grasp.point_m, expected, atol=1e-9)
    no_map = lift_interaction(part.mask, part.depth_m, part.intrinsics, "freeform")
    assert no_map.grasp.source == "mask_centroid"


def test_the_centroid_of_a_ring_shaped_mask_is_moved_onto_the_mask():
    part = door()
    ring = part.mask.copy()
    ring[150:330, 230:420] = False
    result = lift_interaction(ring, part.depth_m, part.intrinsics, "freeform")
    x, y = result.grasp.pixel
    assert ring[round(y), round(x)]


def test_lifting_a_predictor_result_with_default_intrinsics(tiny_predictor, photos):
    rgb = photos["AR_0Mi_dDnmF2Y_6_2610_15.jpg"]
    tiny_predictor.set_image(rgb)
    results = tiny_predictor.predict([(100, 100), (640, 360), (1200, 650)])
    relative = tiny_predictor.depth_at_input_resolution()
    intrinsics = Intrinsics.default(1280, 720)
    for prior in (True, False):
        depth = metric_depth(relative) if prior else metric_depth(relative, (0.5 * relative + 2.5).astype(np.float32))
        for r in results:
            lifted = lift_result(r, depth.metres, intrinsics)
            assert_finite(lifted)
            assert lifted.articulation == r.articulation.label and lifted.movable == r.movable.label
            assert 0 < len(lifted.points_m) <= LiftSettings().max_points
            assert (lifted.reason is None) == lifted.complete
            wants_motion = r.movable.label != "fixture" and r.articulation.label != "freeform"
            assert (lifted.motion is not None) == (wants_motion and lifted.reason is None)
            # the sampled points are mask pixels, back-projected with their own depth
            px = lifted.pixels.astype(int)
            assert r.mask[px[:, 1], px[:, 0]].all()
            np.testing.assert_allclose(lifted.points_m[:, 2], depth.metres[px[:, 1], px[:, 0]], rtol=1e-5)


# --- degenerate cases: a reason, never NaN ------------------------------------------------------


def _assert_flagged(result, needle: str) -> None:
    assert not result.complete and needle in result.reason
    assert result.motion is None and result.axis is None
    assert_finite(result)


def test_empty_mask():
    part = door()
    result = lift_interaction(
        np.zeros_like(part.mask), part.depth_m, part.intrinsics, "rotation", axis_segment_px=part.hinge_segment_px()
    )
    _assert_flagged(result, "empty mask")
    assert result.points_m.shape == (0, 3) and result.plane is None and result.grasp is None


@pytest.mark.parametrize("bad", [0.0, np.nan, np.inf, -1.0])
def test_invalid_depth_in_the_mask(bad):
    part = door()
    depth = part.depth_m.copy()
    depth[part.mask] = bad
    handle_px = part.pixel(part.point(*HANDLE))
    result = lift_interaction(
        part.mask, depth, part.intrinsics, "translation", affordance=part.affordance_at(handle_px)
    )
    _assert_flagged(result, "valid depth")
    assert result.grasp.source == "affordance" and result.grasp.point_m is None  # no depth there either


def test_invalid_pixels_are_left_out_not_used():
    part = door()
    depth = part.depth_m.copy()
    rng = np.random.default_rng(3)
    holes = part.mask & (rng.random(depth.shape) < 0.5)
    depth[holes] = rng.choice([0.0, np.nan, np.inf, -2.0], int(holes.sum()))
    result = lift_door(with_depth(part, depth))
    assert result.complete
    assert angle_deg(result.plane.normal, part.normal) < 0.2


def test_a_large_part_is_read_on_a_grid_and_gives_the_plane_of_every_pixel():
    part = door()
    area = int(part.mask.sum())
    stride = math.isqrt(area // (2 * LiftSettings().max_points))
    assert stride >= 2  # the door is large enough to be read on a grid
    grid = lift_door(part)
    every = lift_door(part, settings=LiftSettings(max_points=area))  # stride 1: all pixels
    assert len(grid.points_m) == LiftSettings().max_points and len(every.points_m) == area
    columns, rows = grid.pixels.astype(int).T
    assert (grid.pixels % stride == 0).all() and part.mask[rows, columns].all()
    assert angle_deg(grid.plane.normal, every.plane.normal) < 0.05
    assert grid.plane.distance_m == pytest.approx(every.plane.distance_m, abs=1e-3)
    assert distance_to_line(every.axis.point_m, grid.axis.point_m, grid.axis.direction) < 1e-3


def test_a_part_whose_valid_depth_misses_the_grid_is_read_pixel_by_pixel():
    part = door()
    stride = math.isqrt(int(part.mask.sum()) // (2 * LiftSettings().max_points))
    ys, xs = np.indices(part.mask.shape)
    depth = np.where((ys % stride == 1) & (xs % stride == 1), part.depth_m, np.nan)  # none on the grid
    result = lift_door(with_depth(part, depth))
    assert result.complete and len(result.points_m) >= LiftSettings().min_points
    assert (result.pixels % stride == 1).all()
    assert angle_deg(result.plane.normal, part.normal) < 0.2


def test_too_few_pixels():
    part = door()
    small = np.zeros_like(part.mask)
    ys, xs = np.nonzero(part.mask)
    small[ys[:12], xs[:12]] = True
    result = lift_interaction(small, part.depth_m, part.intrinsics, "freeform")
    _assert_flagged(result, "only 12 of the mask's 12 pixels")
    assert result.grasp is not None and result.grasp.point_m is not None  # the depth there is still known


def test_collinear_mask():
    part = door()
    line = np.zeros_like(part.mask)
    line[240, 250:400] = part.mask[240, 250:400]
    result = lift_interaction(line, part.depth_m, part.intrinsics, "rotation", axis_segment_px=part.hinge_segment_px())
    _assert_flagged(result, "collinear")
    assert result.plane is None


def test_axis_parallel_to_the_view_direction():
    # A board below the camera running away from it, hinged along the image column through the
    # principal point: that line lifts to a 3D line along the optical axis, i.e. along the view.
    # Seen this way the board itself is nearly edge-on, which the lift reports first.
    k = Intrinsics.default(640, 480)
    board = planar_part(k, (0.0, 0.06, 2.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.6, 1.2)
    segment = np.array([k.cx, 0.0, k.cx, 479.0])
    result = lift_interaction(board.mask, board.depth_m, k, "rotation", axis_segment_px=segment)
    _assert_flagged(result, "edge-on")
    # The axis test itself, on a floor 0.5 m below: 14 deg between that axis and the view ray.
    floor = Plane(np.array([0.0, -1.0, 0.0]), 0.5, 3, 3, 0.0)
    with pytest.raises(ValueError, match=r"parallel to the view direction \(14.0 deg\)"):
        lift_axis(segment, floor, k, np.array([0.3, 0.5, 2.0]), math.radians(20))
    axis = lift_axis(segment, floor, k, np.array([0.3, 0.5, 2.0]), math.radians(10))
    assert angle_deg(axis.direction, np.array([0.0, 0.0, 1.0])) < 1e-6
    np.testing.assert_allclose(axis.point_m, [0.0, 0.5, 2.0], atol=1e-9)


def test_part_seen_edge_on():
    k = Intrinsics.default(640, 480)
    board = planar_part(k, (0.0, 0.06, 2.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.6, 1.2)
    result = lift_interaction(board.mask, board.depth_m, k, "translation")
    _assert_flagged(result, "edge-on")
    assert result.direction is None


def test_lift_axis_refuses_a_part_on_its_axis_and_a_point_segment():
    plane = Plane(np.array([0.0, 0.0, -1.0]), 2.0, 3, 3, 0.0)
    k = Intrinsics.default(640, 480)
    on_axis = np.array([0.0, 0.0, 2.0])
    with pytest.raises(ValueError, match="lies on its rotation axis"):
        lift_axis(np.array([k.cx, 0.0, k.cx, 479.0]), plane, k, on_axis, math.radians(10))
    with pytest.raises(ValueError, match="shorter than a pixel"):
        lift_axis(np.array([10.0, 10.0, 10.2, 10.0]), plane, k, on_axis, math.radians(10))


def test_bad_inputs_raise_with_the_reason():
    part = door()
    with pytest.raises(ValueError, match="needs axis_segment_px"):
        lift_interaction(part.mask, part.depth_m, part.intrinsics, "rotation")
    with pytest.raises(ValueError, match="articulation"):
        lift_interaction(part.mask, part.depth_m, part.intrinsics, "spin")
    with pytest.raises(ValueError, match="bool"):
        lift_interaction(part.mask.astype(np.uint8), part.depth_m, part.intrinsics, "freeform")
    with pytest.raises(ValueError, match="differ in size"):
        lift_interaction(part.mask, part.depth_m[:-1], part.intrinsics, "freeform")
    with pytest.raises(ValueError, match="Intrinsics.scaled"):
        lift_interaction(part.mask, part.depth_m, Intrinsics.default(1280, 960), "freeform")


# --- the pieces on their own --------------------------------------------------------------------


def test_plane_fit_with_outliers_is_oriented_to_the_camera_and_deterministic():
    rng = np.random.default_rng(5)
    normal = np.array([0.2, -0.3, 0.9])
    normal /= np.linalg.norm(normal)
    base = rng.uniform(-1, 1, (3000, 2)) @ np.stack([np.cross(normal, [1, 0, 0]), np.cross(normal, [0, 1, 0])])
    points = base + normal * 2.5 + rng.normal(0, 0.002, (3000, 1)) * normal
    points[:900] = rng.uniform(-2, 2, (900, 3)) + [0, 0, 3]
    plane = fit_plane(points)
    assert angle_deg(plane.normal, normal) < 0.3 and plane.normal @ normal < 0  # flipped towards the camera
    assert plane.distance_m == pytest.approx(2.5 * normal @ normal, abs=0.01)
    assert plane.inliers == pytest.approx(2100, abs=60) and plane.points == 3000 and plane.rms_m < 0.004
    again = fit_plane(points)
    np.testing.assert_array_equal(again.normal, plane.normal)
    with pytest.raises(ValueError, match="collinear"):
        fit_plane(np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0]) + [0, 0, 2])
    with pytest.raises(ValueError, match="at least 3"):
        fit_plane(np.zeros((2, 3)))


def test_motion_builders_validate_their_arguments():
    axis = RotationAxis(np.zeros(3), np.array([0.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="steps"):
        rotation_motion(axis, np.ones((5, 3)), np.ones(3), steps=1)
    with pytest.raises(ValueError, match="positive"):
        translation_motion(np.array([0.0, 0.0, -1.0]), np.ones((5, 3)), np.ones(3), max_distance_m=-0.1)


def test_lifting_is_fast_enough_for_a_node_at_1280x720():
    part = door(Intrinsics.default(1280, 720), yaw_rad=0.2)
    assert part.mask.sum() > 200_000
    lift_door(part)
    times = []
    for _ in range(5):
        start = time.perf_counter()
        lift_door(part)
        times.append(time.perf_counter() - start)
    assert sorted(times)[2] < 0.05, times
