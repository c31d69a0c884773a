"""Negative causes: every chunk is attributed to its own branch's failure, a later one, or none; AUC per cause."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _learned_data import K, tiny_rollouts

from safefilter.data.label_file import label_file
from safefilter.data.labels import LabelConfig
from safefilter.data.outcomes import OutcomeConfig
from safefilter.data.policy import env_and_policy
from safefilter.data.rollout import RolloutConfig, rollout_episode
from safefilter.data.rollouts.read import read_episode
from safefilter.data.rollouts.write import write_episodes
from safefilter.eval.causes import CAUSES, auc_by_cause, negative_causes
from safefilter.learned.chunk_table import ChunkTable


def test_paper_labels_blame_the_executed_chunks_before_the_failure(tmp_path: Path) -> None:
    path = tiny_rollouts(tmp_path / "rollouts.h5", episodes=6)
    table = ChunkTable.from_files(path, with_images=False, progress=False)
    cause = negative_causes(table)
    for row in range(len(table)):
        episode = read_episode(path, int(table.episode[row]))
        t = int(table.chunk_start[row])
        executed = table.candidate_index[row] <= 0  # the main row, or candidate 0, the executed one in tiny files
        if executed and episode.failed and 0 < episode.t_fail - t <= K:
            assert cause[row] == 0
        elif executed and episode.failed and episode.t_fail >= t + K:
            assert cause[row] == 1
        else:
            assert cause[row] == 2  # tiny candidates never fail their own branch


def test_causal_labels_use_each_candidates_own_outcome(tmp_path: Path) -> None:
    env, policy = env_and_policy("reach", render_images=False)
    config = RolloutConfig(render_images=False, outcomes=OutcomeConfig(horizon=10))
    episodes = [rollout_episode(env, policy, seed, config) for seed in (1, 2)]
    env.close()
    path = tmp_path / "scored.h5"
    write_episodes(path, episodes)
    label_file(path, None, LabelConfig(mode="causal", pass_label="failure"))
    table = ChunkTable.from_files(path, with_images=False, progress=False)
    cause = negative_causes(table)
    expected = []
    for row in range(len(table)):
        group = {g.t: g for g in episodes[int(table.episode[row])].candidates}[int(table.chunk_start[row])]
        n = int(table.candidate_index[row])
        expected.append(0 if group.failed[n] else 1 if group.outcomes.failed[n].any() else 2)
    np.testing.assert_array_equal(cause, expected)
    assert 2 in set(cause.tolist())


def test_auc_by_cause_ranks_each_cause_against_all_positives() -> None:
    valid = np.array([1, 1, 1, 0, 0, 0, 0], dtype=bool)
    cause = np.array([2, 2, 2, 0, 0, 1, 1])
    scores = np.array([0.9, 0.8, 0.7, 0.1, 0.2, 0.85, 0.6])  # causes 0 perfectly, cause 1 half
    report = auc_by_cause(scores, valid, cause)
    assert list(report) == list(CAUSES)
    assert report["chunk failure"] == {"share_of_negatives": 0.5, "negatives": 2, "auc": 1.0}
    assert report["later failure"]["auc"] == pytest.approx(4 / 6)
    assert report["no failure"]["auc"] is None and report["no failure"]["negatives"] == 0
