"""The Python API: encode an image once, then answer any number of query points on it."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..checkpoint import CheckpointError, is_synthetic, load_network, synthetic_config, synthetic_network
from ..heads import (
    ACTION,
    ARTICULATION,
    MOVABLE,
    RIGID,
    Classification,
    box_centers,
    cell_to_pixel,
    decode_axis_head,
    peak_cell,
)
from ..io.files import sha256_file
from ..network.config import AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH, CONFIGS, MODEL_HEIGHT, MODEL_WIDTH
from ..network.model import ImageContext, QueryOutputs, ThreeDOINet
from .postprocess import boxes_from_masks, low_res_to_model_frame, resize_maps, resize_tensor_maps
from .preprocess import DEFAULT_LIMITS, InputLimits, image_to_input, points_to_model, validate_image, validate_points
from .results import AxisPrediction, QueryResult
from .runtime import Runtime, configure
from .transfer import to_host

# The decoders' outputs that `predict` reads besides the maps (`QueryOutputs`).
HEAD_OUTPUTS = ("movable", "rigid", "articulation", "action", "axis")


@dataclass(frozen=True)
class StageTimes:
    """Wall seconds of the last `set_image` (encode: encoder + depth) and `predict` (decode: the
    decoders, on the network's device the maps at the model frame's and the input's resolution and
    the boxes, and the copy to the host; postprocess: axes, affordance peaks, the results)."""

    encode: float = 0.0
    decode: float = 0.0
    postprocess: float = 0.0
    queries: int = 0


class Predictor:
    """3DOI inference on one image at a time.

    `set_image` runs the image encoder and the depth decoder; `predict` runs only the prompt
    encoder and the mask/affordance decoders, so many clicks on one image cost one encoding.
    """

    def __init__(
        self,
        net: ThreeDOINet,
        runtime: Runtime,
        checkpoint_sha256: str | None = None,
        limits: InputLimits = DEFAULT_LIMITS,
    ) -> None:
        self.runtime = runtime
        self.limits = limits  # what one set_image / predict may ask; a caller may set its own
        self.net = net.to(self.device).eval().requires_grad_(False)
        if self.runtime.dtype != torch.float32:
            self.net.use_fast_path(self.runtime.dtype)
        self.checkpoint_sha256 = checkpoint_sha256
        self._context: ImageContext | None = None
        self._depth: np.ndarray | None = None
        self._image_size: tuple[int, int] | None = None
        self.timings = StageTimes()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike,
        device: str = "cpu",
        precision: str = "auto",
        config: str | None = None,
        threads: int | None = None,
    ) -> Predictor:
        """Load the authors' checkpoint (or a bare state dict, or .safetensors) strictly.

        precision: "auto" (default) runs the fast path where the hardware has it (bf16 where the
        CPU's bf16 products are native and measure faster than fp32's, `runtime.resolve_precision`;
        bf16 or fp16 on CUDA), else fp32; "fp32" is the exact path. Raises CheckpointError (a ValueError) with a
        one-line reason for any unusable file.
        """
        if config is not None and config not in CONFIGS:
            raise ValueError(f"config: expected one of {', '.join(CONFIGS)}, got {config!r}")
        runtime = configure(device, precision, threads)  # checks the options before the slow load
        net = load_network(path, CONFIGS[config] if config else None)
        return cls(net, runtime, checkpoint_sha256=sha256_file(Path(path)))

    @classmethod
    def open(cls, spec: str, device: str = "cpu", precision: str = "auto", threads: int | None = None) -> Predictor:
        """A checkpoint path, or `synthetic:<vit_b|tiny>[:seed]` to ask for synthetic test weights
        by name (for tests and demos; the answers are meaningless). Nothing else falls back to them."""
        if not is_synthetic(spec):
            return cls.from_checkpoint(Path(spec).expanduser(), device=device, precision=precision, threads=threads)
        synthetic_config(spec)  # a bad name fails before the runtime is set up
        runtime = configure(device, precision, threads)
        return cls(synthetic_network(spec), runtime, checkpoint_sha256=None)

    @property
    def device(self) -> torch.device:
        return self.runtime.device

    @property
    def precision(self) -> str:
        """The arithmetic that runs: "fp32" (exact) or "bf16"/"fp16" (fast)."""
        return self.runtime.precision

    def describe(self) -> str:
        """What runs, for logs: device, precision, exact or fast path and why, threads, and the
        image encoder's attention back-ends."""
        text = f"{self.runtime.describe()}, attention: {self.net.image_encoder.attention_backends()}"
        note = self.runtime.kernel_note()
        return f"{text} ({note})" if note else text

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
        rgb = validate_image(rgb, limits=self.limits)
        start = time.perf_counter()
        self._set_context(
            self.net.encode(image_to_input(rgb, self.device), content_rows=MODEL_HEIGHT), (rgb.shape[0], rgb.shape[1])
        )
        self.timings = replace(self.timings, encode=time.perf_counter() - start)

    @torch.inference_mode()
    def set_embedding(self, embedding: torch.Tensor, image_size: tuple[int, int]) -> None:
        """Take an image whose encoder output (1, 256, 64, 64) is already known (training caches it
        with this predictor's encoder), of (height, width) pixels, and compute its depth: `predict`
        then answers as after `set_image` on that image."""
        config = self.net.encoder_config
        expected = (1, config.out_chans, config.grid_size, config.grid_size)
        if tuple(embedding.shape) != expected:
            raise ValueError(f"embedding: expected shape {expected}, got {tuple(embedding.shape)}")
        self._set_context(self.net.context(embedding.to(self.device, torch.float32)), image_size)

    def _set_context(self, context: ImageContext, image_size: tuple[int, int]) -> None:
        depth = low_res_to_model_frame(self.net.decode_depth(context), (MODEL_HEIGHT, MODEL_WIDTH))
        self._context = context
        self._depth = depth[0].float().cpu().numpy()
        self._image_size = (int(image_size[0]), int(image_size[1]))

    @torch.inference_mode()
    def predict(self, points: object) -> list[QueryResult]:
        """Answer query points (N, 2) given in pixels (x, y) of the current image, in order."""
        if self._context is None:
            raise RuntimeError("no image: call set_image first")
        size = self.image_size
        pts = validate_points(points, size, limits=self.limits)
        model_pts = points_to_model(pts, size)
        start = time.perf_counter()
        out = self.net.decode_queries(self._context, torch.from_numpy(model_pts).to(self.device, torch.float32))
        on_gpu = self.device.type == "cuda"
        arrays = to_host(self._answer_maps(out, size), pack=on_gpu, pinned=on_gpu)
        decoded = time.perf_counter()
        results = self._results(pts, model_pts, arrays)
        self.timings = replace(
            self.timings, decode=decoded - start, postprocess=time.perf_counter() - decoded, queries=len(pts)
        )
        return results

    @staticmethod
    def _answer_maps(out: QueryOutputs, size: tuple[int, int]) -> dict[str, torch.Tensor]:
        """The decoders' outputs -> what `_results` reads, computed on their device: the masks in
        the model frame, the mask logits at the input's `size`, the masks' normalised boxes, the
        affordance probabilities and the heads' outputs, all float32 or bool."""
        model_logits = low_res_to_model_frame(out.mask_logits, (MODEL_HEIGHT, MODEL_WIDTH))
        affordance = low_res_to_model_frame(out.affordance_logits, (AFFORDANCE_HEIGHT, AFFORDANCE_WIDTH))
        model_mask = model_logits > 0
        maps = {
            "model_mask": model_mask,
            "mask_logits": resize_tensor_maps(model_logits, size),
            "box_normalized": boxes_from_masks(model_mask),
            "affordance": torch.sigmoid(affordance),
        }
        return maps | {name: getattr(out, name).float() for name in HEAD_OUTPUTS}

    def _results(self, pts: np.ndarray, model_pts: np.ndarray, arrays: dict[str, np.ndarray]) -> list[QueryResult]:
        """`_answer_maps` on the host -> one QueryResult per query, in the input's pixels."""
        size = self.image_size
        heads, affordance, input_logits = arrays, arrays["affordance"], arrays["mask_logits"]
        model_masks, boxes_norm = arrays["model_mask"], arrays["box_normalized"]
        segments_norm = decode_axis_head(heads["axis"], box_centers(boxes_norm))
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


__all__ = ["Predictor", "CheckpointError"]
