"""`threedoi fetch-weights`: download the authors' released checkpoint into the per-user cache.

Resumes a partial download, renames the file into place only when it is complete, checks that it
loads strictly, and prints its SHA-256.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ..checkpoint.download import CHECKPOINT_URL

    p = sub.add_parser("fetch-weights", help="download the authors' checkpoint", description=__doc__)
    p.add_argument("--url", default=CHECKPOINT_URL, help=f"where to download from (default: {CHECKPOINT_URL})")
    p.add_argument(
        "--dest", default=None, help="file or folder to write (default: the per-user cache, ~/.cache/threedoi_ros/)"
    )
    p.add_argument("--retries", type=int, default=3, help="attempts, resuming each time (default 3)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..checkpoint.download import fetch_weights

    path, digest = fetch_weights(args.url, args.dest, retries=max(1, args.retries))
    print(f"{path}\nsha256 {digest}")
    return 0
