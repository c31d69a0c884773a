"""``safefilter bench <target>``: the benchmarks, where the speed targets are checked."""

from __future__ import annotations

import argparse

from safefilter.cli.names import DEFAULT_PROFILE, PROFILE_NAMES, check_counts, max_repairs_option
from safefilter.paths import DEFAULT_FILTER
from safefilter.scheduler.scheduler import DEFAULT_MAX_REPAIRS

TARGETS = ("kinematic", "wide", "repair", "retime", "data", "verifier", "scheduler")


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``bench`` parser to ``commands``."""
    parser = commands.add_parser("bench", help="benchmarks (speed targets are checked here)")
    parser.add_argument("target", choices=list(TARGETS))
    parser.add_argument("--chunks", type=int, default=1000, help="chunks (kinematic) or near-miss cases (repair)")
    parser.add_argument("--reference-chunks", type=int, default=200, help="chunks run through the PyBullet route")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per family (retime)")
    parser.add_argument(
        "--states", type=int, default=200, help="recorded states to decide on (scheduler; its p99 is their 2nd slowest)"
    )
    parser.add_argument("--quick", action="store_true", help="a small run, for smoke tests")
    parser.add_argument("--profile", default=DEFAULT_PROFILE, choices=PROFILE_NAMES, help="base-policy pace (data)")
    parser.add_argument("--out", help="also write the Markdown report to this file")
    parser.add_argument(
        "--checkpoint", default=str(DEFAULT_FILTER), help="verifier / filter folder (verifier, scheduler)"
    )
    parser.add_argument(
        "--max-repairs",
        default=str(DEFAULT_MAX_REPAIRS or "all"),
        help="scheduler: the fallback stops after this many successful repairs; 'all': every reject (no reference)",
    )
    parser.set_defaults(run=run)


def _report(args: argparse.Namespace) -> str:
    """The Markdown report of ``args.target``."""
    if args.target == "kinematic":
        from safefilter.eval.bench.kinematic import bench_kinematic

        return bench_kinematic(args.chunks, args.reference_chunks, args.seed, quick=args.quick)
    if args.target == "wide":
        from safefilter.eval.bench.wide import bench_wide

        return bench_wide(args.chunks, args.seed, quick=args.quick)
    if args.target == "repair":
        from safefilter.eval.bench.repair import bench_repair

        return bench_repair(args.chunks, None, args.seed, quick=args.quick)
    if args.target == "retime":
        from safefilter.eval.bench.retime import bench_retime

        return bench_retime(args.episodes, args.seed, quick=args.quick)
    if args.target == "data":
        from safefilter.eval.bench.data import bench_data

        return bench_data(seed=args.seed, quick=args.quick, profile=args.profile)
    if args.target == "verifier":
        from safefilter.eval.bench.verifier import bench_verifier

        return bench_verifier(args.checkpoint, quick=args.quick)
    from safefilter.eval.bench.scheduler import bench_scheduler

    return bench_scheduler(
        args.checkpoint, quick=args.quick, n_states=args.states, max_repairs=max_repairs_option(args.max_repairs)
    )


def run(args: argparse.Namespace) -> int:
    """Print the target's report (and write it to ``--out``)."""
    check_counts(args, 1, "chunks", "states")
    check_counts(args, 0, "reference_chunks")
    from safefilter.io import write_text

    report = _report(args)
    print(report)
    if args.out:
        write_text(args.out, report + "\n")
    return 0
