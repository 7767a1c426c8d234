"""Validation: the paper's metrics (docs/metrics.md) of the weights being trained, on a split,
through the predictor and the scorer that `bag eval` uses, so the numbers mean the same."""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..evaluation.scoring import COLUMNS, ImagePrediction, Scorer
from ..inference.predictor import Predictor
from ..inference.runtime import Runtime
from ..network.model import ThreeDOINet
from .sample import TrainingSet


class Validator:
    """Scores weights on `images` with the exact (fp32) predictor on `device`.

    It keeps its own copy of the network, so scoring never touches the one being trained. With
    `embedding` (index -> (1, 256, 64, 64), the decoders and heads modes, whose encoder is frozen)
    the cached encoder outputs stand in for encoding each image again, the same values.
    """

    def __init__(
        self,
        net: ThreeDOINet,
        images: TrainingSet,
        device: torch.device,
        embedding: Callable[[int], torch.Tensor] | None = None,
    ) -> None:
        copy = ThreeDOINet(net.encoder_config)
        copy.load_state_dict(net.state_dict())
        self.predictor = Predictor(copy, Runtime(device, "fp32", torch.get_num_threads()))
        self.images, self.embedding = images, embedding

    def score(self, net: ThreeDOINet) -> dict[str, float | None]:
        """Column -> mean over the split (None where nothing has ground truth for it), `net`'s weights."""
        self.predictor.net.load_state_dict(net.state_dict())
        scorer = Scorer(self.images.dataset, gallery_size=0)
        for index, image in enumerate(self.images.images):
            rgb = image.read_rgb()
            if self.embedding is None:
                self.predictor.set_image(rgb)
            else:
                self.predictor.set_embedding(self.embedding(index), rgb.shape[:2])
            points = [inst.query_pixel(rgb.shape[:2]) for inst in image.annotation.instances]
            results = self.predictor.predict(points)
            depth = image.read_depth()
            scorer.add(
                image.annotation,
                ImagePrediction.from_query_results(results, self.predictor.depth),
                None if depth is None else depth.metres,
            )
        table = scorer.table()
        return {column: table.columns[column].mean for column in COLUMNS}
