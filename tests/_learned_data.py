"""Tiny labelled data for the learned-verifier training tests: a rollout file and an in-memory table."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from safefilter.data.episode import CandidateGroup, Episode
from safefilter.data.label_file import label_file
from safefilter.data.rollouts.write import write_episodes
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.model import VerifierConfig

K = 5
IMAGE = 64


def _obs(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    return {
        "agentview_rgb": rng.integers(0, 256, size=(n, IMAGE, IMAGE, 3), dtype=np.uint8),
        "joint_pos": rng.normal(size=(n, 9)),
        "joint_vel": rng.normal(size=(n, 9)),
        "ee_pose": rng.normal(size=(n, 7)),
        "object_poses": rng.normal(size=(n, 28)),
        "goal": rng.normal(size=(n, 3)),
    }


def tiny_episode(index: int, T: int = 20, n_candidates: int = 3) -> Episode:
    """T steps, rewards that favour positive dx, one candidate group at t = 5 and t = 10."""
    rng = np.random.default_rng(100 + index)
    actions = rng.normal(0.0, 1.0, size=(T, 7))
    rewards = (actions[:, 0] > 0).astype(float)
    failed = index % 3 == 0
    collisions = np.zeros(T + 1, dtype=np.uint8)
    if failed:
        collisions[T - 2] = 1
    groups = []
    for t in (5, 10):
        chunks = rng.normal(size=(n_candidates, K, 7))
        groups.append(
            CandidateGroup(
                t=t,
                chunks=chunks,
                rewards=(chunks[:, :, 0] > 0).astype(float),
                collisions=np.zeros((n_candidates, K + 1), dtype=np.uint8),
                end_obs={key: value for key, value in _obs(rng, n_candidates).items()},
                failed=np.zeros(n_candidates, dtype=bool),
                executed=0,
            )
        )
    return Episode(
        task=["reach", "push"][index % 2],
        task_id=index % 2,
        instruction=["reach the goal", "push the block"][index % 2],
        seed=index,
        obs=_obs(rng, T + 1),
        actions=actions,
        rewards=rewards,
        dones=np.r_[np.zeros(T - 1), 1.0],
        collisions=collisions,
        success=not failed,
        failed=failed,
        t_fail=T - 2 if failed else -1,
        failure="collision" if failed else "",
        candidates=groups,
    )


def tiny_rollouts(path: Path, episodes: int = 12) -> Path:
    """Write and label a tiny rollout file (critic: sum of joint positions)."""
    write_episodes(path, [tiny_episode(i) for i in range(episodes)])
    label_file(path, lambda obs: obs["joint_pos"].sum(axis=1), stride=1)
    return path


def synthetic_table(
    contexts: int = 200, per_context: int = 3, seed: int = 0, negative_share: float = 0.2
) -> ChunkTable:
    """An in-memory table whose label is learnable from the chunk: invalid iff the mean dx is below a quantile."""
    rng = np.random.default_rng(seed)
    m = contexts * per_context
    chunks = rng.normal(size=(m, K, 7)).astype(np.float32)
    score = chunks[:, :, 0].mean(axis=1)
    a_tilde = ((score - np.quantile(score, negative_share)) * 3.0 - 0.21).astype(np.float32)
    binary = (a_tilde >= -0.21).astype(np.int8)
    context = np.repeat(np.arange(contexts), per_context)
    episodes = contexts // 4
    context_episode = np.arange(contexts) // 4
    return ChunkTable(
        chunks=chunks,
        context=context.astype(np.int64),
        binary=binary,
        soft=(1 / (1 + np.exp(-(a_tilde + 0.21) / 0.25))).astype(np.float32),
        advantage_tilde=a_tilde,
        collision=np.zeros(m, dtype=np.int8),
        candidate_index=np.tile(np.arange(per_context) - 1, contexts).astype(np.int64),
        context_states=rng.normal(size=(contexts, 47)).astype(np.float32),
        context_episode=context_episode.astype(np.int64),
        context_t=(np.arange(contexts) % 4 * K).astype(np.int64),
        context_instruction=np.zeros(contexts, dtype=np.int64),
        episode_success=np.arange(episodes) % 2 == 0,
        episode_failed=np.arange(episodes) % 2 == 1,
        episode_task_id=np.zeros(episodes, dtype=np.int64),
        instructions=["reach the goal"],
        tasks={0: "reach"},
        state_keys=("joint_pos", "ee_pose", "object_poses", "goal"),
    )


def tiny_config() -> VerifierConfig:
    """A very small embedded verifier without image (fast enough for unit tests)."""
    return VerifierConfig.embedded(
        state_dim=47,
        state_groups=(9, 7, 28, 3),
        use_image=False,
        d_model=16,
        n_layers=1,
        n_heads=2,
        head_hidden=32,
        max_text_tokens=4,
    )


def tiny_pipeline_run(data: Path, out: Path, **options: Any) -> dict[str, Any]:
    """One epoch of ``run_training_pipeline`` on a tiny rollout file with :func:`tiny_config` (robot "abc123")."""
    from safefilter.eval.training_run import run_training_pipeline
    from safefilter.learned.train import TrainConfig

    defaults: dict[str, Any] = {
        "model_config": tiny_config(),
        "train_config": TrainConfig(epochs=1, batch_size=16, num_threads=1),
        "robot_hash": "abc123",
        "action_space": {"kind": "ee_delta"},
        "progress": False,
        "log": lambda _: None,
        "val_frac": 0.2,
    }
    return run_training_pipeline(data, out, **{**defaults, **options})
