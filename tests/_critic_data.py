"""Synthetic episodes for the critic tests: half succeed (goal near +x), half fail (goal near -x)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from safefilter.data.episode import Episode

N_TASKS = 3
N_JOINTS = 7
T = 20


def one_torch_thread() -> Iterator[None]:
    """A module fixture body: torch on one thread (reproducible training, and the cores stay shared)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def obs(rng: np.random.Generator, n: int, n_objects: int, goal: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "agentview_rgb": np.zeros((n, 8, 8, 3), dtype=np.uint8),
        "joint_pos": rng.normal(size=(n, N_JOINTS)),
        "joint_vel": rng.normal(size=(n, N_JOINTS)),
        "ee_pose": rng.normal(size=(n, 7)),
        "object_poses": rng.normal(size=(n, n_objects, 7)),
        "goal": goal + 0.1 * rng.normal(size=(n, 3)),
    }


def episodes(n: int = 30, seed: int = 0) -> list[Episode]:
    """Half succeed (reward 1 at the last step, goal near +x), half fail (no reward, goal near -x)."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        success = i % 2 == 0
        task_id = i % N_TASKS
        goal = np.array([1.0, 0.0, 0.0]) if success else np.array([-1.0, 0.0, 0.0])
        rewards = np.zeros(T)
        rewards[-1] = 1.0 if success else 0.0
        dones = np.zeros(T)
        dones[-1] = 1.0
        eps.append(
            Episode(
                task=f"task{task_id}",
                task_id=task_id,
                instruction="",
                seed=i,
                obs=obs(rng, T + 1, 2 + task_id * 2, goal),  # 2, 4, 6 objects: padding and truncation
                actions=np.zeros((T, 7)),
                rewards=rewards,
                dones=dones,
                collisions=np.zeros(T + 1),
                success=success,
                failed=not success,
                t_fail=-1 if success else T - 1,
            )
        )
    return eps


def mc_returns(ep: Episode, gamma: float) -> np.ndarray:
    g, out = 0.0, np.zeros(ep.length)
    for j in range(ep.length - 1, -1, -1):
        g = ep.rewards[j] + gamma * g
        out[j] = g
    return out
