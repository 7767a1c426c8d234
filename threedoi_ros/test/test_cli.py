"""`threedoi predict` and `make-test-checkpoint` end to end, as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from threedoi_ros.io.files import sha256_file

from conftest import PHOTOS

THREEDOI = str(Path(sys.executable).parent / "threedoi")
PHOTO = next(p for p in PHOTOS if p.name.startswith("AR_0Mi"))  # 1280 x 720


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([THREEDOI, *args], capture_output=True, text=True, timeout=800)  # under pytest's 900


def test_make_test_checkpoint_cli(tmp_path):
    a = run("make-test-checkpoint", str(tmp_path / "a.pth"), "--tiny", "--seed", "2")
    b = run("make-test-checkpoint", str(tmp_path / "b.pth"), "--tiny", "--seed", "2")
    assert a.returncode == b.returncode == 0
    assert sha256_file(tmp_path / "a.pth") == sha256_file(tmp_path / "b.pth")
    assert sha256_file(tmp_path / "a.pth") in a.stdout
    assert list(tmp_path.iterdir()) and not [p for p in tmp_path.iterdir() if ".part" in p.name]


def test_predict_writes_result_overlay_and_arrays(tmp_path, tiny_checkpoint):
    out = tmp_path / "out"
    proc = run(
        "predict",
        str(PHOTO),
        "--point",
        "640,360",
        "--point",
        "100.5,600",
        "--checkpoint",
        str(tiny_checkpoint),
        "--out",
        str(out),
        "--save-arrays",
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "result.json").read_text())
    assert doc["schema"] == "threedoi_ros/predict" and doc["version"] == 1
    assert doc["image"] == {"path": str(PHOTO), "width": 1280, "height": 720}
    assert doc["checkpoint"]["sha256"] == sha256_file(tiny_checkpoint)
    assert [q["point"] for q in doc["queries"]] == [[640.0, 360.0], [100.5, 600.0]]
    for q in doc["queries"]:
        for head in ("movable", "rigid", "articulation", "action"):
            assert q[head]["label"] in q[head]["probs"]
            assert sum(q[head]["probs"].values()) == pytest.approx(1.0, abs=1e-5)
        assert len(q["box"]) == 4 and len(q["affordance_peak"]) == 2 and q["mask_area"] >= 0
        assert (q["axis_segment"] is None) == (q["articulation"]["label"] != "rotation")

    overlay = cv2.imread(str(out / "overlay.png"))
    assert overlay.shape == (720, 1280, 3)
    assert not np.array_equal(overlay, cv2.imread(str(PHOTO)))

    arrays = np.load(out / "arrays.npz")
    shapes = {k: arrays[k].shape for k in arrays.files}
    assert shapes == {
        "masks": (2, 720, 1280),
        "mask_logits": (2, 720, 1280),
        "affordance": (2, 192, 256),
        "depth": (768, 1024),
        "movable_logits": (2, 3),
        "rigid_logits": (2, 2),
        "articulation_logits": (2, 3),
        "action_logits": (2, 3),
        "axis_params": (2, 3),
        "boxes": (2, 4),
        "axis_segments": (2, 4),
    }
    assert arrays["masks"].dtype == bool
    assert all(arrays[k].dtype == np.float32 for k in arrays.files if k != "masks")
    assert [int(m.sum()) for m in arrays["masks"]] == [q["mask_area"] for q in doc["queries"]]
    np.testing.assert_allclose(arrays["boxes"], [q["box"] for q in doc["queries"]], atol=0.01)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["predict", "missing.jpg", "--point", "1,1"], "no such image file"),
        (["predict", str(PHOTO), "--point", "5000,1"], "outside the 1280x720 image"),
        (["predict", str(PHOTO), "--point", "nan,1"], "not finite"),
        (["predict", str(Path(__file__)), "--point", "1,1"], "cannot decode image"),
    ],
)
def test_predict_bad_input_exits_1_with_one_line(tmp_path, tiny_checkpoint, args, needle):
    proc = run(*args, "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "o"))
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and needle in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_predict_usage_errors_exit_2(tmp_path, tiny_checkpoint):
    proc = run("predict", str(PHOTO), "--point", "1;1", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path))
    assert proc.returncode == 2 and "expected X,Y" in proc.stderr
    assert run("predict", str(PHOTO), "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path)).returncode == 2


def test_module_entry_point_matches_console_script():
    proc = subprocess.run([sys.executable, "-m", "threedoi_ros.cli", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "predict" in proc.stdout and "fetch-weights" in proc.stdout


def test_bench_times_both_paths_and_prints_their_agreement(tmp_path, tiny_checkpoint):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / PHOTO.name).write_bytes(PHOTO.read_bytes())
    proc = run(
        "bench",
        "--checkpoint",
        str(tiny_checkpoint),
        "--images",
        str(photos),
        "--fast",
        "bf16",
        "--repeats",
        "1",
        "--points",
        "3",
        "--skip-memory",  # its two child processes: test_peak_memory_is_measured_in_a_fresh_process
    )
    assert proc.returncode == 0, proc.stderr
    rows = {
        line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
        for line in proc.stdout.splitlines()
        if line.startswith("| ")
    }
    exact_s, fast_s, ratio = (float(v) for v in rows["image encoding (set_image)"][:3])
    assert exact_s > 0 and fast_s > 0 and ratio == pytest.approx(fast_s / exact_s, abs=0.01)
    assert 0.5 < float(rows["mask IoU, mean"][0]) <= 1.0 and "peak RSS MiB (own process)" not in rows
    assert "of the floor" in proc.stdout and "fast: cpu, bf16" in proc.stdout
    assert "probe: torch ISA " in proc.stdout and "auto picks: " in proc.stdout
    assert _first_cells(proc.stdout.split("floors: ")[1])[1:] == ["fp32", "bf16"]
    shares_text = proc.stdout.split("where the time goes")[1].split("floors: ")[0]
    shares = [line.split("|")[1:-1] for line in shares_text.splitlines() if line.startswith("| ")][1:]
    stages = [(c[0].strip(), c[1].strip()) for c in shares]
    assert stages == [(stage, path) for path in ("fp32", "bf16") for stage in ("image encoding", "5 queries")]
    assert all(float(c[-1]) > 0 for c in shares)

    empty = run("bench", "--checkpoint", str(tiny_checkpoint), "--images", str(tmp_path / "nothing"))
    assert empty.returncode == 1 and "no .jpg/.png photos" in empty.stderr


def test_peak_memory_is_measured_in_a_fresh_process(tiny_checkpoint, tiny_predictor):
    """The bench's memory row: a child that loads one path, encodes and answers 15 queries. Its peak
    holds torch, the model's weights and one encoding's input, in MiB (not KiB or bytes)."""
    from threedoi_ros.inference.benchmark import peak_memory_of_path

    mib = peak_memory_of_path(tiny_checkpoint, "fp32", PHOTO, "cpu")
    weights = sum(p.numel() * p.element_size() for p in tiny_predictor.net.parameters()) / 2**20
    image_input = 3 * 1024 * 1024 * 4 / 2**20
    assert max(200.0, weights + image_input) < mib < 4096


def _first_cells(text: str) -> list[str]:
    """The first cell of every row of the Markdown tables in `text`, headers included."""
    return [line.split("|")[1].strip() for line in text.splitlines() if line.startswith("| ")]


@pytest.mark.slow
def test_bench_emulating_an_avx2_cpu_times_the_exact_path_against_every_floor(tmp_path, tiny_checkpoint):
    """With the instruction set capped to AVX2 (in a fresh process: torch reads the caps at import),
    auto picks the exact path and no low-precision candidate is timed (its products run in
    reference code there); the floors still show every precision's product rate."""
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / PHOTO.name).write_bytes(PHOTO.read_bytes())
    args = ["--images", str(photos), "--repeats", "1", "--points", "1", "--skip-memory", "--emulate", "avx2"]
    proc = run("bench", "--checkpoint", str(tiny_checkpoint), *args)
    assert proc.returncode == 0, proc.stderr
    caps = "ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2"
    assert f"instruction-set caps: {caps}" in proc.stdout
    assert "probe: torch ISA AVX2" in proc.stdout and "auto picks: fp32 (no native bf16" in proc.stdout
    assert "no fast column: bf16 and fp16 products have no native unit here" in proc.stdout
    assert "best floor: fp32 products" in proc.stdout and "fast/exact" not in proc.stdout
    assert _first_cells(proc.stdout.split("floors: ")[1])[1:] == ["fp32", "bf16", "fp16"]
