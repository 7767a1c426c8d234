"""The node's bookkeeping, without a ROS graph: frames by stamp, waiting queries, the worker."""

from __future__ import annotations

import threading
import time

import numpy as np

from nodes.frames import Frame, PendingQueries, PendingQuery, StampCache
from nodes.stats import NodeStats
from nodes.worker import InferenceWorker, Job


def test_stamp_cache_matches_exactly_or_within_tolerance_and_forgets_the_oldest():
    cache: StampCache[str] = StampCache(3)
    for sec in (1, 2, 3, 4):
        cache.add((sec, 0), f"frame {sec}")
    assert cache.find((1, 0), 0.0) is None  # evicted
    assert cache.find((3, 0), 0.0) == "frame 3" and cache.latest() == "frame 4"
    assert cache.find((3, 4_000_000), 0.0) is None
    assert cache.find((3, 4_000_000), 0.005) == "frame 3"
    assert cache.find((3, 600_000_000), 0.5) == "frame 4"  # the nearest one
    cache.add((2, 0), "again")
    assert cache.latest() == "again"


def test_pending_queries_match_frames_and_expire():
    pending = PendingQueries(2)
    q1 = PendingQuery(np.zeros((1, 2)), (5, 0), deadline=10.0, received=0.0)
    q2 = PendingQuery(np.ones((1, 2)), (6, 0), deadline=20.0, received=0.0)
    assert pending.add(q1) is None and pending.add(q2) is None
    dropped = pending.add(PendingQuery(np.ones((1, 2)), (7, 0), deadline=30.0, received=0.0))
    assert dropped is q1 and len(pending) == 2
    assert pending.take_matching((6, 0), 0.0) == [q2] and len(pending) == 1
    assert pending.take_expired(25.0) == [] and len(pending.take_expired(31.0)) == 1


def _frame(sec: int) -> Frame:
    return Frame(header=None, rgb=np.zeros((2, 2, 3), np.uint8), stamp=(sec, 0))


def test_worker_keeps_the_newest_frame_queues_queries_and_survives_errors():
    release = threading.Event()
    done: list[Job] = []
    errors: list[BaseException] = []

    def process(job: Job) -> None:
        if job.frame.stamp == (99, 0):
            raise RuntimeError("boom")
        release.wait(10)
        done.append(job)

    worker = InferenceWorker(process, lambda job, exc: errors.append(exc), max_queries=2)
    try:
        worker.submit(Job(_frame(1), np.zeros((1, 2)), tracking=True, received=0.0))
        time.sleep(0.2)  # frame 1 is now being processed and blocks
        for sec in (2, 3, 4):
            worker.submit(Job(_frame(sec), np.zeros((1, 2)), tracking=True, received=0.0))
        for sec in (10, 11, 12):
            worker.submit(Job(_frame(sec), np.zeros((1, 2)), tracking=False, received=0.0))
        assert worker.counters.frames_dropped == 2 and worker.counters.queries_dropped == 1
        worker.submit(Job(_frame(99), np.zeros((1, 2)), tracking=False, received=0.0))
        release.set()
        deadline = time.monotonic() + 10
        while (len(done) < 3 or worker.pending()) and time.monotonic() < deadline:
            time.sleep(0.02)
        # frame 1, then the waiting queries (10 and 11 pushed out; 99 fails), then the newest frame
        assert [j.frame.stamp[0] for j in done] == [1, 12, 4]
        assert worker.counters.queries_dropped == 2
        assert len(errors) == 1 and worker.counters.jobs_failed == 1
        worker.submit(Job(_frame(5), np.zeros((1, 2)), tracking=True, received=0.0))
        deadline = time.monotonic() + 10
        while len(done) < 4 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert done[-1].frame.stamp == (5, 0)  # still serving after the failure
    finally:
        worker.stop()


def test_latency_percentiles():
    stats = NodeStats()
    assert stats.latency_percentiles() == (None, None)
    for v in range(1, 101):
        stats.record_latency(v / 100)
    p50, p95 = stats.latency_percentiles()
    assert abs(p50 - 0.505) < 1e-9 and abs(p95 - 0.9505) < 1e-9


def test_worker_serves_requests_first_and_hands_back_what_it_drops():
    release = threading.Event()
    done: list[int] = []
    dropped: list[int] = []

    def process(job: Job) -> None:
        release.wait(10)
        done.append(job.frame.stamp[0])

    worker = InferenceWorker(
        process, lambda job, exc: None, max_queries=1, on_dropped=lambda job: dropped.append(job.frame.stamp[0])
    )
    worker.submit(Job(_frame(1), np.zeros((1, 2)), tracking=False, received=0.0))
    deadline = time.monotonic() + 10
    while not worker.busy and time.monotonic() < deadline:
        time.sleep(0.01)
    assert worker.busy  # job 1 is being processed and blocks
    worker.submit(Job(_frame(2), np.zeros((1, 2)), tracking=False, received=0.0))
    worker.submit(Job(_frame(3), np.zeros((1, 2)), tracking=False, received=0.0))  # pushes 2 out
    worker.submit(Job(_frame(4), np.zeros((1, 2)), tracking=True, received=0.0))
    worker.submit(Job(_frame(5), np.zeros((1, 2)), tracking=True, received=0.0))  # replaces 4
    worker.submit(Job(_frame(6), np.zeros((1, 2)), tracking=False, received=0.0, request="a service call"))
    assert dropped == [2, 4]
    release.set()
    deadline = time.monotonic() + 10
    while len(done) < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert done == [1, 6, 3, 5]  # the request overtakes the waiting query and frame

    release.clear()
    worker.submit(Job(_frame(7), np.zeros((1, 2)), tracking=False, received=0.0))
    while not worker.busy and time.monotonic() < deadline:
        time.sleep(0.01)
    worker.submit(Job(_frame(8), np.zeros((1, 2)), tracking=False, received=0.0, request="waiting"))
    started = time.monotonic()
    assert worker.stop(timeout=30, keep_waiting=lambda: False) is False  # job 7 still running: not waited for
    assert time.monotonic() - started < 5 and dropped == [2, 4, 8]
    worker.submit(Job(_frame(9), np.zeros((1, 2)), tracking=False, received=0.0))
    assert dropped == [2, 4, 8, 9]  # a stopped worker takes nothing
    release.set()
    assert worker.stop(timeout=10) is True and done[-1] == 7
