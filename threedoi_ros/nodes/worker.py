"""Inference off the executor thread, with bounded waiting work.

Queries (someone asked) wait in a short FIFO; frames answered only because tracking is on share
one slot where the newest frame replaces the one waiting, so a slow model never builds a backlog:
the replaced frames are dropped and counted.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .frames import Frame


@dataclass(frozen=True)
class Job:
    frame: Frame
    points: np.ndarray  # (N, 2) pixels
    tracking: bool  # True: a frame answered for the active query set; False: a query
    received: float  # monotonic time the triggering message arrived (frame or query)


@dataclass
class Counters:
    frames_dropped: int = 0
    queries_dropped: int = 0
    jobs_failed: int = 0


class InferenceWorker:
    """One thread that runs `process(job)` for each job, queries first, newest frame next."""

    def __init__(self, process: Callable[[Job], None], on_error: Callable[[Job, BaseException], None], max_queries: int) -> None:
        self._process = process
        self._on_error = on_error
        self._queries: deque[Job] = deque()
        self._max_queries = max_queries
        self._frame: Job | None = None
        self._cond = threading.Condition()
        self._stopping = False
        self.counters = Counters()
        self._thread = threading.Thread(target=self._run, name="threedoi-inference", daemon=True)
        self._thread.start()

    def submit(self, job: Job) -> None:
        with self._cond:
            if job.tracking:
                if self._frame is not None:
                    self.counters.frames_dropped += 1
                self._frame = job
            else:
                self._queries.append(job)
                if len(self._queries) > self._max_queries:
                    self._queries.popleft()
                    self.counters.queries_dropped += 1
            self._cond.notify()

    def pending(self) -> int:
        with self._cond:
            return len(self._queries) + (self._frame is not None)

    def stop(self, timeout: float = 30.0) -> None:
        """Finish the job in progress, drop the waiting ones, end the thread."""
        with self._cond:
            self._stopping = True
            self._queries.clear()
            self._frame = None
            self._cond.notify()
        self._thread.join(timeout)

    def _next(self) -> Job | None:
        with self._cond:
            while not self._stopping and not self._queries and self._frame is None:
                self._cond.wait()
            if self._stopping:
                return None
            if self._queries:
                return self._queries.popleft()
            job, self._frame = self._frame, None
            return job

    def _run(self) -> None:
        while (job := self._next()) is not None:
            try:
                self._process(job)
            except Exception as exc:  # a bad job must not end the thread: log it and serve the next
                self.counters.jobs_failed += 1
                self._on_error(job, exc)
