"""The noisy scripted policy: shapes, reproducibility, and candidates that differ in quality."""

from __future__ import annotations

import numpy as np

from safefilter.data.policy import NoiseConfig, ScriptedPolicy
from safefilter.data.sim import TaskEnv


def test_chunks_are_reproducible_and_differ_across_seeds() -> None:
    env = TaskEnv("pick_place", render_images=False)
    obs, _ = env.reset(seed=0)
    policy = ScriptedPolicy("pick_place")
    chunk = policy.sample(obs, seed=11)
    assert chunk.shape == (5, 7)
    np.testing.assert_array_equal(chunk, policy.sample(obs, seed=11))
    candidates = np.stack([policy.sample(obs, seed=s) for s in range(40)])
    assert np.unique(candidates.round(6), axis=0).shape[0] == 40
    expert = ScriptedPolicy("pick_place", noise=NoiseConfig(0, 0, 0, 0)).sample(obs, seed=0)
    error = np.linalg.norm(candidates[:, :, :3] - expert[:, :3], axis=(1, 2))
    # The structured failure modes make some candidates far worse than the Gaussian jitter alone.
    assert error.max() > 5 * np.median(error)
    env.close()


def test_expert_steps_are_bounded() -> None:
    env = TaskEnv("reach", render_images=False)
    obs, _ = env.reset(seed=4)
    chunk = ScriptedPolicy("reach", noise=NoiseConfig(0, 0, 0, 0)).sample(obs, seed=0)
    assert np.all(np.linalg.norm(chunk[:, :3], axis=1) <= 0.02 + 1e-12)
    env.close()
