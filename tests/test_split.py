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
