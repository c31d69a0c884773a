"""The slow tail of the layered decision: which layer it spends its time in, and what the repairs cost.

Runs ``safefilter bench scheduler``'s states (the shipped filter, N = 5, T_w = 0, sequential mode) with every
``SafetyFilter._repair`` call timed, and prints the slowest decisions with their per-layer times and the repair
latencies by violation kind, then where the slowest tenth of all kinematic checks spend their time (the
checker's own stage timings), and the verifier calls' latency::

    .venv/bin/python docs/examples/decision_tail.py --states 200
    .venv/bin/python docs/examples/decision_tail.py --states 200 --max-repairs all   # every reject repaired
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from safefilter.cli.names import max_repairs_option
from safefilter.eval.bench import scheduler as bench
from safefilter.filter import SafetyFilter
from safefilter.kinematic.checker import KinematicChecker
from safefilter.paths import DEFAULT_FILTER
from safefilter.scheduler.scheduler import DEFAULT_MAX_REPAIRS, TIMING_KEYS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--checkpoint", default=str(DEFAULT_FILTER))
    parser.add_argument("--top", type=int, default=8)
    parser.add_argument(
        "--max-repairs", default=str(DEFAULT_MAX_REPAIRS or "all"), help="the scheduler's cap on repairs, or 'all'"
    )
    args = parser.parse_args()
    repairs: list[tuple[float, bool, str]] = []
    decisions: list[tuple[float, int, dict[str, float]]] = []
    checks: list[tuple[float, dict[str, float]]] = []
    verifier_calls: list[float] = []
    repair, check, score = SafetyFilter._repair, KinematicChecker.check, SafetyFilter._score_batch

    def timed_score(self: SafetyFilter, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = score(self, *args, **kwargs)
        verifier_calls.append(1e3 * (time.perf_counter() - start))
        return out

    def timed_check(self: KinematicChecker, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        verdict = check(self, *args, **kwargs)
        checks.append((1e3 * (time.perf_counter() - start), {k: 1e3 * v for k, v in verdict.timings.items()}))
        return verdict

    batching = bench.bench_scheduler_batching

    def timed_repair(self: SafetyFilter, verdict: Any, state: Any) -> Any:
        start = time.perf_counter()
        out = repair(self, verdict, state)
        kinds = "+".join(sorted({v.kind.value for v in verdict.reasons}))
        repairs.append((1e3 * (time.perf_counter() - start), bool(out.passed), kinds))
        return out

    def recorded(factory: Any, sample: Any, sample_batch: Any, states: list, repeats: int = 1) -> dict:
        if sample_batch is None:  # the bench's uncapped reference pass: not recorded
            return batching(factory, sample, sample_batch, states, repeats)
        scheduler = factory(False)
        for state in states:  # untimed, as in the bench: the repair's QP workspaces are built here
            scheduler.step(sample, state)
        for state in states:
            decision = scheduler.step(sample, state)
            layers = {k: round(1e3 * v, 2) for k, v in decision.timings.items() if k in TIMING_KEYS}
            decisions.append((1e3 * decision.timings["decision"], decision.attempts, layers))
        return batching(factory, sample, sample_batch, states[:2], repeats)

    SafetyFilter._repair = timed_repair  # type: ignore[method-assign]
    KinematicChecker.check = timed_check  # type: ignore[method-assign]
    SafetyFilter._score_batch = timed_score  # type: ignore[method-assign]
    bench.bench_scheduler_batching = recorded  # type: ignore[assignment]
    try:
        bench.bench_scheduler(args.checkpoint, n_states=args.states, max_repairs=max_repairs_option(args.max_repairs))
    finally:
        SafetyFilter._repair = repair  # type: ignore[method-assign]
        KinematicChecker.check = check  # type: ignore[method-assign]
        SafetyFilter._score_batch = score  # type: ignore[method-assign]
        bench.bench_scheduler_batching = batching  # type: ignore[assignment]
    times = np.array([d[0] for d in decisions])
    print(
        f"{len(decisions)} decisions: p50 {np.median(times):.2f} ms, p90 {np.percentile(times, 90):.2f} ms,"
        f" p99 {np.percentile(times, 99):.2f} ms (sampling excluded)"
    )
    print("slowest decisions (ms, attempts, ms per layer):")
    for row in sorted(decisions, key=lambda d: -d[0])[: args.top]:
        print(f"  {row[0]:7.2f}  {row[1]}  {row[2]}")
    print(f"{len(repairs)} repairs, {sum(r[1] for r in repairs)} successful; by violation kind (p50 / max ms):")
    for kind in sorted({r[2] for r in repairs}):
        ms = np.array([r[0] for r in repairs if r[2] == kind])
        print(f"  {kind or '(none)'}: {len(ms)}, {np.median(ms):.2f} / {ms.max():.2f}")

    _print_check_stages(checks)
    calls = np.array(verifier_calls)
    print(f"{len(calls)} verifier calls: p50 {np.median(calls):.3f} ms, p90 {np.percentile(calls, 90):.3f} ms")


def _print_check_stages(checks: list[tuple[float, dict[str, float]]]) -> None:
    times = np.array([c[0] for c in checks])
    p50, p90, p99 = np.percentile(times, [50, 90, 99])
    print(f"{len(checks)} kinematic checks: p50 {p50:.3f} ms, p90 {p90:.3f} ms, p99 {p99:.3f} ms")
    slowest = [stages for total, stages in checks if total > p90]
    print(f"slowest tenth ({len(slowest)} checks), mean ms per stage:")
    for stage in dict.fromkeys(k for stages in slowest for k in stages):
        print(f"  {stage}: {np.mean([stages.get(stage, 0.0) for stages in slowest]):.3f}")


if __name__ == "__main__":
    main()
