"""A fixed-rate 20 Hz control loop with the layered filter in it, in a PyBullet task.

Every control tick (50 ms) executes one action. At each planning tick (every K ticks) the loop draws candidates
from the base policy, lets the scheduler pick one through the filter, and must be done before the tick's deadline;
a late decision is a deadline miss: the robot holds for that tick and starts the chosen chunk one tick later.

Run it (``--seconds`` of wall time, ``--checkpoint`` a pretrained filter folder, or none for kinematics only)::

    .venv/bin/python docs/examples/control_loop.py --seconds 10 --checkpoint data/defaults/filter
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

import safefilter as sf
from safefilter.data.policy import env_and_policy
from safefilter.data.rollout import candidate_seed
from safefilter.data.sim.env import TaskEnv
from safefilter.eval.closed_loop import checkpoint_profile

CONTROL_PERIOD_S = 0.05  # 20 Hz


@dataclass
class LoopReport:
    """What the loop measured."""

    ticks: int = 0
    decisions: int = 0
    deadline_misses: int = 0
    episodes: int = 0
    successes: int = 0
    decision_ms: list[float] = field(default_factory=list)

    def summary(self) -> str:
        decision = np.array(self.decision_ms) if self.decision_ms else np.zeros(1)
        return (
            f"ticks {self.ticks}, decisions {self.decisions}, deadline misses {self.deadline_misses}, "
            f"episodes {self.episodes} ({self.successes} successful), decision p50 {np.median(decision):.2f} ms, "
            f"max {decision.max():.2f} ms (deadline {CONTROL_PERIOD_S * 1e3:.0f} ms)"
        )


def build_filter(env: TaskEnv, verifier: object | None) -> sf.SafetyFilter:
    """The layered filter on the environment's robot and (synced) scene."""
    checker = sf.KinematicChecker(
        env.robot, env.checker.scene, env.world.action_space, margin=0.01, attached_margin=0.0
    )
    return sf.SafetyFilter(checker, verifier=verifier, repair=sf.Repair(checker))


def run(seconds: float, family: str = "pick_place", checkpoint: str | None = None, seed: int = 0) -> LoopReport:
    """Run the loop for ``seconds`` of wall time; episodes restart when they end."""
    verifier = None
    if checkpoint:
        from safefilter.eval.closed_loop import load_verifier

        verifier = load_verifier(checkpoint)  # with the deployed τ_p of the folder's filter.json
    with_image = bool(getattr(verifier, "uses_image", False))
    # The base policy runs at the pace the verifier was trained on; the camera renders only for a verifier that
    # reads it, since a rendered frame costs more than a step's physics.
    profile = checkpoint_profile(checkpoint) if checkpoint else None
    env, policy = env_and_policy(family, profile, render_images=with_image)
    report = LoopReport()
    obs, _ = env.reset(seed=seed)
    scheduler = sf.Scheduler(build_filter(env, verifier), n_max=5, warmup=20)
    plan: list[np.ndarray] = []
    gripper, q_previous, episode_seed = -1.0, env.world.q.copy(), seed
    next_tick = time.perf_counter()
    end = next_tick + seconds
    while time.perf_counter() < end:
        deadline = next_tick + CONTROL_PERIOD_S
        if not plan:
            state = env.filter_state(obs, with_image, gripper, q_previous)
            t = int(env.steps)
            start = time.perf_counter()
            decision = scheduler.step(
                lambda s, i, obs=obs, t=t, seed=episode_seed: policy.sample(obs, candidate_seed(seed, t, i)), state
            )
            report.decision_ms.append((time.perf_counter() - start) * 1e3)
            report.decisions += 1
            if time.perf_counter() > deadline:
                report.deadline_misses += 1  # too late for this tick: hold it, use the plan from the next one
                plan = [scheduler.filter.hold(state, 1)[0], *decision.chunk]
            else:
                plan = list(decision.chunk)
        action = plan.pop(0)
        gripper, q_previous = float(action[6]), env.world.q.copy()
        obs, _, terminated, truncated, info = env.step(action)
        report.ticks += 1
        if terminated or truncated:
            report.episodes += 1
            report.successes += bool(info["success"])
            episode_seed += 1
            obs, _ = env.reset(seed=episode_seed)
            scheduler = sf.Scheduler(build_filter(env, verifier), n_max=5, warmup=20)
            plan, gripper, q_previous = [], -1.0, env.world.q.copy()
        next_tick += CONTROL_PERIOD_S
        time.sleep(max(0.0, next_tick - time.perf_counter()))
    env.close()
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--family", default="pick_place")
    parser.add_argument("--checkpoint", default=None, help="pretrained filter folder (default: kinematics only)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(run(args.seconds, args.family, args.checkpoint, args.seed).summary())


if __name__ == "__main__":
    main()
