"""The paper's "rendering 3D interaction": the part moved along its proposed opening, frame by frame.

Each frame projects the moved part points into the image, fits a homography from their original
pixels (RANSAC; exact for a planar part), warps the part's pixels with it and composites them over
the image whose part area was filled in; the axis and the grasp path are drawn on top.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..geometry.camera import Intrinsics
from ..geometry.interaction import Interaction3D
from ..inference.results import QueryResult
from ..io.files import atomic_path
from .overlay import draw_overlay, query_color

MIN_DEPTH_M = 0.05  # moved points nearer than this (or behind the camera) are not projected
FILL_SIZE_PX = 320  # the part's area is inpainted at this long side, then scaled up (fast, smooth)
HOMOGRAPHY_REPROJECTION_PX = 2.0
GIF_DITHER = 3  # OpenCV's GIF dithering level; 3 kept colours closest to the frames in our trials
AXIS_COLOR = query_color(0)
PATH_COLOR = (0, 220, 255)  # BGR amber
WHITE = (255, 255, 255)


def render_motion(
    rgb: np.ndarray, mask: np.ndarray, interaction: Interaction3D, intrinsics: Intrinsics, caption: Sequence[str] = ()
) -> list[np.ndarray]:
    """BGR uint8 frames, one per step of `interaction.motion`, of the image's size.

    `mask` is the part's (H, W) bool mask (the pixels that move); `caption` lines are printed under
    the motion's own line. ValueError if the interaction has no motion.
    """
    motion = interaction.motion
    if motion is None:
        raise ValueError(f"animation: no motion to render ({interaction.reason or interaction.articulation})")
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if mask.shape != bgr.shape[:2] or intrinsics.size != mask.shape:
        raise ValueError(
            f"animation: image {bgr.shape[:2]}, mask {mask.shape} and intrinsics {intrinsics.size} differ in size"
        )
    background = fill_part(bgr, mask)
    alpha = mask.astype(np.float32)
    grasp_px = _project_path(motion.grasp_path_m, intrinsics)
    frames = []
    for step in range(len(motion.amounts)):
        moved = motion.part_points_m[step]
        front = moved[:, 2] > MIN_DEPTH_M
        frame = background.copy()
        homography = None
        if front.sum() >= 4:
            target = intrinsics.project(moved[front]).astype(np.float32)
            homography, _ = cv2.findHomography(
                interaction.pixels[front], target, cv2.RANSAC, HOMOGRAPHY_REPROJECTION_PX
            )
        if homography is not None:
            frame = _composite(frame, bgr, alpha, homography)
        thickness = max(1, round(min(frame.shape[:2]) / 300))
        _draw_axis(frame, interaction, intrinsics, thickness)
        _draw_path(frame, grasp_px, step, thickness)
        amount = f"{motion.kind} {motion.amounts[step]:.2f} / {motion.amounts[-1]:.2f} {motion.unit}"
        draw_text_box(frame, [amount, *caption], thickness)
        frames.append(frame)
    return frames


def render_still(rgb: np.ndarray, result: QueryResult, lines: Sequence[str]) -> np.ndarray:
    """The single frame for an answer that does not move: the 2D overlay and why nothing moves."""
    frame = draw_overlay(rgb, [result], legend=False)
    draw_text_box(frame, lines, max(1, round(min(frame.shape[:2]) / 300)))
    return frame


def fill_part(bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The image with the part's area inpainted (so the part can move off it); outside it unchanged."""
    height, width = mask.shape
    scale = min(1.0, FILL_SIZE_PX / max(height, width))
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    small = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
    small_mask = cv2.dilate(
        cv2.resize(mask.astype(np.uint8) * 255, size, interpolation=cv2.INTER_NEAREST), np.ones((3, 3), np.uint8)
    )
    filled = cv2.resize(
        cv2.inpaint(small, small_mask, 3, cv2.INPAINT_TELEA), (width, height), interpolation=cv2.INTER_LINEAR
    )
    out = bgr.copy()
    out[mask] = filled[mask]
    return out


def draw_text_box(frame: np.ndarray, lines: Sequence[str], thickness: int) -> None:
    """White lines in a darkened box at the top left, inside the image."""
    if not lines:
        return
    scale = 0.35 * thickness + 0.15
    sizes = [cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0] for line in lines]
    line_h = max(h for _, h in sizes) + 6 * thickness
    region = frame[: min(frame.shape[0], line_h * len(lines) + 8), : min(frame.shape[1], max(w for w, _ in sizes) + 12)]
    region[:] = (region.astype(np.float32) * 0.35).astype(np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(
            frame,
            line,
            (6, 4 + line_h * (i + 1) - 3 * thickness),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            WHITE,
            1,
            cv2.LINE_AA,
        )


def save_animation(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float) -> None:
    """Write BGR frames as an animated GIF (looping) or an MP4, atomically, chosen by the suffix."""
    path = Path(path)
    if not frames:
        raise ValueError("animation: no frames to write")
    if not fps > 0:
        raise ValueError(f"animation: fps must be positive, got {fps}")
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: the animation must be a .gif or .mp4 file")
    with atomic_path(path) as tmp:
        if suffix == ".gif":
            animation = cv2.Animation()
            animation.frames = list(frames)
            animation.durations = [round(1000 / fps)] * len(frames)
            if not cv2.imwriteanimation(str(tmp), animation, [cv2.IMWRITE_GIF_DITHER, GIF_DITHER]):
                raise OSError(f"{path}: OpenCV could not write the GIF")
        else:
            _write_mp4(frames, tmp, fps)


def _write_mp4(frames: Sequence[np.ndarray], path: Path, fps: float) -> None:
    """MPEG-4 part 2 ('mp4v', built into OpenCV's FFmpeg); odd sizes are cropped to even ones."""
    height, width = (frames[0].shape[0] // 2) * 2, (frames[0].shape[1] // 2) * 2
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
    if not writer.isOpened():
        raise OSError(f"{path}: OpenCV could not open an MP4 writer")
    try:
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[:height, :width]))
    finally:
        writer.release()
    if path.stat().st_size == 0:
        raise OSError(f"{path}: OpenCV wrote an empty MP4")


def _composite(background: np.ndarray, bgr: np.ndarray, alpha: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """The part's pixels warped by `homography` over `background` (anti-aliased edges)."""
    size = (background.shape[1], background.shape[0])
    warped = cv2.warpPerspective(bgr, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    weight = cv2.warpPerspective(alpha, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)[
        ..., None
    ]
    return (background * (1.0 - weight) + warped * weight).astype(np.uint8)


def _project_path(points_m: np.ndarray, intrinsics: Intrinsics) -> list[tuple[int, int] | None]:
    """Pixels of 3D points, None for those not in front of the camera."""
    return [
        tuple(int(round(v)) for v in intrinsics.project(p[None])[0]) if p[2] > MIN_DEPTH_M else None
        for p in np.asarray(points_m, dtype=np.float64)
    ]


def _draw_axis(frame: np.ndarray, interaction: Interaction3D, intrinsics: Intrinsics, thickness: int) -> None:
    """The rotation axis across the part's extent along it (it does not move)."""
    axis = interaction.axis
    if axis is None:
        return
    along = (interaction.points_m.astype(np.float64) - axis.point_m) @ axis.direction
    ends = axis.point_m + np.outer([along.min(), along.max()], axis.direction) * 1.1
    if (ends[:, 2] <= MIN_DEPTH_M).any():
        return
    (x0, y0), (x1, y1) = (tuple(int(round(v)) for v in p) for p in intrinsics.project(ends))
    cv2.line(frame, (x0, y0), (x1, y1), WHITE, thickness + 2, cv2.LINE_AA)
    cv2.line(frame, (x0, y0), (x1, y1), AXIS_COLOR, thickness, cv2.LINE_AA)


def _draw_path(frame: np.ndarray, path_px: list[tuple[int, int] | None], step: int, thickness: int) -> None:
    """The whole grasp path thin, the part travelled so far thick, the grasp point now as a dot."""
    for i in range(len(path_px) - 1):
        a, b = path_px[i], path_px[i + 1]
        if a is not None and b is not None:
            cv2.line(frame, a, b, PATH_COLOR, thickness + (2 if i < step else 0), cv2.LINE_AA)
    if path_px[step] is not None:
        cv2.circle(frame, path_px[step], 3 * thickness + 2, WHITE, -1, cv2.LINE_AA)
        cv2.circle(frame, path_px[step], 3 * thickness, PATH_COLOR, -1, cv2.LINE_AA)
