"""``safefilter <subcommand>``: demo, benchmarks, rollouts, labels, training and evaluation."""

from __future__ import annotations

import argparse
import sys

from safefilter.cli import (
    bench,
    closed_loop,
    demo,
    dynamics,
    evaluate,
    label,
    lerobot,
    libero,
    rollout,
    ship,
    train,
    world_model,
)
from safefilter.core import InputError

#: The subcommand modules, in the order ``safefilter --help`` lists them; a new subcommand is one more module here.
#: Each has ``register(commands)``, which adds its parser to the sub-parsers and sets its ``run`` as the default,
#: and ``run(args) -> int``, which returns the exit code. Heavy imports (torch, Pinocchio, PyBullet) stay inside
#: ``run``, so that ``safefilter --help`` and ``safefilter X --help`` load none of them.
COMMANDS = (demo, bench, rollout, label, lerobot, train, ship, evaluate, closed_loop, world_model, dynamics, libero)


#: The exit status of a run refused for bad input (argparse uses the same one for a bad command line).
INPUT_ERROR_STATUS = 2


def main(argv: list[str] | None = None) -> int:
    """Parse the command line (``argv``, default ``sys.argv[1:]``) and run the subcommand. Returns its exit code.

    Bad input (any :class:`~safefilter.core.InputError`: a missing or damaged file, a malformed checkpoint, a bad
    option value) is one line on stderr, ``safefilter <command>: error: <message>``, and exit status 2; ``--debug``
    lets the exception through with its traceback instead. Any other exception is a bug and keeps its traceback.
    """
    parser = argparse.ArgumentParser(prog="safefilter", description=__doc__)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an input error")
    commands = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(commands)
    arguments = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(arguments)
    args.argv = arguments  # the command line, for the reports that record how they were made
    try:
        return args.run(args)
    except InputError as error:
        if args.debug:
            raise
        # One line, whatever the message holds (an h5py error can span several).
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"safefilter {args.command}: error: {message}", file=sys.stderr)
        return INPUT_ERROR_STATUS
