"""`threedoi`: the command-line tool. Each subcommand is a module here with `register(subparsers)`
setting `run`; commands of other packages (the bag harness) join through the `threedoi_ros.commands`
entry point group, so the core never imports them."""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from . import animate, bench, fetch_weights, make_test_checkpoint, predict, train
from .common import CommandError

COMMANDS = (predict, make_test_checkpoint, fetch_weights, bench, animate, train)
ENTRY_POINT_GROUP = "threedoi_ros.commands"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="threedoi", description="3DOI: what can a robot do at this pixel?")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    # The same package may be installed twice (the editable .venv and a colcon install): once each.
    plugins = {point.name: point for point in entry_points(group=ENTRY_POINT_GROUP)}
    for name in sorted(plugins):
        plugins[name].load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 success, 1 a failure with a one-line reason, 2 a usage error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print(f"threedoi {args.command}: interrupted", file=sys.stderr)
        return 130
    except (CommandError, ValueError, OSError) as exc:
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"threedoi {args.command}: error: {message}", file=sys.stderr)
        return 1
