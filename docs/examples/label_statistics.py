"""The label statistics of a labelled rollout file, as docs/data.md reports them.

Per family: episodes, base success, failures by kind, steps, labelled chunks and negative share; the negative share
split by episode outcome (success / failure / timeout) for executed chunks and counterfactual candidates; and the
percentiles of the standardized advantage Ã of the executed chunks.

Run::

    .venv/bin/python docs/examples/label_statistics.py datasets/default/rollouts.h5
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict

import h5py
import numpy as np

PERCENTILES = (1, 5, 10, 25, 50, 75, 95)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rollouts")
    args = parser.parse_args()
    families: dict[str, Counter] = defaultdict(Counter)
    by_outcome: dict[tuple[str, str], np.ndarray] = defaultdict(lambda: np.zeros(2))
    executed_a_tilde: list[np.ndarray] = []
    with h5py.File(args.rollouts, "r") as handle:
        for name in handle["data"]:
            demo = handle["data"][name]
            if "labels" not in demo or "binary" not in demo["labels"]:
                raise SystemExit(f"{args.rollouts}: {name} has no labels; run `safefilter label` first")
            labels, stats = demo["labels"], families[str(demo.attrs["task"])]
            binary, candidate = labels["binary"][()], labels["candidate_index"][()]
            stats.update(episodes=1, successes=int(demo.attrs["success"]), steps=len(demo["actions"]))
            stats.update(chunks=len(binary), negatives=int(np.sum(binary == 0)))
            if demo.attrs["failed"]:
                stats["failure " + str(demo.attrs["failure"])] += 1
            outcome = "success" if demo.attrs["success"] else ("failure" if demo.attrs["failed"] else "timeout")
            for kind, rows in (("executed", candidate < 0), ("candidate", candidate >= 0)):
                by_outcome[(kind, outcome)] += [np.sum(binary[rows] == 0), np.sum(rows)]
            executed_a_tilde.append(labels["advantage_tilde"][()][candidate < 0])
    total: Counter = Counter()
    for family in sorted(families):
        stats = families[family]
        total.update(stats)
        _print_row(family, stats)
    _print_row("all", total)
    for (kind, outcome), (negatives, rows) in sorted(by_outcome.items()):
        print(f"{kind} chunks of {outcome} episodes: {int(rows)}, {100 * negatives / max(rows, 1):.1f} % negative")
    values = np.percentile(np.concatenate(executed_a_tilde), PERCENTILES)
    listed = " / ".join(f"{v:.2f}" for v in values)
    print(f"Ã of executed chunks, percentiles {'/'.join(map(str, PERCENTILES))}: {listed}")


def _print_row(name: str, stats: Counter) -> None:
    failures = {k.removeprefix("failure "): v for k, v in stats.items() if k.startswith("failure ")}
    print(
        f"{name}: {stats['episodes']} episodes, success {100 * stats['successes'] / stats['episodes']:.1f} %,"
        f" failures {dict(sorted(failures.items()))}, {stats['steps']} steps, {stats['chunks']} labelled chunks,"
        f" {100 * stats['negatives'] / stats['chunks']:.1f} % negative"
    )


if __name__ == "__main__":
    main()
