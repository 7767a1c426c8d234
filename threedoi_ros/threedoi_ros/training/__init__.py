"""Training and fine-tuning 3DOI as the authors do (docs/training.md): their sample, every loss
term, the loop with its three modes (full, decoders on cached embeddings, heads on cached tokens),
checkpoints the predictor loads unchanged, and multi-process training. Pure core: no ROS."""

from .losses import LossWeights, loss_terms
from .sample import TrainingSet, collate

__all__ = ["LossWeights", "TrainingSet", "collate", "loss_terms"]
