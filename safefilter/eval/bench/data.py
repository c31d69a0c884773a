"""``safefilter bench data``: labelled chunks per second on one core, with and without images and branches."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

from safefilter.data.critic.features import feature_dim
from safefilter.data.critic.model import Critic
from safefilter.data.critic.network import ValueNetwork
from safefilter.data.label_file import label_file
from safefilter.data.parallel import RunSpec, generate
from safefilter.data.policy import get_profile
from safefilter.data.rollout import RolloutConfig
from safefilter.eval.bench.report import report_title


def bench_data(episodes_per_family: int = 10, seed: int = 0, quick: bool = False, profile: str | None = None) -> str:
    """Labelled chunks per second on one core: rollouts plus labelling, with and without images.

    A labelled chunk is one row of the label datasets: every executed window of K actions (stride 1) plus, with
    counterfactual branches, every candidate of every planning step.

    Args:
        episodes_per_family: Episodes of each task family (one shard per family, as in a run).
        seed: Seed of the episodes.
        quick: One episode per family, for smoke tests.
        profile: The base policy's pace (None: the default).

    Returns:
        A Markdown report (also printed by the CLI).
    """
    pace = get_profile(profile).name
    torch.set_num_threads(1)
    if quick:
        episodes_per_family = 1
    lines = [report_title("data"), ""]
    lines.append(
        f"One process (one core), all four families x {episodes_per_family} episodes (one shard each, as in a run),"
        f" K=5, N=5 candidates, 64x64 camera at planning steps, base-policy profile {pace}."
    )
    lines.append("")
    for images in (False, True):
        for counterfactual in (False, True):
            spec = RunSpec(
                episodes_per_family=episodes_per_family,
                seed=seed,
                shard_size=episodes_per_family,
                rollout=RolloutConfig(counterfactual=counterfactual, render_images=images, profile=pace),
            )
            with tempfile.TemporaryDirectory(prefix="safefilter_bench_data_") as folder:
                start = time.perf_counter()
                merged = generate(spec, folder, workers=1, progress=False)
                rolled = time.perf_counter() - start
                network = ValueNetwork(feature_dim(9, 4))
                critic = Critic(network, n_tasks=4, n_joints=9)
                summary = label_file(Path(merged), critic, task_count=4, stride=1)
                total = time.perf_counter() - start
            rows = int(summary["rows"])
            lines.append(
                f"- images {'on ' if images else 'off'}, counterfactual {'on ' if counterfactual else 'off'}:"
                f" {rows} labelled chunks in {total:.1f} s (rollouts {rolled:.1f} s) ="
                f" **{rows / total:.0f} chunks/s/core**"
            )
    return "\n".join(lines)
