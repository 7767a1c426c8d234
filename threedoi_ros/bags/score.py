"""Scoring a recording of the node against the ground truth of the bag it answered.

Answers (~/evaluation) and frames (images, metric depth) are streamed side by side and matched by
stamp, so a whole split scores in bounded memory. Everything that makes the numbers partial
becomes one line, which marks the report incomplete: `scope` for what the user chose (a frame
limit, images left out when packing), `problems` for faults (a frame without an answer, an answer
to a different question, answers to frames the bag does not hold).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from msg_adapters.evaluation import parse_evaluation
from threedoi_ros.evaluation.report import LatencySummary
from threedoi_ros.evaluation.scoring import ImagePrediction, Scorer

from . import topics
from .bagfile import BagError, BagReader, open_bag
from .inputs import InputBag, InputFrame, Stamp, frame_pixels, stamp_text
from .replay import FrameReplay, parse_frame_replay

POINT_TOLERANCE_PX = 1e-3
LISTED = 5  # image names quoted in one problem line


@dataclass(frozen=True)
class ScoredRun:
    scorer: Scorer
    scope: tuple[str, ...]  # partial by the user's choice: a frame limit, images left out when packing
    problems: tuple[str, ...]  # partial by a fault: unanswered frames, wrong or stray answers
    latency: LatencySummary | None  # None when the recording has no replay log
    frames: int  # frames expected to be answered
    scored: int


def evaluation_topic(bag: BagReader) -> str:
    """The one ~/evaluation topic of a recording."""
    found = [
        t
        for t, info in bag.topics.items()
        if t.endswith("/" + topics.EVALUATION) and info.msgtype == "std_msgs/msg/String"
    ]
    if len(found) != 1:
        what = "no" if not found else f"{len(found)} ({', '.join(found)})"
        raise BagError(
            f"{bag.path}: {what} ~/{topics.EVALUATION} topics; the recording must hold one node's answers "
            "(publish.evaluation:=true)"
        )
    return found[0]


def replay_log(path: str | os.PathLike) -> tuple[FrameReplay, ...] | None:
    """The harness' log of the replay a recording was made by, None for a recording of another kind."""
    with open_bag(path) as bag:
        if topics.REPLAY_LOG not in bag.topics:
            return None
        entries = []
        for message in bag.messages([topics.REPLAY_LOG]):
            try:
                entries.append(parse_frame_replay(bag.decode(message).data))
            except ValueError as exc:
                raise BagError(f"{bag.path}: {topics.REPLAY_LOG}: {exc}") from None
        return tuple(entries)


Answer = tuple[list[tuple[float, float]], ImagePrediction]  # query points, prediction


def _answers(path: Path) -> Iterator[tuple[Stamp, Answer]]:
    """Every ~/evaluation message decoded, in arrival order."""
    with open_bag(path) as bag:
        topic = evaluation_topic(bag)
        for message in bag.messages([topic]):
            try:
                stamp, points, prediction = parse_evaluation(bag.decode(message).data)
            except ValueError as exc:
                raise BagError(f"{bag.path}: {topic} at log time {message.log_time_ns} ns: {exc}") from None
            yield stamp, (points, prediction)


def _names(frames: list[InputFrame]) -> str:
    shown = ", ".join(f.name for f in frames[:LISTED])
    return shown + (f" and {len(frames) - LISTED} more" if len(frames) > LISTED else "")


def score_recording(recording: str | os.PathLike, inputs: InputBag, *, gallery_size: int = 4) -> ScoredRun:
    """Score the answers in `recording` against `inputs` (read_input_bag of the bag that was played)."""
    recording = Path(recording)
    if not inputs.ground_truth:
        raise BagError(
            f"{inputs.path}: has no ground truth ({topics.GROUND_TRUTH}), so there is nothing to score against"
        )
    log = replay_log(recording)
    replayed = {e.stamp for e in log} if log is not None else None
    frames = [f for f in inputs.frames if replayed is None or f.stamp in replayed]
    scope: list[str] = []
    if len(frames) < len(inputs.frames):
        scope.append(f"only {len(frames)} of the bag's {len(inputs.frames)} frames were replayed (--limit)")
    if inputs.description is not None and inputs.description.skipped:
        skipped = inputs.description.skipped
        scope.append(
            f"{len(skipped)} images of the split were left out when the bag was packed (--skip-bad), first: "
            f"{skipped[0]}"
        )

    problems: list[str] = []
    scorer = Scorer(inputs.dataset, gallery_size=gallery_size)
    by_stamp = {f.stamp: f for f in frames}
    answers = _answers(recording)
    pending: dict[Stamp, Answer | None] = {}  # read ahead of their frame (None: already scored)
    repeated: list[Stamp] = []
    unanswered: list[InputFrame] = []
    mismatched: list[InputFrame] = []

    def take(stamp: Stamp | None) -> Answer | None:
        """Read answers until the one for `stamp` (None: to the end), noting repeats."""
        while stamp is None or pending.get(stamp) is None:
            got = next(answers, None)
            if got is None:
                return None
            if got[0] in pending:
                repeated.append(got[0])
            else:
                pending[got[0]] = got[1]
        answer, pending[stamp] = pending[stamp], None
        return answer

    for pixels in frame_pixels(inputs, set(by_stamp)):
        frame = by_stamp[pixels.stamp]
        answer = take(frame.stamp)
        if answer is None:
            unanswered.append(frame)
            continue
        points, prediction = answer
        if len(points) != len(frame.points) or not np.allclose(points, frame.points, atol=POINT_TOLERANCE_PX, rtol=0):
            mismatched.append(frame)
            continue
        scorer.add(frame.truth.annotation, prediction, pixels.depth_m, pixels.rgb)
    take(None)
    stray = [s for s in pending if s not in by_stamp]

    if unanswered:
        problems.append(
            f"{len(unanswered)} of {len(frames)} frames have no answer in the recording: {_names(unanswered)}"
        )
    if mismatched:
        problems.append(
            f"{len(mismatched)} answers are for other query points than the bag asked: {_names(mismatched)}"
        )
    if repeated:
        problems.append(
            f"{len(repeated)} frames were answered more than once (first: {stamp_text(repeated[0])}); the first "
            "answer was scored"
        )
    if stray:
        problems.append(
            f"{len(stray)} answers are for stamps the bag does not hold (first: {stamp_text(stray[0])}): another "
            "source published into the run"
        )
    latency = None
    if log is not None:
        answered = [e.latency_s for e in log if e.latency_s is not None]
        latency = LatencySummary.from_samples(answered, len(log) - len(answered))
    return ScoredRun(scorer, tuple(scope), tuple(problems), latency, len(frames), len(scorer.images))
