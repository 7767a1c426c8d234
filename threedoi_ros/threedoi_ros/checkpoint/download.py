"""Downloading the authors' checkpoint: resumable, renamed into place only when complete and loadable."""

from __future__ import annotations

import os
import re
import sys
import time
import urllib.error
import urllib.request
from http.client import HTTPException, HTTPResponse
from pathlib import Path
from typing import TextIO

from ..io.files import sha256_file
from .loading import load_network

CHECKPOINT_URL = "https://fouheylab.eecs.umich.edu/~syqian/3DOI/checkpoint_20230515.pth"
CHUNK = 1 << 20


class DownloadError(OSError):
    """The download could not be completed; a partial file is kept for resuming."""


class ServerRefused(DownloadError):
    """The server answered with an HTTP error: retrying will not help."""


def cache_dir() -> Path:
    """Per-user cache folder ($XDG_CACHE_HOME/threedoi_ros, else ~/.cache/threedoi_ros)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "threedoi_ros"


def default_destination(url: str = CHECKPOINT_URL) -> Path:
    name = url.rstrip("/").rsplit("/", 1)[-1] or "checkpoint.pth"
    return cache_dir() / name


def partial_path(dest: Path) -> Path:
    """The fixed temporary name a download grows under, so that a later run can resume it."""
    return dest.with_name(dest.name + ".part")


class _Progress:
    """A one-line progress bar on a terminal; occasional plain lines otherwise."""

    def __init__(self, stream: TextIO, total: int | None, start: int) -> None:
        self.stream, self.total, self.done = stream, total, start
        self.tty = stream.isatty()
        self.last = 0.0

    def update(self, n: int) -> None:
        self.done += n
        now = time.monotonic()
        if now - self.last < (0.2 if self.tty else 5.0):
            return
        self.last = now
        self.show()

    def show(self, end: str = "") -> None:
        mib = self.done / 2**20
        if self.total:
            frac = self.done / self.total
            bar = "#" * int(30 * frac)
            text = f"[{bar:<30}] {100 * frac:5.1f}% {mib:8.1f} / {self.total / 2**20:.1f} MiB"
        else:
            text = f"{mib:8.1f} MiB"
        self.stream.write(("\r" if self.tty else "") + text + ("\n" if not self.tty or end else ""))
        self.stream.flush()


def _total_from(response: HTTPResponse, offset: int) -> int | None:
    content_range = response.headers.get("Content-Range", "")
    match = re.match(r"bytes \d+-\d+/(\d+)", content_range)
    if match:
        return int(match.group(1))
    length = response.headers.get("Content-Length")
    return int(length) + offset if length is not None else None


def _download_once(url: str, part: Path, timeout: float, progress: TextIO) -> None:
    """Append the rest of `url` to `part` (Range request from its current size)."""
    offset = part.stat().st_size if part.exists() else 0
    request = urllib.request.Request(url, headers={"Range": f"bytes={offset}-"} if offset else {})
    try:
        response = urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and offset:
            return  # the partial file already holds everything the server has
        raise ServerRefused(f"{url}: HTTP {exc.code} {exc.reason}") from None
    with response:
        if offset and response.status != 206:
            offset = 0  # the server ignored the range: start over
        total = _total_from(response, offset)
        bar = _Progress(progress, total, offset)
        with open(part, "ab" if offset else "wb") as f:
            while block := response.read(CHUNK):
                f.write(block)
                bar.update(len(block))
        bar.show(end="\n")
        if total is not None and part.stat().st_size < total:
            raise DownloadError(f"{url}: transfer ended at {part.stat().st_size} of {total} bytes")


def fetch_weights(
    url: str = CHECKPOINT_URL,
    dest: str | os.PathLike | None = None,
    retries: int = 3,
    timeout: float = 60.0,
    progress: TextIO = sys.stderr,
) -> tuple[Path, str]:
    """Download `url` to `dest` (default: the per-user cache), check it loads, return (path, sha256).

    The bytes grow under `<dest>.part`; an interrupted transfer resumes from there (on the next
    attempt, or the next run), and `dest` appears only once the file is complete and loads
    strictly into the network. An existing `dest` is checked, not downloaded again.
    """
    dest = Path(dest) if dest is not None else default_destination(url)
    if dest.is_dir():
        dest = dest / default_destination(url).name
    if dest.exists():
        load_network(dest)
        return dest, sha256_file(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = partial_path(dest)
    for attempt in range(1, retries + 1):
        try:
            _download_once(url, part, timeout, progress)
            break
        except ServerRefused:
            raise
        except (DownloadError, urllib.error.URLError, HTTPException, TimeoutError, ConnectionError) as exc:
            if attempt == retries:
                have = part.stat().st_size if part.exists() else 0
                raise DownloadError(
                    f"{url}: download failed after {retries} attempts ({exc}); "
                    f"{have} bytes kept in {part}, run again to resume"
                ) from None
            progress.write(f"transfer interrupted ({exc}); resuming\n")
    try:
        load_network(part)
    except ValueError as exc:
        part.unlink(missing_ok=True)
        raise DownloadError(f"{url}: the downloaded file is not a usable 3DOI checkpoint: {exc}") from None
    os.replace(part, dest)
    return dest, sha256_file(dest)
