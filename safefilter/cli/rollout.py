"""``safefilter rollout``: roll out the base policy in the PyBullet task suite (resumable, shard by shard)."""

from __future__ import annotations

import argparse
import json

from safefilter.cli.names import (
    DEFAULT_PROFILE,
    PROFILE_NAMES,
    add_limits_option,
    add_suite_option,
    check_counts,
    suite_families,
)


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``rollout`` parser to ``commands``."""
    parser = commands.add_parser("rollout", help="roll out the base policy in the PyBullet task suite (resumable)")
    parser.add_argument("out_dir", help="output folder: run.json, shards/, rollouts.h5")
    add_suite_option(parser)
    parser.add_argument("--families", default="", help="comma-separated task families (default: all of the suite's)")
    parser.add_argument("--episodes-per-family", type=int, default=10)
    parser.add_argument("--shard-size", type=int, default=10, help="episodes per shard (unit of resumption)")
    parser.add_argument("--seed", type=int, default=0, help="base seed (libero_spatial: the first init state)")
    parser.add_argument("--candidates", type=int, default=5, help="N candidates per planning step")
    parser.add_argument("--no-counterfactual", action="store_true", help="label only the executed chunks")
    parser.add_argument("--no-images", action="store_true", help="skip camera rendering (zeros)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument(
        "--profile",
        default=DEFAULT_PROFILE,
        choices=PROFILE_NAMES,
        help="the base policy's pace (slow: 0.13 m/s; fast: 0.4 m/s, the v1 dataset the shipped verifier saw)",
    )
    add_limits_option(parser, "; ideal: the shipped datasets")
    parser.add_argument(
        "--outcomes",
        choices=("none", "expert", "policy"),
        default="expert",
        help="score every candidate by its own outcome (causal labels): executed, then continued by the noise-free "
        "expert (default) or by seeded base-policy samples; none: the paper's K-step branches only",
    )
    parser.add_argument("--horizon", type=int, default=20, help="H, continuation steps after a scored chunk")
    parser.add_argument("--continuations", type=int, default=1, help="M, continuations per scored candidate")
    parser.add_argument("--workers", type=int, default=1, help="worker processes on this machine")
    parser.add_argument("--ray", default=None, metavar="auto|ADDRESS|local", help="run the shards on Ray")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Generate (or resume) the run, merge its shards and print the summary as JSON."""
    check_counts(args, 1, "episodes_per_family", "shard_size", "candidates", "image_size", "workers", "continuations")
    check_counts(args, 0, "horizon")
    from safefilter.data.outcomes import OutcomeConfig
    from safefilter.data.parallel import RunSpec, flag_agreement, generate, summarize_rollouts
    from safefilter.data.rollout import RolloutConfig

    check_counts(args, 0, "seed")
    make_pair = None
    if args.suite == "libero_spatial":
        from safefilter.integrations.libero.pipeline import make_pair  # LIBERO renders no camera

        args.no_images = True
    outcomes = None
    if args.outcomes != "none":
        outcomes = OutcomeConfig(args.outcomes, continuations=args.continuations, horizon=args.horizon)

    spec = RunSpec(
        families=suite_families(args),
        episodes_per_family=args.episodes_per_family,
        seed=args.seed,
        shard_size=args.shard_size,
        rollout=RolloutConfig(
            n_candidates=args.candidates,
            counterfactual=not args.no_counterfactual,
            render_images=not args.no_images,
            image_size=args.image_size,
            profile=args.profile,
            limits=args.limits,
            outcomes=outcomes,
        ),
        suite=args.suite,
    )
    merged = generate(spec, args.out_dir, workers=args.workers, ray_address=args.ray, make_pair=make_pair)
    agreement = flag_agreement(args.out_dir)
    summary = {
        "rollouts": str(merged),
        "flag_agreement": {"rate": agreement.rate, **vars(agreement)},
        **summarize_rollouts(merged),
    }
    print(json.dumps(summary, indent=2))
    return 0
