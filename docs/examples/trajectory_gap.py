"""Trajectory pass rates of verifiers on fresh episodes, at their τ_p and over a sweep of τ_p.

The trajectory pass rate of an episode is the share of its executed chunks that a verifier passes
(``learned.metrics.trajectory_pass_rates``, the paper's trajectory table); issue 14's target is a gap of at least
0.30 between successful and failed episodes. A run's own test split has only 10-22 episodes; this scores every
executed chunk of a rollout that no verifier was trained on, so that all its episodes count, and sweeps τ_p to show
the largest gap each verifier reaches at any threshold (not only at its own), with the labels' own gap beside it
(a verifier that agreed with every label of the file).

Each verifier is ``NAME=DIR``: a verifier checkpoint (a pretrained filter folder such as ``data/defaults/filter``,
whose ``filter.json`` gives the deployed τ_p, or a ``safefilter train`` run's ``verifier/``, whose recorded
τ_p is used). A verifier that reads the camera needs a rollout recorded with images.

Run (a fresh labelled rollout on layouts no verifier saw, e.g. ``safefilter rollout runs/fresh
--episodes-per-family 25 --seed 2 && safefilter label runs/fresh/rollouts.h5``)::

    .venv/bin/python docs/examples/trajectory_gap.py runs/fresh/rollouts.h5 \\
        "shipped=data/defaults/filter" "state only=data/defaults/filter_state" --plot docs/results/trajectory_gap.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from safefilter.eval.ablation import executed_mask
from safefilter.learned.calibrate import calibration_from_dict
from safefilter.learned.checkpoint import load_checkpoint
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.evaluate import predict
from safefilter.learned.metrics import trajectory_pass_rates
from safefilter.pretrained import read_filter_config

#: τ_p grid of the sweep: dense near 1, where calibrated verifiers on rare negatives put their thresholds.
TAU_GRID = np.unique(np.concatenate([np.linspace(0.0, 0.9, 91), 1.0 - np.geomspace(0.1, 1e-4, 60)]))


def _deployed_tau(directory: Path, meta: dict) -> float:
    if (directory / "filter.json").is_file():
        return float(read_filter_config(directory)["tau_p"])
    return float(meta["thresholds"]["tau_p"])


def _gap(passed: np.ndarray, episodes: np.ndarray, success: np.ndarray) -> tuple[float, float, float]:
    rates = trajectory_pass_rates(passed, episodes, success)
    ok, failed = rates["pass_rate_success_episodes"], rates["pass_rate_failed_episodes"]
    return ok, failed, ok - failed


def score(rollouts: str, name: str, directory: Path, with_precheck: bool) -> dict:
    """Pass probabilities of every executed chunk of ``rollouts`` under one verifier, and its gap per τ_p.

    With ``with_precheck`` a chunk passes only if the deployed kinematic precheck (its verdict recorded by the
    rollout) passes it too: what the layered filter, rather than the verifier alone, judges valid.
    """
    model, meta = load_checkpoint(directory)
    images = bool(model.backbone.uses_image)
    table = ChunkTable.from_files(rollouts, state_spec=model.config.state_spec, with_images=images, progress=False)
    every = np.arange(len(table))
    rows = every[executed_mask(table, every)]
    logits, _ = predict(model, table, rows)
    p = calibration_from_dict(meta["calibration"]).apply(logits)
    episodes = table.episode[rows]
    success = table.episode_success[episodes]
    if with_precheck:
        p = np.where(table.passes_precheck[rows], p, -1.0)
    tau = _deployed_tau(directory, meta)
    sweep = np.array([_gap(p >= t, episodes, success) for t in TAU_GRID])
    labels = _gap(table.binary[rows] == 1, episodes, success)
    return {
        "name": name,
        "tau_p": tau,
        "at_tau_p": _gap(p >= tau, episodes, success),
        "best": (float(TAU_GRID[int(np.argmax(sweep[:, 2]))]), float(np.max(sweep[:, 2]))),
        "sweep": sweep,
        "labels": labels,
        "episodes": (int(np.unique(episodes[success]).size), int(np.unique(episodes[~success]).size)),
    }


def plot(results: list[dict], out: Path) -> None:
    figure, axis = plt.subplots(figsize=(6.4, 4.0))
    for result in results:
        (line,) = axis.plot(TAU_GRID, result["sweep"][:, 2], label=result["name"])
        axis.plot([result["tau_p"]], [result["at_tau_p"][2]], "o", color=line.get_color())
    axis.axhline(0.30, color="k", linestyle="--", linewidth=0.8, label="target 0.30")
    axis.axhline(
        results[0]["labels"][2], color="gray", linestyle=":", linewidth=0.8, label="the file's labels' own gap"
    )
    axis.set_xscale("logit")
    axis.set_xlim(0.05, 1 - 1e-4)
    axis.set_xlabel("τ_p (logit scale; dots: each verifier's deployed τ_p)")
    axis.set_ylabel("pass rate, successful − failed episodes")
    axis.legend(fontsize=8, loc="center right")
    axis.grid(alpha=0.3)
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=120)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rollouts", help="a labelled rollouts file of episodes the verifiers did not train on")
    parser.add_argument("verifiers", nargs="+", metavar="NAME=DIR")
    parser.add_argument("--plot", type=Path, help="write the gap-against-τ_p figure here")
    parser.add_argument(
        "--with-precheck",
        action="store_true",
        help="a chunk passes only if the recorded precheck verdict passes it too",
    )
    args = parser.parse_args()
    results = []
    for spec in args.verifiers:
        name, _, directory = spec.rpartition("=")
        results.append(score(args.rollouts, name or directory, Path(directory), args.with_precheck))
    n_ok, n_failed = results[0]["episodes"]
    labels = results[0]["labels"]
    print(
        f"{n_ok} successful, {n_failed} failed episodes; the labels' own pass rates {labels[0]:.3f} / "
        f"{labels[1]:.3f}, gap {labels[2]:.3f}"
    )
    print("verifier | deployed τ_p | pass rate successful / failed | gap | largest gap over τ_p (at τ_p)")
    for r in results:
        ok, failed, gap = r["at_tau_p"]
        print(
            f"{r['name']} | {r['tau_p']:.4g} | {ok:.3f} / {failed:.3f} | {gap:.3f} | "
            f"{r['best'][1]:.3f} ({r['best'][0]:.4g})"
        )
    if args.plot:
        plot(results, args.plot)


if __name__ == "__main__":
    main()
