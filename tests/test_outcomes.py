"""Causal branch outcomes: scoring restores the simulator, candidate 0's record is the executed one, failures and
the precheck are attributed to the candidate that caused them, and the outcomes survive a write and a read."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from safefilter.core import DatasetError, InputError
from safefilter.data.outcomes import BranchScorer, OutcomeConfig, continuation_seed
from safefilter.data.policy import env_and_policy
from safefilter.data.rollout import RolloutConfig, candidate_seed, rollout_episode
from safefilter.data.rollouts.read import read_episode
from safefilter.data.rollouts.write import write_episodes

SCORED = RolloutConfig(render_images=False, outcomes=OutcomeConfig(horizon=10))


@pytest.fixture(scope="module")
def scored_episode():
    env, policy = env_and_policy("pick_place", render_images=False)
    episode = rollout_episode(env, policy, 3, SCORED)
    plain = rollout_episode(env, policy, 3, RolloutConfig(render_images=False, counterfactual=False))
    env.close()
    return episode, plain


def test_scoring_leaves_the_executed_trajectory_unchanged(scored_episode) -> None:
    episode, plain = scored_episode
    # The physics after a restoreState differs slightly where the hand touches the cube (Bullet's contact state is
    # not all in a saved state: docs/data.md), so the fingers and the cube differ by millimetres; the arm follows
    # its commanded targets, and the episode's outcome is the same.
    assert episode.length == plain.length
    np.testing.assert_allclose(episode.obs["joint_pos"][:, :7], plain.obs["joint_pos"][:, :7], atol=1e-3)
    assert (episode.success, episode.failure) == (plain.success, plain.failure)


def test_every_group_is_scored_and_candidate_zero_is_the_executed_chunk(scored_episode) -> None:
    episode, _ = scored_episode
    assert len(episode.candidates) == int(np.ceil(episode.length / 5))
    for group in episode.candidates:
        out = group.outcomes
        assert out is not None and out.failed.shape == (5, 1) and out.precheck.shape == (5,)
        steps = min(5, episode.length - group.t)
        np.testing.assert_array_equal(group.rewards[0, :steps], episode.rewards[group.t : group.t + steps])
        np.testing.assert_array_equal(
            group.collisions[0, 1 : steps + 1], episode.collisions[group.t + 1 : group.t + steps + 1]
        )
        # A failure inside the chunk is also a failure over the horizon, at a step <= K.
        assert np.all(out.failed[group.failed, 0])
        assert np.all((out.t_fail[group.failed, 0] >= 1) & (out.t_fail[group.failed, 0] <= 5))
        assert np.all(out.t_fail[~out.failed] == -1)
        assert np.all(out.returns >= 0.0) and np.all(out.returns[~out.success] == 0.0)


def test_a_too_fast_candidate_fails_its_own_branch_and_the_precheck() -> None:
    env, policy = env_and_policy("reach", render_images=False)
    obs, _ = env.reset(seed=4)
    q_before = env.world.q.copy()
    scorer = BranchScorer(env, policy, OutcomeConfig(horizon=5))
    safe = policy.expert_chunk(obs)
    fast = safe.copy()
    fast[:, :3] = [0.08, 0.0, 0.0]  # 1.6 m/s of TCP motion: past the joint velocity limits -> limit reflex
    state = env.filter_state(obs, False, -1.0, q_before)
    group = scorer.score(np.stack([safe, fast]), 0, 4, state, 0.0)
    out = group.outcomes
    assert out is not None
    assert out.precheck.tolist() == [True, False]
    # The precheck's margins of each candidate: the fast one is over its velocity limit (ratio > 1).
    assert out.precheck_features is not None and out.precheck_features.shape == (2, 5)
    assert out.precheck_features[0, 2] <= 1.0 < out.precheck_features[1, 2]
    assert out.failed[:, 0].tolist() == [False, True] and group.failed.tolist() == [False, True]
    assert out.t_fail[1, 0] == 1  # the reflex is the first step
    np.testing.assert_array_equal(env.world.q, q_before)  # rolled back
    assert env.steps == 0
    env.close()


def test_policy_continuations_are_seeded_and_distinct() -> None:
    seeds = {continuation_seed(1, 0, i, m, s) for i in range(3) for m in range(2) for s in range(4)}
    assert len(seeds) == 24 and not seeds & {candidate_seed(1, 0, i) for i in range(3)}
    config = RolloutConfig(render_images=False, outcomes=OutcomeConfig("policy", continuations=3, horizon=10))
    env, policy = env_and_policy("reach", render_images=False)
    a = rollout_episode(env, policy, 5, config)
    b = rollout_episode(env, policy, 5, config)
    env.close()
    for ga, gb in zip(a.candidates, b.candidates):
        np.testing.assert_array_equal(ga.outcomes.failed, gb.outcomes.failed)
        np.testing.assert_array_equal(ga.outcomes.returns, gb.outcomes.returns)
        assert ga.outcomes.failed.shape == (5, 3)


def test_config_is_validated() -> None:
    with pytest.raises(InputError, match="continuation"):
        OutcomeConfig("oracle")
    with pytest.raises(InputError, match="continuations"):
        OutcomeConfig("expert", continuations=2)
    with pytest.raises(InputError, match="horizon"):
        OutcomeConfig(horizon=-1)
    with pytest.raises(InputError, match="outcomes"):
        RolloutConfig(outcomes={"horizon": 5})  # type: ignore[arg-type]


def test_outcomes_round_trip_and_damage(scored_episode, tmp_path: Path) -> None:
    episode, _ = scored_episode
    path = tmp_path / "scored.h5"
    write_episodes(path, [episode])
    back = read_episode(path, 0)
    for ga, gb in zip(episode.candidates, back.candidates):
        for field in ("failed", "t_fail", "success", "returns", "precheck", "precheck_features"):
            np.testing.assert_array_equal(getattr(ga.outcomes, field), getattr(gb.outcomes, field), err_msg=field)
    # Files written before the margins were recorded still read, without them.
    older = tmp_path / "older.h5"
    write_episodes(older, [episode])
    with h5py.File(older, "r+") as f:
        del f["data/demo_0/candidates/outcomes/precheck_features"]
    assert all(group.outcomes.precheck_features is None for group in read_episode(older, 0).candidates)
    with h5py.File(path, "r+") as f:
        outcomes = f["data/demo_0/candidates/outcomes"]
        data = outcomes["returns"][()]
        del outcomes["returns"]
        outcomes.create_dataset("returns", data=data[:, :2])
    with pytest.raises(DatasetError, match="outcomes/returns"):
        read_episode(path, 0)
    with h5py.File(path, "r+") as f:
        del f["data/demo_0/candidates/outcomes/returns"]
    with pytest.raises(DatasetError, match="missing"):
        read_episode(path, 0)
