"""The animation: a synthetic door and drawer rendered frame by frame must move where the known
geometry says; GIF/MP4 writing; and `threedoi animate` end to end on a real photo."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from threedoi_ros.cli import main
from threedoi_ros.geometry import Intrinsics, LiftSettings, lift_interaction, lift_result, metric_depth
from threedoi_ros.render.animation import fill_part, render_motion, render_still, save_animation

from conftest import PHOTOS
from geometry_scenes import planar_part, rotate_about

THREEDOI = str(Path(sys.executable).parent / "threedoi")
PHOTO = next(p for p in PHOTOS if p.name.startswith("AR_0Mi"))  # 1280 x 720
K = Intrinsics.default(640, 480)


def small_door():
    """A 0.7 x 1.0 m door 2.4 m away, hinged on its left edge, clear of the caption box."""
    return planar_part(K, (0.05, 0.25, 2.4), (np.cos(0.2), 0.0, np.sin(0.2)), (0.0, 1.0, 0.0), 0.7, 1.0)


def scene_image(part, seed: int = 0) -> np.ndarray:
    """RGB: a grey textured wall and a green checkered part (so a warp is visible and trackable)."""
    rng = np.random.default_rng(seed)
    height, width = part.mask.shape
    rgb = rng.integers(90, 140, (height, width, 1), dtype=np.uint8).repeat(3, axis=2)
    ys, xs = np.mgrid[0:height, 0:width]
    green = np.where(((xs // 12 + ys // 12) % 2)[..., None] == 0, [20, 235, 30], [10, 180, 20]).astype(np.uint8)
    rgb[part.mask] = green[part.mask]
    return rgb


def part_pixels(bgr_frame: np.ndarray) -> np.ndarray:
    b, g, r = (bgr_frame[..., i].astype(int) for i in range(3))
    return (g > 150) & (r < 80) & (b < 80)


def centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def true_region(part, corners_m: list[np.ndarray]) -> np.ndarray:
    """The image area of the part's four (moved) corners, from the scene's own geometry."""
    quad = np.round(K.project(np.array(corners_m))).astype(np.int32)
    region = np.zeros(part.mask.shape, np.uint8)
    cv2.fillConvexPoly(region, quad, 1)
    return region.astype(bool)


def test_door_frames_swing_the_door_as_the_geometry_says():
    part = small_door()
    rgb = scene_image(part)
    handle = part.pixel(part.point(0.4, 0.0))
    lifted = lift_interaction(
        part.mask,
        part.depth_m,
        K,
        "rotation",
        affordance=part.affordance_at(handle),
        axis_segment_px=part.hinge_segment_px(),
        settings=LiftSettings(steps=6, max_rotation_rad=1.0),
    )
    frames = render_motion(rgb, part.mask, lifted, K)
    assert len(frames) == 6 and all(f.shape == (480, 640, 3) and f.dtype == np.uint8 for f in frames)

    original = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    inside = part.mask & ~(cv2.dilate(np.any(frames[0] != original, axis=2).astype(np.uint8), np.ones((5, 5))) > 0)
    assert inside.mean() > 0.5 * part.mask.mean()  # most of the door is untouched by the drawings at rest
    assert np.abs(frames[0].astype(int) - original)[inside].mean() < 1.0

    hinge, sign = part.point(-0.5, 0.0), part.down
    if (rotate_about(part.point(0.5, 0.0), hinge, sign, 0.01) - part.point(0.5, 0.0)) @ part.normal < 0:
        sign = -sign
    corners = [part.point(a, b) for a, b in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5))]
    tracked = []
    for step, (frame, angle) in enumerate(zip(frames, lifted.motion.amounts)):
        seen = part_pixels(frame)
        expected = true_region(part, [rotate_about(c, hinge, sign, angle) for c in corners])
        closing = true_region(part, [rotate_about(c, hinge, -sign, angle) for c in corners])  # the wrong way
        tracked.append(centroid(seen))
        assert np.linalg.norm(tracked[-1] - centroid(expected)) < 4.0, angle
        assert (seen & expected).sum() / (seen | expected).sum() > 0.9, angle
        if step >= 2:
            assert np.linalg.norm(tracked[-1] - centroid(closing)) > 10.0, angle
    # The yawed door first turns to face the camera (grows), then swings round towards its hinge.
    sizes = [part_pixels(f).sum() for f in frames]
    assert sizes[2] > 1.1 * sizes[0] and sizes[-1] < sizes[3]
    assert tracked[-1][0] < tracked[0][0] - 8

    vacated = part.mask & ~true_region(part, [rotate_about(c, hinge, sign, 1.0) for c in corners])
    assert part_pixels(frames[-1])[vacated].mean() < 0.02  # the old door area was filled in


def test_the_default_swing_past_edge_on_renders_without_failing():
    part = small_door()
    lifted = lift_interaction(part.mask, part.depth_m, K, "rotation", axis_segment_px=part.hinge_segment_px())
    frames = render_motion(scene_image(part), part.mask, lifted, K, caption=["caption line"])
    assert len(frames) == 10 and not np.array_equal(frames[0], frames[-1])


def test_drawer_frames_grow_as_it_slides_towards_the_camera():
    drawer = planar_part(K, (0.0, 0.2, 1.6), (1.0, 0.0, 0.0), (0.0, 0.96, 0.28), 0.5, 0.25)
    lifted = lift_interaction(drawer.mask, drawer.depth_m, K, "translation", settings=LiftSettings(steps=5))
    frames = render_motion(scene_image(drawer), drawer.mask, lifted, K)
    corners = [drawer.point(a, b) for a, b in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5))]
    areas = []
    for frame, distance in zip(frames, lifted.motion.amounts):
        expected = true_region(drawer, [c + distance * drawer.normal for c in corners])
        areas.append(part_pixels(frame).sum())
        assert areas[-1] == pytest.approx(expected.sum(), rel=0.05)
    assert all(later > earlier for earlier, later in zip(areas, areas[1:]))


def test_render_motion_refuses_an_interaction_without_motion():
    part = small_door()
    free = lift_interaction(part.mask, part.depth_m, K, "freeform")
    with pytest.raises(ValueError, match="no motion"):
        render_motion(scene_image(part), part.mask, free, K)


def test_fill_part_removes_the_part_and_keeps_the_rest():
    part = small_door()
    bgr = cv2.cvtColor(scene_image(part), cv2.COLOR_RGB2BGR)
    filled = fill_part(bgr, part.mask)
    assert part_pixels(filled).mean() < 0.001
    np.testing.assert_array_equal(filled[~part.mask], bgr[~part.mask])


def test_save_gif_and_mp4_with_the_frame_count(tmp_path):
    frames = [np.full((120, 161, 3), 30 * i, np.uint8) for i in range(5)]
    save_animation(frames, tmp_path / "a.gif", fps=10)
    ok, animation = cv2.imreadanimation(str(tmp_path / "a.gif"))
    assert ok and len(animation.frames) == 5 and list(animation.durations) == [100] * 5
    assert abs(int(animation.frames[3][0, 0, 0]) - 90) <= 8
    save_animation(frames, tmp_path / "a.mp4", fps=10)
    video = cv2.VideoCapture(str(tmp_path / "a.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 5 and int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 160
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "a.mp4"]  # no temporary files left
    with pytest.raises(ValueError, match=".gif or .mp4"):
        save_animation(frames, tmp_path / "a.avi", fps=10)
    with pytest.raises(ValueError, match="no frames"):
        save_animation([], tmp_path / "b.gif", fps=10)
    assert not (tmp_path / "b.gif").exists()


# --- `threedoi animate` end to end ----------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_answers(tiny_predictor, photos) -> dict:
    """The tiny model on the photo, once: the answers at the points the tests click, and its depth."""
    tiny_predictor.set_image(photos[PHOTO.name])
    moving, fixture = tiny_predictor.predict([(100, 100), (100, 360)])
    return {"moving": moving, "fixture": fixture, "relative": tiny_predictor.depth_at_input_resolution()}


def sensor_depth_file(tmp_path: Path, relative: np.ndarray) -> tuple[Path, np.ndarray]:
    """A registered 16UC1 depth PNG that is an exact affine map of the tiny model's own depth."""
    millimetres = np.round((0.5 * relative + 2.5) * 1000).astype(np.uint16)
    path = tmp_path / "depth.png"
    assert cv2.imwrite(str(path), millimetres)
    return path, millimetres


def expected_frames(result, relative: np.ndarray, sensor_mm: np.ndarray | None, intrinsics: Intrinsics, steps: int):
    """What the command should write for this answer: its lift, and the frame count."""
    lifted = lift_result(result, metric_depth(relative, sensor_mm).metres, intrinsics, LiftSettings(steps=steps))
    return lifted, (steps if lifted.motion is not None else 1)


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_cli_animates_a_real_photo(tmp_path, tiny_checkpoint, tiny_answers, suffix):
    depth_png, millimetres = sensor_depth_file(tmp_path, tiny_answers["relative"])
    result = tiny_answers["moving"]
    _, count = expected_frames(result, tiny_answers["relative"], millimetres, Intrinsics.default(1280, 720), 4)
    assert count == 4, "the tiny weights no longer answer a moving part at (100, 100)"
    out, frames_dir = tmp_path / f"anim{suffix}", tmp_path / "frames"
    proc = subprocess.run(
        [
            THREEDOI,
            "animate",
            str(PHOTO),
            "--point",
            "100,100",
            "--checkpoint",
            str(tiny_checkpoint),
            "--precision",
            "fp32",
            "--out",
            str(out),
            "--steps",
            "4",
            "--depth",
            str(depth_png),
            "--frames-dir",
            str(frames_dir),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out} (4 frames)" in proc.stdout and "depth: sensor fit, scale 0.500 m, shift 2.500 m" in proc.stdout
    assert f"{result.articulation.label} {result.articulation.probs[result.articulation.label]:.2f}" in proc.stdout
    if suffix == ".gif":
        ok, animation = cv2.imreadanimation(str(out))
        assert ok and len(animation.frames) == 4 and animation.frames[0].shape[:2] == (720, 1280)
    else:
        video = cv2.VideoCapture(str(out))
        assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
        assert (video.get(cv2.CAP_PROP_FRAME_WIDTH), video.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (1280, 720)
    pngs = sorted(frames_dir.iterdir())
    assert [p.name for p in pngs] == [f"frame_{i:03d}.png" for i in range(4)]
    first, last = cv2.imread(str(pngs[0])), cv2.imread(str(pngs[-1]))
    assert first.shape == (720, 1280, 3) and np.abs(first.astype(int) - last).mean() > 1.0  # something moved


def test_cli_fixture_answer_is_one_frame_that_says_so(tmp_path, tiny_checkpoint, tiny_answers, capsys):
    _, millimetres = sensor_depth_file(tmp_path, tiny_answers["relative"])
    result = tiny_answers["fixture"]
    _, count = expected_frames(result, tiny_answers["relative"], millimetres, Intrinsics.default(1280, 720), 10)
    assert result.movable.label == "fixture" and count == 1
    out = tmp_path / "still.gif"
    code = main(
        [
            "animate",
            str(PHOTO),
            "--point",
            "100,360",
            "--checkpoint",
            str(tiny_checkpoint),
            "--precision",
            "fp32",
            "--out",
            str(out),
            "--frames-dir",
            str(tmp_path / "f"),
        ]
    )
    printed = capsys.readouterr().out
    assert code == 0 and "fixture: the part does not move" in printed and f"wrote {out} (1 frame)" in printed
    ok, animation = cv2.imreadanimation(str(out))
    assert ok and len(animation.frames) == 1
    assert [p.name for p in (tmp_path / "f").iterdir()] == ["frame_000.png"]


def test_cli_flagged_answer_with_camera_info_is_one_frame_with_the_reason(
    tmp_path, tiny_checkpoint, tiny_answers, capsys
):
    # 1920x1080 calibration used on the 1280x720 photo: scaled, same aspect. With the prior depth the
    # tiny model's random surface is seen edge-on, which the frame must say rather than animate.
    yaml_path = tmp_path / "cam.yaml"
    yaml_path.write_text(
        "image_width: 1920\nimage_height: 1080\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [1400.0, 0.0, 960.0, 0.0, 1400.0, 540.0, 0.0, 0.0, 1.0]\n"
    )
    intrinsics = Intrinsics.from_yaml(yaml_path).scaled(1280, 720)
    lifted, count = expected_frames(tiny_answers["moving"], tiny_answers["relative"], None, intrinsics, 10)
    assert count == 1 and lifted.reason
    out = tmp_path / "flagged.mp4"
    code = main(
        [
            "animate",
            str(PHOTO),
            "--point",
            "100,100",
            "--checkpoint",
            str(tiny_checkpoint),
            "--precision",
            "fp32",
            "--out",
            str(out),
            "--camera-info",
            str(yaml_path),
        ]
    )
    printed = capsys.readouterr().out
    # the reason's number (an angle) is compared loosely: torch's thread settings may move its last digit
    assert (
        code == 0
        and f"no motion: {lifted.reason.split(' (')[0]}" in printed
        and "fx 933.3 fy 933.3 px (camera info)" in printed
    )
    assert int(cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FRAME_COUNT)) == 1


def _bad_inputs(tmp_path: Path) -> list[tuple[list[str], str]]:
    wrong_depth = tmp_path / "small.png"
    cv2.imwrite(str(wrong_depth), np.ones((100, 100), np.uint16))
    eight_bit = tmp_path / "eight.png"
    cv2.imwrite(str(eight_bit), np.ones((720, 1280), np.uint8))
    square_cam = tmp_path / "square.yaml"
    square_cam.write_text(
        "image_width: 640\nimage_height: 640\ncamera_matrix: "
        "{rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 320, 0, 0, 1]}\n"
    )
    photo = str(PHOTO)
    return [
        (["missing.jpg", "--point", "1,1"], "no such image file"),
        ([photo, "--point", "5000,1"], "outside the 1280x720 image"),
        ([photo, "--point", "1,1", "--steps", "1"], "steps must be an integer >= 2"),
        ([photo, "--point", "1,1", "--max-angle", "-1"], "must be positive"),
        ([photo, "--point", "1,1", "--fps", "0"], "--fps must be positive"),
        ([photo, "--point", "1,1", "--depth", str(wrong_depth)], "not the same size or an exact integer scale"),
        ([photo, "--point", "1,1", "--depth", str(eight_bit)], "uint8 is not a depth encoding"),
        ([photo, "--point", "1,1", "--depth", "nope.png"], "no such depth file"),
        ([photo, "--point", "1,1", "--camera-info", str(square_cam)], "different aspect ratio"),
        ([photo, "--point", "1,1", "--camera-info", "nope.yaml"], "no such camera info file"),
    ]


def test_cli_bad_input_exits_1_with_one_line_and_writes_nothing(tmp_path, tiny_checkpoint, capsys):
    for args, needle in _bad_inputs(tmp_path):
        out = tmp_path / "out.gif"
        code = main(["animate", *args, "--checkpoint", str(tiny_checkpoint), "--out", str(out)])
        err = capsys.readouterr().err
        assert code == 1, args
        assert err.count("\n") == 1 and needle in err and err.startswith("threedoi animate: error:"), (args, err)
        assert not out.exists()
    code = main(
        [
            "animate",
            str(PHOTO),
            "--point",
            "1,1",
            "--checkpoint",
            str(tiny_checkpoint),
            "--out",
            str(tmp_path / "x.avi"),
        ]
    )
    assert code == 1 and "must end in .gif or .mp4" in capsys.readouterr().err


def test_cli_bad_checkpoint_and_usage_errors(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    proc = subprocess.run(
        [THREEDOI, "animate", str(PHOTO), "--point", "1,1", "--checkpoint", str(bad), "--out", str(tmp_path / "a.gif")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "a.gif").exists()
    usage = subprocess.run(
        [THREEDOI, "animate", str(PHOTO), "--point", "1;1", "--checkpoint", str(bad), "--out", "a.gif"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert usage.returncode == 2 and "expected X,Y" in usage.stderr


def test_still_frame_is_the_overlay_with_the_message(tiny_answers, photos):
    from threedoi_ros.render.overlay import draw_overlay

    rgb = photos[PHOTO.name]
    result = tiny_answers["fixture"]
    still = render_still(rgb, result, ["fixture: the part does not move"])
    plain = draw_overlay(rgb, [result], legend=False)
    assert still.shape == plain.shape == (720, 1280, 3)
    changed = np.any(still != plain, axis=2)
    ys, xs = np.nonzero(changed)
    assert changed.any() and ys.max() < 60 and xs.max() < 400  # only the message box, at the top left


def test_depth_files_in_the_encodings_the_tools_read(tmp_path):
    from threedoi_ros.io.images import ImageFileError, read_depth_file

    metres = np.linspace(0.5, 3.0, 12, dtype=np.float32).reshape(3, 4)
    np.save(tmp_path / "d.npy", metres)
    cv2.imwrite(str(tmp_path / "d.tiff"), metres)
    cv2.imwrite(str(tmp_path / "d.png"), np.round(metres * 1000).astype(np.uint16))
    np.testing.assert_array_equal(read_depth_file(str(tmp_path / "d.npy")), metres)
    np.testing.assert_array_equal(read_depth_file(str(tmp_path / "d.tiff")), metres)
    assert read_depth_file(str(tmp_path / "d.png")).dtype == np.uint16
    np.save(tmp_path / "pickled.npy", np.array([{"not": "an array"}], dtype=object))
    with pytest.raises(ImageFileError, match="not a plain numpy array"):
        read_depth_file(str(tmp_path / "pickled.npy"))
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((3, 4, 3), np.uint8))
    with pytest.raises(ImageFileError, match="one channel"):
        read_depth_file(str(tmp_path / "rgb.png"))
