"""Test-side helpers for the bag harness: the shipped mini datasets in the authors' layout, bags
edited message by message (to make the broken bags the harness must refuse), and the `threedoi`
command line run as a separate process in the colcon install's environment."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from threedoi_ros.dataset import write_demo_datasets

DATA = Path(__file__).resolve().parent / "data"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

# edit(topic, message, log_time_ns) -> the message to keep (changed or not), or None to drop it.
Edit = Callable[[str, Any, int], Any]


def demo_root(root: Path) -> Path:
    """The shipped mini datasets (3doi_v1/test and whirl/test) written under `root`."""
    write_demo_datasets(DATA / "annotations.json", DATA / "images", root)
    return root


def rewrite_bag(src: Path, dst: Path, edit: Edit, drop_topics: tuple[str, ...] = ()) -> Path:
    """A copy of bag `src` at `dst` with every message passed through `edit` (rosbags on both ends)."""
    with Reader(src) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        out = {}
        for conn in reader.connections:
            if conn.topic not in drop_topics:
                out[conn.id] = writer.add_connection(
                    conn.topic, conn.msgtype, typestore=TYPESTORE, offered_qos_profiles=conn.ext.offered_qos_profiles
                )
        for conn, log_time, data in reader.messages():
            if conn.id not in out:
                continue
            msg = edit(conn.topic, TYPESTORE.deserialize_cdr(data, conn.msgtype), log_time)
            if msg is not None:
                writer.write(out[conn.id], log_time, TYPESTORE.serialize_cdr(msg, conn.msgtype))
    return dst


def threedoi(
    args: list[str], env: dict[str, str], timeout: float = 240.0, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    """`threedoi ARGS` as its own process (what a user types), output captured."""
    return subprocess.run(
        [sys.executable, "-m", "threedoi_ros.cli", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def plain_env() -> dict[str, str]:
    """The environment without a sourced ROS install, for commands that must not need one."""
    return {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH",)}
