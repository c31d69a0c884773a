"""Where ``check()`` spends its time: cProfile over the chunks of ``safefilter bench kinematic``, policy-like
(steps up to half the velocity limits) and wide (up to 0.9 of them), as docs/performance.md reports it.

Run::

    .venv/bin/python docs/examples/profile_check.py --chunks 300 --top 15
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats

import numpy as np

import safefilter as sf
from safefilter.eval.bench.kinematic import latency, policy_like_cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunks", type=int, default=300, help="chunks per motion width")
    parser.add_argument("--top", type=int, default=15, help="entries of the profile to print")
    parser.add_argument("--boxes", type=int, default=3, help="boxes on the table")
    args = parser.parse_args()
    robot = sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(
        robot, sf.Scene.table_with_boxes(args.boxes, seed=0), sf.JointPosition(dt=0.05), margin=0.01
    )
    for name, fraction in (("policy-like", 0.5), ("wide", 0.9)):
        cases = policy_like_cases(checker, args.chunks, K=5, seed=0, speed_fraction=fraction)
        latency(checker, cases[:20])  # warm-up: numba compilation and first-call caches
        profile = cProfile.Profile()
        profile.enable()
        times, verdicts = latency(checker, cases)
        profile.disable()
        passed = sum(v.passed for v in verdicts)
        print(
            f"## {name} (speed fraction {fraction}): {len(cases)} chunks, {passed} pass, "
            f"p50 {np.median(times) * 1e3:.3f} ms under the profiler"
        )
        text = io.StringIO()
        pstats.Stats(profile, stream=text).strip_dirs().sort_stats("tottime").print_stats(args.top)
        print(text.getvalue())


if __name__ == "__main__":
    main()
