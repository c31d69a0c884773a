"""``safefilter <subcommand>``: demo, benchmarks, rollouts, labels, training and evaluation."""

from __future__ import annotations

import argparse
import sys

from safefilter.cli import bench, closed_loop, demo, dynamics, evaluate, label, rollout, ship, train, world_model

#: The subcommand modules, in the order ``safefilter --help`` lists them; a new subcommand is one more module here.
#: Each has ``register(commands)``, which adds its parser to the sub-parsers and sets its ``run`` as the default,
#: and ``run(args) -> int``, which returns the exit code. Heavy imports (torch, Pinocchio, PyBullet) stay inside
#: ``run``, so that ``safefilter --help`` and ``safefilter X --help`` load none of them.
COMMANDS = (demo, bench, rollout, label, train, ship, evaluate, closed_loop, world_model, dynamics)


def main(argv: list[str] | None = None) -> int:
    """Parse the command line (``argv``, default ``sys.argv[1:]``) and run the subcommand. Returns its exit code."""
    parser = argparse.ArgumentParser(prog="safefilter", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(commands)
    arguments = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(arguments)
    args.argv = arguments  # the command line, for the reports that record how they were made
    return args.run(args)
