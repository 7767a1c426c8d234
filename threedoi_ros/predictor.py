"""The Python API: encode an image once, then answer any number of query points on it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from .affordance import cell_to_pixel, peak_cell
from .axis import decode_axis
from .checkpoint import CheckpointError, load_network
from .files import sha256_file
from .network.config import AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH, CONFIGS, MODEL_HEIGHT, MODEL_WIDTH
from .network.model import ThreeDOINet
from .postprocess import box_from_mask, low_res_to_model_frame, resize_maps
from .preprocess import image_to_input, points_to_model, validate_image, validate_points
from .properties import ACTION, ARTICULATION, MOVABLE, RIGID, Classification
from .results import AxisPrediction, QueryResult

DEVICES = ("cpu", "cuda", "auto")
PRECISIONS = ("fp32",)


def resolve_device(device: str) -> torch.device:
    if device not in DEVICES:
        raise ValueError(f"device: expected one of {', '.join(DEVICES)}, got {device!r}")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device: 'cuda' requested but torch sees no CUDA device")
    return torch.device(device)


def resolve_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


class Predictor:
    """3DOI inference on one image at a time.

    `set_image` runs the image encoder and the depth decoder; `predict` runs only the prompt
    encoder and the mask/affordance decoders, so many clicks on one image cost one encoding.
    """

    def __init__(self, net: ThreeDOINet, device: str = "cpu", precision: str = "fp32", checkpoint_sha256: str | None = None) -> None:
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision)
        self.net = net.to(self.device).eval()
        self.checkpoint_sha256 = checkpoint_sha256
        self._embedding: torch.Tensor | None = None
        self._depth: np.ndarray | None = None
        self._image_size: tuple[int, int] | None = None

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str = "cpu", precision: str = "fp32", config: str | None = None) -> Predictor:
        """Load the authors' checkpoint (or a bare state dict, or .safetensors) strictly.

        Raises CheckpointError (a ValueError) with a one-line reason for any unusable file.
        """
        if config is not None and config not in CONFIGS:
            raise ValueError(f"config: expected one of {', '.join(CONFIGS)}, got {config!r}")
        net = load_network(path, CONFIGS[config] if config else None)
        return cls(net, device=device, precision=precision, checkpoint_sha256=sha256_file(Path(path)))

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the current image."""
        if self._image_size is None:
            raise RuntimeError("no image: call set_image first")
        return self._image_size

    @property
    def depth(self) -> np.ndarray:
        """(768, 1024) float32 raw relative depth of the current image in the model frame (unclamped)."""
        if self._depth is None:
            raise RuntimeError("no image: call set_image first")
        return self._depth

    def depth_at_input_resolution(self) -> np.ndarray:
        """(H, W) float32 raw relative depth resized (bilinear) to the current image."""
        return resize_maps(self.depth[None], self.image_size)[0]

    @torch.inference_mode()
    def set_image(self, rgb: np.ndarray) -> None:
        """Encode an HxWx3 uint8 RGB image of any size and compute its depth."""
        rgb = validate_image(rgb)
        embedding = self.net.encode(image_to_input(rgb, self.device))
        depth = low_res_to_model_frame(self.net.decode_depth(embedding), (MODEL_HEIGHT, MODEL_WIDTH))
        self._embedding = embedding
        self._depth = depth[0].float().cpu().numpy()
        self._image_size = (rgb.shape[0], rgb.shape[1])

    @torch.inference_mode()
    def predict(self, points: object) -> list[QueryResult]:
        """Answer query points (N, 2) given in pixels (x, y) of the current image, in order."""
        if self._embedding is None:
            raise RuntimeError("no image: call set_image first")
        size = self.image_size
        pts = validate_points(points, size)
        model_pts = points_to_model(pts, size)
        out = self.net.decode_queries(self._embedding, torch.from_numpy(model_pts).to(self.device, torch.float32))

        model_logits = low_res_to_model_frame(out.mask_logits, (MODEL_HEIGHT, MODEL_WIDTH)).float().cpu().numpy()
        affordance = low_res_to_model_frame(out.affordance_logits, (AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH))
        affordance = torch.sigmoid(affordance).float().cpu().numpy()
        heads = {name: getattr(out, name).float().cpu().numpy() for name in ("movable", "rigid", "articulation", "action", "axis")}

        model_masks = model_logits > 0
        boxes_norm = np.stack([box_from_mask(m) for m in model_masks])
        centers = np.stack([(boxes_norm[:, 0] + boxes_norm[:, 2]) / 2, (boxes_norm[:, 1] + boxes_norm[:, 3]) / 2], axis=1)
        segments_norm = decode_axis(heads["axis"], centers)
        input_logits = resize_maps(model_logits, size)
        scale = np.array([size[1], size[0], size[1], size[0]], dtype=np.float64)

        results = []
        for i in range(len(pts)):
            peak = cell_to_pixel(peak_cell(affordance[i]), (AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH), size)
            results.append(
                QueryResult(
                    point=(float(pts[i, 0]), float(pts[i, 1])),
                    model_point=(int(model_pts[i, 0]), int(model_pts[i, 1])),
                    movable=Classification(MOVABLE, heads["movable"][i]),
                    rigid=Classification(RIGID, heads["rigid"][i]),
                    articulation=Classification(ARTICULATION, heads["articulation"][i]),
                    action=Classification(ACTION, heads["action"][i]),
                    mask=input_logits[i] > 0,
                    mask_logits=input_logits[i],
                    model_mask=model_masks[i],
                    box=(boxes_norm[i] * scale).astype(np.float32),
                    box_normalized=boxes_norm[i],
                    axis=AxisPrediction(
                        params=heads["axis"][i],
                        segment_normalized=segments_norm[i].astype(np.float32),
                        segment=(segments_norm[i] * scale).astype(np.float32),
                    ),
                    affordance=affordance[i],
                    affordance_peak=peak,
                )
            )
        return results

    def predict_image(self, rgb: np.ndarray, points: object) -> list[QueryResult]:
        """`set_image` then `predict`."""
        self.set_image(rgb)
        return self.predict(points)


__all__ = ["Predictor", "CheckpointError", "resolve_device"]
