"""`threedoi bag`: the bag harness. Pack a dataset (or a folder of images) into a rosbag2 MCAP bag,
replay it through the live interaction node while recording its outputs, and score the recording
with the paper's metrics.

The `threedoi` tool finds this parser through the `threedoi_ros.commands` entry point (setup.py),
so the pure core never imports the harness; this module is light (argparse only) and the harness,
which needs rosbags and rclpy, is imported only when a bag command runs.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from threedoi_ros.cli.common import CommandError, point_arg


def _positive(kind: type) -> Callable[[str], float]:
    """argparse type for a positive int or float."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
        return value

    return parse


def _add_pack_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="the bag folder to write (must not exist)")
    p.add_argument(
        "--compressed",
        action="store_true",
        help="sensor_msgs/CompressedImage keeping each file's own JPEG/PNG bytes (default: Image rgb8)",
    )
    p.add_argument("--skip-bad", action="store_true", help="leave bad images out (listed) instead of writing nothing")
    p.add_argument(
        "--interval", type=_positive(float), default=1.0, metavar="S", help="seconds between frames (default 1.0)"
    )


def _add_protocol(p: argparse.ArgumentParser) -> None:
    from threedoi_ros.evaluation.scoring import PROTOCOLS

    p.add_argument(
        "--protocol",
        default="correct",
        choices=PROTOCOLS,
        help="rigidity over rigid labels (correct, default) or the authors' quirk (authors)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    from threedoi_ros.inference.runtime import DEVICES, PRECISIONS

    bag = sub.add_parser(
        "bag", help="pack, replay and score rosbag2 MCAP bags through the live node", description=__doc__
    )
    cmds = bag.add_subparsers(dest="bag_command", required=True, metavar="BAG_COMMAND")

    p = cmds.add_parser("pack", help="an annotated split in the authors' layout -> input bag with ground truth")
    p.add_argument("root", help="dataset root (<root>/<dataset>/data_<split>.pt, images beside it)")
    p.add_argument("--dataset", required=True, help="dataset folder name, e.g. whirl or 3doi_v1")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="default test")
    p.add_argument("--depth-root", help="Omnidata depth root (default <root>/omnidata_filtered)")
    _add_pack_options(p)

    p = cmds.add_parser(
        "pack-images", help="a folder of your own images -> input bag with the same query points on each"
    )
    p.add_argument("folder", help="folder of images (jpg, png, ...), packed in name order")
    p.add_argument(
        "--point",
        action="append",
        type=point_arg,
        required=True,
        metavar="X,Y",
        help="query point in pixels; repeat for more",
    )
    p.add_argument(
        "--camera-info",
        metavar="YAML",
        help="ROS camera_calibration file for the images (default: the authors' 1 rad field of view)",
    )
    _add_pack_options(p)

    p = cmds.add_parser("eval", help="replay a bag through the node, record its outputs, score and report")
    p.add_argument("bag", help="input bag folder (from `threedoi bag pack`)")
    p.add_argument(
        "--checkpoint", help="checkpoint for the node the harness starts (synthetic:tiny names synthetic test weights)"
    )
    p.add_argument("--out", required=True, help="results folder: report.md, results.json, ..., recording/")
    p.add_argument(
        "--attach",
        action="store_true",
        help="use a running node (it must publish ~/evaluation) instead of starting one",
    )
    p.add_argument(
        "--node", default="/interaction_node", help="the running node's name with --attach (default /interaction_node)"
    )
    p.add_argument(
        "--rate",
        default="fast",
        choices=("fast", "realtime"),
        help="fast: next frame when answered (default); realtime: the bag's timing",
    )
    p.add_argument("--limit", type=_positive(int), metavar="N", help="replay only the first N frames")
    p.add_argument(
        "--timeout",
        type=_positive(float),
        default=60.0,
        metavar="S",
        help="seconds to wait for an answer before a frame is a miss (default 60)",
    )
    p.add_argument(
        "--startup-timeout",
        type=_positive(float),
        default=60.0,
        metavar="S",
        help="seconds for the node to come up and match (default 60)",
    )
    p.add_argument(
        "--precision",
        default="fp32",
        choices=PRECISIONS,
        help="the started node's precision (default fp32, the exact path)",
    )
    p.add_argument("--device", default="cpu", choices=DEVICES, help="the started node's device (default cpu)")
    p.add_argument("--threads", type=int, default=0, help="the started node's CPU threads (default 0: one per core)")
    p.add_argument(
        "--record",
        default="all",
        choices=("all", "evaluation"),
        help="record every output (default) or only ~/evaluation (small bags)",
    )
    _add_protocol(p)

    p = cmds.add_parser("score", help="score an existing recording against the bag it answered")
    p.add_argument("recording", help="output bag of `bag eval` (RESULTS/recording) or any recording of ~/evaluation")
    p.add_argument("ground_truth", help="the input bag that was played")
    p.add_argument("--out", required=True, help="results folder")
    _add_protocol(p)

    p = cmds.add_parser("demo", help="the whole loop on the repository's shipped photos and annotations")
    p.add_argument(
        "--checkpoint", required=True, help="checkpoint (synthetic:tiny runs anywhere, with meaningless scores)"
    )
    p.add_argument(
        "--out", default="threedoi_bag_demo", help="folder for bag/ and results/ (default ./threedoi_bag_demo)"
    )
    p.add_argument(
        "--dataset",
        default="3doi_v1",
        choices=("3doi_v1", "whirl"),
        help="which shipped split (default 3doi_v1: 6 photos, every source, depth)",
    )
    p.add_argument("--data", help="folder with annotations.json and images/ (default: the repository's test/data)")
    p.add_argument("--precision", default="fp32", choices=PRECISIONS, help="default fp32")
    p.add_argument(
        "--timeout",
        type=_positive(float),
        default=60.0,
        metavar="S",
        help="seconds per answer before a miss (default 60)",
    )

    bag.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    try:
        from . import cli
    except ImportError as exc:
        raise CommandError(
            f"the bag harness needs rosbags and rclpy ({exc}); install requirements.txt or source a ROS 2 setup"
        ) from None
    return cli.run(args)
