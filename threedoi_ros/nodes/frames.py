"""Recent frames by stamp, so that a stamped query (or a depth image) finds the image it belongs to."""

from __future__ import annotations

import itertools
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

T = TypeVar("T")


def stamp_ns(key: tuple[int, int]) -> int:
    return key[0] * 1_000_000_000 + key[1]


_serial = itertools.count(1)


@dataclass(frozen=True)
class Frame:
    """A decoded colour image with the header it arrived with."""

    header: Any
    rgb: np.ndarray
    stamp: tuple[int, int]  # (sec, nanosec)
    received: float = field(default_factory=time.monotonic)  # when the message reached the node
    serial: int = field(default_factory=lambda: next(_serial))  # identifies the frame (stamps may repeat)


class StampCache(Generic[T]):
    """The last `capacity` items by stamp; lookups match exactly or within a tolerance."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: OrderedDict[tuple[int, int], T] = OrderedDict()

    def add(self, stamp: tuple[int, int], item: T) -> None:
        self._items.pop(stamp, None)
        self._items[stamp] = item
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)

    def latest(self) -> T | None:
        return next(reversed(self._items.values()), None)

    def find(self, stamp: tuple[int, int], tolerance_s: float) -> T | None:
        """The item with this stamp, else the nearest one within `tolerance_s`, else None."""
        if stamp in self._items:
            return self._items[stamp]
        if tolerance_s <= 0 or not self._items:
            return None
        target = stamp_ns(stamp)
        nearest = min(self._items, key=lambda k: abs(stamp_ns(k) - target))
        return self._items[nearest] if abs(stamp_ns(nearest) - target) <= tolerance_s * 1e9 else None


@dataclass
class PendingQuery:
    """A stamped query whose image has not arrived (yet)."""

    points: np.ndarray
    stamp: tuple[int, int]
    deadline: float  # time.monotonic() after which it is dropped
    received: float


class PendingQueries:
    """Stamped queries that arrived before their image; matched as frames come, expired on time."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._queries: list[PendingQuery] = []

    def add(self, query: PendingQuery) -> PendingQuery | None:
        """Park a query; returns the oldest one if it had to make room."""
        self._queries.append(query)
        return self._queries.pop(0) if len(self._queries) > self.capacity else None

    def take_matching(self, stamp: tuple[int, int], tolerance_s: float) -> list[PendingQuery]:
        target = stamp_ns(stamp)
        return self._take(lambda q: abs(stamp_ns(q.stamp) - target) <= max(tolerance_s, 0.0) * 1e9)

    def take_expired(self, now: float) -> list[PendingQuery]:
        return self._take(lambda q: q.deadline <= now)

    def _take(self, selected: Callable[[PendingQuery], bool]) -> list[PendingQuery]:
        taken, kept = [], []
        for q in self._queries:
            (taken if selected(q) else kept).append(q)
        self._queries = kept
        return taken

    def __len__(self) -> int:
        return len(self._queries)
