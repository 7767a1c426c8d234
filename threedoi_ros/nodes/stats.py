"""Running figures for diagnostics: counts and latency percentiles over a recent window."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

WINDOW = 200  # latencies kept for the percentiles


@dataclass
class NodeStats:
    frames_in: int = 0
    depth_in: int = 0
    camera_info_in: int = 0
    frames_processed: int = 0
    frames_unheard: int = 0  # tracked frames not answered: nobody subscribed to any output
    images_encoded: int = 0
    queries_in: int = 0
    queries_answered: int = 0
    queries_unheard: int = 0  # queries not answered: nobody subscribed to any output
    requests_in: int = 0  # ~/query service calls
    requests_answered: int = 0
    requests_refused: int = 0
    bad_messages: int = 0
    published: dict = field(default_factory=dict)  # output name -> messages published
    latencies: deque = field(default_factory=lambda: deque(maxlen=WINDOW))
    inferences: deque = field(
        default_factory=lambda: deque(maxlen=WINDOW)
    )  # seconds in the model (encoding, prediction, lifting)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            setattr(self, name, getattr(self, name) + n)

    def count_published(self, output: str) -> None:
        with self.lock:
            self.published[output] = self.published.get(output, 0) + 1

    def published_counts(self) -> dict[str, int]:
        with self.lock:
            return dict(self.published)

    def record_latency(self, seconds: float) -> None:
        with self.lock:
            self.latencies.append(seconds)

    def record_inference(self, seconds: float) -> None:
        with self.lock:
            self.inferences.append(seconds)

    def latency_percentiles(self) -> tuple[float | None, float | None]:
        """(p50, p95) seconds from input to answer over the window, None before the first answer."""
        return self._percentiles(self.latencies)

    def inference_percentiles(self) -> tuple[float | None, float | None]:
        """(p50, p95) seconds of the model's own work (encoding if needed, prediction, lifting) per answer."""
        return self._percentiles(self.inferences)

    def _percentiles(self, window: deque) -> tuple[float | None, float | None]:
        with self.lock:
            if not window:
                return None, None
            values = np.array(window)
        return float(np.percentile(values, 50)), float(np.percentile(values, 95))
