#!/usr/bin/env python3
"""Measure the interaction node over real DDS on this machine against `predict` itself, in one table.

1. The node, started from install/ with 5 tracked queries, one frame at a time: click-to-answer is
   image publish -> the last subscribed output of that frame arriving here, p50/p95 over --frames
   frames, with (a) ~/interactions and ~/markers subscribed, (b) every output the node offers by
   default subscribed. Outputs are computed only for listeners, so (a) is the manipulation-stack
   case and (b) everything a person could look at besides.
2. `predict`: the same image and queries through a Predictor in this process (set_image, then
   predict for the 5 points, as the node does for every new frame), one run before each of the
   node's frames while the node is idle: on a shared machine whose load drifts, both see the same.
   The node also reports its own inference time per answer (diagnostics "inference p50 s": encoding,
   prediction and lifting of the very same frames), so what the node adds is read three ways:
   against predict's p50, as the median of each frame's node-minus-predict (the frame and the
   predict run just before it see about the same load), and against the node's own inference.
   Before its frames, the idle node's CPU use over 3 s (an executor woken often costs inference).
3. With --seconds S, also a 30 Hz image stream for S seconds with every output subscribed: the
   node's CPU use, memory, and how many frames it answered and dropped.

Run after scripts/setup (it builds install/). The node chooses its Fast DDS profile itself (the
shipped one unless the environment names one; THREEDOI_FASTDDS_PROFILE=off keeps Fast DDS's
defaults) and the output prints its choice (diagnostics "middleware"); the probe inherits the
environment as it is.
Usage: .venv/bin/python scripts/measure_node.py [--device cpu] [--checkpoint synthetic:vit_b] [--frames 10]
       [--seconds 0]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "threedoi_ros"))

import numpy as np  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import Point32, PolygonStamped  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from bags.graph import Harness  # noqa: E402
from msg_adapters.image import array_to_image  # noqa: E402
from nodes.launcher import NodeProcess, workspace_env  # noqa: E402
from threedoi_ros.inference.benchmark import cpu_model, format_table  # noqa: E402
from threedoi_ros.inference.predictor import Predictor  # noqa: E402
from threedoi_ros.io.images import read_rgb  # noqa: E402

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
PHOTO = REPO / "threedoi_ros" / "test" / "data" / "images" / "AR_0Mi_dDnmF2Y_6_2610_15.jpg"
POINTS = ((200, 200), (640, 360), (1000, 500), (300, 600), (1100, 150))
DOMAIN = 57


def output_types() -> dict[str, type]:
    """Every output the node offers by default and publishes for every answer (~/depth/image and its
    camera info need a depth image, which is not sent), by topic name under the node."""
    from threedoi_msgs.msg import InteractionArray

    return {
        "interactions": InteractionArray,
        "markers": MarkerArray,
        "interactions/json": String,
        "masks": Image,
        "affordance": Image,
        "affordance/color": Image,
        "depth/relative": Image,
        "overlay": Image,
        "overlay/compressed": CompressedImage,
    }


class Probe:
    """Publishes frames and notes when each subscribed output of each stamp arrives."""

    def __init__(self, outputs: dict[str, type]) -> None:
        self.harness = Harness("measure_node", domain_id=DOMAIN)
        self.node = self.harness.node
        self.images = self.node.create_publisher(Image, "/image", RELIABLE)
        self.queries = self.node.create_publisher(PolygonStamped, "/query_points", RELIABLE)
        self.outputs = outputs
        self.arrivals: dict[int, dict[str, float]] = {}
        self.diagnostics: list[DiagnosticArray] = []
        for name, kind in outputs.items():
            self.node.create_subscription(
                kind, f"/interaction_node/{name}", lambda m, n=name: self._arrived(n, m), RELIABLE
            )
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)

    def _arrived(self, name: str, msg) -> None:
        now = time.monotonic()
        header = msg.markers[0].header if name == "markers" else getattr(msg, "header", None)
        sec = header.stamp.sec if header is not None else json.loads(msg.data)["stamp"]["sec"]
        self.arrivals.setdefault(sec, {})[name] = now

    def values(self) -> dict[str, str]:
        return {kv.key: kv.value for kv in self.diagnostics[-1].status[0].values} if self.diagnostics else {}

    def ready(self) -> bool:
        """The node subscribes to the inputs and reports every one of our subscriptions."""
        listed = set(self.values().get("outputs subscribed", "").split(", "))
        wanted = {n.replace("/", "_") for n in self.outputs}
        return (
            self.images.get_subscription_count() > 0 and self.queries.get_subscription_count() > 0 and wanted <= listed
        )

    def complete(self, sec: int) -> bool:
        return len(self.arrivals.get(sec, {})) == len(self.outputs)


def _header(sec: int) -> Header:
    return Header(stamp=Time(sec=sec, nanosec=0), frame_id="camera_color_optical_frame")


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _percentiles(values: list[float]) -> dict[str, float]:
    return {"p50": statistics.median(values), "p95": float(np.percentile(values, 95)), "max": max(values)}


def timed_predict(predictor: Predictor, rgb: np.ndarray) -> float:
    """Seconds for set_image + predict on a fresh copy of the frame, as the node does per frame."""
    image = rgb.copy()
    start = time.perf_counter()
    predictor.set_image(image)
    predictor.predict(np.array(POINTS, dtype=np.float64))
    return time.perf_counter() - start


def measure_node(
    predictor: Predictor,
    checkpoint: str,
    device: str,
    precision: str,
    frames: int,
    rgb: np.ndarray,
    label: str,
    outputs: dict[str, type],
    seconds: float = 0.0,
) -> tuple[dict[str, object], list[float]]:
    """The node's click-to-answer over `frames` frames (after one to warm up), and predict's time
    measured in this process just before each of them (the node idle meanwhile)."""
    env = workspace_env(REPO / "install") | {"ROS_DOMAIN_ID": str(DOMAIN)}
    node = NodeProcess(
        {
            "checkpoint": checkpoint,
            "device": device,
            "precision": precision,
            "image_reliability": "reliable",
            "tracking": True,
            "diagnostics_period": 0.5,
        },
        env=env,
    )
    probe = Probe(outputs)
    spin_until = probe.harness.spin_until
    try:
        if not spin_until(probe.ready, 180):
            raise RuntimeError(f"node did not come up:\n{node.output()[-3000:]}")
        cpu_start, wall_start = _cpu_seconds(node.pid), time.monotonic()
        probe.harness.spin_for(3.0)
        idle_cpu = 100 * (_cpu_seconds(node.pid) - cpu_start) / (time.monotonic() - wall_start)
        query = PolygonStamped(header=_header(0))
        query.polygon.points = [Point32(x=float(x), y=float(y)) for x, y in POINTS]
        probe.queries.publish(query)
        latencies, predicts = [], []
        for i in range(frames + 1):  # frame 0 warms up
            sec = i + 1
            alone = timed_predict(predictor, rgb)
            msg = array_to_image(rgb, "rgb8", _header(sec), Image)
            start = time.monotonic()
            probe.images.publish(msg)
            # only the outputs' callbacks complete a frame: a long step keeps this process idle meanwhile
            if not spin_until(lambda: probe.complete(sec), 300, step_s=1.0):
                raise RuntimeError(f"frame {sec} not answered:\n{node.output()[-3000:]}")
            if i:
                latencies.append(max(probe.arrivals[sec].values()) - start)
                predicts.append(alone)
        if not spin_until(
            lambda: probe.values().get("frames processed") == str(frames + 1), 30
        ):  # diagnostics after the last frame
            raise RuntimeError(f"the node's diagnostics never counted {frames + 1} frames: {probe.values()}")
        row: dict[str, object] = {
            "what": f"node, {label}",
            "precision": probe.values().get("precision", precision),
            **_percentiles(latencies),
            "paired": statistics.median(node_s - predict_s for node_s, predict_s in zip(latencies, predicts)),
            "inference_p50": float(probe.values()["inference p50 s"]),
            "idle_cpu": idle_cpu,
            "middleware": probe.values().get("middleware", "?"),
        }
        if seconds > 0:
            row.update(_stream(probe, node, rgb, seconds))
        return row, predicts
    finally:
        probe.harness.close()
        node.stop()


def _stream(probe: Probe, node: NodeProcess, rgb: np.ndarray, seconds: float) -> dict[str, object]:
    """A 30 Hz stream for `seconds`: what the node answered, dropped, and used."""
    spin_until = probe.harness.spin_until
    rss_start, cpu_start, wall_start = _rss_mib(node.pid), _cpu_seconds(node.pid), time.monotonic()
    rss_peak, sent, sec = rss_start, 0, 10_000
    next_frame = time.monotonic()
    while time.monotonic() - wall_start < seconds:
        if time.monotonic() >= next_frame:
            sec += 1
            probe.images.publish(array_to_image(rgb, "rgb8", _header(sec), Image))
            sent += 1
            next_frame += 1 / 30
            rss_peak = max(rss_peak, _rss_mib(node.pid))
        spin_until(lambda: time.monotonic() >= next_frame, max(0.0, next_frame - time.monotonic()))
    wall = time.monotonic() - wall_start
    cpu = _cpu_seconds(node.pid) - cpu_start
    probe.harness.spin_for(3.0)
    answered = sum(1 for s in probe.arrivals if s > 10_000 and probe.complete(s))
    return {
        "sent": sent,
        "answered": answered,
        "dropped": probe.values().get("frames dropped", "?"),
        "cpu": 100 * cpu / wall,
        "rss": f"{rss_start:.0f} / {rss_peak:.0f} / {_rss_mib(node.pid):.0f}",
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--checkpoint",
        default="synthetic:vit_b",
        help="checkpoint spec for both (default: synthetic ViT-B weights; same cost as the released ones)",
    )
    parser.add_argument(
        "--precision", default="auto", help="the node's precision parameter, used for predict too (default auto)"
    )
    parser.add_argument("--device", default="cpu", help="the node's device parameter (cpu, cuda), used for predict too")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument(
        "--seconds",
        type=float,
        default=0.0,
        help="also a 30 Hz stream for this long with every output subscribed (default: none)",
    )
    args = parser.parse_args()
    rgb = read_rgb(PHOTO)
    everything = output_types()
    few = {k: everything[k] for k in ("interactions", "markers")}
    predictor = Predictor.open(args.checkpoint, device=args.device, precision=args.precision)
    timed_predict(predictor, rgb)  # warm up
    few_row, few_predict = measure_node(
        predictor,
        args.checkpoint,
        args.device,
        args.precision,
        args.frames,
        rgb,
        "~/interactions + ~/markers subscribed",
        few,
    )
    all_row, all_predict = measure_node(
        predictor,
        args.checkpoint,
        args.device,
        args.precision,
        args.frames,
        rgb,
        f"every output subscribed ({len(everything)} topics)",
        everything,
        args.seconds,
    )
    rows = []
    for row, predicts in ((few_row, few_predict), (all_row, all_predict)):
        baseline = {
            "what": "  predict, just before each of those frames",
            "precision": predictor.precision,
            **_percentiles(predicts),
        }
        rows += [baseline, row | {"overhead": row["p50"] - baseline["p50"]}]
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores; checkpoint {args.checkpoint}; image 1280x720 rgb8, "
        f"{len(POINTS)} tracked queries, reliable QoS, one DDS domain on one host; {args.frames} frames each\n"
        f"node's middleware: {all_row['middleware']}\n"
        f"idle node CPU (3 s before its frames): {few_row['idle_cpu']:.1f} % and {all_row['idle_cpu']:.1f} % "
        "of one core"
    )
    header = [
        "",
        "precision",
        "p50 s",
        "p95 s",
        "max s",
        "p95 / p50",
        "p50 - predict p50 s",
        "p50 of (node - predict) per frame s",
        "node's own inference p50 s",
        "p50 - own inference p50 s",
    ]
    table = [
        [
            r["what"],
            str(r["precision"]),
            f"{r['p50']:.3f}",
            f"{r['p95']:.3f}",
            f"{r['max']:.3f}",
            f"{r['p95'] / r['p50']:.2f}",
            f"{r['overhead']:+.3f}" if "overhead" in r else "",
            f"{r['paired']:+.3f}" if "paired" in r else "",
            f"{r['inference_p50']:.3f}" if "inference_p50" in r else "",
            f"{r['p50'] - r['inference_p50']:+.3f}" if "inference_p50" in r else "",
        ]
        for r in rows
    ]
    print(format_table(header, table))
    stream = all_row
    if "sent" in stream:
        print(
            format_table(
                [
                    f"30 Hz for {args.seconds:.0f} s: sent",
                    "answered",
                    "dropped",
                    "node CPU %",
                    "RSS MiB start / peak / end",
                ],
                [
                    [
                        str(stream["sent"]),
                        str(stream["answered"]),
                        str(stream["dropped"]),
                        f"{stream['cpu']:.0f}",
                        str(stream["rss"]),
                    ]
                ],
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
