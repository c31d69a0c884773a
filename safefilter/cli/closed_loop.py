"""``safefilter evaluate-closed-loop``: the closed-loop comparison of the filter and its baselines."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from safefilter.cli.names import (
    BLEND_S,
    PROFILE_NAMES,
    add_limits_option,
    add_suite_option,
    check_counts,
    int_list,
    max_repairs_option,
    options,
    suite_families,
)
from safefilter.core import InputError
from safefilter.paths import DEFAULT_FILTER
from safefilter.scheduler.scheduler import DEFAULT_MAX_REPAIRS

#: The default first layout seed, :data:`safefilter.eval.closed_loop.EVAL_SEED_OFFSET` (not imported here: that
#: module loads torch, and the parser must not).
SEED_OFFSET = 1_000_000
#: LIBERO's defaults: the held-out init states 33-49 (:data:`safefilter.integrations.libero.pipeline.FIRST_EVAL_INIT`).
LIBERO_SEED_OFFSET, LIBERO_EPISODES = 33, 17


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``evaluate-closed-loop`` parser to ``commands``."""
    parser = commands.add_parser("evaluate-closed-loop", help="closed-loop comparison of the filter and baselines")
    parser.add_argument("--checkpoint", default=str(DEFAULT_FILTER), help="pretrained filter folder")
    parser.add_argument("--out", default="closed_loop_out", help="output folder (Markdown, JSON, PNG)")
    add_suite_option(parser)
    parser.add_argument(
        "--episodes", type=int, default=None, help="episodes per family, same seeds for every method (200; LIBERO 17)"
    )
    parser.add_argument("--families", default="", help="comma-separated (default: all of the suite's)")
    parser.add_argument("--methods", default="base,random,best_of_n,verifier,layered,kinematic")
    parser.add_argument("--n-max", type=int, default=5, help="N, candidates per planning step")
    parser.add_argument("--warmup", type=int, default=20, help="T_w [control steps]")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--seed-offset",
        type=int,
        default=None,
        help=f"first layout seed: episode e of every family uses offset + e (rerun on layouts nobody looked at); "
        f"default {SEED_OFFSET}, LIBERO: the first held-out init state, {LIBERO_SEED_OFFSET}",
    )
    add_limits_option(parser)
    parser.add_argument(
        "--profile",
        default="",
        choices=["", *PROFILE_NAMES],
        help="the base policy's pace (default: the one the checkpoint's verifier was trained on)",
    )
    parser.add_argument(
        "--no-retime", action="store_true", help="layered: the QP repair only, no time-scaling pass (ablation)"
    )
    parser.add_argument(
        "--blend-s", type=float, default=BLEND_S, help="the controller's blend time T_b of a velocity change [s]"
    )
    parser.add_argument(
        "--tau-p",
        type=float,
        default=None,
        help="τ_p of the learned methods instead of the checkpoint's deployed one (a threshold sweep)",
    )
    parser.add_argument(
        "--base-policy",
        default="",
        help="a LeRobot pretrained_model folder (lerobot-train on export-lerobot demos), or a folder of one per task "
        "family named by it, as the base policy instead "
        "of the scripted one; needs the lerobot extra (docs/lerobot.md)",
    )
    parser.add_argument(
        "--perturbation-std",
        type=float,
        default=0.1,
        help="noise of a LeRobot base policy's candidates 1..N-1, in its normalised action units",
    )
    parser.add_argument("--batched", action="store_true", help="score the N candidates in one verifier pass")
    parser.add_argument(
        "--max-repairs",
        default=str(DEFAULT_MAX_REPAIRS or "all"),
        help="layered, kinematic: the fallback stops after this many successful repairs; 'all': repair every reject"
        f" (default: {DEFAULT_MAX_REPAIRS or 'all'})",
    )
    parser.add_argument("--budgets", default="1,3,5,10", help="N values of the decision-time sweep ('' to skip)")
    parser.add_argument("--budget-episodes", type=int, default=25, help="episodes per family in the sweep")
    parser.add_argument(
        "--merge", nargs="*", default=[], help="closed_loop.json files of earlier runs (same seeds) to report together"
    )
    parser.set_defaults(run=run)


def _earlier_episodes(path: str) -> list[dict]:
    """The ``episodes`` records of an earlier run's ``closed_loop.json``.

    Raises:
        InputError: naming ``--merge`` and the file, when it is missing or holds no such records.
    """
    try:
        episodes = json.loads(Path(path).read_text())["episodes"]
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as error:
        raise InputError(f"--merge: {path}: not a closed_loop.json with 'episodes' ({error!r})") from None
    if not isinstance(episodes, list) or not all(isinstance(r, dict) and "method" in r for r in episodes):
        raise InputError(f"--merge: {path}: 'episodes' must be a list of records with a 'method'")
    return episodes


def run(args: argparse.Namespace) -> int:
    """Run the methods (and the decision-time sweep), merge earlier runs' episodes, write and print the report."""
    libero = args.suite == "libero_spatial"
    if args.episodes is None:
        args.episodes = LIBERO_EPISODES if libero else 200
    if args.seed_offset is None:
        args.seed_offset = LIBERO_SEED_OFFSET if libero else SEED_OFFSET
    check_counts(args, 1, "episodes", "n_max", "workers", "budget_episodes")
    check_counts(args, 0, "warmup", "seed_offset")
    args.max_repairs = max_repairs_option(args.max_repairs)
    budgets = int_list(args.budgets, "--budgets")
    earlier = [_earlier_episodes(path) for path in args.merge]  # before the long run, not after it
    from safefilter.eval.closed_loop import ClosedLoopConfig, run_closed_loop
    from safefilter.eval.report import budget_sweep, write_report

    config = ClosedLoopConfig(
        families=suite_families(args),
        methods=tuple(m for m in args.methods.split(",") if m),
        retime=not args.no_retime,
        **options(args, "episodes", "n_max", "warmup", "checkpoint", "workers", "batched"),
        **options(args, "seed_offset", "limits", "blend_s", "profile", "tau_p", "suite"),
        **options(args, "base_policy", "perturbation_std", "max_repairs"),
    )
    records = run_closed_loop(config)
    for previous in earlier:
        records += [r for r in previous if r["method"] not in config.methods]
    sweep = budget_sweep(config, budgets, episodes=args.budget_episodes) if budgets else None
    command = "safefilter " + " ".join(args.argv)
    print(write_report(records, Path(args.out), config, sweep, command=command))
    return 0
