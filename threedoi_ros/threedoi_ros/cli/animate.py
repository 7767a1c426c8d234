"""`threedoi animate`: render how the part at a query point would open, as a GIF or MP4.

The part is lifted into 3D (metric depth from --depth, else the authors' prior; intrinsics from
--camera-info, else a 1.0 rad horizontal field of view), moved along its proposed opening, and
drawn frame by frame. A freeform or fixture answer gives a single frame that says so.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..geometry.camera import DEFAULT_HFOV_RAD, Intrinsics
from ..geometry.depth import MetricDepth, check_registered_size, metric_depth
from ..geometry.interaction import FIXTURE, FREEFORM, Interaction3D, LiftSettings, lift_result
from ..geometry.motion import DEFAULT_STEPS, MAX_ROTATION_RAD, MAX_TRANSLATION_M
from ..inference.preprocess import validate_points
from ..io.images import read_depth_file, read_rgb, write_image_file
from ..render.animation import render_motion, render_still, save_animation
from ..render.overlay import describe
from .common import CommandError, add_model_args, point_arg

ASPECT_TOLERANCE = 0.01  # camera info and image differ in aspect by more: a crop, not a resize


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "animate", help="render the predicted opening motion of the part at a point", description=__doc__
    )
    p.add_argument("image", help="image file (any size; JPEG, PNG, ...)")
    p.add_argument("--point", type=point_arg, required=True, metavar="X,Y", help="query point in image pixels")
    add_model_args(p)
    p.add_argument("--out", required=True, help="animation to write: FILE.gif or FILE.mp4")
    p.add_argument(
        "--steps", type=int, default=DEFAULT_STEPS, help=f"poses from closed to open, >= 2 (default: {DEFAULT_STEPS})"
    )
    p.add_argument("--fps", type=float, default=8.0, help="frames per second (default: 8)")
    p.add_argument(
        "--max-angle",
        type=float,
        default=MAX_ROTATION_RAD,
        help=f"opening of a rotating part, radians (default: {MAX_ROTATION_RAD})",
    )
    p.add_argument(
        "--max-translation",
        type=float,
        default=MAX_TRANSLATION_M,
        help=f"opening of a sliding part, metres (default: {MAX_TRANSLATION_M})",
    )
    p.add_argument(
        "--camera-info",
        metavar="YAML",
        help="ROS camera_calibration YAML of the camera (default: horizontal FOV 1.0 rad)",
    )
    p.add_argument(
        "--depth",
        metavar="DEPTH",
        help="registered depth: 16-bit PNG/TIFF in millimetres, 32-bit float TIFF or .npy in metres",
    )
    p.add_argument("--frames-dir", metavar="DIR", help="also write every frame as a PNG into DIR")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..inference.predictor import Predictor

    out = Path(args.out)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise CommandError(f"{out}: --out must end in .gif or .mp4")
    if args.frames_dir and Path(args.frames_dir).exists() and not Path(args.frames_dir).is_dir():
        raise CommandError(f"{args.frames_dir}: exists and is not a folder")
    if not args.fps > 0:
        raise CommandError(f"--fps must be positive, got {args.fps}")
    settings = LiftSettings(steps=args.steps, max_rotation_rad=args.max_angle, max_translation_m=args.max_translation)
    rgb = read_rgb(args.image)
    height, width = rgb.shape[:2]
    validate_points([args.point], (height, width), name="--point")
    intrinsics = camera_intrinsics(args.camera_info, width, height)
    sensor = read_depth_file(args.depth) if args.depth else None
    if sensor is not None:
        check_registered_size(sensor.shape, (height, width))

    predictor = Predictor.open(args.checkpoint, device=args.device, precision=args.precision)
    result = predictor.predict_image(rgb, [args.point])[0]
    depth = metric_depth(predictor.depth_at_input_resolution(), sensor)
    interaction = lift_result(result, depth.metres, intrinsics, settings)

    caption = [describe(result), depth_line(depth), camera_line(intrinsics)]
    if interaction.motion is not None:
        frames = render_motion(rgb, result.mask, interaction, intrinsics, caption)
    else:
        why = no_motion_message(interaction)
        frames = [render_still(rgb, result, [why, *caption])]
        print(why)
    save_animation(frames, out, args.fps)
    if args.frames_dir:
        for i, frame in enumerate(frames):
            write_image_file(Path(args.frames_dir) / f"frame_{i:03d}.png", frame)
    for line in summary(interaction, caption):
        print(line)
    print(
        f"wrote {out} ({len(frames)} frame{'s' if len(frames) != 1 else ''})"
        + (f" and PNG frames in {args.frames_dir}" if args.frames_dir else "")
    )
    return 0


def no_motion_message(interaction: Interaction3D) -> str:
    """Why a single frame: the answer does not move, or the geometry could not say how."""
    if interaction.movable == FIXTURE:
        return "fixture: the part does not move"
    if interaction.articulation == FREEFORM:
        return "freeform: no articulated motion to animate"
    return f"no motion: {interaction.reason}"


def camera_intrinsics(yaml_path: str | None, width: int, height: int) -> Intrinsics:
    """The image's intrinsics: the calibration scaled to the image if it was resized, else the default."""
    if yaml_path is None:
        return Intrinsics.default(width, height)
    if not Path(yaml_path).is_file():
        raise CommandError(f"{yaml_path}: no such camera info file")
    calibration = Intrinsics.from_yaml(yaml_path)
    if (calibration.width, calibration.height) == (width, height):
        return calibration
    if abs(calibration.width / calibration.height - width / height) > ASPECT_TOLERANCE * width / height:
        raise CommandError(
            f"{yaml_path}: camera info is for {calibration.width}x{calibration.height} but the image is "
            f"{width}x{height}, a different aspect ratio (a crop or another camera?)"
        )
    return calibration.scaled(width, height)


def depth_line(depth: MetricDepth) -> str:
    if depth.metric:
        return (
            f"depth: sensor fit, scale {depth.scale:.3f} m, shift {depth.shift_m:.3f} m, residual "
            f"{depth.residual_m * 1000:.1f} mm over {depth.valid_pixels} px"
        )
    return f"depth: prior (raw * {depth.scale} + {depth.shift_m} m), not metric"


def camera_line(intrinsics: Intrinsics) -> str:
    source = "camera info" if intrinsics.calibrated else f"default, horizontal FOV {DEFAULT_HFOV_RAD} rad"
    return f"camera: fx {intrinsics.fx:.1f} fy {intrinsics.fy:.1f} px ({source})"


def summary(interaction: Interaction3D, caption: list[str]) -> list[str]:
    """What was computed, in numbers, for the terminal."""

    def vec(v: np.ndarray) -> str:
        return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"

    lines = list(caption)
    if interaction.plane is not None:
        lines.append(
            f"plane: normal {vec(interaction.plane.normal)}, {interaction.plane.distance_m:.3f} m from the camera"
        )
    if interaction.grasp is not None and interaction.grasp.point_m is not None:
        g = interaction.grasp
        lines.append(
            f"grasp: pixel ({g.pixel[0]:.0f}, {g.pixel[1]:.0f}) from the {g.source.replace('_', ' ')}, "
            f"point {vec(g.point_m)} m"
        )
    if interaction.axis is not None:
        lines.append(f"axis: through {vec(interaction.axis.point_m)} m, direction {vec(interaction.axis.direction)}")
    if interaction.direction is not None:
        lines.append(f"direction: {vec(interaction.direction)}")
    if interaction.motion is not None:
        m = interaction.motion
        lines.append(f"path: grasp point ends at {vec(m.grasp_path_m[-1])} m after {m.amounts[-1]:.2f} {m.unit}")
    return lines
