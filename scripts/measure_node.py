#!/usr/bin/env python3
"""Measure the interaction node over real DDS on this machine and print a table.

1. Latency: image publish -> the last output of that frame, p50/p95 over --frames frames (ViT-B,
   fp32 and the fastest precision the machine has), one frame at a time with 5 tracked queries.
2. Load: a 30 Hz image stream for --seconds seconds: the node's CPU use, memory, and how many
   frames it answered and dropped.

Needs the colcon install sourced (source install/setup.bash) or run from scripts/, which finds it.
The node and the probe inherit the environment, so a Fast DDS profile exported beforehand
(FASTDDS_DEFAULT_PROFILES_FILE=config/fastdds_v3.xml) applies to both; the table says which.
Usage: .venv/bin/python scripts/measure_node.py [--checkpoint PATH] [--frames 20] [--seconds 60]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "threedoi_ros"))

import numpy as np  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import Point32, PolygonStamped  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402
from std_msgs.msg import Header, String  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from bags.graph import Harness  # noqa: E402
from msg_adapters.image import array_to_image  # noqa: E402
from nodes.launcher import NodeProcess, workspace_env  # noqa: E402
from threedoi_ros.checkpoint import make_test_checkpoint  # noqa: E402
from threedoi_ros.inference.benchmark import cpu_model, format_table  # noqa: E402
from threedoi_ros.inference.runtime import cpu_has_amx_bf16  # noqa: E402
from threedoi_ros.io.images import read_rgb  # noqa: E402

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
OUTPUTS = {
    "masks": Image,
    "affordance": Image,
    "affordance/color": Image,
    "depth": Image,
    "overlay": Image,
    "markers": MarkerArray,
    "interactions": String,
}
PHOTO = REPO / "threedoi_ros" / "test" / "data" / "images" / "AR_0Mi_dDnmF2Y_6_2610_15.jpg"
DOMAIN = 57


class Probe:
    """Publishes frames and notes when each output of each stamp arrives."""

    def __init__(self) -> None:
        self.harness = Harness("measure_node", domain_id=DOMAIN)
        self.node = self.harness.node
        self.images = self.node.create_publisher(Image, "/image", RELIABLE)
        self.queries = self.node.create_publisher(PolygonStamped, "/query_points", RELIABLE)
        self.arrivals: dict[int, dict[str, float]] = {}
        self.diagnostics: list[DiagnosticArray] = []
        for name, kind in OUTPUTS.items():
            self.node.create_subscription(
                kind, f"/interaction_node/{name}", lambda m, n=name: self._arrived(n, m), RELIABLE
            )
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)

    def _arrived(self, name: str, msg) -> None:
        header = msg.markers[0].header if name == "markers" else getattr(msg, "header", None)
        sec = header.stamp.sec if header is not None else json.loads(msg.data)["stamp"]["sec"]
        self.arrivals.setdefault(sec, {})[name] = time.monotonic()

    def complete(self, sec: int) -> bool:
        return len(self.arrivals.get(sec, {})) == len(OUTPUTS)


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


def run_precision(checkpoint: Path, precision: str, frames: int, seconds: float, rgb: np.ndarray) -> dict[str, object]:
    env = workspace_env(REPO / "install") | {"ROS_DOMAIN_ID": str(DOMAIN)}
    node = NodeProcess(
        {
            "checkpoint": str(checkpoint),
            "precision": precision,
            "image_reliability": "reliable",
            "tracking": True,
            "diagnostics_period": 1.0,
        },
        env=env,
    )
    probe = Probe()
    spin_until = probe.harness.spin_until
    try:
        if not spin_until(
            lambda: probe.images.get_subscription_count() > 0 and probe.queries.get_subscription_count() > 0, 180
        ):
            raise RuntimeError(f"node did not come up:\n{node.output()}")
        query = PolygonStamped(header=_header(0))
        query.polygon.points = [
            Point32(x=float(x), y=float(y)) for x, y in ((200, 200), (640, 360), (1000, 500), (300, 600), (1100, 150))
        ]
        probe.queries.publish(query)
        image_msgs = {}
        latencies = []
        for i in range(frames + 1):  # frame 0 warms up
            sec = i + 1
            msg = image_msgs.setdefault(sec, array_to_image(rgb, "rgb8", _header(sec), Image))
            start = time.monotonic()
            probe.images.publish(msg)
            if not spin_until(lambda: probe.complete(sec), 120):
                raise RuntimeError(f"frame {sec} not answered:\n{node.output()[-3000:]}")
            if i:
                latencies.append(max(probe.arrivals[sec].values()) - start)
        rss_start, cpu_start, wall_start = _rss_mib(node.pid), _cpu_seconds(node.pid), time.monotonic()
        rss_peak, sent, sec = rss_start, 0, 10_000
        next_frame = time.monotonic()
        while time.monotonic() - wall_start < seconds:
            now = time.monotonic()
            if now >= next_frame:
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
        values = {kv.key: kv.value for kv in probe.diagnostics[-1].status[0].values} if probe.diagnostics else {}
        return {
            "precision": values.get("precision", precision),
            "p50": statistics.median(latencies),
            "p95": float(np.percentile(latencies, 95)),
            "max": max(latencies),
            "sent": sent,
            "answered": answered,
            "dropped": values.get("frames dropped", "?"),
            "cpu": 100 * cpu / wall,
            "rss_start": rss_start,
            "rss_peak": rss_peak,
            "rss_end": _rss_mib(node.pid),
        }
    finally:
        probe.harness.close()
        node.stop()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--checkpoint", help="ViT-B checkpoint (default: synthetic ViT-B weights in a temporary file; same cost)"
    )
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    rgb = read_rgb(PHOTO)
    precisions = ["fp32"] + (["bf16"] if cpu_has_amx_bf16() else [])
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = (
            Path(args.checkpoint) if args.checkpoint else make_test_checkpoint(Path(tmp) / "synthetic_vit_b.pth")
        )
        rows = [run_precision(checkpoint, p, args.frames, args.seconds, rgb) for p in precisions]
    profile = (
        os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE")
        or os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")
        or "none (Fast DDS defaults)"
    )
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores; image 1280x720 rgb8, 5 tracked queries, reliable QoS, "
        f"one DDS domain on one host; Fast DDS profile: {profile}"
    )
    print(
        format_table(
            [
                "precision",
                f"latency p50 s ({args.frames} frames)",
                "p95 s",
                "max s",
                f"30 Hz for {args.seconds:.0f} s: sent",
                "answered",
                "dropped",
                "node CPU %",
                "RSS MiB start / peak / end",
            ],
            [
                [
                    r["precision"],
                    f"{r['p50']:.3f}",
                    f"{r['p95']:.3f}",
                    f"{r['max']:.3f}",
                    str(r["sent"]),
                    str(r["answered"]),
                    str(r["dropped"]),
                    f"{r['cpu']:.0f}",
                    f"{r['rss_start']:.0f} / {r['rss_peak']:.0f} / {r['rss_end']:.0f}",
                ]
                for r in rows
            ],
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
