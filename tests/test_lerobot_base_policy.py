"""A saved LeRobot ACT as the closed loop's base policy: loaded offline from its folder, its own chunk first, seeded
perturbations around it, one chunk call per observation, and a whole episode through the closed loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("lerobot", reason="lerobot (Python >= 3.12; docs/lerobot.md)")
torch = pytest.importorskip("torch")

from _act import tiny_act  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402

import safefilter as sf  # noqa: E402
from safefilter.data.policy import env_and_policy  # noqa: E402
from safefilter.eval.closed_loop import ClosedLoopConfig, _Method, run_episode  # noqa: E402
from safefilter.integrations.lerobot.base_policy import LeRobotBasePolicy, observation_features  # noqa: E402

K = 5


@pytest.fixture(scope="module")
def saved_act(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small untrained ACT on reach's features, saved as lerobot-train saves it (policy and processors)."""
    env, _ = env_and_policy("reach")
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    widths = {name: value.shape[0] for name, value in observation_features(obs).items()}
    # as lerobot-train makes them from an export: every observation.* column is an input feature
    policy = tiny_act(widths, 7, chunk_size=10, n_action_steps=K)
    config = policy.config
    stats = {name: {"mean": torch.zeros(width), "std": torch.ones(width)} for name, width in widths.items()}
    stats["action"] = {"mean": torch.zeros(7), "std": torch.full((7,), 0.3)}
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    folder = tmp_path_factory.mktemp("act") / "pretrained_model"
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


def test_own_chunk_first_then_seeded_perturbations(saved_act: Path) -> None:
    base = LeRobotBasePolicy.from_pretrained(saved_act, K=K, perturbation_std=0.5)
    env, _ = env_and_policy("reach")
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    calls = []
    predict = base.policy.predict_action_chunk
    base.policy.predict_action_chunk = lambda batch: calls.append(1) or predict(batch)
    own = base.sample(obs, None)
    assert own.shape == (K, 7) and np.all(np.abs(own) <= 1.0)
    np.testing.assert_array_equal(base.sample(obs, None), own)  # deterministic
    a, b = base.sample(obs, 1), base.sample(obs, 2)
    np.testing.assert_array_equal(base.sample(obs, 1), a)  # the seed fixes the perturbation
    assert not np.allclose(a, own) and not np.allclose(a, b)
    assert len(calls) == 1  # the candidates of one observation share its chunk call
    moved = {**obs, "joint_pos": obs["joint_pos"] + 0.1}
    base.sample(moved, None)
    assert len(calls) == 2  # a new observation: a new call


def test_a_refused_or_missing_policy_names_the_field(saved_act: Path, tmp_path: Path) -> None:
    with pytest.raises(sf.InputError, match="base_policy: .*config.json"):
        LeRobotBasePolicy.from_pretrained(tmp_path)
    with pytest.raises(sf.InputError, match="K: 11 steps .* predicts 10"):
        LeRobotBasePolicy.from_pretrained(saved_act, K=11)
    broken = LeRobotBasePolicy.from_pretrained(saved_act, K=K)
    broken.postprocessor = lambda chunk: chunk * float("inf")  # e.g. a zero std in the stats
    env, _ = env_and_policy("reach")
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    with pytest.raises(sf.InputError, match="postprocessor: expected a finite"):
        broken.sample(obs, None)
    with pytest.raises(sf.InputError, match="obs: missing object_poses, goal"):
        observation_features({"joint_pos": np.zeros(9), "joint_vel": np.zeros(9), "ee_pose": np.zeros(7)})


def test_one_closed_loop_episode_with_the_act_base(saved_act: Path) -> None:
    config = ClosedLoopConfig(families=("reach",), methods=("kinematic",), episodes=1, base_policy=str(saved_act))
    base = LeRobotBasePolicy.from_pretrained(saved_act, K=K)
    env, _ = env_and_policy("reach")
    try:
        result = run_episode(
            env, base, lambda env: _Method("kinematic", config, env, None, np.random.default_rng(0)), 3
        )
    finally:
        env.close()
    assert result.steps > 0 and result.decisions == len(result.attempts) == len(result.outcomes)
    assert result.violations == 0  # the kinematic filter executes only chunks that pass the audit
