"""``safefilter libero-calibrate``: the OSC_POSE gains of LIBERO's controller and the chunk prediction error."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from safefilter.cli.names import check_counts


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``libero-calibrate`` parser to ``commands``."""
    parser = commands.add_parser(
        "libero-calibrate", help="LIBERO's OSC gains, and the joint-waypoint prediction error (needs the libero extra)"
    )
    parser.add_argument("--task", type=int, default=0, help="LIBERO-Spatial task index")
    parser.add_argument("--init", type=int, default=0, help="init state index")
    parser.add_argument("--chunks", type=int, default=200, help="random chunks: half fit the gains, half measure")
    parser.add_argument("--reset-every", type=int, default=10, help="back to the init state every this many chunks")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--rollouts",
        default=None,
        help="instead: the models' prediction error on the chunks executed in this LIBERO rollouts file",
    )
    parser.add_argument("--out", default=None, help="also write the JSON here")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the calibration as JSON."""
    check_counts(args, 2, "chunks")
    check_counts(args, 1, "reset_every")
    from safefilter.io import write_json

    if args.rollouts:
        from safefilter.data.rollouts.read import iter_episodes
        from safefilter.integrations.libero.osc import policy_chunk_errors
        from safefilter.integrations.libero.robot import libero_panda

        report = policy_chunk_errors(iter_episodes(args.rollouts), libero_panda())
        if args.out:
            write_json(Path(args.out), report)
        print(json.dumps(report, indent=2))
        return 0
    from safefilter.integrations.libero.osc import measure
    from safefilter.integrations.libero.robot import libero_panda
    from safefilter.integrations.libero.suite import get_suite, make_env, reset_to_init

    suite = get_suite()
    env = make_env(args.task, suite)
    try:

        def reset() -> None:
            reset_to_init(env, suite, args.task, args.init, seed=args.seed)

        reset()
        report = measure(
            env, libero_panda(), chunks=args.chunks, seed=args.seed, reset=reset, reset_every=args.reset_every
        ).to_dict()
    finally:
        env.close()
    report["settings"] = {
        "task": args.task,
        "init": args.init,
        "seed": args.seed,
        "K": 5,
        "reset_every": args.reset_every,
    }
    if args.out:
        write_json(Path(args.out), report)
    print(json.dumps(report, indent=2))
    return 0
