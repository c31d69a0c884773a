"""Merging rollouts files: renumbered episodes, env_args, labels kept on request, bad shards refused."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from _rollouts_data import CONFIG, assert_episode_equal, critic, episode_a, episode_b, toy_rollouts

from safefilter.core import DatasetError, InputError
from safefilter.data.label_file import label_file
from safefilter.data.rollouts.merge import merge_shards
from safefilter.data.rollouts.read import episode_count, read_episode, read_labels
from safefilter.data.rollouts.write import write_episodes


@pytest.fixture
def rollouts(tmp_path: Path) -> Path:
    return toy_rollouts(tmp_path)


def test_merge_shards(rollouts: Path, tmp_path: Path) -> None:
    label_file(rollouts, critic, CONFIG)
    other = tmp_path / "other.hdf5"
    write_episodes(other, [episode_b()], env_args={"env_name": "toy"})
    out = tmp_path / "merged.hdf5"
    assert merge_shards([rollouts, other], out) == 3
    assert episode_count(out) == 3
    for i, want in enumerate([episode_a(), episode_b(), episode_b()]):
        assert_episode_equal(read_episode(out, i), want)
    assert read_labels(out, 0) is None
    with h5py.File(out, "r") as f:
        assert f["data"].attrs["total"] == 14
        assert json.loads(f.attrs["env_args"]) == {"env_name": "toy"}
    merge_shards([other, rollouts], out, keep_labels=True)
    assert read_labels(out, 0) is None
    np.testing.assert_array_equal(read_labels(out, 2)[0]["candidate_index"], [-1, -1, 0, 1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["merged.hdf5", "other.hdf5", "rollouts.hdf5"]


def test_differing_env_args_are_kept_per_shard(rollouts: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.hdf5"
    write_episodes(other, [episode_b()], env_args={"env_name": "other"})
    out = tmp_path / "merged.hdf5"
    merge_shards([rollouts, other], out)
    with h5py.File(out, "r") as f:
        assert json.loads(f.attrs["env_args"]) == {"merged": [{"env_name": "toy"}, {"env_name": "other"}]}


def test_a_bad_shard_is_refused_and_nothing_is_written(rollouts: Path, tmp_path: Path) -> None:
    out = tmp_path / "merged.hdf5"
    with pytest.raises(InputError, match="shard_paths"):
        merge_shards([], out)
    with pytest.raises(DatasetError, match="no such rollouts file"):
        merge_shards([rollouts, tmp_path / "missing.h5"], out)
    with h5py.File(rollouts, "r+") as f:
        f["data/demo_0"].attrs["t_fail"] = 99  # readable, but not an episode write_episodes would write
    with pytest.raises(DatasetError, match=r"demo_0\.t_fail: expected 0 <= t_fail <= T = 6"):
        merge_shards([rollouts], out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rollouts.hdf5"]
