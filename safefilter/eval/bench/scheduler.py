"""``safefilter bench scheduler``: sequential against batched candidate scoring in the layered filter's scheduler."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

import safefilter as sf
from safefilter.core import State
from safefilter.data.policy import ScriptedPolicy
from safefilter.data.rollout import candidate_seed
from safefilter.eval.bench.report import report_title
from safefilter.eval.bench.verifier import bench_profile, bench_verifier_model, close_envs, recorded_states
from safefilter.filter import SafetyFilter
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.repair import Repair
from safefilter.scheduler.scheduler import BatchSampler, Sampler, Scheduler


def bench_scheduler(checkpoint: str, quick: bool = False, n_states: int = 200) -> str:
    """Sequential against batched candidate scoring in the layered filter's scheduler, on recorded states.

    Args:
        checkpoint: A pretrained filter folder (without a verifier in it, an untrained model scores).
        quick: 20 states, for smoke tests.
        n_states: Recorded states to decide on.

    Returns:
        A Markdown report (also printed by the CLI).
    """
    if quick:
        n_states = 20
    verifier, source = bench_verifier_model(checkpoint)
    profile = bench_profile(checkpoint)
    recorded = recorded_states(n_states, profile=profile, with_image=verifier.uses_image)
    lines = [report_title("scheduler"), "", f"- {source}"]
    results = []
    for env in dict.fromkeys(e for _, _, e in recorded):
        states = [(s, o) for s, o, e in recorded if e is env]
        obs_of = {id(s): o for s, o in states}
        policy = ScriptedPolicy(env.family.name, profile=profile)
        checker = KinematicChecker(env.robot, env.checker.scene, env.chunk_space, margin=0.01)

        def sample(state: sf.State, i: int, obs_of: dict = obs_of, policy: ScriptedPolicy = policy) -> np.ndarray:
            return policy.sample(obs_of[id(state)], candidate_seed(0, state.t, i))

        def sample_batch(state: sf.State, n: int, sample: object = sample) -> np.ndarray:
            return np.stack([sample(state, i) for i in range(n)])  # type: ignore[operator]

        def factory(batched: bool, checker: KinematicChecker = checker) -> Scheduler:
            layered = SafetyFilter(checker, verifier=verifier, repair=Repair(checker))
            return Scheduler(layered, n_max=5, warmup=0, batched=batched)

        results.append(bench_scheduler_batching(factory, sample, sample_batch, [s for s, _ in states]))
    for mode in ("sequential", "batched"):
        decisions = np.concatenate([r[mode]["decision_ms"] for r in results])  # every state of every family
        calls = np.mean([r[mode]["verifier_calls_mean"] for r in results])
        attempts = np.mean([r[mode]["attempts_mean"] for r in results])
        lines.append(
            f"- {mode:10s}: decision p50 {np.median(decisions):.2f} ms, p99 {np.percentile(decisions, 99):.2f} ms"
            f" (sampling excluded), verifier calls / step {calls:.2f}, attempts / step {attempts:.2f}"
        )
    close_envs(recorded)
    same = np.mean([r["same_decisions"] for r in results])
    lines.append(f"- same decisions in both modes: {100 * same:.1f} % of {len(recorded)} states (T_w = 0, N = 5)")
    return "\n".join(lines)


def bench_scheduler_batching(
    scheduler_factory: Callable[[bool], Scheduler],
    sample: Sampler,
    sample_batch: BatchSampler,
    states: list[State],
    repeats: int = 1,
) -> dict[str, Any]:
    """Time sequential against batched candidate scoring on the same states.

    Args:
        scheduler_factory: ``factory(batched)`` builds a scheduler (so both runs get fresh, equal ones).
        sample: Sequential sampler ``sample(state, i)``.
        sample_batch: Batch sampler ``sample_batch(state, n)``; its row i must equal ``sample(state, i)``.
        states: The states to decide at.
        repeats: Passes over ``states``.

    Returns:
        Per mode (``sequential``, ``batched``): every decision time (``decision_ms``), their p50 and mean [ms]
        (sampling excluded), mean total time [ms], mean verifier calls and attempts per step; plus
        ``speedup_p50`` (sequential / batched) and ``same_decisions``, the fraction of steps whose chosen chunks
        agree.
    """
    results: dict[str, Any] = {}
    chosen: dict[str, list[np.ndarray]] = {}
    for name, batched in (("sequential", False), ("batched", True)):
        scheduler = scheduler_factory(batched)
        decision_ms, total_ms, calls, attempts, chunks = [], [], [], [], []
        for _ in range(repeats):
            for state in states:
                decision = scheduler.step(sample_batch if batched else sample, state)
                decision_ms.append(1e3 * decision.timings["decision"])
                total_ms.append(1e3 * decision.timings["total"])
                calls.append(decision.verifier_calls)
                attempts.append(decision.attempts)
                chunks.append(decision.chunk)
        results[name] = {
            "decision_ms": np.array(decision_ms),
            "decision_ms_p50": float(np.median(decision_ms)),
            "decision_ms_mean": float(np.mean(decision_ms)),
            "total_ms_mean": float(np.mean(total_ms)),
            "verifier_calls_mean": float(np.mean(calls)),
            "attempts_mean": float(np.mean(attempts)),
        }
        chosen[name] = chunks
    same = [np.allclose(a, b) for a, b in zip(chosen["sequential"], chosen["batched"])]
    results["same_decisions"] = float(np.mean(same)) if same else 1.0
    results["speedup_p50"] = results["sequential"]["decision_ms_p50"] / max(
        results["batched"]["decision_ms_p50"], 1e-12
    )
    return results
