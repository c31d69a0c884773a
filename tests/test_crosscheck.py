"""Cross-check of the kinematic checker's collision verdicts against an independent engine (PyBullet)."""

from __future__ import annotations

import time

import pytest

from safefilter.eval.crosscheck import crosscheck

# The two engines see the same convex hulls, but PyBullet pads each hull by a 1 mm collision margin (and rounds box
# edges by it), so their distances differ by up to ~1 mm: that is the tolerance of the distance comparison below.
# Chunks that graze an obstacle within that band are the only disagreements measured: 100 % agreement on the fast
# runs below, 99.5 % (Panda) and 99.6 % (UR5) over 1000 chunks each, every disagreement within 0.9 mm of contact.
# 95 % leaves room for a few more such grazes on 100 chunks, while a systematic error (a wrong pose, a missing pair,
# a sweep that never fires) costs far more than 5 points at a ~35 % collision rate.
AGREEMENT_THRESHOLD = 0.95


@pytest.mark.parametrize("robot_name", ["panda", "ur5"])
def test_crosscheck_fast(robot_name: str) -> None:
    report = crosscheck(robot_name, n_chunks=100, seed=7)
    print(f"\n{report}")
    assert report.n_chunks == 100
    assert report.unsafe_passes == 0, [
        (c.index, c.reference_min_distance, c.reference_pair) for c in report.unsafe_cases
    ]
    assert report.agreement >= AGREEMENT_THRESHOLD
    # The comparison means something only when both verdicts occur often.
    assert 0.15 <= report.collision_rate <= 0.7


@pytest.mark.slow
@pytest.mark.parametrize("robot_name", ["panda", "ur5"])
def test_crosscheck_slow(robot_name: str) -> None:
    t = time.perf_counter()
    report = crosscheck(robot_name, n_chunks=1000, seed=2024)
    print(f"\n{report}\n  wall time {time.perf_counter() - t:.1f} s")
    print(f"agreement {robot_name}: {100 * report.agreement:.2f} %")
    assert report.n_chunks == 1000
    assert report.unsafe_passes == 0, [
        (c.index, c.reference_min_distance, c.reference_pair) for c in report.unsafe_cases
    ]
