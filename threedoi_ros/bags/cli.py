"""The `threedoi bag ...` commands (parsers in bags/command.py): arguments in, one
summary out, failures as ValueError / OSError that the CLI prints as one line with exit status 1.

Every report records the command that made it, spelled out with every option's value, so that
re-running it reproduces the run even where defaults change.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from threedoi_ros.cli.common import CommandError
from threedoi_ros.evaluation.report import LatencySummary

from .demo import run_demo
from .evaluate import EvalOptions, EvalOutcome, evaluate, score_only
from .pack import PackRefused, PackResult, pack_images, pack_split


def command_line(*words: object, **options: object) -> list[str]:
    """`threedoi bag WORDS --option value ...`; None and False options are left out, True is a flag."""
    line = ["threedoi", "bag", *map(str, words)]
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            line.append(flag)
        elif isinstance(value, (list, tuple)):
            for item in value:
                line += [flag, str(item)]
        else:
            line += [flag, str(value)]
    return line


def _say(text: str) -> None:
    print(text, flush=True)


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr, flush=True)


def _packed(result: PackResult) -> int:
    for line in result.skipped:
        _warn(f"left out {line}")
    topics = ", ".join(f"{t} ({n})" for t, n in result.counts.items())
    _say(
        f"wrote {result.path}: {result.frames} frames"
        + (f", {len(result.skipped)} left out" if result.skipped else "")
        + f"; topics {topics}"
    )
    return 0


def _refused(exc: PackRefused) -> CommandError:
    """Every bad entry on its own line, then the one-line reason."""
    if len(exc.problems) > 1:
        for line in exc.problems:
            print(f"bad: {line}", file=sys.stderr)
    return CommandError(str(exc))


def run_pack(args: argparse.Namespace) -> int:
    from threedoi_ros.dataset import load_split

    split = load_split(args.root, args.dataset, args.split, skip_bad=True, depth_root=args.depth_root)
    try:
        return _packed(
            pack_split(split, args.out, compressed=args.compressed, skip_bad=args.skip_bad, interval_s=args.interval)
        )
    except PackRefused as exc:
        raise _refused(exc) from None


def run_pack_images(args: argparse.Namespace) -> int:
    from threedoi_ros.geometry import Intrinsics

    intrinsics = Intrinsics.from_yaml(args.camera_info) if args.camera_info else None
    try:
        result = pack_images(
            args.folder,
            args.point,
            args.out,
            intrinsics=intrinsics,
            compressed=args.compressed,
            skip_bad=args.skip_bad,
            interval_s=args.interval,
        )
    except PackRefused as exc:
        raise _refused(exc) from None
    return _packed(result)


def _ms(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{seconds * 1000:.0f} ms"


def _finish(outcome: EvalOutcome) -> int:
    for line in outcome.warnings:
        _warn(line)
    frames = outcome.replay.frames
    answered = [f.latency_s for f in frames if f.latency_s is not None]
    latency = LatencySummary.from_samples(answered, len(frames) - len(answered))
    _say(
        f"replayed {latency.frames} frames: {latency.frames - latency.misses} answered, {latency.misses} missed; "
        f"latency p50 {_ms(latency.p50_s)}, p95 {_ms(latency.p95_s)}, max {_ms(latency.max_s)}"
    )
    _say(f"recording: {outcome.recording}")
    if outcome.report is None:
        _say("the bag has no ground truth: nothing scored")
    else:
        _say(f"report: {outcome.report.directory / 'report.md'}" + ("" if outcome.report.complete else " (INCOMPLETE)"))
    if outcome.faults:
        raise CommandError(
            f"the run is INCOMPLETE: {outcome.faults[0]}"
            + (f" (and {len(outcome.faults) - 1} more problems, see the report)" if len(outcome.faults) > 1 else "")
        )
    return 0


def run_eval(args: argparse.Namespace) -> int:
    options = EvalOptions(
        bag=Path(args.bag),
        out=Path(args.out),
        checkpoint=args.checkpoint,
        attach=args.attach,
        node=args.node,
        rate=args.rate,
        limit=args.limit,
        timeout_s=args.timeout,
        startup_timeout_s=args.startup_timeout,
        precision=args.precision,
        device=args.device,
        threads=args.threads,
        protocol=args.protocol,
        record=args.record,
    )
    command = command_line(
        "eval",
        args.bag,
        checkpoint=args.checkpoint,
        out=args.out,
        attach=args.attach,
        node=args.node if args.attach else None,
        rate=args.rate,
        limit=args.limit,
        timeout=args.timeout,
        startup_timeout=args.startup_timeout,
        precision=None if args.attach else args.precision,
        device=None if args.attach else args.device,
        threads=None if args.attach else args.threads,
        record=args.record,
        protocol=args.protocol,
    )
    return _finish(evaluate(options, command))


def run_score(args: argparse.Namespace) -> int:
    command = command_line("score", args.recording, args.ground_truth, out=args.out, protocol=args.protocol)
    files, scored = score_only(
        Path(args.recording), Path(args.ground_truth), Path(args.out), protocol=args.protocol, command=command
    )
    _say(
        f"scored {scored.scored} of {scored.frames} frames; report: {files.directory / 'report.md'}"
        + ("" if files.complete else " (INCOMPLETE)")
    )
    if scored.problems:
        raise CommandError(f"the scores are INCOMPLETE: {scored.problems[0]}")
    return 0


def run_demo_command(args: argparse.Namespace) -> int:
    data = Path(args.data) if args.data else None
    command = command_line(
        "demo",
        checkpoint=args.checkpoint,
        out=args.out,
        dataset=args.dataset,
        data=args.data,
        precision=args.precision,
        timeout=args.timeout,
    )
    packed, outcome = run_demo(
        args.checkpoint,
        Path(args.out),
        command=command,
        dataset=args.dataset,
        data=data,
        precision=args.precision,
        timeout_s=args.timeout,
    )
    _packed(packed)
    return _finish(outcome)


COMMANDS = {
    "pack": run_pack,
    "pack-images": run_pack_images,
    "eval": run_eval,
    "score": run_score,
    "demo": run_demo_command,
}


def _terminated(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def run(args: argparse.Namespace) -> int:
    """SIGTERM ends a command like Ctrl-C does: through every `finally`, so that a node the
    harness started is stopped and a bag being written is removed, never left behind."""
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        return COMMANDS[args.bag_command](args)
    finally:
        signal.signal(signal.SIGTERM, previous)
