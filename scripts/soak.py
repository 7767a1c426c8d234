#!/usr/bin/env python3
"""Soak the interaction node: a camera stream for a given time, with everything a robot does to it.

The node runs from install/ as its own process. This script is the camera and the users: a
--rate Hz colour stream with its CameraInfo, a registered depth image on every other phase, a
click every --click-every seconds; phases of --phase seconds cycle through the camera restarting
at another resolution (with the matching CameraInfo), tracking switched on and off through the
parameter service, depth on and off, and the image outputs' subscribers created and destroyed.
~/interactions stays subscribed throughout: its answers give the latency (the node's own
input-to-answer time, `latency_s`).

Every --report seconds it prints a row: answers, latency p50/p95 of that window, the node's RSS,
frames dropped, queries dropped, bad messages and failed jobs (the node's diagnostics). At the end
it checks that the node is alive, answered, failed no job, and that its RSS after warm-up (the
first row after one whole cycle of phases, so every resolution and mode has run once) grew by less
than --rss-bound MiB: the node's caches are bounded by count (frame_cache frames and depth images,
pending_queries queries), so once they have filled at the largest resolution, growth is only
allocator slack. Exit status 0 when all hold, 1 otherwise.

Run after scripts/setup: .venv/bin/python scripts/soak.py --minutes 30 [--checkpoint synthetic:tiny]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "threedoi_ros"))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import Point  # noqa: E402
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from std_msgs.msg import Header  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from bags.graph import Harness  # noqa: E402
from msg_adapters.image import array_to_image  # noqa: E402
from nodes.launcher import NodeProcess, workspace_env  # noqa: E402
from threedoi_msgs.msg import InteractionArray  # noqa: E402
from threedoi_ros.inference.benchmark import cpu_model, format_table  # noqa: E402
from threedoi_ros.io.images import read_rgb  # noqa: E402

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
SENSOR = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
PHOTO = REPO / "threedoi_ros" / "test" / "data" / "images" / "AR_0Mi_dDnmF2Y_6_2610_15.jpg"
RESOLUTIONS = ((1280, 720), (640, 360), (960, 540))  # a camera driver restarting at another mode
COMING_AND_GOING = {"overlay": Image, "markers": MarkerArray, "masks": Image, "depth/relative": Image}
NODE = "/interaction_node"


@dataclass(frozen=True)
class Phase:
    width: int
    height: int
    tracking: bool
    depth: bool
    viewers: bool  # the image outputs' subscribers exist


def phases() -> list[Phase]:
    """Each combination once per cycle of 6: resolution changes every phase, the rest alternate."""
    return [
        Phase(*RESOLUTIONS[i % 3], tracking=i % 2 == 1, depth=i % 3 != 2, viewers=(i // 2) % 2 == 0) for i in range(6)
    ]


@dataclass
class Window:
    latencies: list[float] = field(default_factory=list)


def camera_info(width: int, height: int, header: Header) -> CameraInfo:
    f = 0.9 * width
    return CameraInfo(
        header=header, width=width, height=height, k=[f, 0.0, width / 2, 0.0, f, height / 2, 0.0, 0.0, 1.0]
    )


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class Soak:
    def __init__(self, args: argparse.Namespace) -> None:
        env = workspace_env(REPO / "install") | {"ROS_DOMAIN_ID": str(args.domain)}
        params = {"checkpoint": args.checkpoint, "precision": "fp32", "diagnostics_period": 1.0}
        self.node = NodeProcess(params, env=env)
        os.environ["ROS_DOMAIN_ID"] = str(args.domain)
        self.harness = Harness("threedoi_soak", domain_id=args.domain)
        n = self.harness.node
        self.images = n.create_publisher(Image, "/image", SENSOR)
        self.infos = n.create_publisher(CameraInfo, "/camera_info", SENSOR)
        self.depths = n.create_publisher(Image, "/depth", SENSOR)
        self.clicks = n.create_publisher(Point, "/query_point", RELIABLE)
        self.window = Window()
        self.answers = 0
        self.diagnostics: dict[str, str] = {}
        n.create_subscription(InteractionArray, f"{NODE}/interactions", self._answered, RELIABLE)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._diagnosed, 10)
        self.viewers: list[object] = []
        self.parameters = n.create_client(SetParameters, f"{NODE}/set_parameters")
        rgb = read_rgb(PHOTO)
        self.frames = {(w, h): cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA) for w, h in RESOLUTIONS}

    def _answered(self, msg: InteractionArray) -> None:
        self.answers += 1
        self.window.latencies.append(float(msg.latency_s))

    def _diagnosed(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith(NODE):
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def count(self, key: str) -> int:
        value = self.diagnostics.get(key, "0")
        return int(value) if value.isdigit() else 0

    def set_tracking(self, on: bool) -> None:
        value = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=on)
        request = SetParameters.Request(parameters=[Parameter(name="tracking", value=value)])
        future = self.parameters.call_async(request)
        self.harness.spin_until(future.done, 10.0)

    def set_viewers(self, on: bool) -> None:
        n = self.harness.node
        for sub in self.viewers:
            n.destroy_subscription(sub)
        self.viewers = []
        if on:
            self.viewers = [
                n.create_subscription(kind, f"{NODE}/{topic}", lambda _m: None, RELIABLE)
                for topic, kind in COMING_AND_GOING.items()
            ]

    def publish_frame(self, phase: Phase) -> None:
        now = self.harness.node.get_clock().now().to_msg()
        header = Header(stamp=now, frame_id="camera_color_optical_frame")
        self.infos.publish(camera_info(phase.width, phase.height, header))
        self.images.publish(array_to_image(self.frames[(phase.width, phase.height)], "rgb8", header, Image))
        if phase.depth:
            depth = np.full((phase.height, phase.width), 1500, np.uint16)
            self.depths.publish(array_to_image(depth, "16UC1", header, Image))

    def click(self, phase: Phase, rng: np.random.Generator) -> None:
        x, y = rng.uniform(0, phase.width - 1), rng.uniform(0, phase.height - 1)
        self.clicks.publish(Point(x=float(x), y=float(y)))

    def row(self, started: float) -> list[str]:
        lat = self.window.latencies
        p50 = statistics.median(lat) if lat else float("nan")
        p95 = float(np.percentile(lat, 95)) if lat else float("nan")
        self.window = Window()
        return [
            f"{(time.monotonic() - started) / 60:.1f}",
            str(self.answers),
            f"{p50:.2f}",
            f"{p95:.2f}",
            self.diagnostics.get("inference p50 s", "n/a"),
            f"{rss_mib(self.node.pid):.0f}",
            str(self.count("frames dropped")),
            str(self.count("queries dropped")),
            str(self.count("bad messages")),
            str(self.count("failed jobs")),
        ]

    def close(self) -> None:
        self.harness.close()
        self.node.stop()


HEADER = ["min", "answers", "latency p50 s", "latency p95 s", "inference p50 s", "RSS MiB", "frames dropped",
          "queries dropped", "bad msgs", "failed jobs"]  # fmt: skip
RSS, FAILED = HEADER.index("RSS MiB"), HEADER.index("failed jobs")


def run(args: argparse.Namespace) -> int:
    soak = Soak(args)
    rng = np.random.default_rng(0)
    rows: list[list[str]] = []
    try:
        if not soak.harness.spin_until(lambda: soak.parameters.service_is_ready() and soak.diagnostics, 120):
            print(f"soak: the node did not come up\n{soak.node.output()[-3000:]}", file=sys.stderr)
            return 1
        started = time.monotonic()
        end = started + args.minutes * 60
        next_report, next_click, next_phase, index = started + args.report, started, started, -1
        phase = phases()[0]
        while time.monotonic() < end and soak.node.running():
            tick = time.monotonic()
            if tick >= next_phase:
                index += 1
                phase = phases()[index % 6]
                soak.set_tracking(phase.tracking)
                soak.set_viewers(phase.viewers)
                next_phase = tick + args.phase
            soak.publish_frame(phase)
            if tick >= next_click:
                soak.click(phase, rng)
                next_click = tick + args.click_every
            if tick >= next_report:
                rows.append(soak.row(started))
                print(" | ".join(rows[-1]), flush=True)
                next_report = tick + args.report
            soak.harness.spin_for(max(0.0, 1.0 / args.rate - (time.monotonic() - tick)))
        rows.append(soak.row(started))
        alive = soak.node.running()
        output = soak.node.output()
    finally:
        soak.close()
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores; checkpoint {args.checkpoint}; {args.rate:g} Hz camera")
    print(format_table(HEADER, rows))
    warm = next((r for r in rows if float(r[0]) * 60 >= 6 * args.phase), rows[0])
    growth = float(rows[-1][RSS]) - float(warm[RSS])
    checks = {
        "node alive to the end": alive,
        "answers": int(rows[-1][1]) > 0,
        "no failed job": rows[-1][FAILED] == "0",
        f"RSS growth after warm-up (from minute {warm[0]}) {growth:.0f} MiB < {args.rss_bound:g} MiB": growth
        < args.rss_bound,
    }
    warnings = Counter(line.split("]: ", 1)[-1] for line in output.splitlines() if "[WARN]" in line)
    for text, n in warnings.most_common(8):
        print(f"node warning x{n}: {text}")
    for name, ok in checks.items():
        print(f"{'ok  ' if ok else 'FAIL'} {name}")
    if not all(checks.values()):
        print(output[-3000:], file=sys.stderr)
    return 0 if all(checks.values()) else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument(
        "--checkpoint", default="synthetic:tiny", help="a checkpoint, or synthetic:tiny / synthetic:vit_b"
    )
    parser.add_argument("--rate", type=float, default=30.0, help="camera frames per second")
    parser.add_argument("--phase", type=float, default=20.0, help="seconds per phase (resolution, tracking, ...)")
    parser.add_argument("--click-every", type=float, default=2.0)
    parser.add_argument("--report", type=float, default=60.0, help="seconds per row of the table")
    parser.add_argument("--rss-bound", type=float, default=64.0, help="MiB the node may grow after the first row")
    parser.add_argument("--domain", type=int, default=120, help="ROS_DOMAIN_ID of the soak (outside the tests' 1..101)")
    return run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
