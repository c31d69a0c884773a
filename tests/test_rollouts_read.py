"""The one rollouts-file reader: whole episodes, the robomimic layout, the pieces other packages read, errors."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from _rollouts_data import assert_episode_equal, episode_a, episode_b, toy_rollouts, write_robomimic

from safefilter.core import DatasetError, InputError
from safefilter.data.rollouts.read import (
    candidate_arrays,
    demo_groups,
    episode_actions,
    episode_attr,
    episode_count,
    episode_labels,
    episode_length,
    episode_meta,
    iter_episodes,
    obs_keys,
    obs_rows,
    open_rollouts,
    read_episode,
    read_labels,
    rollout_profile,
)
from safefilter.data.rollouts.write import write_episodes


@pytest.fixture
def rollouts(tmp_path: Path) -> Path:
    return toy_rollouts(tmp_path)


def test_round_trip(rollouts: Path) -> None:
    assert episode_count(rollouts) == 2
    assert_episode_equal(read_episode(rollouts, 0), episode_a())
    assert_episode_equal(read_episode(rollouts, 1), episode_b())
    for got, want in zip(iter_episodes(rollouts), [episode_a(), episode_b()]):
        assert_episode_equal(got, want)
    with h5py.File(rollouts, "r") as f:
        assert f.attrs["format"] == "safefilter-rollouts"
        assert f.attrs["format_version"] == 1
        assert json.loads(f.attrs["env_args"]) == {"env_name": "toy"}
        assert f["data"].attrs["total"] == 10
        assert f["data/demo_0"].attrs["num_samples"] == 6
        assert f["data/demo_0/obs/agentview_rgb"].shape == (7, 8, 8, 3)
        assert f["data/demo_1/candidates/chunks"].shape == (1, 2, 2, 7)
        assert f["data/demo_1/candidates/end_obs/joint_pos"].shape == (1, 2, 7)
        assert_episode_equal(read_episode(f, 1), episode_b())  # an open file works too
    with pytest.raises(InputError, match="index"):
        read_episode(rollouts, 2)


def test_the_pieces_of_an_episode(rollouts: Path) -> None:
    a, b = episode_a(), episode_b()
    with open_rollouts(rollouts) as handle:
        demos = demo_groups(handle)
        assert list(demos) == ["demo_0", "demo_1"]
        first, second = demos.values()
        assert episode_meta(second) == {"instruction": "open the drawer", "task": "open", "task_id": 1, "seed": 12}
        assert episode_attr(first, "failure", "") == "collision" and episode_attr(first, "absent", 7) == 7
        assert episode_length(first) == 6
        np.testing.assert_array_equal(episode_actions(first), a.actions)
        assert set(obs_keys(first)) == {"agentview_rgb", "joint_pos", "goal"}
        np.testing.assert_array_equal(obs_rows(first, "joint_pos", [4, 0, 6]), a.obs["joint_pos"][[4, 0, 6]])
        assert obs_rows(first, "agentview_rgb", []).shape == (0, 8, 8, 3)
        assert candidate_arrays(first) == ({}, {})
        arrays, end_obs = candidate_arrays(second, ("t", "chunks"), end_obs=())
        assert set(arrays) == {"t", "chunks"} and end_obs == {}
        np.testing.assert_array_equal(arrays["chunks"][0], b.candidates[0].chunks)
        _, end_obs = candidate_arrays(second, (), end_obs=["joint_pos"])
        np.testing.assert_array_equal(end_obs["joint_pos"][0], b.candidates[0].end_obs["joint_pos"])
        assert episode_labels(first) is None
        with pytest.raises(DatasetError, match="wrist"):
            obs_rows(first, "wrist", [0])
        with pytest.raises(DatasetError, match="rows up to 7"):
            obs_rows(first, "joint_pos", [7])


def test_robomimic_layout_is_read(tmp_path: Path) -> None:
    path = tmp_path / "libero.hdf5"
    states = write_robomimic(path)
    assert episode_count(path) == 2
    episode = read_episode(path, 0)  # demo_1
    assert episode.length == 6
    np.testing.assert_array_equal(episode.obs["joint_states"], states[0])
    assert episode.obs["agentview_rgb"].shape == (7, 8, 8, 3)
    np.testing.assert_array_equal(episode.collisions, np.zeros(7))
    assert episode.instruction == "put the bowl on the plate"
    assert (episode.task, episode.task_id, episode.success, episode.failed) == ("libero_bowl", 0, True, False)
    assert rollout_profile(path) is None  # not made by safefilter rollout
    with open_rollouts(path) as handle:
        demo = demo_groups(handle)["demo_1"]
        # x_T of the robomimic layout is next_obs[T-1]
        np.testing.assert_array_equal(obs_rows(demo, "joint_states", [4, 6]), states[0][[4, 6]])
        assert obs_rows(demo, "agentview_rgb", [0, 6]).shape == (2, 8, 8, 3)


def test_rollout_profile_from_env_args(rollouts: Path, tmp_path: Path) -> None:
    episodes = list(iter_episodes(rollouts))
    for env_args, expected in (
        ({"rollout": {"K": 5, "profile": "slow"}}, "slow"),
        ({"rollout": {"K": 5}}, "fast"),  # written before profiles existed
        ({"merged": [{"rollout": {"profile": "slow"}}, {"rollout": {"profile": "fast"}}]}, None),
        ({}, None),
    ):
        path = tmp_path / "profile.h5"
        write_episodes(path, episodes, env_args=env_args)
        assert rollout_profile(path) == expected, env_args


def _drop(name: str) -> Callable[[h5py.Group], None]:
    def damage(demo: h5py.Group) -> None:
        del demo[name]

    return damage


def _replace(name: str, value: np.ndarray) -> Callable[[h5py.Group], None]:
    def damage(demo: h5py.Group) -> None:
        del demo[name]
        demo.create_dataset(name, data=value)

    return damage


def _half_labels(demo: h5py.Group) -> None:
    demo.create_dataset("labels/chunk_start", data=np.zeros(1, dtype=np.int64))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_drop("actions"), "no 'actions'"),
        (_drop("rewards"), "no 'rewards'"),
        (_drop("obs"), "no 'obs'"),
        (_replace("obs/goal", np.zeros((3, 3))), r"obs/goal: expected T\+1 = 7 rows"),
        (_replace("collisions", np.zeros(2)), r"collisions: expected shape \(T\+1,\)"),
        (_half_labels, r"labels: missing \['advantage'"),
    ],
)
def test_a_malformed_episode_raises_dataset_error(
    tmp_path: Path, damage: Callable[[h5py.Group], None], message: str
) -> None:
    path = tmp_path / "damaged.h5"
    write_episodes(path, [episode_a()])
    with h5py.File(path, "r+") as f:
        damage(f["data/demo_0"])
    with pytest.raises(DatasetError, match=message) as caught:
        read_labels(path, 0) if damage is _half_labels else read_episode(path, 0)
    assert f"{path}:/data/demo_0" in str(caught.value)  # the message names the file and the episode


def test_a_missing_or_foreign_file_raises_dataset_error(rollouts: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such rollouts file"):
        episode_count(tmp_path / "missing.h5")
    (tmp_path / "text.h5").write_text("not HDF5")
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        read_episode(tmp_path / "text.h5", 0)
    with h5py.File(tmp_path / "empty.h5", "w"):
        pass
    with pytest.raises(DatasetError, match="no 'data' group"):
        episode_count(tmp_path / "empty.h5")
    with pytest.raises(InputError, match="index") as caught:
        read_episode(rollouts, -1)
    assert not isinstance(caught.value, DatasetError)  # a bad argument is no bad file
