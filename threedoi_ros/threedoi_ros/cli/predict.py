"""`threedoi predict`: answer query points on one image and write result.json, overlay.png, arrays."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..io.files import atomic_path, write_text_atomic
from ..io.images import read_rgb, write_image_file
from .common import CommandError, add_model_args, point_arg

SCHEMA = "threedoi_ros/predict"
SCHEMA_VERSION = 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="run the model on an image at query points", description=__doc__)
    p.add_argument("image", help="image file (any size; JPEG, PNG, ...)")
    p.add_argument(
        "--point",
        action="append",
        type=point_arg,
        required=True,
        metavar="X,Y",
        help="query point in image pixels; repeat for more",
    )
    add_model_args(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--save-arrays", action="store_true", help="also write arrays.npz (masks, logits, maps, depth)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..inference.predictor import Predictor
    from ..io.serialize import query_json, result_arrays
    from ..render.overlay import draw_overlay

    rgb = read_rgb(args.image)
    height, width = rgb.shape[:2]
    try:
        predictor = Predictor.open(args.checkpoint, device=args.device, precision=args.precision)
        results = predictor.predict_image(rgb, args.point)
    except ValueError as exc:
        raise CommandError(str(exc)) from None

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"{out}: exists and is not a folder")
    document = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "image": {"path": str(args.image), "width": width, "height": height},
        "checkpoint": {"path": str(args.checkpoint), "sha256": predictor.checkpoint_sha256},
        "device": str(predictor.device),
        "precision": predictor.precision,
        "queries": [query_json(r) for r in results],
    }
    write_text_atomic(out / "result.json", json.dumps(document, indent=2) + "\n")
    write_image_file(out / "overlay.png", draw_overlay(rgb, results))
    if args.save_arrays:
        with atomic_path(out / "arrays.npz") as tmp:
            np.savez(tmp, **result_arrays(results, predictor.depth))
    for i, r in enumerate(results):
        print(
            f"{i + 1}: ({r.point[0]:.0f}, {r.point[1]:.0f}) {r.movable.label}, rigid={r.rigid.label}, "
            f"{r.articulation.label}, {r.action.label}, mask {r.mask_area} px"
        )
    print(
        f"wrote {out / 'result.json'} and {out / 'overlay.png'}"
        + (f" and {out / 'arrays.npz'}" if args.save_arrays else "")
    )
    return 0
