"""The world-model gate in use: imagined rollouts with and without the filter, checked against the simulator.

From the same initial state, a 10-chunk rollout is imagined by the world model (the policy samples from the
*imagined* state, as in world-model planning) while the simulator executes the same chunks alongside, which gives
the ground truth of every imagined step.

- **Ungated**: the base policy's first candidate is imagined at every step (one world-model call per step).
- **Gated**: the layered scheduler runs in imagine mode: rejected candidates never reach the world model, the
  chosen chunk is imagined, and the rollout is truncated when even the best candidate is judged high-risk
  (Â < ``tau_trunc``) or only the hold is left.

World-model calls are counted against two references: one call per step (ungated), and one call per *drawn*
candidate, as a planner that imagines every candidate to rank them would make.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from safefilter.core import InputError, State
from safefilter.data.policy import env_and_policy, get_profile
from safefilter.data.rollout import candidate_seed
from safefilter.filter import SafetyFilter
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.repair import Repair
from safefilter.scheduler.scheduler import Scheduler

IMAGINED_KEYS = ("ee_pose", "object_poses", "goal")
#: How far outside a joint limit an imagined position is taken for the world model's error and moved back [rad] or
#: [m]. The shipped model overshoots by up to 4.3 mm (``max_limit_overshoot_mm_or_mrad`` of the ungated rollouts in
#: ``safefilter evaluate-world-model --episodes 20``); a larger overshoot stays, so that the precheck rejects every
#: candidate from it, as it must.
LIMIT_ERROR_TOLERANCE = 5e-3


def clamp_model_error(q: np.ndarray, lower: np.ndarray, upper: np.ndarray, tolerance: float) -> np.ndarray:
    """``q`` with each entry at most ``tolerance`` outside ``[lower, upper]`` moved onto the limit; others kept.

    The simulator clamps joint targets to the limits, so a prediction a hair outside them is model error, and left
    there it would make every later candidate fail the precheck. A prediction far outside is left for the precheck
    to reject: clamping it would turn a bad prediction into a pass.
    """
    clamped = np.clip(q, lower, upper)
    return np.where(np.abs(clamped - q) <= tolerance, clamped, q)


@dataclass
class ImagineStats:
    """Per-step errors against the simulator and the world-model calls of one method."""

    ee_error_m: list[list[float]] = field(default_factory=list)  # [h] -> errors of the rollouts that reached h
    object_error_m: list[list[float]] = field(default_factory=list)
    calls: int = 0
    candidates_drawn: int = 0
    truncated: int = 0
    rollouts: int = 0
    steps: int = 0
    max_limit_overshoot: float = 0.0  # largest predicted joint position outside its limit, before clamping [rad|m]

    def add(self, h: int, ee: float, obj: float) -> None:
        while len(self.ee_error_m) <= h:
            self.ee_error_m.append([])
            self.object_error_m.append([])
        self.ee_error_m[h].append(ee)
        self.object_error_m[h].append(obj)

    def to_dict(self) -> dict[str, Any]:
        return {
            "rollouts": self.rollouts,
            "imagined_steps": self.steps,
            "world_model_calls": self.calls,
            "candidates_drawn": self.candidates_drawn,
            "truncated_rollouts": self.truncated,
            "max_limit_overshoot_mm_or_mrad": 1e3 * self.max_limit_overshoot,
            "ee_error_mm_mean": [1e3 * float(np.mean(e)) for e in self.ee_error_m],
            "object_error_mm_mean": [1e3 * float(np.mean(e)) for e in self.object_error_m],
            "reached": [len(e) for e in self.ee_error_m],
        }


def _obs_of(state: State, like: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The policy's observation of an imagined state (velocities unknown: zero)."""
    obs = {key: np.asarray(state.obs[key]) for key in IMAGINED_KEYS}
    obs["joint_pos"] = state.q
    obs["joint_vel"] = np.zeros_like(like["joint_vel"])
    obs["agentview_rgb"] = like["agentview_rgb"]
    return obs


def imagine_episode(
    env: Any,
    policy: Any,
    world_model: Any,
    seed: int,
    make_scheduler: Any | None,
    stats: ImagineStats,
    horizon_chunks: int = 10,
) -> None:
    """One imagined rollout of ``horizon_chunks`` chunks from layout ``seed``, executed alongside in ``env``.

    ``make_scheduler(env)`` builds the gating scheduler on the reset scene (None: ungated).
    """
    obs, _ = env.reset(seed=seed)
    scheduler = make_scheduler(env) if make_scheduler is not None else None
    real = env.filter_state(obs, False, -1.0, env.q)
    imagined = State(q=real.q, instruction=real.instruction, t=0, obs={k: real.obs[k] for k in IMAGINED_KEYS})
    stats.rollouts += 1
    gripper, q_previous = -1.0, env.q
    for h in range(horizon_chunks):
        # The filter checks against the simulator's scene and velocity; the policy sees the imagined state.
        real = env.filter_state(obs, False, gripper, q_previous)
        imagined_obs = _obs_of(imagined, obs)
        query = State(
            q=imagined.q,
            dq=real.dq,
            instruction=imagined.instruction,
            t=real.t,
            obs=real.obs | {k: imagined.obs[k] for k in IMAGINED_KEYS},
        )

        def sample(_: State, i: int, imagined_obs: dict = imagined_obs, t: int = int(env.steps)) -> np.ndarray:
            return policy.sample(imagined_obs, candidate_seed(seed, t, i))

        if scheduler is None:
            chunk = sample(query, 0)
            stats.candidates_drawn += 1
        else:
            decision = scheduler.step(sample, query)
            stats.candidates_drawn += decision.attempts
            if decision.truncated:
                stats.truncated += 1
                return
            chunk = decision.chunk
        imagined = world_model.predict(imagined, chunk)
        overshoot = np.max(np.maximum(imagined.q - env.robot.upper, env.robot.lower - imagined.q))
        stats.max_limit_overshoot = max(stats.max_limit_overshoot, float(overshoot))
        imagined.q = clamp_model_error(imagined.q, env.robot.lower, env.robot.upper, LIMIT_ERROR_TOLERANCE)
        stats.calls += 1
        stats.steps += 1
        done = False
        for action in chunk:
            gripper, q_previous = float(action[6]), env.q
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            if done:
                break
        ee = float(np.linalg.norm(imagined.obs["ee_pose"][:3] - obs["ee_pose"][:3]))
        tracked = np.any(obs["object_poses"].reshape(-1, 7) != 0.0, axis=1)
        difference = (imagined.obs["object_poses"] - obs["object_poses"]).reshape(-1, 7)[tracked, :3]
        stats.add(h, ee, float(np.linalg.norm(difference, axis=1).max()) if len(difference) else 0.0)
        if done:
            return


def world_model_gate_report(
    verifier: Any,
    world_model: Any,
    families: tuple[str, ...] = ("pick_place", "push", "reach", "two_stage"),
    episodes: int = 25,
    horizon_chunks: int = 10,
    tau_trunc: float | None = -1.0,
    seed_offset: int = 3_000_000,
    progress: bool = True,
    profile: str | None = None,
    limits: str = "reflex",
) -> dict[str, Any]:
    """Ungated against gated imagination over ``episodes`` layouts per family (same seeds for both).

    Args:
        verifier: The learned verifier (e.g. ``LearnedVerifier.from_checkpoint``).
        world_model: Anything with ``predict(state, chunk) -> State`` (e.g. ``LearnedDynamics.load``).
        families: Task families.
        episodes: Rollouts per family.
        horizon_chunks: H, imagined chunks per rollout.
        tau_trunc: Truncate when the fallback's best Â is below it (None: only on the hold).
        seed_offset: First layout seed.
        progress: tqdm bar.
        profile: The base policy's pace (:data:`~safefilter.data.policy.PROFILES` name; None: the default). Use
            the verifier's (:func:`~safefilter.eval.closed_loop.checkpoint_profile`).
        limits: The simulator's controller at its limits (``reflex``, ``clamp`` or ``ideal``).
    """
    if getattr(verifier, "uses_image", False):
        raise InputError(
            "verifier: reads the camera image, which the learned dynamics do not predict; gate imagined rollouts"
            " with a state-only verifier (safefilter.paths.DEFAULT_STATE_FILTER)"
        )
    stats = {"ungated": ImagineStats(), "gated": ImagineStats()}

    def gated_scheduler(env: Any) -> Scheduler:
        checker = KinematicChecker(env.robot, env.checker.scene, env.chunk_space, margin=0.01)
        layered = SafetyFilter(checker, verifier=verifier, repair=Repair(checker))
        return Scheduler(layered, mode="imagine", warmup=0, tau_trunc=tau_trunc)

    bar = tqdm(total=2 * len(families) * episodes, desc="imagined rollouts", disable=not progress)
    for family in families:
        env, policy = env_and_policy(family, profile, render_images=False, limits=limits)
        for e in range(episodes):
            for name in ("ungated", "gated"):
                make = gated_scheduler if name == "gated" else None
                imagine_episode(env, policy, world_model, seed_offset + e, make, stats[name], horizon_chunks)
                bar.update(1)
        env.close()
    bar.close()
    report = {name: s.to_dict() for name, s in stats.items()}
    gated, ungated = stats["gated"], stats["ungated"]
    report["calls_saved_vs_one_per_step"] = ungated.calls - gated.calls
    report["calls_saved_vs_imagining_every_candidate"] = gated.candidates_drawn - gated.calls
    report["settings"] = {
        "episodes_per_family": episodes,
        "horizon_chunks": horizon_chunks,
        "tau_trunc": tau_trunc,
        "profile": get_profile(profile).name,
    }
    return report
