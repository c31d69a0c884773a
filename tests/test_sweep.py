"""The certified between-waypoint check: tunnelling is caught, and a certified segment is free everywhere."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf


def _tunnel(fast_panda: sf.Robot) -> tuple[sf.KinematicChecker, np.ndarray, np.ndarray]:
    """A thin wall in front of the arm; the two waypoints sit on either side of it."""
    scene = sf.Scene().add_box("wall", (0.3, 0.004, 0.4), ((0.45, 0.0, 0.35), (0, 0, 0, 1)))
    checker = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(dt=0.05), margin=0.0)
    q_left, q_right = fast_panda.home.copy(), fast_panda.home.copy()
    q_left[0], q_right[0] = -0.5, 0.5
    return checker, q_left, q_right


def test_tunnelling_segment_is_caught(fast_panda: sf.Robot) -> None:
    checker, q_left, q_right = _tunnel(fast_panda)
    state = sf.State(q_left)
    # Both endpoints are free ...
    assert checker.check(q_left[None], state).passed
    assert checker.check(q_right[None], sf.State(q_right)).passed
    # ... so a waypoint-only check passes the chunk, while the sweep catches the wall in between.
    unswept = sf.KinematicChecker(fast_panda, checker.scene, sf.JointPosition(dt=0.05), margin=0.0, sweep=False)
    assert unswept.check(q_right[None], state).passed
    verdict = checker.check(q_right[None], state)
    assert not verdict.passed and verdict.flags.tolist() == [True]
    hits = [v for v in verdict.reasons if v.segment]
    assert hits and all(v.kind == sf.ViolationKind.SCENE_COLLISION and v.pair[1] == "wall" for v in hits)
    assert all(v.step == 1 and v.amount < 0 for v in hits)


def test_tunnelling_is_caught_inside_a_longer_chunk(fast_panda: sf.Robot) -> None:
    checker, q_left, q_right = _tunnel(fast_panda)
    approach = np.repeat(q_left[None], 3, axis=0)  # waypoints that stay on one side of the wall
    approach[:, 0] = [-0.8, -0.7, -0.5]
    chunk = np.vstack([approach, q_right, q_right])
    verdict = checker.check(chunk, sf.State(approach[0]))
    assert verdict.flags.tolist() == [False, False, False, True, False]


def test_certified_segments_are_free_under_dense_sampling(fast_panda: sf.Robot, rng: np.random.Generator) -> None:
    """Soundness: whenever the sweep passes a segment, no densely sampled configuration is closer than the margin."""
    margin = 0.01
    passed = 0
    for trial in range(8):
        scene = sf.Scene.table_with_boxes(10, seed=trial)
        checker = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(dt=0.05), margin=margin)
        model = checker.collision
        every_pair = np.arange(model.n_pairs)
        for _ in range(10):
            q_a = np.clip(fast_panda.home + rng.normal(0, 0.5, fast_panda.nq), fast_panda.lower, fast_panda.upper)
            q_b = np.clip(q_a + rng.normal(0, 0.4, fast_panda.nq), fast_panda.lower, fast_panda.upper)
            verdict = checker.check(q_b[None], sf.State(q_a))
            if not verdict.passed:
                continue
            passed += 1
            for s in np.linspace(0.0, 1.0, 201):
                d = model.distances(q_a + s * (q_b - q_a), every_pair)
                assert np.all(d >= model.pair_margin - 1e-9)
    assert passed >= 10


def test_unresolvable_grazing_is_rejected_not_passed(fast_panda: sf.Robot) -> None:
    """A coarse resolution leaves a grazing pair unresolved: the verdict must reject, saying it is not certified."""
    checker, q_left, q_right = _tunnel(fast_panda)
    coarse = sf.KinematicChecker(
        fast_panda, checker.scene, sf.JointPosition(dt=0.05), margin=0.0, sweep_resolution_m=10.0
    )
    verdict = coarse.check(q_right[None], sf.State(q_left))
    assert not verdict.passed
    assert any("not certified" in v.detail for v in verdict.reasons)


def test_collision_continues_into_the_next_segment(fast_panda: sf.Robot) -> None:
    """A waypoint in collision flags the step after it too: the segment out of it starts in collision."""
    hand = fast_panda.frame_pose(fast_panda.home, "panda_hand")[:3, 3]
    scene = sf.Scene().add_box("cube", (0.04, 0.04, 0.04), (hand, (0, 0, 0, 1)))
    q0, q1, q2 = fast_panda.home.copy(), fast_panda.home.copy(), fast_panda.home.copy()
    q0[0], q2[0] = -0.5, 0.5
    checker = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(), margin=0.0)
    verdict = checker.check(np.vstack([q1, q2]), sf.State(q0))
    assert verdict.flags.tolist() == [True, True]
    carried = [v for v in verdict.reasons if v.step == 2 and v.segment]
    assert carried and all(v.amount < 0 for v in carried)


def test_a_segment_grazing_inside_the_margin_is_rejected(fast_panda: sf.Robot) -> None:
    """Regression: the fingers swing over a block and pass 7 mm above it, mid-segment, at a 10 mm margin.

    Both waypoints are far from the block, so only the sweep sees the pass; a sweep that certified to half the
    margin (the mutant the brute-force search found: clearances of 9.95-9.99 mm passed) lets this segment through.
    """
    hand = fast_panda.frame_pose(fast_panda.home, "panda_hand")[:3, 3]
    scene = sf.Scene().add_box("block", (0.04, 0.04, 0.04), ((hand[0], hand[1], 0.4504), (0, 0, 0, 1)))
    q_left, q_right = fast_panda.home.copy(), fast_panda.home.copy()
    q_left[0], q_right[0] = -0.5, 0.5  # the base swings the hand across the block (closest at s = 0.27, 0.73)
    checker = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(dt=0.05), margin=0.01)
    assert checker.check(q_left[None], sf.State(q_left)).passed
    assert checker.check(q_right[None], sf.State(q_right)).passed
    verdict = checker.check(q_right[None], sf.State(q_left))
    assert not verdict.passed and verdict.flags.tolist() == [True]
    hits = [v for v in verdict.reasons if v.segment]
    assert hits and all(v.kind == sf.ViolationKind.SCENE_COLLISION and v.pair[1] == "block" for v in hits)
    assert min(v.amount for v in hits) == pytest.approx(0.007, abs=5e-4)
    assert all(0.1 < v.s < 0.9 for v in hits)
    # The clearance is real: at a 5 mm margin the same segment is certified.
    loose = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(dt=0.05), margin=0.005)
    assert loose.check(q_right[None], sf.State(q_left)).passed


def test_the_level_kernel_certified_only_above_twice_the_margin() -> None:
    # One level of the sweep's bisection on hand-made intervals of one segment, margin m = 10 mm: an interval is
    # certified (dropped) only when d_lo + d_hi - M w > 2 m; at or below, or NaN, it stays open and is bisected.
    from safefilter.kinematic import _kernels

    ends = np.array([0.02, 0.02, 0.02, np.nan])
    motion = np.array([[0.019, 0.020, 0.021, 0.001]])  # M of the segment for pairs 0..3 [m]
    pairs = np.arange(4, dtype=np.int64)
    level = (np.zeros(4, dtype=np.int64), pairs, np.zeros(4), np.ones(4), ends, ends)
    found = np.zeros((1, 4), dtype=bool)
    selected = _kernels.sweep_select(*level, motion, np.full(4, 0.01), found, 1e-4)
    unresolved, kept_pairs = selected[0], selected[3]
    assert len(unresolved) == 0
    assert kept_pairs.tolist() == [1, 2, 3]  # 0.021 > 0.02: certified; 0.020 (equal), 0.019 and NaN stay open


def test_the_exact_kernel_evaluates_what_the_midpoint_bound_leaves_open() -> None:
    # Margin m = 0.25, bound M w = 0.5 (binary-exact values): a midpoint bound d settles both halves only when
    # d > 2 m + M w / 2 - min(d_lo, d_hi) = 0.75 - 0.5 = 0.25; equality, a NaN end or a NaN bound do not.
    from safefilter.kinematic import _kernels

    d_mid = np.array([0.375, 0.25, np.nan, 0.5, 0.5, 0.0625])
    d_lo = np.array([0.5, 0.5, 0.5, np.nan, 0.5, 1.0])
    d_hi = np.array([0.75, 0.75, 0.75, 0.75, 0.75, 0.5])
    inverse = np.array([0, 0, 0, 1, 1, 2], dtype=np.int64)  # the midpoint of each interval, sorted
    pair = np.zeros(6, dtype=np.int64)
    exact, ends = _kernels.sweep_exact(d_mid, np.full(6, 0.5), d_lo, d_hi, pair, np.full(1, 0.25), inverse)
    assert exact.tolist() == [1, 2, 3, 5]  # 0.375 and (0.5 over ends 0.5 / 0.75) are settled
    assert ends.tolist() == [2, 3, 4]  # one run per midpoint: rows (1, 2) at midpoint 0, (3) at 1, (5) at 2
