"""Two versions of ``kinematic/repair.py`` on the same near-misses: do they repair the same chunks?

Loads another version of the repair module from a file next to the installed one, and repairs the near-miss cases
of ``safefilter bench repair`` with both, cold (``warm_start=False``, so that neither depends on the order of the
cases), on one checker. Prints how many each repairs and how many repaired chunks are bit-identical::

    git show <commit>:kinematic/repair.py > other_repair.py
    .venv/bin/python docs/examples/compare_repair_versions.py other_repair.py --cases 1000
"""

from __future__ import annotations

import argparse
import importlib.util
import sys

import numpy as np

import safefilter as sf
from safefilter.eval.bench.repair import near_miss_cases, near_miss_scene, place_obstacle


def load_repair_module(path: str) -> object:
    """The module in ``path`` (another version of ``safefilter.kinematic.repair``), imported under its own name."""
    spec = importlib.util.spec_from_file_location("other_repair", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{path}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules["other_repair"] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("other", help="the other version of kinematic/repair.py")
    parser.add_argument("--cases", type=int, default=1000)
    args = parser.parse_args()
    other = load_repair_module(args.other)
    robot = sf.Robot.from_preset("panda")
    scene = near_miss_scene(10, 0)
    checker = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
    ours = sf.Repair(checker, retime=False, warm_start=False)
    theirs = other.Repair(checker, retime=False, warm_start=False)  # type: ignore[attr-defined]
    cases = near_miss_cases(ours, args.cases, seed=0)
    passed = [0, 0]
    identical = 0
    for case in cases:
        place_obstacle(scene, case.obstacle_pose)
        verdict = checker.check(case.chunk, case.state)
        a, b = ours.repair(case.chunk, case.state, verdict), theirs.repair(case.chunk, case.state, verdict)
        passed[0] += a.passed
        passed[1] += b.passed
        identical += a.passed == b.passed and (not a.passed or np.array_equal(a.chunk, b.chunk))
    print(f"{len(cases)} near-misses: repaired {passed[0]} (installed) / {passed[1]} ({args.other});")
    print(f"same outcome, bit-identical chunk: {identical}")


if __name__ == "__main__":
    main()
