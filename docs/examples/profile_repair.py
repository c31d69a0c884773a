"""Where ``Repair.repair()`` spends its time: the near-miss cases of ``safefilter bench repair``, as docs/performance.md
reports it. First the wall time of each phase (perf_counter around the phase's functions, no profiler), then the
top entries of cProfile.

Run::

    .venv/bin/python docs/examples/profile_repair.py --cases 1000 --top 12

The phases are found by name, so that the script also runs on the repair before issue 17 (``kinematic/`` at commit
469fa4e), where the rows were built by ``Repair._distance_rows`` and ``Repair._linear_rows`` and OSQP was called
through ``osqp.OSQP``.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import importlib
import io
import pstats
import time
from collections import defaultdict
from collections.abc import Callable, Iterator

import numpy as np
import osqp

import safefilter as sf
from safefilter.eval.bench.repair import near_miss_cases, near_miss_scene, place_obstacle
from safefilter.kinematic.repair import Repair

# Phase -> (module, class, method) of the functions it times; the ones a version lacks are skipped.
PHASES: dict[str, list[tuple[str, str, str]]] = {
    "clearance rows (coal distances, witness points, Jacobians)": [
        ("safefilter.kinematic.repair_rows", "RepairRows", "clearance"),
        ("safefilter.kinematic.repair", "Repair", "_distance_rows"),
    ],
    "limit rows (bounds)": [("safefilter.kinematic.repair", "Repair", "_linear_rows")],
    "OSQP set-up (KKT factorisation)": [("osqp", "OSQP", "setup")],
    "OSQP update (new values; A changed: rescaling, refactorisation)": [
        ("safefilter.kinematic.osqp_problem", "OSQPProblem", "update"),
        ("osqp", "OSQP", "update"),
    ],
    "OSQP solve (ADMM, polishing)": [
        ("safefilter.kinematic.osqp_problem", "OSQPProblem", "solve"),
        ("osqp", "OSQP", "solve"),
    ],
    "OSQP settings and warm start": [
        ("safefilter.kinematic.osqp_problem", "OSQPProblem", "update_settings"),
        ("safefilter.kinematic.osqp_problem", "OSQPProblem", "warm_start"),
        ("osqp", "OSQP", "update_settings"),
        ("osqp", "OSQP", "warm_start"),
    ],
    "KKT check of the loose pass": [("safefilter.kinematic.repair_qp", "QPWorkspace", "_kkt_rows")],
}


_RUNNING: set[str] = set()  # phases being timed: a phase's function calling another of its own counts once


def _timed(totals: dict[str, float], phase: str, function: Callable) -> Callable:
    def timed(*args: object, **kwargs: object) -> object:
        if phase in _RUNNING:
            return function(*args, **kwargs)
        _RUNNING.add(phase)
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            totals[phase] += time.perf_counter() - start
            _RUNNING.discard(phase)

    return timed


@contextlib.contextmanager
def phase_timers(totals: dict[str, float]) -> Iterator[None]:
    """Wrap every phase's functions (and the checker's ``check``, split into the re-check of the rejected chunk and
    of each candidate) with timers for the duration of the block."""
    patched: list[tuple[type, str, object]] = []
    seen: set[int] = set()  # a function listed twice is wrapped once
    for phase, targets in PHASES.items():
        for module_name, class_name, method in targets:
            try:
                owner = getattr(importlib.import_module(module_name), class_name)
            except (ImportError, AttributeError):
                continue
            function = owner.__dict__.get(method)
            if function is None or id(function) in seen:
                continue
            seen.add(id(function))
            patched.append((owner, method, function))
            setattr(owner, method, _timed(totals, phase, function))
    inside = [False]
    check, repair_loop = sf.KinematicChecker.check, Repair._repair

    def timed_check(self: sf.KinematicChecker, *args: object, **kwargs: object) -> sf.Verdict:
        phase = "re-check of each candidate" if inside[0] else "complete re-check of the rejected chunk"
        return _timed(totals, phase, check)(self, *args, **kwargs)

    def timed_loop(self: Repair, *args: object, **kwargs: object) -> sf.Verdict:
        inside[0] = True
        try:
            return repair_loop(self, *args, **kwargs)
        finally:
            inside[0] = False

    patched += [(sf.KinematicChecker, "check", check), (Repair, "_repair", repair_loop)]
    sf.KinematicChecker.check, Repair._repair = timed_check, timed_loop  # type: ignore[method-assign]
    try:
        yield
    finally:
        for owner, method, function in patched:
            setattr(owner, method, function)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=1000, help="near-miss chunks")
    parser.add_argument("--top", type=int, default=12, help="entries of the profile to print")
    args = parser.parse_args()
    robot = sf.Robot.from_preset("panda")
    scene = near_miss_scene(10, 0)
    checker = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
    repair = Repair(checker, retime=False)  # as the bench: the QP, no time-scaling pass
    cases = near_miss_cases(repair, args.cases, K=5, seed=0)
    verdicts = []
    for case in cases:
        place_obstacle(scene, case.obstacle_pose)
        verdicts.append(checker.check(case.chunk, case.state))
    for case, verdict in zip(cases[:8], verdicts):  # warm-up, as the bench's
        place_obstacle(scene, case.obstacle_pose)
        repair.repair(case.chunk, case.state, verdict=verdict)

    def run() -> list[float]:
        times = []
        for case, verdict in zip(cases, verdicts):
            place_obstacle(scene, case.obstacle_pose)
            start = time.perf_counter()
            repair.repair(case.chunk, case.state, verdict=verdict)
            times.append(time.perf_counter() - start)
        return times

    totals: dict[str, float] = defaultdict(float)
    with phase_timers(totals):
        times = run()
    n, total = len(cases), float(np.sum(times))
    print(f"## Phases: {n} repairs, p50 {np.median(times) * 1e3:.3f} ms, mean {total / n * 1e3:.3f} ms (timers on)")
    print("\n| phase | mean per repair | share |\n|---|---|---|")
    for phase, seconds in sorted(totals.items(), key=lambda item: -item[1]):
        print(f"| {phase} | {seconds / n * 1e3:.3f} ms | {seconds / total:.0%} |")
    rest = total - sum(totals.values())
    print(f"| the rest (validation, radii, report, action space) | {rest / n * 1e3:.3f} ms | {rest / total:.0%} |")
    profile = cProfile.Profile()
    profile.enable()
    times = run()
    profile.disable()
    print(f"\n## cProfile: p50 {np.median(times) * 1e3:.3f} ms under the profiler (osqp {osqp.__version__})\n")
    text = io.StringIO()
    pstats.Stats(profile, stream=text).strip_dirs().sort_stats("tottime").print_stats(args.top)
    print(text.getvalue())
    place_obstacle(scene, None)


if __name__ == "__main__":
    main()
