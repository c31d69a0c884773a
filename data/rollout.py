"""Rollouts of the base policy in the task suite, chunk by chunk, with counterfactual candidate branches.

At every planning step t (every K steps) the policy draws N candidates from the same state with fresh noise
ξ_i (seeds derived from the episode seed, t and i). With counterfactual branches on, candidates 1..N-1 are each
executed for K steps from a saved simulator state, recorded, and rolled back; candidate 0 — the base policy's first
sample — is then executed for real. Every executed step carries its d^collision flag from the kinematic precheck.
With ``outcomes`` set, every candidate (the executed one included) is instead scored by its own outcome: executed
and then continued for a horizon from the saved state (:mod:`safefilter.data.outcomes`), the causal labels' input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safefilter.core import InputError
from safefilter.data.episode import OBS_KEYS, CandidateGroup, Episode
from safefilter.data.outcomes import BranchScorer, OutcomeConfig
from safefilter.data.policy import DEFAULT_PROFILE, ScriptedPolicy, get_profile
from safefilter.data.sim.env import TaskEnv
from safefilter.data.sim.world import LIMIT_MODES


@dataclass(frozen=True)
class RolloutConfig:
    """How episodes are rolled out.

    Attributes:
        K: Chunk length (the paper's K).
        n_candidates: N, candidates drawn per planning step (the paper's budget).
        counterfactual: Execute and label every candidate, not only the executed one.
        render_images: Render the camera at planning steps (held between them).
        image_size: Camera image side [px].
        profile: The base policy's pace (:data:`~safefilter.data.policy.PROFILES` name): its step length, the
            episode step limits and the noise ξ.
        limits: The simulated controller at the velocity and acceleration limits: ``reflex`` (a refused target is
            the failure ``limit_reflex``, which the labels see), ``clamp`` or ``ideal`` (the shipped datasets,
            which predate the modes).
        outcomes: Score every candidate by its own execution and continuation (causal labels); None: the paper's
            K-step branches only.
    """

    K: int = 5
    n_candidates: int = 5
    counterfactual: bool = True
    render_images: bool = True
    image_size: int = 64
    profile: str = DEFAULT_PROFILE
    limits: str = "reflex"
    outcomes: OutcomeConfig | None = None

    def __post_init__(self) -> None:
        get_profile(self.profile)
        if self.outcomes is not None and not isinstance(self.outcomes, OutcomeConfig):
            raise InputError(f"outcomes: expected an OutcomeConfig or None, got {type(self.outcomes).__name__}")
        if self.limits not in LIMIT_MODES:
            raise InputError(f"limits: expected one of {list(LIMIT_MODES)}, got {self.limits!r}")


@dataclass
class FlagAgreement:
    """Per-step d^collision flags against PyBullet's own contact reports."""

    both: int = 0
    neither: int = 0
    checker_only: int = 0
    pybullet_only: int = 0

    def add(self, checker: bool, pybullet_contact: bool) -> None:
        if checker and pybullet_contact:
            self.both += 1
        elif checker:
            self.checker_only += 1
        elif pybullet_contact:
            self.pybullet_only += 1
        else:
            self.neither += 1

    @property
    def total(self) -> int:
        return self.both + self.neither + self.checker_only + self.pybullet_only

    @property
    def rate(self) -> float:
        return (self.both + self.neither) / max(self.total, 1)


def candidate_seed(episode_seed: int, t: int, index: int) -> int:
    """The noise seed of candidate ``index`` at planning step ``t`` of an episode: reproducible and distinct."""
    return int(np.random.SeedSequence([episode_seed, t, index]).generate_state(1)[0])


def _stack(observations: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([o[key] for o in observations]) for key in OBS_KEYS}


def rollout_episode(
    env: TaskEnv, policy: ScriptedPolicy, seed: int, config: RolloutConfig, agreement: FlagAgreement | None = None
) -> Episode:
    """Roll out one episode of ``env``'s family from layout ``seed``."""
    K = config.K
    obs, _ = env.reset(seed=seed)
    observations = [obs]
    actions, rewards, collisions, dones = [], [], [0.0], []
    groups: list[CandidateGroup] = []
    failure, t_fail, success, done = "", -1, False, False
    scorer = BranchScorer(env, policy, config.outcomes) if config.outcomes is not None else None
    gripper_command, q_previous = -1.0, env.q
    while not done:
        t = len(actions)
        chunks = np.stack([policy.sample(obs, candidate_seed(seed, t, i)) for i in range(config.n_candidates)])
        if scorer is not None:
            state = env.filter_state(obs, False, gripper_command, q_previous)
            groups.append(scorer.score(chunks, t, seed, state, collisions[-1]))
        elif config.counterfactual and config.n_candidates > 1:
            groups.append(_branches(env, chunks, t, collisions[-1], K))
        executed_rewards, executed_flags, executed_failed = [], [], False
        for action in chunks[0]:
            gripper_command, q_previous = float(action[6]), env.q
            obs, reward, terminated, truncated, info = env.step(action)
            if agreement is not None:
                agreement.add(info["collision"], info["pybullet_contact"])
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            collisions.append(float(info["collision"]))
            executed_rewards.append(reward)
            executed_flags.append(float(info["collision"]))
            done = terminated or truncated
            dones.append(float(done))
            if info["failure"] and not failure:
                failure, t_fail = info["failure"], len(actions)
                executed_failed = True
            success = success or info["success"]
            if done:
                break
        if groups and groups[-1].t == t:
            _record_executed(groups[-1], executed_rewards, executed_flags, executed_failed, obs, K)
    return Episode(
        task=env.family.name,
        task_id=env.task_id,
        instruction=env.instruction,
        seed=int(seed),
        obs=_stack(observations),
        actions=np.array(actions),
        rewards=np.array(rewards),
        dones=np.array(dones),
        collisions=np.array(collisions),
        success=bool(success),
        failed=bool(failure),
        t_fail=int(t_fail),
        failure=failure,
        candidates=groups,
    )


def _branches(env: TaskEnv, chunks: np.ndarray, t: int, shared_flag: float, K: int) -> CandidateGroup:
    """Execute candidates 1..N-1 for K steps each from the current state and roll back after each."""
    n = len(chunks)
    rewards = np.zeros((n, K))
    collisions = np.zeros((n, K + 1))
    collisions[:, 0] = shared_flag
    failed = np.zeros(n, dtype=bool)
    end_obs: dict[str, list[np.ndarray]] = {key: [] for key in OBS_KEYS}
    saved = env.snapshot()
    placeholder: dict[str, np.ndarray] = {}
    # A branch's end image would only feed the critic, which does not look at images: skip their renders (an image
    # costs more than a step's physics, docs/performance.md).
    env.hold_image = True
    for i in range(1, n):
        obs = None
        for k, action in enumerate(chunks[i]):
            obs, reward, terminated, truncated, info = env.step(action)
            rewards[i, k] = reward
            collisions[i, k + 1] = float(info["collision"])
            failed[i] |= bool(info["failure"])
            if terminated or truncated:
                break
        assert obs is not None
        placeholder = obs
        for key in OBS_KEYS:
            end_obs[key].append(obs[key])
        env.restore(saved, drop=(i == n - 1))
    env.hold_image = False
    # Candidate 0's branch is the executed one; its entries are filled in when it has run.
    for key in OBS_KEYS:
        end_obs[key].insert(0, np.zeros_like(placeholder[key]))
    return CandidateGroup(
        t=t,
        chunks=chunks.copy(),
        rewards=rewards,
        collisions=collisions,
        end_obs={key: np.stack(values) for key, values in end_obs.items()},
        failed=failed,
        executed=0,
    )


def _record_executed(
    group: CandidateGroup, rewards: list[float], flags: list[float], failed: bool, obs: dict[str, np.ndarray], K: int
) -> None:
    group.rewards[0, : len(rewards)] = rewards
    group.collisions[0, 1 : len(flags) + 1] = flags
    group.failed[0] = failed
    for key in OBS_KEYS:
        group.end_obs[key][0] = obs[key]
