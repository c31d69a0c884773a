"""The episode split: disjoint by episode, each split at least its fraction, seeded."""

from __future__ import annotations

import numpy as np
from _learned_data import synthetic_table

from safefilter.learned.split import split_by_episode


def test_split_by_episode_is_disjoint_and_large_enough() -> None:
    table = synthetic_table(contexts=400)
    split = split_by_episode(table, test_frac=0.08, val_frac=0.1, seed=3)
    episodes = {name: set(table.episode[getattr(split, name)].tolist()) for name in ("train", "val", "test")}
    assert not (episodes["train"] & episodes["val"]) and not (episodes["train"] & episodes["test"])
    assert not (episodes["val"] & episodes["test"])
    assert split.train.size + split.val.size + split.test.size == len(table)
    assert split.test.size >= 0.08 * len(table) and split.val.size >= 0.1 * len(table)
    assert set(split.test_episodes.tolist()) == episodes["test"]
    again = split_by_episode(table, test_frac=0.08, val_frac=0.1, seed=3)
    np.testing.assert_array_equal(again.test, split.test)


def test_families_too_small_for_three_splits_are_pooled() -> None:
    # LIBERO-Spatial with 2 episodes per task: stratified per task, one would go to test and one to validation,
    # leaving nothing to train on.
    table = synthetic_table(contexts=80)  # 20 episodes of 4 contexts
    table.episode_task_id[:] = np.arange(20) // 2  # 10 tasks, 2 episodes each
    split = split_by_episode(table, test_frac=0.08, val_frac=0.08, seed=0)
    episodes = {name: set(table.episode[getattr(split, name)].tolist()) for name in ("train", "val", "test")}
    assert all(episodes.values()) and len(episodes["train"]) >= 14
    assert not (episodes["train"] & episodes["val"]) and not (episodes["val"] & episodes["test"])
    assert split.test.size >= 0.08 * len(table) and split.val.size >= 0.08 * len(table)
    table.episode_task_id[:] = np.arange(20) // 10  # 2 tasks of 10 episodes: stratified as before
    split = split_by_episode(table, test_frac=0.08, val_frac=0.08, seed=0)
    tested = table.episode_task_id[np.unique(table.episode[split.test])]
    assert set(tested.tolist()) == {0, 1}  # each family in the test split
