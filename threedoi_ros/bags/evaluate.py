"""`bag eval` and `bag score` end to end: check the input bag, replay it through a live node while
recording every output, score the recording, write the report.

Order matters for what a failure leaves behind: the bag is checked in full before a node is
started; the recording is written under a temporary name and appears only once it is closed; the
report is written last and says INCOMPLETE whenever its numbers do not cover every frame.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from threedoi_ros import __version__
from threedoi_ros.evaluation.report import ReportFiles, write_report
from threedoi_ros.io.files import sha256_file

from . import content, target, topics
from .bagfile import bag_qos, create_bag
from .graph import Harness
from .inputs import InputBag, read_input_bag
from .recorder import Recorder
from .replay import ReplayLog, replay
from .score import ScoredRun, score_recording

RECORDING = "recording"  # the output bag, inside the results folder
SETTLE_S = 10.0  # longest wait after the last answer for the outputs published beside it
RECORD_CHOICES = ("all", "evaluation")
SYNTHETIC = "synthetic:"


@dataclass(frozen=True)
class EvalOptions:
    bag: Path
    out: Path
    checkpoint: str | None  # None with attach: the running node has its own
    attach: bool = False
    node: str = "/" + topics.NODE_NAME
    rate: str = "fast"
    limit: int | None = None
    timeout_s: float = 60.0
    startup_timeout_s: float = 60.0
    precision: str = "fp32"
    device: str = "cpu"
    threads: int = 0
    protocol: str = "correct"
    record: str = "all"


@dataclass(frozen=True)
class EvalOutcome:
    recording: Path
    replay: ReplayLog
    report: ReportFiles | None  # None: the bag has no ground truth to score against
    scored: ScoredRun | None
    warnings: tuple[str, ...]

    @property
    def faults(self) -> tuple[str, ...]:
        """What went wrong (as opposed to a partial run the user asked for)."""
        faults = [] if self.replay.stopped is None else [f"the replay stopped: {self.replay.stopped}"]
        if self.scored is not None:
            faults += self.scored.problems
        elif any(f.latency_s is None for f in self.replay.frames):
            faults.append(
                f"{sum(f.latency_s is None for f in self.replay.frames)} of {len(self.replay.frames)} frames got no "
                "answer"
            )
        return tuple(faults)


def _package_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def versions(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """What produced a report: the software, then the model and bags given in `extra`."""
    from rclpy.utilities import get_rmw_implementation_identifier

    found = {
        "threedoi_ros": __version__,
        "python": platform.python_version(),
        **{name: _package_version(name) for name in ("torch", "numpy", "rosbags", "mcap", "rclpy")},
        "rmw": get_rmw_implementation_identifier(),
        "ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID", "0"),
    }
    return found | dict(extra or {})


def describe_checkpoint(spec: str) -> str:
    if spec.startswith(SYNTHETIC):
        return f"{spec} (synthetic test weights: the scores say nothing about the model)"
    path = Path(spec).expanduser()
    return f"{path} (sha256 {sha256_file(path)})"


def check_checkpoint(spec: str | None, attach: bool) -> None:
    """Fail before anything starts: a node would only say so after seconds of start-up."""
    if attach:
        return
    if spec is None:
        raise ValueError(
            "checkpoint: give --checkpoint PATH (or synthetic:tiny for the synthetic test weights), or --attach to a "
            "running node"
        )
    if not spec.startswith(SYNTHETIC) and not Path(spec).expanduser().is_file():
        raise ValueError(f"checkpoint: {spec} is not a file (`threedoi fetch-weights` downloads the released one)")


def record_replay(
    options: EvalOptions, inputs: InputBag, env: Mapping[str, str]
) -> tuple[ReplayLog, dict[str, str], tuple[str, ...], list[str]]:
    """Replay `inputs` through the node while recording its outputs into OUT/recording.

    Returns the replay log, what is known of the node (for the report), warnings, and when frames
    went unanswered the started node's last complaints (for the report's problems).
    """
    recording = options.out / RECORDING
    settings = target.NodeSettings(
        checkpoint=options.checkpoint or "",
        precision=options.precision,
        device=options.device,
        threads=options.threads,
        compressed=inputs.image_topic == topics.COMPRESSED_IMAGE,
        evaluation_only=options.record == "evaluation",
        query_timeout_s=options.timeout_s,
    )
    warnings: list[str] = []
    with Harness() as harness:
        publishers = {t: harness.publisher(t, topics.TYPES[t], topics.PLAYBACK_QOS) for t in inputs.played}
        node = (
            target.attach(harness, options.node, options.startup_timeout_s)
            if options.attach
            else target.start(harness, settings, dict(env))
        )
        try:
            outputs = target.outputs(harness, node, options.startup_timeout_s)
            if options.record == "evaluation":
                outputs = {node.evaluation_topic: outputs[node.evaluation_topic]}
            with create_bag(recording, replace=True) as bag:
                recorder = Recorder(harness, bag, node.evaluation_topic)
                recorder.record(outputs)
                target.wait_ready(harness, node, publishers, recorder.matched, options.startup_timeout_s)
                about = _about(harness, node, None if options.attach else settings)
                log = replay(
                    inputs,
                    harness,
                    publishers,
                    recorder.answers,
                    node.failure,
                    rate=options.rate,
                    limit=options.limit,
                    timeout_s=options.timeout_s,
                )
                if not recorder.settle(SETTLE_S):
                    warnings.append(
                        f"some outputs of the last frames had not arrived {SETTLE_S:g} s after their answers; the "
                        "recording lacks them"
                    )
                notes = (
                    [f"the node said: {line}" for line in _node_complaints(node)]
                    if any(f.latency_s is None for f in log.frames)
                    else []
                )
                bag.add_topic(topics.REPLAY_LOG, topics.TYPES[topics.REPLAY_LOG], [bag_qos(topics.PLAYBACK_QOS)])
                for entry in log.frames:
                    bag.write(topics.REPLAY_LOG, recorder.log_time_ns(), content.string(entry.to_json()))
        finally:
            node.stop()
    return log, about, tuple(node.warnings + warnings), notes


def _node_complaints(node: target.Target, most: int = 10) -> list[str]:
    """The started node's last warnings and errors: why frames went unanswered."""
    output = node.process.output() if node.process is not None else ""
    return [line.strip() for line in output.splitlines() if "[WARN]" in line or "[ERROR]" in line][-most:]


def _about(harness: Harness, node: target.Target, settings: target.NodeSettings | None) -> dict[str, str]:
    """The node and model behind a run, for the report: as started, or as an attached node says."""
    if settings is None:
        model = harness.parameters_of(node.name, ["checkpoint", "precision", "device"])
        return {"node": f"{node.name} (attached)", **{f"node {k}": str(v) for k, v in model.items()}}
    return {
        "node": f"{node.name} (started by the harness)",
        "checkpoint": describe_checkpoint(settings.checkpoint),
        "precision": settings.precision,
        "device": settings.device,
    }


def report(
    out: Path,
    inputs: InputBag,
    scored: ScoredRun,
    *,
    protocol: str,
    command: Sequence[str] | str,
    versions: Mapping[str, str],
    problems: Sequence[str] = (),
) -> ReportFiles:
    scorer = scored.scorer
    return write_report(
        out,
        scorer.table(protocol),
        scorer.instances,
        scorer.images,
        dataset=inputs.dataset,
        split=inputs.split,
        command=command,
        versions=versions,
        latency=scored.latency,
        gallery=scorer.gallery(),
        problems=[*problems, *scored.scope, *scored.problems],
    )


def evaluate(options: EvalOptions, command: Sequence[str] | str, env: Mapping[str, str] = os.environ) -> EvalOutcome:
    if options.out.exists() and not options.out.is_dir():
        raise ValueError(f"{options.out}: exists and is not a folder")
    if options.limit is not None and options.limit < 1:
        raise ValueError(f"limit: expected at least 1 frame, got {options.limit}")
    if not options.timeout_s > 0 or not options.startup_timeout_s > 0:
        raise ValueError("timeouts: expected positive seconds")
    if options.record not in RECORD_CHOICES:
        raise ValueError(f"record: expected one of {', '.join(RECORD_CHOICES)}, got {options.record!r}")
    check_checkpoint(options.checkpoint, options.attach)
    inputs = read_input_bag(options.bag)
    log, about, warnings, notes = record_replay(options, inputs, env)
    recording = options.out / RECORDING
    if not inputs.ground_truth:
        return EvalOutcome(recording, log, None, None, warnings)
    scored = score_recording(recording, inputs)
    provenance = versions(
        {
            **about,
            "input bag": f"{inputs.path} ({len(inputs.frames)} frames, {inputs.image_topic})",
            "recording": f"{RECORDING}/ (rosbag2 MCAP)",
        }
    )
    stopped = [] if log.stopped is None else [f"the replay stopped: {log.stopped}"]
    files = report(
        options.out,
        inputs,
        scored,
        protocol=options.protocol,
        command=command,
        versions=provenance,
        problems=stopped + notes,
    )
    return EvalOutcome(recording, log, files, scored, warnings)


def score_only(
    recording: Path, ground_truth: Path, out: Path, *, protocol: str, command: Sequence[str] | str
) -> tuple[ReportFiles, ScoredRun]:
    """`bag score`: an existing recording against the bag it answered, without replaying."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    inputs = read_input_bag(ground_truth)
    scored = score_recording(recording, inputs)
    provenance = versions({"input bag": f"{inputs.path} ({len(inputs.frames)} frames)", "recording": str(recording)})
    return report(out, inputs, scored, protocol=protocol, command=command, versions=provenance), scored
