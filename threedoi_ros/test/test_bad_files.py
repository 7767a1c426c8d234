"""Files of any content where a checkpoint, an annotation file, an image, a depth image or a bag is
expected: random bytes, text, a zip of something else, a valid file truncated at every few bytes.
Each gets the package's own error, one line naming the file; never another exception type."""

from __future__ import annotations

import io
import pickle
import shutil
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bags.bagfile import BagError
from bags.inputs import frame_pixels, read_input_bag
from bags.pack import pack_split
from threedoi_ros.checkpoint import CheckpointError, read_state_dict
from threedoi_ros.dataset.layout import annotation_path, load_split
from threedoi_ros.io.images import ImageFileError, read_depth_file, read_rgb

from bag_helpers import demo_root
from conftest import PHOTOS, predict_with_checkpoint


def _torch_bytes(obj: object) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _zip_of_something_else() -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        z.writestr("notes/readme.txt", "not a checkpoint")
    return buffer.getvalue()


def _corpus(valid: bytes, cuts: int = 40) -> Iterator[tuple[str, bytes]]:
    """The bad contents for a file whose valid form is `valid`."""
    rng = np.random.default_rng(0)
    yield "empty", b""
    yield "text", b"hello world\n"
    yield "random bytes", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    yield "a zip of something else", _zip_of_something_else()
    yield "a pickle naming code", pickle.dumps(exec)
    step = max(1, len(valid) // cuts)
    for end in sorted({*range(1, min(len(valid), 64), 7), *range(64, len(valid), step)}):
        yield f"truncated at {end} of {len(valid)} bytes", valid[:end]


def _each_bad_file(tmp_path: Path, name: str, valid: bytes) -> Iterator[tuple[str, Path]]:
    path = tmp_path / name
    for label, data in _corpus(valid):
        path.write_bytes(data)
        yield label, path


def _one_line_naming(error: BaseException, path: Path) -> None:
    text = str(error)
    assert "\n" not in text and str(path) in text, text


def _check(reader: Callable[[Path], object], expected: type[Exception], tmp_path: Path, name: str, valid: bytes) -> int:
    count = 0
    for label, path in _each_bad_file(tmp_path, name, valid):
        try:
            reader(path)
        except expected as exc:
            _one_line_naming(exc, path)
        else:
            raise AssertionError(f"{label}: accepted")
        count += 1
    return count


def test_bad_checkpoints_are_refused_in_one_line_naming_the_file(tmp_path):
    state = {"image_encoder.pos_embed": torch.zeros(1, 4, 4, 8), "depth_query.weight": torch.ones(2, 3)}
    valid = _torch_bytes({"model": state})
    assert _check(read_state_dict, CheckpointError, tmp_path, "notes.pth", valid) > 40


def test_a_text_file_given_as_checkpoint_is_one_line_on_the_command_line(tmp_path):
    notes = tmp_path / "notes.pth"
    notes.write_text("hello world")
    done = predict_with_checkpoint(notes, tmp_path / "out")
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert (
        line == f"threedoi predict: error: {notes}: not a loadable checkpoint: not a file written by torch.save "
        "(neither its zip archive nor its legacy format)"
    )


def test_bad_annotation_files_are_refused_in_one_line_naming_the_file(tmp_path):
    path = annotation_path(tmp_path, "3doi_v1", "test")
    path.parent.mkdir(parents=True)
    valid = _torch_bytes([{"img_name": "a.jpg", "instances": [{"keypoint": [0.5, 0.5], "movable": "fixture"}]}])
    count = 0
    for _label, data in _corpus(valid):
        path.write_bytes(data)
        with pytest.raises(ValueError) as caught:
            load_split(tmp_path, "3doi_v1", "test", skip_bad=True)
        _one_line_naming(caught.value, path)
        count += 1
    assert count > 40


def test_bad_depth_files_are_refused_in_one_line_naming_the_file(tmp_path):
    ok, png = cv2.imencode(".png", np.full((48, 64), 1500, np.uint16))
    assert ok
    assert _check(read_depth_file, ImageFileError, tmp_path, "depth.png", png.tobytes()) > 40
    buffer = io.BytesIO()
    np.save(buffer, np.ones((48, 64), np.float32))
    assert _check(read_depth_file, ImageFileError, tmp_path, "depth.npy", buffer.getvalue()) > 40


def test_bad_image_files_are_refused_in_one_line_naming_the_file(tmp_path):
    assert _check(read_rgb, ImageFileError, tmp_path, "photo.jpg", PHOTOS[0].read_bytes()) > 40


def _read_whole_bag(path: Path) -> None:
    inputs = read_input_bag(path)
    for _ in frame_pixels(inputs, {f.stamp for f in inputs.frames}):
        pass


def test_bad_bag_files_are_refused_in_one_line_naming_the_bag(tmp_path):
    """The bag's MCAP file, then its metadata.yaml, replaced by each bad content in turn."""
    good = pack_split(load_split(demo_root(tmp_path / "data"), "whirl", "test"), tmp_path / "good").path
    _read_whole_bag(good)
    for member in ("*.mcap", "metadata.yaml"):
        bag = tmp_path / f"bad_{member.strip('*.')}"
        shutil.copytree(good, bag)
        (target,) = bag.glob(member)
        count = 0
        for label, data in _corpus((good / target.name).read_bytes()):
            target.write_bytes(data)
            try:
                _read_whole_bag(bag)
            except BagError as exc:
                _one_line_naming(exc, bag)
            else:
                raise AssertionError(f"{target.name} {label}: accepted")
            count += 1
        assert count > 40
