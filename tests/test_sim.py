"""The PyBullet task suite: observations, the expert, failure events, and the precheck's flags."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.data.policy import PROFILES, NoiseConfig, ScriptedPolicy, env_and_policy
from safefilter.data.sim import FAMILIES, TaskEnv
from safefilter.data.sim.world import BLEND_S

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
    # The expert's geometry, under an ideal controller (two_stage's expert trips the reflex at its wrist).
    env, _ = env_and_policy(family, profile, render_images=False, limits="ideal")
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
    for _ in range(80):  # 0.16 m/s down: within the arm's limits, so the table, not a reflex, ends it
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, -0.008, 0.0, 0.0, 0.0, -1.0]))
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


class _SlowThenFast:
    """Three slow steps (2 mm at the TCP), then one of 10 cm in 50 ms (2 m/s, beyond every joint's limit)."""

    K = 5

    def sample(self, obs: dict, seed: int) -> np.ndarray:
        chunk = np.zeros((self.K, 7))
        chunk[:, 6] = -1.0
        chunk[:3, 0] = 0.002
        chunk[3, 0] = 0.1
        return chunk


def test_reflex_ends_the_episode_with_its_t_fail() -> None:
    from safefilter.data.rollout import RolloutConfig, rollout_episode

    env = TaskEnv("reach", render_images=False)
    config = RolloutConfig(K=5, n_candidates=1, counterfactual=False, render_images=False)
    episode = rollout_episode(env, _SlowThenFast(), seed=2, config=config)  # type: ignore[arg-type]
    assert episode.failure == "limit_reflex" and episode.failed and not episode.success
    # The fourth action is refused: T_fail counts the actions taken, as for every failure event.
    assert episode.t_fail == 4 and len(episode.actions) == 4
    # The refused target was not executed: the arm stopped where the third step left it.
    np.testing.assert_allclose(episode.obs["joint_pos"][4], episode.obs["joint_pos"][3], atol=2e-3)
    assert env.world.reflex is not None and env.world.reflex["quantity"] in ("velocity", "acceleration")
    env.close()


@pytest.mark.parametrize("limits", ["clamp", "ideal"])
def test_clamp_saturates_and_ideal_follows(limits: str) -> None:
    env = TaskEnv("reach", render_images=False, limits=limits)
    env.reset(seed=2)
    world, robot = env.world, env.robot
    q_before = world.q.copy()
    _, _, _, _, info = env.step(np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
    assert info["failure"] != "limit_reflex" and world.reflex is None
    velocity = (world.q - q_before) / 0.05
    commanded = (info["commanded"] - q_before) / 0.05
    if limits == "clamp":
        dv_max = robot.acceleration_limit * robot.acceleration_blend_s
        assert np.all(np.abs(velocity) <= np.minimum(robot.velocity_limit, dv_max) + 1e-9)
        assert np.any(np.abs(commanded) > robot.velocity_limit)  # it was a too-fast command
    else:
        np.testing.assert_allclose(world.q, np.clip(info["commanded"], robot.position_lower, robot.position_upper))
    env.close()


@pytest.mark.parametrize("family", ["pick_place", "reach"])
def test_the_noise_free_fast_expert_passes_the_reflex(family: str) -> None:
    """The controller model refuses the base policy's noise, not a smooth 0.4 m/s motion (two_stage's expert, whose
    wrist turns fast near a singularity, does trip it: docs/results.md)."""
    env, _ = env_and_policy(family, "fast", render_images=False)
    info = _run(env, ScriptedPolicy(family, noise=EXPERT, profile="fast"), seed=3)
    assert info["success"] and not info["failure"], info
    env.close()


def test_simulator_and_checker_read_one_robot_model() -> None:
    env = TaskEnv("reach", render_images=False)
    env.reset(seed=0)
    checker = sf.KinematicChecker(env.robot, env.checker.scene, env.world.action_space)
    assert checker.acceleration_limit.blend == env.robot.acceleration_blend_s == BLEND_S
    np.testing.assert_array_equal(checker.acceleration_limit.acceleration_limit, env.robot.acceleration_limit)
    assert np.all(np.isfinite(env.robot.acceleration_limit[:7]))
    with pytest.raises(sf.InputError, match="limits"):
        TaskEnv("reach", render_images=False, limits="none")
    env.close()
