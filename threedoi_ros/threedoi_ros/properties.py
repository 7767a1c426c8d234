"""The four classification heads: their classes, and a decoded answer with its probabilities."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Class names in the index order of each head's logits (MODEL.md, "Decoding the heads").
MOVABLE = ("one_hand", "two_hands", "fixture")
RIGID = ("no", "yes")
ARTICULATION = ("freeform", "rotation", "translation")
ACTION = ("free", "pull", "push")

HEADS: dict[str, tuple[str, ...]] = {
    "movable": MOVABLE,
    "rigid": RIGID,
    "articulation": ARTICULATION,
    "action": ACTION,
}


def softmax(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return shifted / shifted.sum(axis=-1, keepdims=True)


@dataclass(frozen=True)
class Classification:
    """One head's answer for one query: the argmax class and the softmax over all classes."""

    classes: tuple[str, ...]
    logits: np.ndarray  # (k,) float32

    @property
    def index(self) -> int:
        return int(np.argmax(self.logits))

    @property
    def label(self) -> str:
        return self.classes[self.index]

    @property
    def probs(self) -> dict[str, float]:
        return dict(zip(self.classes, softmax(self.logits.astype(np.float64)).tolist()))

    def to_json(self) -> dict:
        return {"label": self.label, "probs": self.probs}
