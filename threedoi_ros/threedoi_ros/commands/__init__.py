"""One module per `threedoi` subcommand; each has `register(subparsers)` setting `run`."""

from . import animate, bag, bench, fetch_weights, make_test_checkpoint, predict

COMMANDS = (predict, make_test_checkpoint, fetch_weights, bench, animate, bag)
