"""Rollouts: counterfactual branches restore the simulator exactly, and groups are recorded consistently."""

from __future__ import annotations

import numpy as np

from safefilter.data.policy import ScriptedPolicy
from safefilter.data.rollout import FlagAgreement, RolloutConfig, rollout_episode
from safefilter.data.sim import TaskEnv


def test_branches_do_not_change_the_executed_trajectory() -> None:
    env = TaskEnv("pick_place", render_images=False)
    policy = ScriptedPolicy("pick_place")
    with_branches = rollout_episode(env, policy, 3, RolloutConfig(render_images=False, counterfactual=True))
    without = rollout_episode(env, policy, 3, RolloutConfig(render_images=False, counterfactual=False))
    np.testing.assert_array_equal(with_branches.actions, without.actions)
    np.testing.assert_allclose(with_branches.obs["joint_pos"], without.obs["joint_pos"], atol=1e-9)
    np.testing.assert_allclose(with_branches.obs["object_poses"], without.obs["object_poses"], atol=1e-9)
    assert with_branches.success == without.success and with_branches.failure == without.failure
    env.close()


def test_groups_are_consistent_with_the_episode() -> None:
    env = TaskEnv("push", render_images=False)
    agreement = FlagAgreement()
    episode = rollout_episode(env, ScriptedPolicy("push"), 1, RolloutConfig(render_images=False), agreement)
    T = episode.length
    assert episode.obs["joint_pos"].shape == (T + 1, 9) and episode.collisions.shape == (T + 1,)
    assert len(episode.candidates) == int(np.ceil(T / 5))
    for group in episode.candidates:
        assert group.chunks.shape == (5, 5, 7) and group.collisions.shape == (5, 6)
        # Candidate 0 is the executed chunk: its branch record is the episode's own.
        steps = min(5, T - group.t)
        np.testing.assert_array_equal(group.chunks[0, :steps], episode.actions[group.t : group.t + steps])
        np.testing.assert_array_equal(group.rewards[0, :steps], episode.rewards[group.t : group.t + steps])
        np.testing.assert_array_equal(
            group.collisions[0, 1 : steps + 1], episode.collisions[group.t + 1 : group.t + steps + 1]
        )
    # One pair of flags per executed step; the checker's side is the episode's own d^collision record.
    assert agreement.total == T
    assert agreement.both + agreement.checker_only == int(episode.collisions[1:].sum())
    assert agreement.rate == (agreement.both + agreement.neither) / T
    env.close()
