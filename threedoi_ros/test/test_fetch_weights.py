"""`fetch-weights` against a real HTTP server on loopback serving a synthetic checkpoint."""

from __future__ import annotations

import http.server
import io
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from threedoi_ros.checkpoint.download import DownloadError, ServerRefused, fetch_weights, partial_path
from threedoi_ros.io.files import sha256_file

THREEDOI = str(Path(sys.executable).parent / "threedoi")


class CheckpointServer:
    """Serves one file at /ckpt.pth with Range support; can cut the first `cuts` transfers short."""

    def __init__(self, payload: bytes) -> None:
        self.payload = payload
        self.cuts = 0
        self.honour_range = True
        self.requests: list[str | None] = []
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                server.requests.append(self.headers.get("Range"))
                if self.path != "/ckpt.pth":
                    self.send_error(404, "Not Found")
                    return
                start = 0
                match = re.match(r"bytes=(\d+)-", self.headers.get("Range") or "")
                if match and server.honour_range:
                    start = int(match.group(1))
                    if start >= len(server.payload):
                        self.send_error(416, "Range Not Satisfiable")
                        return
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{len(server.payload) - 1}/{len(server.payload)}")
                else:
                    self.send_response(200)
                body = server.payload[start:]
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if server.cuts > 0:
                    server.cuts -= 1
                    self.wfile.write(body[: len(body) // 3])
                    self.wfile.flush()
                    self.connection.shutdown(2)  # drop the connection mid-transfer
                    return
                self.wfile.write(body)

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/ckpt.pth"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server(tiny_checkpoint):
    s = CheckpointServer(tiny_checkpoint.read_bytes())
    yield s
    s.close()


def test_download_checks_and_prints_sha(server, tiny_checkpoint, tmp_path):
    dest = tmp_path / "cache" / "checkpoint.pth"
    progress = io.StringIO()
    path, digest = fetch_weights(server.url, dest, progress=progress)
    assert path == dest and digest == sha256_file(tiny_checkpoint) == sha256_file(dest)
    assert not partial_path(dest).exists()
    assert "MiB" in progress.getvalue()
    # an existing file is checked, not fetched again
    before = len(server.requests)
    assert fetch_weights(server.url, dest, progress=io.StringIO())[1] == digest
    assert len(server.requests) == before


def test_interrupted_transfer_resumes_with_a_range_request(server, tiny_checkpoint, tmp_path):
    server.cuts = 1
    dest = tmp_path / "ckpt.pth"
    path, digest = fetch_weights(server.url, dest, progress=io.StringIO())
    assert digest == sha256_file(tiny_checkpoint)
    assert server.requests[0] is None and server.requests[1].startswith("bytes=")
    assert int(server.requests[1][6:-1]) == len(server.payload) // 3


def test_failed_run_keeps_partial_and_next_run_resumes(server, tiny_checkpoint, tmp_path):
    server.cuts = 2
    dest = tmp_path / "ckpt.pth"
    with pytest.raises(DownloadError, match="run again to resume"):
        fetch_weights(server.url, dest, retries=2, progress=io.StringIO())
    assert not dest.exists()
    kept = partial_path(dest).stat().st_size
    assert 0 < kept < len(server.payload)
    _, digest = fetch_weights(server.url, dest, progress=io.StringIO())
    assert server.requests[-1] == f"bytes={kept}-"
    assert digest == sha256_file(tiny_checkpoint)


def test_server_ignoring_range_restarts_cleanly(server, tiny_checkpoint, tmp_path):
    server.cuts = 1
    server.honour_range = False
    _, digest = fetch_weights(server.url, tmp_path / "ckpt.pth", progress=io.StringIO())
    assert digest == sha256_file(tiny_checkpoint)


def test_http_error_is_not_retried(server, tmp_path):
    with pytest.raises(ServerRefused, match="HTTP 404"):
        fetch_weights(server.url.replace("ckpt.pth", "missing.pth"), tmp_path / "x.pth", progress=io.StringIO())
    assert len(server.requests) == 1 and not list(tmp_path.iterdir())


def test_download_that_is_not_a_checkpoint_is_discarded(server, tmp_path):
    server.payload = b"<html>a login page, not a checkpoint</html>" * 100
    dest = tmp_path / "ckpt.pth"
    with pytest.raises(DownloadError, match="not a usable 3DOI checkpoint"):
        fetch_weights(server.url, dest, progress=io.StringIO())
    assert not dest.exists() and not partial_path(dest).exists()


def test_cli_fetch_weights(server, tiny_checkpoint, tmp_path):
    proc = subprocess.run(
        [THREEDOI, "fetch-weights", "--url", server.url, "--dest", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"sha256 {sha256_file(tiny_checkpoint)}" in proc.stdout
    assert (tmp_path / "ckpt.pth").is_file()
    bad = subprocess.run(
        [THREEDOI, "fetch-weights", "--url", server.url + "x", "--dest", str(tmp_path / "y.pth")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "HTTP 404" in bad.stderr


def test_default_destination_is_the_user_cache(monkeypatch, tmp_path):
    from threedoi_ros.checkpoint.download import default_destination

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_destination() == tmp_path / "threedoi_ros" / "checkpoint_20230515.pth"
