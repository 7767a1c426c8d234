"""The outputs' way to the host: packed into one copy (what `predict` does on a GPU) or tensor by
tensor (on the CPU). The packing is device-independent code, so it is tested here on the CPU."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from threedoi_ros.inference import predictor as predictor_module
from threedoi_ros.inference.postprocess import boxes_from_masks
from threedoi_ros.inference.transfer import to_host


def _tensors() -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    logits = torch.randn(3, 96, 128)
    return {
        "mask": logits > 0,  # bool, 1 byte
        "crop": logits[:, :70],  # a strided view, as the model-frame crop is
        "half": torch.randn(3, 5).half(),
        "index": torch.arange(7),  # int64
        "scalar": torch.tensor(2.5),
        "empty": torch.empty(0, 4),
    }


def test_packed_copy_gives_each_tensor_back_with_its_dtype_and_shape():
    tensors = _tensors()
    packed, single = to_host(tensors, pack=True), to_host(tensors, pack=False)
    assert packed.keys() == tensors.keys()
    for name, t in tensors.items():
        assert packed[name].dtype == single[name].dtype and packed[name].shape == tuple(t.shape), name
        np.testing.assert_array_equal(packed[name], single[name])
    # One host buffer: the arrays with any bytes lie side by side, each at a multiple of 64 bytes.
    filled = [a for a in packed.values() if a.size]
    start = min(a.ctypes.data for a in filled)
    span = max(a.ctypes.data + a.nbytes for a in filled) - start
    assert span <= sum(-(-a.nbytes // 64) * 64 for a in filled)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (scripts/cuda_check runs this on a GPU)")
def test_packed_copy_from_a_gpu_lands_in_page_locked_memory():
    tensors = {name: t.cuda() for name, t in _tensors().items()}
    packed = to_host(tensors, pack=True, pinned=True)
    for name, t in _tensors().items():
        np.testing.assert_array_equal(packed[name], t.numpy(), err_msg=name)


def test_packed_arrays_are_fresh_per_call():
    tensors = {"x": torch.zeros(4)}
    first = to_host(tensors, pack=True)["x"]
    tensors["x"] += 1
    assert first.sum() == 0 and to_host(tensors, pack=True)["x"].sum() == 4


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_predict_through_the_gpus_single_copy_gives_the_same_answers(monkeypatch, tiny_checkpoint, photos, precision):
    """`predict` on a GPU computes every map on the device and copies them in one transfer; on the
    CPU the same maps are viewed in place. Forced to pack here, the answers are bit for bit the same."""
    predictor = predictor_module.Predictor.from_checkpoint(tiny_checkpoint, precision=precision)
    rgb = next(iter(photos.values()))
    points = [[1, 1], [rgb.shape[1] / 2, rgb.shape[0] / 2], [rgb.shape[1] - 2, rgb.shape[0] - 3]]
    viewed = predictor.predict_image(rgb, points)
    monkeypatch.setattr(predictor_module, "to_host", functools.partial(to_host, pack=True))
    packed = predictor.predict(points)
    for a, b in zip(viewed, packed):
        for field in ("mask", "mask_logits", "model_mask", "box", "box_normalized", "affordance"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        np.testing.assert_array_equal(a.axis.segment, b.axis.segment)
        assert a.affordance_peak == b.affordance_peak and a.movable.index == b.movable.index


def test_boxes_of_masks_are_tight_and_an_empty_mask_gives_the_whole_frame():
    masks = torch.zeros(3, 768, 1024, dtype=torch.bool)
    masks[0, 100:201, 300:513] = True
    masks[1, 767, 0] = True
    boxes = boxes_from_masks(masks).numpy()
    np.testing.assert_allclose(boxes[0], [300 / 1024, 100 / 768, 512 / 1024, 200 / 768], rtol=1e-6)
    np.testing.assert_allclose(boxes[1], [0, 767 / 768, 0, 767 / 768], rtol=1e-6)
    np.testing.assert_allclose(boxes[2], [0, 0, 1023 / 1024, 767 / 768], rtol=1e-6)
    assert boxes.dtype == np.float32
