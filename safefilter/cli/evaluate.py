"""``safefilter evaluate``: the ablation table of a finished training run on its test split."""

from __future__ import annotations

import argparse


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``evaluate`` parser to ``commands``."""
    parser = commands.add_parser("evaluate", help="the ablation table of a finished training run on its test split")
    parser.add_argument("run_dir", help="a `safefilter train` run folder")
    parser.add_argument("--rollouts", nargs="*", default=None, help="rollout files (default: the recorded ones)")
    parser.add_argument("--out", default=None, help="output folder (default RUN_DIR/eval)")
    parser.add_argument(
        "--tau-p",
        type=float,
        default=None,
        help="the full method's τ_p (default: the run's own), e.g. a deployed one",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Re-evaluate the run's checkpoints and write the table."""
    from safefilter.eval.training_run import evaluate_run

    evaluate_run(args.run_dir, paths=args.rollouts or None, out_dir=args.out, tau_p=args.tau_p)
    return 0
