"""``safefilter demo``: the kinematic examples, then base against the layered filter in closed loop."""

from __future__ import annotations

import argparse
from pathlib import Path

from safefilter.cli.names import check_counts
from safefilter.paths import DEFAULT_FILTER


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``demo`` parser to ``commands``."""
    parser = commands.add_parser("demo", help="kinematic examples, then base vs the layered filter in closed loop")
    parser.add_argument("--episodes", type=int, default=5, help="closed-loop episodes per family")
    parser.add_argument("--checkpoint", default=str(DEFAULT_FILTER), help="pretrained filter folder")
    parser.add_argument("--out", default="demo_out", help="folder of the PNG strip")
    parser.add_argument("--workers", type=int, default=2)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the kinematic examples and the closed-loop table; write the PNG strip."""
    check_counts(args, 1, "episodes", "workers")
    from safefilter.eval.demo import run_closed_loop_demo, run_demo

    run_demo()
    run_closed_loop_demo(Path(args.checkpoint), args.episodes, Path(args.out), args.workers)
    return 0
