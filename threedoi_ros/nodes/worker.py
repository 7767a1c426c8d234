"""Inference off the executor thread, with bounded waiting work.

Service requests (someone waits for the reply) come first, then queries (someone asked) in a
short FIFO; frames answered only because tracking is on share one slot where the newest frame
replaces the one waiting, so a slow model never builds a backlog: the replaced frames are dropped
and counted. A job that leaves the queue without being run (pushed out, or the worker stopped)
is handed to `on_dropped`, so whoever waits for it (a service call) hears about it.

Locking: the worker's condition is a leaf lock; `process`, `on_error` and `on_dropped` are always
called without it held.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .frames import Frame


@dataclass(frozen=True)
class Job:
    """One answer to compute.

    `request` is set for a service call: it carries what the call brought (camera intrinsics,
    depth) and how to reply; topic jobs leave it None and take those from the node's caches.
    """

    frame: Frame
    points: np.ndarray  # (N, 2) pixels
    tracking: bool  # True: a frame answered for the active query set; False: a query
    received: float  # monotonic time the triggering message arrived (frame, query or request)
    request: Any = None


@dataclass
class Counters:
    frames_dropped: int = 0
    queries_dropped: int = 0
    jobs_failed: int = 0


class InferenceWorker:
    """One thread that runs `process(job)` for each job: requests first, queries next, newest frame last."""

    def __init__(
        self,
        process: Callable[[Job], None],
        on_error: Callable[[Job, BaseException], None],
        max_queries: int,
        on_dropped: Callable[[Job], None] = lambda job: None,
    ) -> None:
        self._process = process
        self._on_error = on_error
        self._on_dropped = on_dropped
        self._requests: deque[Job] = deque()
        self._queries: deque[Job] = deque()
        self._max_queries = max_queries
        self._frame: Job | None = None
        self._cond = threading.Condition()
        self._stopping = False
        self._busy = False
        self.counters = Counters()
        self._thread = threading.Thread(target=self._run, name="threedoi-inference", daemon=True)
        self._thread.start()

    def submit(self, job: Job) -> None:
        """Queue a job; never blocks. A full query queue drops its oldest, a frame replaces the
        waiting frame; after stop() every job is dropped at once."""
        dropped: Job | None = None
        with self._cond:
            if self._stopping:
                dropped = job
            elif job.request is not None:
                self._requests.append(job)
            elif job.tracking:
                if self._frame is not None:
                    self.counters.frames_dropped += 1
                    dropped = self._frame
                self._frame = job
            else:
                self._queries.append(job)
                if len(self._queries) > self._max_queries:
                    dropped = self._queries.popleft()
                    self.counters.queries_dropped += 1
            self._cond.notify()
        if dropped is not None:
            self._on_dropped(dropped)

    def pending(self) -> int:
        with self._cond:
            return len(self._requests) + len(self._queries) + (self._frame is not None)

    @property
    def busy(self) -> bool:
        """A job is being processed right now."""
        with self._cond:
            return self._busy

    def stop(self, timeout: float = 30.0, keep_waiting: Callable[[], bool] = lambda: True) -> bool:
        """Drop the waiting jobs and end the thread once the job in progress (if any) is done.

        Waits at most `timeout` seconds, and no longer than `keep_waiting()` stays true (checked
        every 0.1 s: a process being shut down by a signal does not wait for a long inference).
        Returns True if the thread has ended; otherwise it ends by itself after its job.
        """
        with self._cond:
            self._stopping = True
            dropped = [*self._requests, *self._queries, *([self._frame] if self._frame is not None else [])]
            self._requests.clear()
            self._queries.clear()
            self._frame = None
            self._cond.notify()
        for job in dropped:
            self._on_dropped(job)
        deadline = time.monotonic() + timeout
        while self._thread.is_alive() and time.monotonic() < deadline and keep_waiting():
            self._thread.join(min(0.1, max(0.0, deadline - time.monotonic())))
        return not self._thread.is_alive()

    def _next(self) -> Job | None:
        with self._cond:
            self._busy = False
            while not self._stopping and not self._requests and not self._queries and self._frame is None:
                self._cond.wait()
            if self._stopping:
                return None
            self._busy = True
            if self._requests:
                return self._requests.popleft()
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
