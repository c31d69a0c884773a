"""Two tiny hand-checkable episodes, a test critic and a robomimic-layout writer, for the rollouts-file tests."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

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


def toy_rollouts(folder: Path) -> Path:
    """``folder/rollouts.hdf5`` holding episode_a and episode_b (env_args ``{"env_name": "toy"}``)."""
    from safefilter.data.rollouts.write import write_episodes

    path = folder / "rollouts.hdf5"
    write_episodes(path, [episode_a(), episode_b()], env_args={"env_name": "toy"})
    return path


def write_robomimic(path: Path) -> list[np.ndarray]:
    """Two demos in the plain robomimic / LIBERO layout (T rows of obs + next_obs, no collisions).

    Returns:
        The joint states x_0..x_T of each demo.
    """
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
