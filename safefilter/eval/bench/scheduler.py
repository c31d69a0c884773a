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
from safefilter.scheduler.scheduler import DEFAULT_MAX_REPAIRS, BatchSampler, Sampler, Scheduler


def bench_scheduler(
    checkpoint: str, quick: bool = False, n_states: int = 200, max_repairs: int | None = DEFAULT_MAX_REPAIRS
) -> str:
    """Sequential against batched candidate scoring in the layered filter's scheduler, on recorded states.

    Each scheduler decides every state once before the timed pass, as a running control loop has (its repair's QP
    workspaces built); that first pass is reported on its own line. With a cap on the fallback's repairs, the
    sequential scheduler that repairs every reject runs on the same states beside it, as the reference: its decision
    times and how many decisions the cap changes.

    Args:
        checkpoint: A pretrained filter folder (without a verifier in it, an untrained model scores).
        quick: 20 states, for smoke tests.
        n_states: Recorded states to decide on.
        max_repairs: The schedulers' ``max_repairs`` (None: every reject repaired, no reference run).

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

        def factory(batched: bool, cap: int | None = max_repairs, checker: KinematicChecker = checker) -> Scheduler:
            layered = SafetyFilter(checker, verifier=verifier, repair=Repair(checker))
            return Scheduler(layered, n_max=5, warmup=0, batched=batched, max_repairs=cap)

        results.append(bench_scheduler_batching(factory, sample, sample_batch, [s for s, _ in states]))
        if max_repairs is not None:
            reference = bench_scheduler_batching(
                lambda batched, factory=factory: factory(batched, None), sample, None, [s for s, _ in states]
            )
            results[-1]["uncapped"] = reference["sequential"]
    for mode in ("sequential", "batched"):
        decisions = np.concatenate([r[mode]["decision_ms"] for r in results])  # every state of every family
        calls = np.mean([r[mode]["verifier_calls_mean"] for r in results])
        attempts = np.mean([r[mode]["attempts_mean"] for r in results])
        lines.append(
            f"- {mode:10s}: decision p50 {np.median(decisions):.2f} ms, p99 {np.percentile(decisions, 99):.2f} ms"
            f" (sampling excluded), verifier calls / step {calls:.2f}, attempts / step {attempts:.2f}"
        )
    first = np.concatenate([r["sequential"]["first_pass_ms"] for r in results])
    lines.append(
        f"- sequential, first pass (untimed above: the repair's QP workspaces are built in it): decision p50"
        f" {np.median(first):.2f} ms, p99 {np.percentile(first, 99):.2f} ms"
    )
    if max_repairs is not None:
        decisions = np.concatenate([r["uncapped"]["decision_ms"] for r in results])
        same = [a for r in results for a in r["uncapped"]["chunks"]]
        capped = [a for r in results for a in r["sequential"]["chunks"]]
        changed = sum(not np.allclose(a, b) for a, b in zip(same, capped))
        lines.append(
            f"- sequential, every reject repaired (reference; the rows above stop after {max_repairs} successful"
            f" repair{'s' if max_repairs > 1 else ''}): decision p50 {np.median(decisions):.2f} ms,"
            f" p99 {np.percentile(decisions, 99):.2f} ms; the cap changes {changed} of {len(same)} decisions"
        )
    close_envs(recorded)
    same = np.mean([r["same_decisions"] for r in results])
    lines.append(f"- same decisions in both modes: {100 * same:.1f} % of {len(recorded)} states (T_w = 0, N = 5)")
    return "\n".join(lines)


def bench_scheduler_batching(
    scheduler_factory: Callable[[bool], Scheduler],
    sample: Sampler,
    sample_batch: BatchSampler | None,
    states: list[State],
    repeats: int = 1,
) -> dict[str, Any]:
    """Time sequential against batched candidate scoring on the same states.

    Args:
        scheduler_factory: ``factory(batched)`` builds a scheduler (so both runs get fresh, equal ones).
        sample: Sequential sampler ``sample(state, i)``.
        sample_batch: Batch sampler ``sample_batch(state, n)``; its row i must equal ``sample(state, i)``. None:
            the sequential mode only (no ``batched``, ``same_decisions`` or ``speedup_p50`` entries).
        states: The states to decide at.
        repeats: Timed passes over ``states``, after one pass that builds what a running control loop has built
            (the repair's QP workspaces, first-call costs), timed on its own as ``first_pass_ms``.

    Returns:
        Per mode (``sequential``, ``batched``): every timed decision time (``decision_ms``) and those of the
        first pass (``first_pass_ms``), their p50 and mean [ms]
        (sampling excluded), mean total time [ms], mean verifier calls and attempts per step, the chosen chunks
        (``chunks``); plus
        ``speedup_p50`` (sequential / batched) and ``same_decisions``, the fraction of steps whose chosen chunks
        agree.
    """
    results: dict[str, Any] = {}
    chosen: dict[str, list[np.ndarray]] = {}
    modes = (("sequential", False), ("batched", True)) if sample_batch is not None else (("sequential", False),)
    for name, batched in modes:
        scheduler = scheduler_factory(batched)
        step_sample = sample_batch if batched else sample
        first_pass = [1e3 * scheduler.step(step_sample, state).timings["decision"] for state in states]
        decision_ms, total_ms, calls, attempts, chunks = [], [], [], [], []
        for _ in range(repeats):
            for state in states:
                decision = scheduler.step(step_sample, state)
                decision_ms.append(1e3 * decision.timings["decision"])
                total_ms.append(1e3 * decision.timings["total"])
                calls.append(decision.verifier_calls)
                attempts.append(decision.attempts)
                chunks.append(decision.chunk)
        results[name] = {
            "decision_ms": np.array(decision_ms),
            "first_pass_ms": np.array(first_pass),
            "decision_ms_p50": float(np.median(decision_ms)),
            "decision_ms_mean": float(np.mean(decision_ms)),
            "total_ms_mean": float(np.mean(total_ms)),
            "verifier_calls_mean": float(np.mean(calls)),
            "attempts_mean": float(np.mean(attempts)),
            "chunks": chunks,
        }
        chosen[name] = chunks
    if sample_batch is None:
        return results
    same = [np.allclose(a, b) for a, b in zip(chosen["sequential"], chosen["batched"])]
    results["same_decisions"] = float(np.mean(same)) if same else 1.0
    results["speedup_p50"] = results["sequential"]["decision_ms_p50"] / max(
        results["batched"]["decision_ms_p50"], 1e-12
    )
    return results
