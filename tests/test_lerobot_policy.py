"""The filter around a real LeRobot ACT policy, offline: chunks served from the queue are the scheduler's choice,
a chunk beyond the limits never runs, and policies a chunk call cannot serve are refused."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("lerobot", reason="lerobot (Python >= 3.12; docs/lerobot.md)")
torch = pytest.importorskip("torch")

from _act import tiny_act  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402

import safefilter as sf  # noqa: E402
from safefilter.integrations.lerobot.policy import FilteredPolicy, chunk_steps  # noqa: E402

K = 5
ENV_DIM = 3


def _act(action_std: float, **overrides: object) -> tuple[ACTPolicy, object, object, np.ndarray]:
    """A small untrained ACT on (joint positions, a 3-D environment state) -> absolute joint targets, whose
    normalisation centres its output on the Panda's home pose (fingers half open) with ``action_std`` [rad] per unit."""
    home = sf.Robot.from_preset("panda").home.copy()
    home[7:] = 0.02  # the home pose has the fingers at their upper limit
    policy = tiny_act({"observation.state": 9, "observation.environment_state": ENV_DIM}, 9, **overrides)
    config = policy.config
    stats = {
        "observation.state": {"mean": torch.tensor(home, dtype=torch.float32), "std": torch.ones(9)},
        "observation.environment_state": {"mean": torch.zeros(ENV_DIM), "std": torch.ones(ENV_DIM)},
        "action": {"mean": torch.tensor(home, dtype=torch.float32), "std": torch.full((9,), action_std)},
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    return policy, pre, post, home


def _filtered(action_std: float, n_max: int = 5) -> tuple[FilteredPolicy, sf.Robot, np.ndarray]:
    policy, pre, post, home = _act(action_std)
    robot = sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(robot, sf.Scene(), sf.JointPosition(dt=0.05), margin=0.01)
    scheduler = sf.Scheduler(sf.SafetyFilter(checker), n_max=n_max, warmup=0)

    def state_of(observation: dict) -> sf.State:
        return sf.State(q=observation["observation.state"][0].numpy().astype(np.float64))

    wrapped = FilteredPolicy(policy, scheduler, state_of, preprocessor=pre, postprocessor=post, seed=1)
    return wrapped, robot, home


def _observation(q: np.ndarray) -> dict:
    return {
        "observation.state": torch.tensor(q, dtype=torch.float32)[None],
        "observation.environment_state": torch.zeros(1, ENV_DIM),
    }


def test_act_chunks_are_served_from_the_schedulers_choice() -> None:
    wrapped, _, home = _filtered(action_std=0.01)  # small motions about home: the policy's own chunk passes
    assert chunk_steps(wrapped.policy) == (10, K) and (wrapped.prediction_steps, wrapped.execution_steps) == (10, K)
    observation = _observation(home)
    served = [wrapped.select_action(observation) for _ in range(2 * K)]
    assert all(a.shape == (1, 9) and a.dtype == torch.float32 for a in served)
    assert wrapped.calls == 2  # one chunk call per K actions
    decision = wrapped.last_decision
    assert decision.verdict.passed and decision.attempts == 1 and not decision.used_hold
    np.testing.assert_allclose(torch.cat(served[K:]).numpy(), decision.chunk, atol=1e-6)
    assert np.max(np.abs(decision.chunk - home)) < 0.2  # physical units: the post-processor ran
    wrapped.reset()
    assert wrapped.calls == 0 and wrapped.last_decision is None


def test_a_chunk_beyond_the_limits_never_runs() -> None:
    wrapped, robot, home = _filtered(action_std=3.0)  # ±3 rad per unit: jumps far beyond the velocity limits
    observation = _observation(home)
    served = torch.cat([wrapped.select_action(observation) for _ in range(K)]).numpy().astype(np.float64)
    decision = wrapped.last_decision
    assert not decision.candidates[0].kinematic_passed  # the policy's own chunk was refused
    assert decision.used_hold or decision.used_repair
    verdict = sf.KinematicChecker(robot, sf.Scene(), sf.JointPosition(dt=0.05), margin=0.0).check(
        served, sf.State(q=home)
    )
    assert verdict.passed, verdict.reasons  # what was served passes the check at margin 0


def test_policies_a_chunk_call_cannot_serve_are_refused() -> None:
    policy, *_ = _act(0.01, n_action_steps=1, temporal_ensemble_coeff=0.01)
    with pytest.raises(sf.InputError, match="policy: ACTPolicy: .*temporal ensembling"):
        chunk_steps(policy)

    class History:
        class config:  # LeRobot's attribute name
            n_obs_steps = 2
            horizon = 16
            n_action_steps = 8

        def predict_action_chunk(self, batch: dict) -> None: ...

    with pytest.raises(sf.InputError, match="n_obs_steps=2 .*history-based"):
        chunk_steps(History())
    with pytest.raises(sf.InputError, match="no predict_action_chunk"):
        chunk_steps(object())


def test_a_non_finite_post_processed_chunk_is_never_served() -> None:
    wrapped, _, home = _filtered(action_std=0.01)
    wrapped.postprocessor = lambda chunk: chunk * float("inf")  # e.g. a zero std in the dataset's stats
    served = wrapped.select_action(_observation(home))
    decision = wrapped.last_decision
    # every candidate raised InputError ("postprocessor: expected a finite ..."): the scheduler holds
    assert decision.used_hold and not any(c.kinematic_passed for c in decision.candidates)
    assert bool(torch.isfinite(served).all())
    np.testing.assert_allclose(served.numpy()[0], home, atol=1e-6)  # the hold keeps the arm where it is
