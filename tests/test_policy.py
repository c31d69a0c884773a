"""The noisy scripted policy: shapes, reproducibility, and candidates that differ in quality."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.data.policy import PROFILES, NoiseConfig, ScriptedPolicy, env_and_policy, get_profile
from safefilter.data.sim import TaskEnv


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_chunks_are_reproducible_and_differ_across_seeds(profile: str) -> None:
    env = TaskEnv("pick_place", render_images=False)
    obs, _ = env.reset(seed=0)
    policy = ScriptedPolicy("pick_place", profile=profile)
    chunk = policy.sample(obs, seed=11)
    assert chunk.shape == (5, 7)
    np.testing.assert_array_equal(chunk, policy.sample(obs, seed=11))
    candidates = np.stack([policy.sample(obs, seed=s) for s in range(200)])
    assert np.unique(candidates.round(6), axis=0).shape[0] == 200
    expert = ScriptedPolicy("pick_place", noise=NoiseConfig(0, 0, 0, 0), profile=profile).sample(obs, seed=0)
    error = np.linalg.norm(candidates[:, :, :3] - expert[:, :3], axis=(1, 2))
    # The structured failure modes make some candidates far worse than the Gaussian jitter alone.
    assert error.max() > 2.5 * np.median(error)
    env.close()


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_expert_steps_are_bounded_by_the_profile(profile: str) -> None:
    env, policy = env_and_policy("reach", profile, render_images=False)
    assert env.max_steps == round(env.family.max_steps * PROFILES[profile].time_scale)
    obs, _ = env.reset(seed=4)
    chunk = ScriptedPolicy("reach", noise=NoiseConfig(0, 0, 0, 0), profile=profile).sample(obs, seed=0)
    steps = np.linalg.norm(chunk[:, :3], axis=1)
    assert np.all(steps <= PROFILES[profile].max_step_m + 1e-12)
    assert steps.max() > 0.9 * PROFILES[profile].max_step_m  # far from the target, the expert moves at full pace
    assert policy.noise == PROFILES[profile].noise["reach"]
    env.close()


def test_profiles_by_name() -> None:
    assert get_profile(None).name == "slow"
    assert get_profile("fast").max_step_m == pytest.approx(0.02)
    with pytest.raises(sf.InputError, match="profile"):
        get_profile("medium")
    with pytest.raises(sf.InputError, match="max_steps"):
        TaskEnv("reach", render_images=False, max_steps=0)
