"""Two versions of the kinematic check, interleaved chunk by chunk in one process: latency and agreement.

This VM's speed swings by up to 2x within a minute, so two benchmark runs one after the other compare phases as much
as code. Here both versions check every chunk, one after the other (the order alternating), so that each chunk's
pair of timings shares the phase, and the median of the per-chunk ratios compares the code. The other version is a
folder holding other copies of some of ``kinematic/``'s modules (``checker.py``, ``collision.py``, ``sweep.py``,
``_kernels.py``, ...), loaded as a package of their own; the modules they import and that the folder does not hold
(robot, scene, action spaces, limits) are the installed ones, so both checkers take the same robots and scenes::

    mkdir -p runs/base_kinematic
    for m in checker collision sweep _kernels; do git show <commit>:kinematic/$m.py > runs/base_kinematic/$m.py; done
    .venv/bin/python docs/examples/compare_check_versions.py runs/base_kinematic --chunks 300

Workloads: the policy-like chunks of ``safefilter bench kinematic`` (its 1000 headline chunks), the wide-motion chunks
of ``safefilter bench wide`` (Panda and UR10, 1-3 obstacles), and the near-contact checks of ``safefilter bench
scheduler`` (every candidate the shipped filter tries to repair, and each repair).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import safefilter as sf
from safefilter.eval.bench import scheduler as scheduler_bench
from safefilter.eval.bench.kinematic import _checker, policy_like_cases
from safefilter.eval.bench.wide import _place, wide_cases, wide_robot, wide_scene
from safefilter.filter import SafetyFilter
from safefilter.paths import DEFAULT_FILTER

PACKAGE = "other_kinematic"


def load_other_checker(folder: str) -> type:
    """``KinematicChecker`` of the modules in ``folder``, imported as the package :data:`PACKAGE`."""
    modules = sorted(path.stem for path in Path(folder).glob("*.py"))
    if "checker" not in modules:
        raise SystemExit(f"{folder}: no checker.py")
    root = Path(tempfile.mkdtemp()) / PACKAGE
    root.mkdir()
    (root / "__init__.py").write_text("")
    for name in modules:
        text = (Path(folder) / f"{name}.py").read_text()
        for other in modules:  # imports among the folder's own modules stay inside the other package
            text = text.replace(f"safefilter.kinematic.{other} ", f"{PACKAGE}.{other} ")
            text = text.replace(f"safefilter.kinematic.{other}\n", f"{PACKAGE}.{other}\n")
            text = text.replace(f"from safefilter.kinematic import {other}\n", f"from {PACKAGE} import {other}\n")
        (root / f"{name}.py").write_text(text)
    sys.path.insert(0, str(root.parent))
    return importlib.import_module(f"{PACKAGE}.checker").KinematicChecker


def _outcome(verdict: sf.Verdict) -> tuple:
    """What a verdict decides: pass or not, and which limit or pair fails where (amounts aside, see below)."""
    reasons = [(r.kind.value, r.step, r.pair, r.segment) for r in verdict.reasons]
    return verdict.passed, reasons, verdict.flags.tolist()


Case = tuple[Any, Any, np.ndarray, sf.State, Callable[[], None] | None]  # (other, ours, chunk, state, before)


def interleaved(cases: list[Case], label: str) -> None:
    """Both checkers on every case, alternating which goes first; prints latencies and agreement."""
    times: dict[str, list[float]] = {"other": [], "installed": []}
    same, largest = 0, 0.0
    for i, (other, ours, chunk, state, before) in enumerate(cases):
        if before is not None:
            before()
        verdicts = {}
        order = (("other", other), ("installed", ours)) if i % 2 == 0 else (("installed", ours), ("other", other))
        for name, checker in order:
            start = time.perf_counter()
            verdict = checker.check(chunk, state)
            times[name].append(time.perf_counter() - start)
            verdicts[name] = verdict
        same += _outcome(verdicts["other"]) == _outcome(verdicts["installed"])
        # Distances agree to GJK's tolerance, not bitwise: coal starts each pair's GJK from the result of its last
        # call, and the two checkers' histories differ (the installed one also drew the cases).
        gap = abs(verdicts["other"].min_distance - verdicts["installed"].min_distance)
        largest = max(largest, gap if np.isfinite(gap) else 0.0)
    a, b = (1e3 * np.array(times[name]) for name in ("other", "installed"))
    print(
        f"{label}: {len(a)} checks; other p50 {np.median(a):.3f} ms, p90 {np.percentile(a, 90):.3f} ms; installed"
        f" p50 {np.median(b):.3f} ms, p90 {np.percentile(b, 90):.3f} ms; median ratio installed / other"
        f" {np.median(b / a):.3f}; same outcome {same}/{len(a)}, min_distance within {largest:.1e} m"
    )


def policy_like(other_checker: type, chunks: int) -> list[Case]:
    """The headline chunks of ``safefilter bench kinematic``: Panda, table + 10 boxes, K = 5."""
    ours = _checker("panda", 10, 0)
    other = other_checker(ours.robot, ours.scene, ours.action_space, margin=ours.margin)
    return [(other, ours, case.chunk, case.state, None) for case in policy_like_cases(ours, chunks, K=5, seed=0)]


def wide(other_checker: type, robot_name: str, chunks: int) -> list[Case]:
    robot, rng, cases = wide_robot(robot_name), np.random.default_rng(0), []
    for n_obstacles in (1, 2, 3):
        scene = wide_scene(rng, n_obstacles)
        ours = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
        other = other_checker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
        for case in wide_cases(ours, chunks, seed=int(rng.integers(2**31))):
            cases.append((other, ours, case.chunk, case.state, lambda s=scene, p=case.poses: _place(s, p)))
    return cases


def near_contact(other_checker: type, states: int) -> list[Case]:
    """Every chunk the shipped filter repairs in ``safefilter bench scheduler``, and each chunk a repair returns."""
    recorded: list[tuple[Any, np.ndarray, sf.State]] = []
    repair = SafetyFilter._repair

    def recording(self: SafetyFilter, verdict: sf.Verdict, state: sf.State) -> sf.Verdict:
        out = repair(self, verdict, state)
        recorded.append((self.checker, verdict.chunk, state))
        if out.passed:
            recorded.append((self.checker, out.chunk, state))
        return out

    SafetyFilter._repair = recording  # type: ignore[method-assign]
    try:
        scheduler_bench.bench_scheduler(str(DEFAULT_FILTER), n_states=states)
    finally:
        SafetyFilter._repair = repair  # type: ignore[method-assign]
    others: dict[int, Any] = {}
    cases = []
    for ours, chunk, state in recorded:
        if id(ours) not in others:
            others[id(ours)] = other_checker(ours.robot, ours.scene, ours.action_space, margin=ours.margin)
        cases.append((others[id(ours)], ours, chunk, state, None))
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("other", help="a folder with other versions of kinematic/ modules (checker.py, ...)")
    parser.add_argument("--chunks", type=int, default=300, help="wide chunks per obstacle count and robot")
    parser.add_argument("--policy-chunks", type=int, default=1000, help="policy-like chunks (bench kinematic's)")
    parser.add_argument("--states", type=int, default=300, help="scheduler-bench states (0: skip)")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the policy-like and near-contact checks")
    args = parser.parse_args()
    other_checker = load_other_checker(args.other)
    interleaved(policy_like(other_checker, args.policy_chunks) * args.repeats, "policy-like (bench kinematic)")
    for robot_name in ("panda", "ur10"):
        interleaved(wide(other_checker, robot_name, args.chunks), f"wide, {robot_name}")
    if args.states:
        cases = near_contact(other_checker, args.states)
        interleaved(cases * args.repeats, "near contact (scheduler bench repairs)")


if __name__ == "__main__":
    main()
