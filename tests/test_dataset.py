"""HDF5 rollout files: round trip, atomic writes, labelling and the streaming sample reader."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

import safefilter.data.dataset as ds
from safefilter.core import InputError
from safefilter.data.dataset import (
    ChunkSampleReader,
    episode_count,
    iter_episodes,
    label_file,
    merge_shards,
    read_episode,
    read_labels,
    write_episodes,
    write_labels,
)
from safefilter.data.episode import CandidateGroup, Episode
from safefilter.data.labels import LabelConfig

# K = 2, gamma = 0.5, W = 3, kappa = 1: small enough to label by hand.
CONFIG = LabelConfig(K=2, gamma=0.5, W=3, kappa=1.0, lambda_fail=1.0, eps=1e-4, tau_A=-0.21, tau_temp=0.25)


def critic(obs: dict[str, np.ndarray]) -> np.ndarray:
    return obs["joint_pos"].sum(axis=1)


def _obs(values: list[float], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Obs whose joint_pos sums to ``values`` (so the test critic returns them)."""
    n = len(values)
    joint_pos = np.zeros((n, 7))
    joint_pos[:, 0] = values
    return {
        "agentview_rgb": rng.integers(0, 256, size=(n, 8, 8, 3), dtype=np.uint8),
        "joint_pos": joint_pos,
        "goal": rng.normal(size=(n, 3)),
    }


def episode_a() -> Episode:
    """T = 6, task 0, failure at t = 6, collision at d_3; no candidate groups."""
    rng = np.random.default_rng(0)
    T = 6
    return Episode(
        task="stack",
        task_id=0,
        instruction="stack the blocks",
        seed=11,
        obs=_obs([0, 1, 2, 3, 4, 5, 6], rng),  # V(x_j) = j
        actions=rng.normal(size=(T, 7)),
        rewards=np.array([1.0, 0.0, 1.0, 0.0, 1.0, 0.0]),
        dones=np.array([0, 0, 0, 0, 0, 1], dtype=np.uint8),
        collisions=np.array([0, 0, 0, 1, 0, 0, 0], dtype=np.uint8),
        success=False,
        failed=True,
        t_fail=6,
        failure="collision",
    )


def episode_b() -> Episode:
    """T = 4, task 1, no failure; one counterfactual group of N = 2 at t = 2."""
    rng = np.random.default_rng(1)
    T, N, K = 4, 2, 2
    group = CandidateGroup(
        t=2,
        chunks=rng.normal(size=(N, K, 7)),
        rewards=np.array([[1.0, 0.0], [0.0, 0.0]]),
        collisions=np.array([[0, 0, 0], [0, 1, 0]], dtype=np.uint8),
        end_obs=_obs([4.0, 8.0], rng),
        failed=np.array([False, True]),
        executed=0,
    )
    return Episode(
        task="open",
        task_id=1,
        instruction="open the drawer",
        seed=12,
        obs=_obs([0, 1, 2, 3, 4], rng),
        actions=rng.normal(size=(T, 7)),
        rewards=np.zeros(T),
        dones=np.array([0, 0, 0, 1], dtype=np.uint8),
        collisions=np.zeros(T + 1, dtype=np.uint8),
        success=True,
        failed=False,
        candidates=[group],
    )


def assert_episode_equal(a: Episode, b: Episode) -> None:
    for name in ("task", "task_id", "instruction", "seed", "success", "failed", "t_fail", "failure"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("actions", "rewards", "dones", "collisions"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.obs.keys() == b.obs.keys()
    for key in a.obs:
        np.testing.assert_array_equal(a.obs[key], b.obs[key], err_msg=key)
        assert a.obs[key].dtype == b.obs[key].dtype
    assert len(a.candidates) == len(b.candidates)
    for ga, gb in zip(a.candidates, b.candidates):
        assert (ga.t, ga.executed) == (gb.t, gb.executed)
        for name in ("chunks", "rewards", "collisions", "failed"):
            np.testing.assert_array_equal(getattr(ga, name), getattr(gb, name), err_msg=name)
        for key in ga.end_obs:
            np.testing.assert_array_equal(ga.end_obs[key], gb.end_obs[key])


@pytest.fixture
def rollouts(tmp_path: Path) -> Path:
    path = tmp_path / "rollouts.hdf5"
    write_episodes(path, [episode_a(), episode_b()], env_args={"env_name": "toy"})
    return path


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


def test_invalid_episode_is_rejected_before_writing(tmp_path: Path) -> None:
    bad = episode_a()
    bad.rewards = np.zeros(5)
    with pytest.raises(InputError, match=r"episodes\[1\]\.rewards: expected shape \(6,\)"):
        write_episodes(tmp_path / "x.hdf5", [episode_a(), bad])
    assert list(tmp_path.iterdir()) == []


def test_write_is_atomic(rollouts: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = rollouts.read_bytes()
    calls = []
    real = ds._write_episode

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(ds, "_write_episode", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        write_episodes(rollouts, [episode_b(), episode_a()])
    assert len(calls) == 2
    assert rollouts.read_bytes() == before
    assert [p.name for p in rollouts.parent.iterdir()] == [rollouts.name]
    assert_episode_equal(read_episode(rollouts, 0), episode_a())


def test_label_write_is_atomic(rollouts: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def failing(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(ds, "_put_labels", failing)
    before = rollouts.read_bytes()
    with pytest.raises(RuntimeError, match="interrupted"):
        label_file(rollouts, critic, CONFIG)
    assert rollouts.read_bytes() == before
    assert [p.name for p in rollouts.parent.iterdir()] == [rollouts.name]


def _hand_labels() -> tuple[np.ndarray, np.ndarray]:
    """Ā of episode_a (task 0) and episode_b (task 1, main rows then its 2 candidates), by hand."""
    # episode_a, V(x_j) = j, r = [1,0,1,0,1,0], d_3 = 1, t_fail = 6, chunk starts 0, 2, 4:
    #   A_0 = 1 + 0 + 0.25*2 - 0 = 1.5       F: lag 6-2 = 4 > W -> 0
    #   A_2 = 1 + 0 + 0 (H=0, d_3) - 2 = -1  F: lag 2 -> e^-2
    #   A_4 = 1 + 0 + 0.25*6 - 4 = -1.5      F: lag 0 -> 1
    a = np.array([1.5, -1.0 - math.exp(-2.0), -2.5])
    # episode_b, V(x_j) = j, r = 0, no failure, chunk starts 0, 2:
    #   A_0 = 0.25*2 - 0 = 0.5 ; A_2 = 0.25*4 - 2 = -1
    #   candidates at t=2 (V(x_2) = 2): n=0 (executed): 1 + 0.25*4 - 2 = 0, F = 0 (episode did not fail)
    #                                   n=1: H = 0 -> 0 - 2 = -2, own branch failed -> F = 1 -> -3
    b = np.array([0.5, -1.0, 0.0, -3.0])
    return a, b


def test_label_file_matches_hand_computation(rollouts: Path) -> None:
    summary = label_file(rollouts, critic, CONFIG, task_count=3)
    a, b = _hand_labels()
    labels_a, config = read_labels(rollouts, 0)
    labels_b, _ = read_labels(rollouts, 1)
    assert config == CONFIG
    np.testing.assert_array_equal(labels_a["chunk_start"], [0, 2, 4])
    np.testing.assert_array_equal(labels_a["candidate_index"], [-1, -1, -1])
    np.testing.assert_array_equal(labels_a["collision"], [0, 1, 0])
    np.testing.assert_allclose(labels_a["advantage"], a)
    np.testing.assert_array_equal(labels_b["chunk_start"], [0, 2, 2, 2])
    np.testing.assert_array_equal(labels_b["candidate_index"], [-1, -1, 0, 1])
    np.testing.assert_array_equal(labels_b["collision"], [0, 0, 0, 1])
    np.testing.assert_allclose(labels_b["advantage"], b)
    for labels, raw in ((labels_a, a), (labels_b, b)):  # one task per episode here
        tilde = (raw - raw.mean()) / (raw.std() + 1e-4)
        np.testing.assert_allclose(labels["advantage_tilde"], tilde)
        np.testing.assert_array_equal(labels["binary"], (tilde >= -0.21).astype(int))
        np.testing.assert_allclose(labels["soft"], 1.0 / (1.0 + np.exp(-(tilde + 0.21) / 0.25)))
    # task 0: Ã = [1.3321, -0.2551, -1.0770] -> two negatives; task 1: Ã = [1.0257, -0.0932, 0.6527, -1.5851] -> one
    assert summary["rows"] == 7 and summary["main_rows"] == 5 and summary["candidate_rows"] == 2
    assert summary["per_task"][0]["negatives"] == 2
    assert summary["per_task"][1]["negatives"] == 1
    assert summary["per_task"][2]["rows"] == 0
    assert summary["negative_share"] == pytest.approx(3 / 7)
    # the episodes themselves are untouched
    assert_episode_equal(read_episode(rollouts, 1), episode_b())


def test_write_labels_validates(rollouts: Path) -> None:
    label_file(rollouts, critic, CONFIG)
    labels, config = read_labels(rollouts, 0)
    bad = {**labels, "chunk_start": np.array([0, 2, 5])}  # 5 > T - K = 4
    with pytest.raises(InputError, match="chunk_start"):
        write_labels(rollouts, 0, bad, config)
    with pytest.raises(InputError, match="missing"):
        write_labels(rollouts, 0, {k: v for k, v in labels.items() if k != "soft"}, config)
    write_labels(rollouts, 0, {**labels, "binary": np.ones(3, dtype=np.int8)}, config)
    np.testing.assert_array_equal(read_labels(rollouts, 0)[0]["binary"], [1, 1, 1])


def _write_robomimic(path: Path) -> list[np.ndarray]:
    """Two demos in the plain robomimic / LIBERO layout (T rows of obs + next_obs, no collisions)."""
    rng = np.random.default_rng(5)
    joint_states = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "libero"})
        data.attrs["problem_info"] = json.dumps(
            {"language_instruction": "put the bowl on the plate", "problem_name": "libero_bowl"}
        )
        data.attrs["total"] = 13
        for name, T in (("demo_1", 6), ("demo_2", 7)):
            states = rng.normal(size=(T + 1, 7))
            images = rng.integers(0, 256, size=(T + 1, 8, 8, 3), dtype=np.uint8)
            demo = data.create_group(name)
            demo.attrs["num_samples"] = T
            demo.create_dataset("obs/agentview_rgb", data=images[:T])
            demo.create_dataset("obs/joint_states", data=states[:T])
            demo.create_dataset("next_obs/agentview_rgb", data=images[1:])
            demo.create_dataset("next_obs/joint_states", data=states[1:])
            demo.create_dataset("actions", data=rng.normal(size=(T, 7)))
            rewards = np.zeros(T)
            rewards[-1] = 1.0
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=(np.arange(T) == T - 1).astype(np.uint8))
            joint_states.append(states)
    return joint_states


def test_robomimic_layout_is_read_and_labelled(tmp_path: Path) -> None:
    path = tmp_path / "libero.hdf5"
    states = _write_robomimic(path)
    assert episode_count(path) == 2
    episode = read_episode(path, 0)  # demo_1
    assert episode.length == 6
    np.testing.assert_array_equal(episode.obs["joint_states"], states[0])
    assert episode.obs["agentview_rgb"].shape == (7, 8, 8, 3)
    np.testing.assert_array_equal(episode.collisions, np.zeros(7))
    assert episode.instruction == "put the bowl on the plate"
    assert (episode.task, episode.task_id, episode.success, episode.failed) == ("libero_bowl", 0, True, False)

    assert ds.rollout_profile(path) is None  # not made by safefilter rollout
    summary = label_file(path, lambda obs: obs["joint_states"].sum(axis=1), CONFIG)
    assert summary["rows"] == 3 + 3  # starts 0,2,4 for T=6 and T=7
    labels, _ = read_labels(path, 0)
    v = states[0].sum(axis=1)
    r = [0, 0, 0, 0, 0, 1.0]
    by_hand = [r[t] + 0.5 * r[t + 1] + 0.25 * v[t + 2] - v[t] for t in (0, 2, 4)]
    np.testing.assert_allclose(labels["advantage"], by_hand)

    reader = ChunkSampleReader(path)
    assert len(reader) == 6
    samples = list(reader)
    assert samples[2]["t"] == 4
    np.testing.assert_array_equal(samples[2]["state"], states[0][4])
    assert samples[2]["instruction"] == "put the bowl on the plate"
    assert samples[2]["image"].shape == (8, 8, 3)


def test_chunk_sample_reader(rollouts: Path) -> None:
    label_file(rollouts, critic, CONFIG)
    reader = ChunkSampleReader([rollouts])
    assert len(reader) == 7
    samples = list(reader)
    assert len(samples) == 7
    assert [s["index"] for s in samples] == list(range(7))
    fields = {
        "instruction",
        "task_id",
        "image",
        "state",
        "chunk",
        "advantage_tilde",
        "binary",
        "soft",
        "episode",
        "t",
        "candidate_index",
        "index",
    }
    for s in samples:
        assert set(s) == fields
        assert s["image"].shape == (8, 8, 3) and s["image"].dtype == np.uint8
        assert s["state"].shape == (7,)
        assert s["chunk"].shape == (2, 7)
    a, b = episode_a(), episode_b()
    np.testing.assert_array_equal(samples[1]["chunk"], a.actions[2:4])
    np.testing.assert_array_equal(samples[1]["state"], a.obs["joint_pos"][2])
    np.testing.assert_array_equal(samples[1]["image"], a.obs["agentview_rgb"][2])
    assert (samples[6]["episode"], samples[6]["t"], samples[6]["candidate_index"]) == (1, 2, 1)
    np.testing.assert_array_equal(samples[6]["chunk"], b.candidates[0].chunks[1])
    assert samples[6]["instruction"] == "open the drawer" and samples[6]["task_id"] == 1
    assert reader.group_index() == {(0, 0): [0], (0, 2): [1], (0, 4): [2], (1, 0): [3], (1, 2): [4, 5, 6]}

    def order(seed: int) -> list[int]:
        return [s["index"] for s in ChunkSampleReader(rollouts, shuffle_buffer=3, seed=seed, with_images=False)]

    assert order(3) == order(3)
    assert sorted(order(3)) == list(range(7))
    assert any(order(s) != list(range(7)) for s in range(5))
    assert "image" not in next(iter(ChunkSampleReader(rollouts, with_images=False)))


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


def test_standardization_pools_all_rows_of_a_task(tmp_path: Path) -> None:
    path = tmp_path / "one_task.hdf5"
    b = episode_b()
    b.task_id = 0
    write_episodes(path, [episode_a(), b])
    summary = label_file(path, critic, CONFIG)
    a_raw, b_raw = _hand_labels()
    pooled = np.concatenate([a_raw, b_raw])
    tilde = (pooled - pooled.mean()) / (pooled.std() + 1e-4)
    got = np.concatenate([read_labels(path, i)[0]["advantage_tilde"] for i in (0, 1)])
    np.testing.assert_allclose(got, tilde)
    assert summary["per_task"][0]["rows"] == 7
    assert summary["per_task"][0]["mu"] == pytest.approx(pooled.mean())


def test_rollout_profile_from_env_args(rollouts: Path, tmp_path: Path) -> None:
    episodes = list(ds.iter_episodes(rollouts))
    for env_args, expected in (
        ({"rollout": {"K": 5, "profile": "slow"}}, "slow"),
        ({"rollout": {"K": 5}}, "fast"),  # written before profiles existed
        ({"merged": [{"rollout": {"profile": "slow"}}, {"rollout": {"profile": "fast"}}]}, None),
        ({}, None),
    ):
        path = tmp_path / "profile.h5"
        ds.write_episodes(path, episodes, env_args=env_args)
        assert ds.rollout_profile(path) == expected, env_args
