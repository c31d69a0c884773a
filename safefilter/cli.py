"""``safefilter <subcommand>``: demo and benchmarks."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="safefilter", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("demo", help="check hand-made and random chunks on a Panda at a table with boxes")
    bench = commands.add_parser("bench", help="benchmarks (speed targets are checked here)")
    bench.add_argument("target", choices=["kinematic", "repair"])
    bench.add_argument("--chunks", type=int, default=1000, help="chunks (kinematic) or near-miss cases (repair)")
    bench.add_argument("--reference-chunks", type=int, default=200, help="chunks run through the PyBullet route")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--quick", action="store_true", help="a small run, for smoke tests")
    bench.add_argument("--out", help="also write the Markdown report to this file")
    args = parser.parse_args(argv)

    if args.command == "demo":
        from safefilter.demo import run_demo

        run_demo()
        return 0
    if args.command == "bench":
        from safefilter.bench import bench_kinematic, bench_repair

        if args.target == "kinematic":
            report = bench_kinematic(args.chunks, args.reference_chunks, args.seed, quick=args.quick)
        else:
            report = bench_repair(args.chunks, None, args.seed, quick=args.quick)
        print(report)
        if args.out:
            with open(args.out, "w") as stream:
                stream.write(report + "\n")
        return 0
    parser.print_help(sys.stderr)
    return 2
