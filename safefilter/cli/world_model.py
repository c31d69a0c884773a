"""``safefilter evaluate-world-model``: imagined rollouts of the learned dynamics, with and without the gate."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from safefilter.cli.names import add_limits_option, check_counts
from safefilter.paths import DEFAULT_DYNAMICS, DEFAULT_STATE_FILTER


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``evaluate-world-model`` parser to ``commands``."""
    parser = commands.add_parser("evaluate-world-model", help="imagined rollouts with and without the filter's gate")
    parser.add_argument(
        "--checkpoint",
        default=str(DEFAULT_STATE_FILTER),
        help="pretrained filter folder; its verifier must read the state only (the dynamics predict no pixels)",
    )
    parser.add_argument("--dynamics", default=str(DEFAULT_DYNAMICS), help="learned dynamics folder")
    parser.add_argument("--episodes", type=int, default=25, help="rollouts per family")
    parser.add_argument("--horizon", type=int, default=10, help="imagined chunks per rollout")
    parser.add_argument("--tau-trunc", type=float, default=-1.0, help="truncate when the best Â is below it")
    parser.add_argument("--out", default="world_model_out", help="output folder (world_model.json)")
    add_limits_option(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Write ``world_model.json`` into ``--out`` and print it."""
    check_counts(args, 1, "episodes", "horizon")
    from safefilter.eval.closed_loop import checkpoint_profile, load_verifier
    from safefilter.eval.imagine import world_model_gate_report
    from safefilter.io import write_json
    from safefilter.learned.dynamics.model import LearnedDynamics

    report = world_model_gate_report(
        load_verifier(args.checkpoint),
        LearnedDynamics.load(args.dynamics),
        profile=checkpoint_profile(args.checkpoint),
        episodes=args.episodes,
        horizon_chunks=args.horizon,
        tau_trunc=args.tau_trunc,
        limits=args.limits,
    )
    write_json(Path(args.out) / "world_model.json", report)
    print(json.dumps(report, indent=2))
    return 0
