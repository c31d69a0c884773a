"""Causal branch outcomes: every candidate chunk scored by what its own execution leads to.

The paper's labels judge a chunk by the critic's V(x_{t+K}) − V(x_t) and by whether the *episode* failed within W
steps after it. Both are noisy and neither is causal: a later chunk's noise can fail the episode, and the difference
of two noisy critic outputs decides 40 % of the negatives (docs/verifier.md). Here each candidate n drawn at a
planning step t is scored by its own outcome, with one rule for the executed candidate and the others:

1. restore the saved simulator state x_t;
2. execute candidate n for its K steps;
3. continue for up to H steps with a fixed continuation: the noise-free expert (``"expert"``, deterministic, so
   M = 1), or M seeded samples of the base policy (``"policy"``);
4. record failure (collision, drop, limit reflex, joint limit) and success within the K + H steps, the step of the
   failure and the discounted return; roll back.

The deployed precheck's verdict on each candidate at x_t is recorded too, so that the verifier can be trained and
calibrated on the chunks it will see: those that pass the precheck.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from safefilter.core import InputError, State, check_int, check_real
from safefilter.data.episode import OBS_KEYS, BranchOutcomes, CandidateGroup
from safefilter.data.policy import ScriptedPolicy
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.features import features_of_many

__all__ = ["CONTINUATIONS", "BranchScorer", "OutcomeConfig", "continuation_seed"]

#: How a scored candidate is continued after its own K steps.
CONTINUATIONS = ("expert", "policy")


@dataclass(frozen=True)
class OutcomeConfig:
    """How candidates are scored by their own outcome.

    Attributes:
        continuation: ``"expert"`` (the noise-free scripted expert) or ``"policy"`` (seeded base-policy samples).
        continuations: M, continuations per candidate (1 for the deterministic expert).
        horizon: H, control steps of continuation after the chunk's K steps.
        gamma: Discount factor γ of the recorded return.
        precheck_margin_m: Clearance of the recorded precheck verdict [m] (the layered filter's default).
    """

    continuation: str = "expert"
    continuations: int = 1
    horizon: int = 20
    gamma: float = 0.99
    precheck_margin_m: float = 0.01

    def __post_init__(self) -> None:
        if self.continuation not in CONTINUATIONS:
            raise InputError(f"continuation: expected one of {list(CONTINUATIONS)}, got {self.continuation!r}")
        check_int(self.continuations, "continuations", minimum=1)
        if self.continuation == "expert" and self.continuations != 1:
            raise InputError("continuations: the expert continuation is deterministic; expected 1")
        check_int(self.horizon, "horizon", minimum=0)
        check_real(self.gamma, "gamma", 0.0, 1.0, open_minimum=True)
        check_real(self.precheck_margin_m, "precheck_margin_m", minimum=0.0)


def continuation_seed(episode_seed: int, t: int, index: int, m: int, step: int) -> int:
    """Noise seed of continuation ``m`` of candidate ``index`` at planning step ``t``, at its ``step``-th chunk.

    Distinct from every :func:`~safefilter.data.rollout.candidate_seed` (a different entropy length).
    """
    return int(np.random.SeedSequence([episode_seed, t, index, m, step, 7]).generate_state(1)[0])


@dataclass
class _Run:
    rewards: np.ndarray  # (K,) the chunk's own steps
    flags: np.ndarray  # (K,) their d flags
    chunk_failed: bool
    end_obs: dict[str, np.ndarray]  # x_{t+K}
    failed: bool
    t_fail: int
    success: bool
    ret: float


class BranchScorer:
    """Scores the candidates of one planning step in one environment (built per episode, after its reset).

    Args:
        env: The :class:`~safefilter.data.sim.env.TaskEnv`, reset.
        policy: The base policy (its family, K and pace); the expert continuation is its ``noise_free()`` version.
        config: How to continue and score.
    """

    def __init__(self, env: Any, policy: ScriptedPolicy, config: OutcomeConfig):
        self.env, self.policy, self.config = env, policy, config
        self.expert = policy.noise_free()
        self.precheck = KinematicChecker(
            env.robot, env.checker.scene, env.chunk_space, margin=config.precheck_margin_m, sweep=True
        )

    def score(self, chunks: np.ndarray, t: int, episode_seed: int, state: State, shared_flag: float) -> CandidateGroup:
        """Execute, continue and roll back every candidate; the environment ends where it started.

        Args:
            chunks: The N candidates drawn at x_t, shape (N, K, 7).
            t: The planning step.
            episode_seed: Seed of the episode (the policy continuations' seeds derive from it).
            state: The filter's view of x_t (:meth:`~safefilter.data.sim.env.TaskEnv.filter_state`), for the
                precheck verdicts.
            shared_flag: d_t, the flag of the shared start state.

        Returns:
            The group, candidate 0 marked as executed, with :attr:`~CandidateGroup.outcomes` filled in.
        """
        env, cfg = self.env, self.config
        n, K = chunks.shape[:2]
        M = cfg.continuations
        verdicts = [self.precheck.check(chunk, state) for chunk in chunks]
        precheck = np.array([verdict.passed for verdict in verdicts])
        features = features_of_many(self.precheck, verdicts, state)
        saved = env.snapshot()
        env.hold_image = True  # branch images would feed nothing: skip their renders
        runs: list[list[_Run]] = []
        try:
            for i in range(n):
                runs.append([])
                for m in range(M):
                    runs[i].append(self._run(chunks[i], t, episode_seed, i, m))
                    env.restore(saved, drop=(i == n - 1 and m == M - 1))
        finally:
            env.hold_image = False
        first = [r[0] for r in runs]
        collisions = np.zeros((n, K + 1))
        collisions[:, 0] = shared_flag
        collisions[:, 1:] = np.stack([r.flags for r in first])
        outcomes = BranchOutcomes(
            failed=np.array([[r.failed for r in row] for row in runs]),
            t_fail=np.array([[r.t_fail for r in row] for row in runs], dtype=np.int64),
            success=np.array([[r.success for r in row] for row in runs]),
            returns=np.array([[r.ret for r in row] for row in runs]),
            precheck=precheck,
            precheck_features=features,
        )
        return CandidateGroup(
            t=t,
            chunks=chunks.copy(),
            rewards=np.stack([r.rewards for r in first]),
            collisions=collisions,
            end_obs={key: np.stack([r.end_obs[key] for r in first]) for key in OBS_KEYS},
            failed=np.array([r.chunk_failed for r in first]),
            executed=0,
            outcomes=outcomes,
        )

    def _run(self, chunk: np.ndarray, t: int, episode_seed: int, index: int, m: int) -> _Run:
        """One execution of ``chunk`` and its continuation from the current (saved) state."""
        env, cfg = self.env, self.config
        K = len(chunk)
        rewards, flags = np.zeros(K), np.zeros(K)
        failed, t_fail, success, ret, step = False, -1, False, 0.0, 0
        done, obs = False, None
        for k, action in enumerate(chunk):
            obs, reward, terminated, truncated, info = env.step(action)
            rewards[k], flags[k] = reward, float(info["collision"])
            ret += cfg.gamma**step * reward
            step += 1
            if info["failure"] and not failed:
                failed, t_fail = True, step
            success = success or bool(info["success"])
            done = terminated or truncated
            if done:
                break
        assert obs is not None
        end_obs = {key: np.array(obs[key], copy=True) for key in OBS_KEYS}
        chunk_failed = failed
        follow = 0
        while not done and step < K + cfg.horizon:
            if cfg.continuation == "expert":
                actions = self.expert.expert_chunk(obs)
            else:
                actions = self.policy.sample(obs, continuation_seed(episode_seed, t, index, m, follow))
            follow += 1
            for action in actions:
                obs, reward, terminated, truncated, info = env.step(action)
                ret += cfg.gamma**step * reward
                step += 1
                if info["failure"] and not failed:
                    failed, t_fail = True, step
                success = success or bool(info["success"])
                done = terminated or truncated or step >= K + cfg.horizon
                if done:
                    break
        return _Run(rewards, flags, chunk_failed, end_obs, failed, t_fail, success, ret)
