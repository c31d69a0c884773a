"""Training data: loading labelled chunks, the episode split and the batch samplers."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from _learned_data import synthetic_table, tiny_rollouts

from safefilter.core import InputError
from safefilter.learned.batch import StateSpec
from safefilter.learned.sampler import (
    BalancedBatchSampler,
    ChunkTable,
    GroupBatchSampler,
    UniformBatchSampler,
    split_by_episode,
)


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_rollouts(tmp_path_factory.mktemp("sampler") / "tiny.h5")


def test_chunk_table_matches_the_file(rollouts: Path) -> None:
    table = ChunkTable.from_files(rollouts, progress=False)
    with h5py.File(rollouts, "r") as f:
        rows = sum(f[f"data/demo_{i}/labels/chunk_start"].shape[0] for i in range(12))
        demo = f["data/demo_1"]
        labels = {k: demo["labels"][k][()] for k in ("chunk_start", "candidate_index", "binary")}
        actions, cand = demo["actions"][()], demo["candidates/chunks"][()]
        obs = {k: demo["obs"][k][()] for k in demo["obs"]}
    assert len(table) == rows and table.chunk_len == 5 and table.action_dim == 7 and table.state_dim == 47
    assert table.state_sizes == (9, 7, 28, 3)
    mine = np.flatnonzero(table.episode == 1)
    np.testing.assert_array_equal(table.chunk_start[mine], labels["chunk_start"])
    np.testing.assert_array_equal(table.binary[mine], labels["binary"])
    for j, (t, n) in zip(mine, zip(labels["chunk_start"], labels["candidate_index"])):
        want = actions[t : t + 5] if n < 0 else cand[[5, 10].index(t), n]
        np.testing.assert_allclose(table.chunks[j], want.astype(np.float32))
        np.testing.assert_allclose(table.context_states[table.context[j]], StateSpec().vector_from_obs(obs, int(t)))
        np.testing.assert_array_equal(table.context_images[table.context[j]], obs["agentview_rgb"][t])
    # Candidates and the executed chunk at t = 5 share one context (= group id).
    at5 = mine[table.chunk_start[mine] == 5]
    assert len(at5) == 4 and len(set(table.context[at5].tolist())) == 1
    assert table.tasks == {0: "reach", 1: "push"} and table.episode_success.tolist()[:3] == [False, True, True]
    batch = table.batch(mine[:3])
    assert batch.images.shape == (3, 64, 64, 3) and batch.instructions == ["push the block"] * 3
    no_images = ChunkTable.from_files(rollouts, progress=False, with_images=False, max_episodes=2)
    assert no_images.context_images is None and set(no_images.episode.tolist()) == {0, 1}
    with pytest.raises(InputError, match="obs"):
        ChunkTable.from_files(rollouts, StateSpec(("joint_pos", "wrist_camera")), progress=False)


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
