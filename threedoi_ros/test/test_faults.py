"""Faults in the middle of work (issue 24): a node killed during `bag eval`, `bag pack` and
`threedoi train` killed or out of disk, a replayed clock whose stamps jump backwards, a subscriber
that vanishes while a large image is in flight. Each leaves nothing corrupt under a final name
and a clear reason."""

from __future__ import annotations

import csv
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PointStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from std_msgs.msg import Header, String

from bags import topics
from bags.bagfile import open_bag
from bags.inputs import read_input_bag
from bags.pack import pack_split
from msg_adapters.image import array_to_image
from threedoi_ros.dataset import load_split

from bag_helpers import demo_root
from conftest import PHOTOS, load_rgb
from ros_helpers import (
    JSON,
    OUT,
    answered,
    diagnostic,
    diagnostics_values,
    header,
    install_env,
    interactions_for,
    new_domain_id,
    running_node,
    seen_frames,
    wait_ready,
)
from training_data import DATASET, ONE_DOOR, write_tiny_dataset

pytestmark = pytest.mark.ros

PHOTO = load_rgb(next(p for p in PHOTOS if p.name.startswith("AR_0Mi")))  # 1280 x 720


def _threedoi(args: list[str], env: dict[str, str], **popen: object) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "threedoi_ros.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **popen,
    )


def _children(pid: int, timeout: float = 60.0) -> list[str]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    deadline = time.monotonic() + timeout
    while not (found := path.read_text().split()) and time.monotonic() < deadline:
        time.sleep(0.05)
    return found


@pytest.fixture(scope="module")
def whirl(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("whirl")
    return pack_split(load_split(demo_root(tmp / "data"), "whirl", "test"), tmp / "bag", compressed=True).path


def _wait_for(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_a_node_killed_during_bag_eval_ends_it_with_a_reason_and_an_incomplete_report(whirl, tmp_path):
    out = tmp_path / "out"
    args = ["bag", "eval", str(whirl), "--checkpoint", "synthetic:tiny", "--precision", "fp32", "--out", str(out)]
    proc = _threedoi([*args, "--timeout", "20"], install_env() | {"ROS_DOMAIN_ID": str(new_domain_id())})
    (node,) = _children(proc.pid)
    assert _wait_for(lambda: list(out.glob(".recording.*.partial")), 120), proc.communicate()  # recording began
    time.sleep(1.0)  # the replay is under way
    os.kill(int(node), signal.SIGKILL)
    started = time.monotonic()
    stdout, stderr = proc.communicate(timeout=120)
    assert time.monotonic() - started < 600  # ends within its --timeout and settling, not forever
    assert proc.returncode == 1, stdout + stderr
    (line,) = stderr.strip().splitlines()
    assert line.startswith("threedoi bag: error: the run is INCOMPLETE: "), line
    assert "exited" in line or "no answer" in line, line
    assert not list(out.glob(".recording*")), "a partial recording was left beside the final one"
    with open_bag(out / "recording") as bag:  # readable to its end: what was recorded up to the cut
        seen = {m.topic for m in bag.messages()}
    assert topics.REPLAY_LOG in seen
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False
    assert "(INCOMPLETE)" in (out / "report.md").read_text().splitlines()[0]


def _pack_args(root: Path, out: Path) -> list[str]:
    return ["bag", "pack", str(root), "--dataset", "whirl", "--split", "test", "--out", str(out)]


def _no_partial_bag(out: Path) -> None:
    """`out` is absent or a whole bag (it opens and every message reads)."""
    if out.exists():
        with open_bag(out) as bag:
            assert sum(1 for _ in bag.messages()) > 0


def test_bag_pack_killed_at_any_point_leaves_no_partial_bag_and_a_rerun_succeeds(tmp_path):
    root = demo_root(tmp_path / "data")
    env = install_env()
    out = tmp_path / "whirl"
    for delay in (0.3, 0.8, 1.5, 2.5, 4.0):
        proc = _threedoi(_pack_args(root, out), env)
        time.sleep(delay)
        proc.kill()
        proc.communicate(timeout=60)
        _no_partial_bag(out)
        if out.exists():  # it had finished: start the next try from nothing
            subprocess.run(["rm", "-r", str(out)], check=True)
    done = _threedoi(_pack_args(root, out), env)
    stdout, stderr = done.communicate(timeout=300)
    assert done.returncode == 0, stderr
    _no_partial_bag(out)
    assert read_input_bag(out).frames


def _file_size_cap(limit: int):
    def cap() -> None:  # in the child: writes past `limit` bytes fail with EFBIG, as on a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return cap


def test_bag_pack_on_a_full_disk_fails_in_one_line_with_nothing_left_and_a_rerun_succeeds(tmp_path):
    root = demo_root(tmp_path / "data")
    out = tmp_path / "whirl"
    proc = _threedoi(_pack_args(root, out), install_env(), preexec_fn=_file_size_cap(64 * 1024))
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 1, stdout + stderr
    (line,) = stderr.strip().splitlines()
    assert line.startswith("threedoi bag: error: ") and "File too large" in line, line
    assert not out.exists() and not list(tmp_path.glob(".whirl*")), sorted(p.name for p in tmp_path.iterdir())
    done = _threedoi(_pack_args(root, out), install_env())
    assert done.communicate(timeout=300) and done.returncode == 0
    assert read_input_bag(out).frames


def test_a_replayed_clock_and_stamps_that_jump_backwards_keep_the_node_answering():
    """use_sim_time with a /clock from a bag played in a loop: the clock and the stamps of the images
    and stamped queries go back to the start every lap; every query still finds its own image."""
    with running_node(use_sim_time=True) as (node, client):
        client.collect(String, JSON)
        clock = client.publisher(Clock, "/clock")
        images = client.publisher(Image, "/image")
        stamped = client.publisher(PointStamped, "/query_point_stamped")
        lap_start = [time.monotonic()]

        def now() -> Time:  # the bag's time: 100 s at the start of each lap, then running
            t = 100.0 + time.monotonic() - lap_start[0]
            return Time(sec=int(t), nanosec=int(t % 1 * 1e9))

        client.node.create_timer(0.02, lambda: clock.publish(Clock(clock=now())))  # as `ros2 bag play --clock`
        wait_ready(node, client, images)
        small = np.ascontiguousarray(PHOTO[:360, :640])
        asked: list[tuple[int, int]] = []
        for _lap in range(3):
            lap_start[0] = time.monotonic()
            for _frame in range(3):
                stamp = now()
                frame_header = Header(stamp=stamp, frame_id="camera")
                images.publish(array_to_image(small, "rgb8", frame_header, Image))
                stamped.publish(PointStamped(header=frame_header, point=Point(x=10.0, y=20.0)))
                asked.append((stamp.sec, stamp.nanosec))
                answered(client, len(asked), timeout=120)
        assert [(d["stamp"]["sec"], d["stamp"]["nanosec"]) for d in interactions_for(client)] == asked
        assert asked[3] < asked[2]  # the stamps did go backwards
        assert diagnostic(client, "queries waiting for images") == 0
        assert node.running()


def test_a_subscriber_killed_while_a_large_image_is_in_flight_does_not_stop_the_node():
    """A separate process subscribed (reliable) to ~/overlay, SIGKILLed while the node sends it
    1280x720 overlays; the node's next answers still come."""
    with running_node() as (node, client):
        client.collect(String, JSON)
        images = client.publisher(Image, "/image")
        clicks = client.publisher(Point, "/query_point")
        env = dict(os.environ) | install_env() | {"ROS_DOMAIN_ID": str(client.harness.domain_id)}
        viewer = subprocess.Popen([sys.executable, "-c", VIEWER, OUT + "overlay"], env=env, stdout=subprocess.PIPE)
        try:
            assert viewer.stdout.readline().strip() == b"subscribed"
            listed = lambda: diagnostics_values(client).get("outputs subscribed", "").split(", ")  # noqa: E731
            assert client.spin_until(lambda: "overlay" in listed(), 60), node.output()
            images.publish(array_to_image(PHOTO, "rgb8", header(1), Image))
            seen_frames(client, 1)
            for _ in range(3):
                clicks.publish(Point(x=640.0, y=360.0))
            client.spin_for(0.5)  # answers, and their overlays, under way
            viewer.kill()
        finally:
            viewer.wait(30)
        answered(client, 3, timeout=180)
        clicks.publish(Point(x=100.0, y=100.0))
        answered(client, 4, timeout=120)
        assert node.running()


VIEWER = """
import sys, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
rclpy.init()
node = rclpy.create_node("doomed_viewer")
reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
node.create_subscription(Image, sys.argv[1], lambda m: None, reliable)
print("subscribed", flush=True)
rclpy.spin(node)
"""


def _train_args(root: Path, out: Path, *extra: str) -> list[str]:
    return ["train", str(root), "--dataset", DATASET, "--init", "synthetic:tiny", "--out", str(out),
            "--mode", "heads", "--batch-size", "1", "--epochs", "3", *extra]  # fmt: skip


def _whole_run_files(out: Path) -> list[str]:
    """The files under their final names in a run folder, each readable whole."""
    names = []
    for path in sorted(p for p in out.iterdir() if not p.name.startswith(".")):
        if path.suffix == ".pth":
            assert set(torch.load(path, weights_only=True)) >= {"model", "epoch"}, path
        elif path.suffix == ".csv":
            assert list(csv.DictReader(path.open(newline=""))), path
        elif path.suffix == ".yaml":
            assert yaml.safe_load(path.read_text()), path
        names.append(path.name)
    return names


def test_threedoi_train_killed_at_any_point_leaves_only_whole_files_and_resumes(tmp_path):
    root = write_tiny_dataset(tmp_path / "data", entries=ONE_DOOR)
    env = install_env()
    for i, delay in enumerate((2.0, 5.0, 9.0)):
        out = tmp_path / f"run{i}"
        proc = _threedoi(_train_args(root, out), env)
        time.sleep(delay)
        proc.kill()
        proc.communicate(timeout=60)
        if out.exists():
            _whole_run_files(out)
    resumed = _threedoi(_train_args(root, out, *(["--resume"] if (out / "last.pth").exists() else [])), env)
    _, stderr = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, stderr
    assert {"last.pth", "best.pth", "metrics.csv", "config.yaml"} <= set(_whole_run_files(out))


def test_threedoi_train_on_a_full_disk_fails_in_one_line_and_a_rerun_succeeds(tmp_path):
    root = write_tiny_dataset(tmp_path / "data", entries=ONE_DOOR)
    out = tmp_path / "run"
    proc = _threedoi(_train_args(root, out), install_env(), preexec_fn=_file_size_cap(64 * 1024))
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 1, stderr
    (line,) = stderr.strip().splitlines()
    assert line.startswith("threedoi train: error: ") and "File too large" in line, line
    assert "last.pth" not in _whole_run_files(out) if out.exists() else True
    assert not [p.name for p in out.glob(".*")] if out.exists() else True, "temporary files left behind"
    rerun = _threedoi(_train_args(root, out), install_env())
    _, stderr = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, stderr
    assert "last.pth" in _whole_run_files(out)
