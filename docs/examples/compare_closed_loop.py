"""Closed-loop runs of one method side by side: success, decision-time tail and paired episode outcomes.

Reads the ``closed_loop.json`` of ``safefilter evaluate-closed-loop`` runs on the same layouts (same families,
episodes and ``--seed-offset``) that differ in one setting, for example ``--max-repairs``::

    .venv/bin/python docs/examples/compare_closed_loop.py runs/clv_cap_{all,1,2}/closed_loop.json

The first file is the reference: for each other run it counts the episodes that succeed in one run and fail in the
other (same layout), and gives the exact two-sided sign test of those discordant pairs.
"""

from __future__ import annotations

import argparse
import json
from math import comb
from pathlib import Path

import numpy as np


def _load(path: str, method: str) -> dict[tuple[str, int], dict]:
    episodes = json.loads(Path(path).read_text())["episodes"]
    return {(e["family"], e["seed"]): e for e in episodes if e["method"] == method}


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test of ``wins`` against ``losses`` discordant pairs (1.0 when there are none)."""
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(comb(n, i) for i in range(min(wins, losses) + 1)) / 2**n
    return min(1.0, 2 * tail)


def summary(name: str, runs: dict[tuple[str, int], dict]) -> str:
    times = 1e3 * np.concatenate([e["decision_time_s"] for e in runs.values()])
    success = np.mean([e["success"] for e in runs.values()])
    fallbacks = sum(e["fallbacks"] for e in runs.values())
    repairs = sum(e["repairs"] for e in runs.values())
    holds = sum(e["holds"] for e in runs.values())
    violating = sum(e["violations"] for e in runs.values())
    return (
        f"| {name} | {len(runs)} | {100 * success:.1f} % | {len(times)} | {np.median(times):.2f} |"
        f" {np.percentile(times, 99):.2f} | {np.percentile(times, 99.9):.2f} | {times.max():.2f} |"
        f" {fallbacks} | {repairs} | {holds} | {violating} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="closed_loop.json files; the first is the reference")
    parser.add_argument("--method", default="layered")
    args = parser.parse_args()
    runs = [_load(path, args.method) for path in args.files]
    header = "| run | episodes | success | decisions | decision p50 [ms] | p99 | p99.9 | max | fallbacks |"
    print(header + " repaired chunks run | holds | violating chunks |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for path, run in zip(args.files, runs):
        print(summary(Path(path).parent.name, run))
    reference = runs[0]
    for path, run in zip(args.files[1:], runs[1:]):
        common = sorted(set(reference) & set(run))
        wins = sum(run[k]["success"] and not reference[k]["success"] for k in common)
        losses = sum(reference[k]["success"] and not run[k]["success"] for k in common)
        same = sum(run[k]["outcomes"] == reference[k]["outcomes"] for k in common)
        print(
            f"- {Path(path).parent.name} against {Path(args.files[0]).parent.name}: {len(common)} paired episodes,"
            f" {same} with identical decisions; succeeds where the reference fails {wins}, fails where it"
            f" succeeds {losses} (sign test p = {sign_test(wins, losses):.2f})"
        )


if __name__ == "__main__":
    main()
