"""How the causal labels' horizon sets the trajectory pass-rate gap that a verifier agreeing with them can reach.

A causal label marks a chunk negative when the chunk, or the fixed continuation after it, fails within K + h
steps (docs/data.md). The recorded ``t_fail`` of every scored candidate gives the label for every horizon h up to
the rollout's H at once. For each h this prints the negative share of all candidates and of the executed ones, and
the labels' own trajectory pass rates (the mean share of positive executed chunks per successful and per failed
episode, as ``learned.metrics.trajectory_pass_rates`` computes it for a verifier): the gap a verifier that agreed
with every label would show.

It also prints what a verifier that agreed with every label would cost the resampling scheduler: the share of
planning steps whose N recorded candidates are all negative (every resample rejected: the argmax-Â fallback or the
hold decides) and the mean attempts per step (the first positive candidate's rank, N when there is none).

For comparison it prints the same for the paper's non-causal window rule: an executed chunk is negative when the
*episode* fails within K + h steps after the chunk's start (which also penalises chunks whose successors caused the
failure), another candidate when its own K-step branch fails.

``--truncate H OUT`` writes a copy whose recorded failures are cut to K + H steps: the failure labels of a rollout
made with ``--horizon H`` on the same episodes (the recorded returns, the target of Â, keep the long horizon).

Run (a rollout with a long horizon, e.g. ``safefilter rollout runs/causal_h200 --episodes-per-family 15
--horizon 200 --no-images --seed 1``)::

    .venv/bin/python docs/examples/label_horizon.py runs/causal_h200/rollouts.h5
    .venv/bin/python docs/examples/label_horizon.py runs/causal_h200/rollouts.h5 --truncate 20 runs/h20/rollouts.h5
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import h5py
import numpy as np

from safefilter.learned.metrics import trajectory_pass_rates

HORIZONS = (0, 5, 10, 20, 40, 80, 120, 200)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rollouts")
    parser.add_argument("--horizons", default=",".join(map(str, HORIZONS)), help="comma-separated h [steps]")
    parser.add_argument("--truncate", nargs=2, metavar=("H", "OUT"), help="write a copy cut to K + H steps")
    args = parser.parse_args()
    if args.truncate:
        _truncate(args.rollouts, int(args.truncate[0]), Path(args.truncate[1]))
        return
    horizons = [int(h) for h in args.horizons.split(",")]
    rows = _read(args.rollouts)
    k = rows["K"]
    print(f"{len(np.unique(rows['episode']))} episodes, {int(np.sum(rows['executed']))} executed chunks, K = {k}")
    print(
        "rule | h [steps] | negatives (all / executed) | pass rate successful / failed episodes | gap | "
        "steps with every candidate negative | attempts per step"
    )
    for rule in ("causal", "window"):
        for h in horizons:
            if rule == "causal":
                negative = rows["failed"] & (rows["t_fail"] <= k + h)
            else:
                # the paper's two rules: the executed chunk takes the episode's failure window, the other
                # candidates only their own K-step branch
                window = rows["episode_failed"] & (rows["episode_t_fail"] - rows["t"] <= k + h)
                own = rows["failed"] & (rows["t_fail"] <= k)
                negative = np.where(rows["executed"], window, own)
            ex = rows["executed"]
            rates = trajectory_pass_rates(~negative[ex], rows["episode"][ex], rows["success"][ex])
            ok, bad = rates["pass_rate_success_episodes"], rates["pass_rate_failed_episodes"]
            all_negative, attempts = _oracle_scheduler(negative, rows["group"])
            print(
                f"{rule} | {h} | {100 * negative.mean():.1f} % / {100 * negative[ex].mean():.1f} % | "
                f"{ok:.3f} / {bad:.3f} | {ok - bad:.3f} | {100 * all_negative:.1f} % | {attempts:.2f}"
            )


def _oracle_scheduler(negative: np.ndarray, group: np.ndarray) -> tuple[float, float]:
    """Share of groups with no positive candidate, and mean attempts (first positive's rank, or N) per group."""
    n = np.bincount(group)
    first = np.full(len(n), np.iinfo(np.int64).max)
    rank = np.arange(len(group)) - np.searchsorted(group, group)  # position within its group (rows are grouped)
    np.minimum.at(first, group[~negative], rank[~negative])
    none = first == np.iinfo(np.int64).max
    return float(none.mean()), float(np.where(none, n, first + 1).mean())


def _truncate(path: str, horizon: int, out: Path) -> None:
    """Copy ``path`` to ``out`` with every failure after K + horizon steps of its chunk removed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, out)
    with h5py.File(out, "r+") as handle:
        for name in handle["data"]:
            outcomes = handle["data"][name]["candidates/outcomes"]
            k = handle["data"][name]["candidates/chunks"].shape[2]
            late = outcomes["t_fail"][()] > k + horizon
            outcomes["failed"][late] = False
            outcomes["t_fail"][late] = -1
    print(f"{out}: failures after K + {horizon} steps removed")


def _read(path: str) -> dict[str, np.ndarray]:
    """One row per scored candidate: its episode, planning step, outcome, and whether it was executed."""
    keys = ("group", "episode", "t", "failed", "t_fail", "executed", "success", "episode_failed", "episode_t_fail")
    columns: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    k, groups = None, 0
    with h5py.File(path, "r") as handle:
        for index, name in enumerate(sorted(handle["data"], key=lambda n: int(n.split("_")[-1]))):
            demo = handle["data"][name]
            if "candidates" not in demo or "outcomes" not in demo["candidates"]:
                raise SystemExit(f"{path}: {name} has no scored candidates (rollout with --outcomes expert)")
            cand = demo["candidates"]
            # (G, N, M) -> (G, N): the share of the M continuations that failed within K + h must reach 1/2,
            # as the label y = 1[F < 0.5] asks; the expert continuation has M = 1
            failed = cand["outcomes/failed"][()].astype(bool)
            t_fail = np.where(failed, cand["outcomes/t_fail"][()], np.iinfo(np.int64).max)
            t = cand["t"][()]
            k = cand["chunks"].shape[2]
            executed = np.zeros(failed.shape[:2], dtype=bool)
            executed[np.arange(len(t)), cand["executed"][()]] = True
            shape = failed.shape[:2]
            attrs = demo.attrs
            groups += len(t)
            columns["group"].append(groups - len(t) + np.broadcast_to(np.arange(len(t))[:, None], shape))
            columns["episode"].append(np.full(shape, index))
            columns["t"].append(np.broadcast_to(t[:, None], shape))
            # the smallest h at which half the continuations have failed: the median-rank failure step
            half = np.sort(t_fail, axis=-1)[..., (t_fail.shape[-1] - 1) // 2]
            columns["failed"].append(half < np.iinfo(np.int64).max)
            columns["t_fail"].append(half)
            columns["executed"].append(executed)
            columns["success"].append(np.full(shape, bool(attrs["success"])))
            columns["episode_failed"].append(np.full(shape, bool(attrs["failed"])))
            columns["episode_t_fail"].append(np.full(shape, int(attrs["t_fail"])))
    out = {key: np.concatenate([v.ravel() for v in values]) for key, values in columns.items()}
    out["K"] = np.int64(k)
    return out


if __name__ == "__main__":
    main()
