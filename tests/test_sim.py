"""The PyBullet task suite: observations, the expert, failure events, and the precheck's flags."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.data.policy import PROFILES, NoiseConfig, ScriptedPolicy, env_and_policy
from safefilter.data.sim import FAMILIES, TaskEnv

EXPERT = NoiseConfig(0.0, 0.0, 0.0, 0.0)


def _run(env: TaskEnv, policy: ScriptedPolicy, seed: int) -> dict:
    obs, _ = env.reset(seed=seed)
    info: dict = {}
    for _ in range(env.max_steps):
        for action in policy.sample(obs, seed=0):
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                return info
    return info


@pytest.mark.parametrize("profile", sorted(PROFILES))
@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_expert_solves_each_family_at_each_pace(family: str, profile: str) -> None:
    env, _ = env_and_policy(family, profile, render_images=False)
    info = _run(env, ScriptedPolicy(family, noise=EXPERT, profile=profile), seed=3)
    assert info["success"] and not info["failure"], info
    env.close()


def test_observation_layout_and_image() -> None:
    env = TaskEnv("pick_place", image_size=32, render_images=True)
    obs, info = env.reset(seed=1)
    assert info["instruction"] == "put the red cube in the bin"
    assert obs["agentview_rgb"].shape == (32, 32, 3) and obs["agentview_rgb"].dtype == np.uint8
    assert obs["agentview_rgb"].std() > 0  # a real render, not zeros
    assert obs["joint_pos"].shape == (9,) and obs["object_poses"].shape == (28,) and obs["goal"].shape == (3,)
    assert env.observation_space.contains(obs)
    env.close()


def test_layout_is_seeded() -> None:
    env = TaskEnv("push", render_images=False)
    first = env.reset(seed=5)[0]["object_poses"].copy()
    again = env.reset(seed=5)[0]["object_poses"]
    other = env.reset(seed=6)[0]["object_poses"]
    np.testing.assert_allclose(first, again)
    assert not np.allclose(first, other)
    env.close()


def test_driving_into_the_table_is_a_collision_event() -> None:
    env = TaskEnv("reach", render_images=False)
    env.reset(seed=0)
    info = {}
    for _ in range(40):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, -0.02, 0.0, 0.0, 0.0, -1.0]))
        if terminated:
            break
    assert info["failure"] == "collision" and info["collision"]
    assert any(v.kind == sf.ViolationKind.SCENE_COLLISION and v.pair[1] == "table" for v in info["reasons"])
    env.close()


def test_releasing_high_is_a_drop() -> None:
    env = TaskEnv("pick_place", render_images=False)
    policy = ScriptedPolicy("pick_place", noise=EXPERT)
    obs, _ = env.reset(seed=2)
    info = {}
    while env.world.grasped is None:
        for action in policy.sample(obs, seed=0):
            obs, _, _, _, info = env.step(action)
    for _ in range(4):  # lift 8 cm, well away from the bin
        obs, _, _, _, info = env.step(np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.0, 1.0]))
    _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
    assert terminated and info["failure"] == "drop"
    env.close()


def test_unknown_family_raises() -> None:
    with pytest.raises(sf.InputError, match="unknown task family"):
        TaskEnv("fold_laundry")


@pytest.mark.filterwarnings("ignore:.*Box observation space m")  # joints and poses are unbounded by nature
@pytest.mark.parametrize("family", ["reach", "two_stage"])
def test_passes_gymnasiums_env_checker(family: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = TaskEnv(family, render_images=False)
    check_env(env, skip_render_check=True)
    env.close()
