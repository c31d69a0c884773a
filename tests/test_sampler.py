"""The batch samplers: exact negative shares, DDP sharding, whole candidate groups."""

from __future__ import annotations

import numpy as np
import pytest

from safefilter.core import InputError
from safefilter.learned.sampler import BalancedBatchSampler, GroupBatchSampler, UniformBatchSampler


def test_balanced_batches_hold_exactly_30_percent_negatives() -> None:
    labels = np.r_[np.zeros(13, np.int8), np.ones(187, np.int8)]  # 6.5% negatives: they must be oversampled
    sampler = BalancedBatchSampler(labels, batch_size=20, negative_share=0.3, seed=1)
    assert sampler.n_negative == 6 and len(sampler) == 14  # ceil(187 / 14)
    seen = []
    for batch in sampler:
        assert batch.size == 20
        assert int(np.sum(labels[batch] == 0)) == 6
        seen.append(batch)
    assert set(np.concatenate(seen)[labels[np.concatenate(seen)] == 1].tolist()) == set(range(13, 200))
    sampler.set_epoch(0)
    np.testing.assert_array_equal(np.concatenate(list(sampler)), np.concatenate(seen))
    sampler.set_epoch(1)
    assert not np.array_equal(np.concatenate(list(sampler)), np.concatenate(seen))
    # round(0.3 * 512) = 154 (153.6 rounds up)
    assert BalancedBatchSampler(labels, batch_size=512).n_negative == 154
    with pytest.raises(InputError, match="negative"):
        BalancedBatchSampler(np.ones(5, np.int8), batch_size=4)


def test_ddp_sharding_splits_the_global_batches() -> None:
    labels = np.r_[np.zeros(30, np.int8), np.ones(70, np.int8)]
    whole = list(BalancedBatchSampler(labels, 10, seed=2))
    ranks = [list(BalancedBatchSampler(labels, 10, seed=2, rank=r, world_size=2)) for r in range(2)]
    assert len(ranks[0]) == len(ranks[1]) == 5  # 10 global batches -> 5 per rank
    for i in range(5):
        np.testing.assert_array_equal(ranks[0][i], whole[2 * i])
        np.testing.assert_array_equal(ranks[1][i], whole[2 * i + 1])
    uniform = [list(UniformBatchSampler(25, 4, seed=0, rank=r, world_size=2)) for r in range(2)]
    assert len(uniform[0]) == len(uniform[1]) == 4  # ceil(25/4) = 7 global -> 4 per rank (wrapped)


def test_group_batches_are_whole_groups() -> None:
    groups = np.array([0, 0, 0, 1, 2, 2, 3, 3, 3, 3])
    sampler = GroupBatchSampler(groups, groups_per_batch=2, num_batches=5, seed=0)
    batches = list(sampler)
    assert len(batches) == 5
    for batch in batches:
        ids = groups[batch]
        assert 1 not in ids.tolist()  # singleton groups are never drawn
        for g in set(ids.tolist()):
            assert np.sum(ids == g) == np.sum(groups == g)


def test_every_sampler_takes_the_batch_count_from_one_place() -> None:
    labels = np.array([1] * 70 + [0] * 30)
    balanced = BalancedBatchSampler(labels, batch_size=10, negative_share=0.3)
    assert balanced.global_batches() == 10  # 70 positives, 7 per batch
    assert BalancedBatchSampler(labels, 10, 0.3, batches_per_epoch=4).global_batches() == 4
    assert UniformBatchSampler(95, batch_size=10).global_batches() == 10
    assert len(UniformBatchSampler(95, batch_size=10, world_size=3, rank=2)) == 4
    groups = GroupBatchSampler(np.repeat(np.arange(6), 2), groups_per_batch=2, num_batches=7)
    assert groups.global_batches() == 7 and len(list(groups)) == 7
    for bad in (0, True, 2.5):
        with pytest.raises(InputError, match="batches_per_epoch"):
            UniformBatchSampler(95, batch_size=10, batches_per_epoch=bad)
    with pytest.raises(InputError, match="num_batches"):
        GroupBatchSampler(np.repeat(np.arange(6), 2), groups_per_batch=2, num_batches=0)
