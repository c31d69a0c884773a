"""Limit classes against hand-computed finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from safefilter.core import ViolationKind
from safefilter.kinematic.limits import AccelerationLimit, BrakingLimit, PositionLimit, VelocityLimit

NAMES = ["a", "b"]


def test_position_limit_reports_step_joint_amount() -> None:
    limit = PositionLimit(np.array([-1.0, 0.0]), np.array([1.0, 0.5]), NAMES)
    path = np.array([[0.0, 0.1], [0.5, 0.2], [1.25, 0.2], [0.0, -0.1]])
    found = {(v.step, v.joint): v.amount for v in limit.violations(path)}
    assert found.keys() == {(2, "a"), (3, "b")}
    assert found[(2, "a")] == 0.25 and abs(found[(3, "b")] - 0.1) < 1e-12


def test_position_limit_on_the_bound_is_admissible() -> None:
    limit = PositionLimit(np.array([-1.0, 0.0]), np.array([1.0, 0.5]), NAMES)
    assert limit.violations(np.array([[1.0, 0.5], [-1.0, 0.0]])) == []


def test_velocity_limit_includes_the_first_step() -> None:
    limit = VelocityLimit(np.array([1.0, 1.0]), dt=0.1, joint_names=NAMES)
    path = np.array([[0.0, 0.0], [0.15, 0.0], [0.2, 0.0]])  # v_1 = 1.5, v_2 = 0.5
    violations = limit.violations(path)
    assert [(v.kind, v.step, v.joint) for v in violations] == [(ViolationKind.VELOCITY_LIMIT, 1, "a")]
    assert abs(violations[0].amount - 0.5) < 1e-9


def test_acceleration_limit_uses_current_velocity() -> None:
    limit = AccelerationLimit(np.array([10.0, 10.0]), dt=0.1, joint_names=NAMES)
    path = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]])  # v = 1, 1
    # From rest, a_1 = (1 - 0) / 0.1 = 10: on the limit. From dq0 = -1, a_1 = 20: over by 10.
    assert limit.violations(path, np.zeros(2)) == []
    over = limit.violations(path, np.array([-1.0, 0.0]))
    assert [(v.step, v.joint) for v in over] == [(1, "a")] and abs(over[0].amount - 10.0) < 1e-9
    # Without dq0 the first acceleration is a_2 = 0.
    assert limit.violations(path, None) == []
    accelerations, first = limit.accelerations(np.array([[0.0, 0.0], [0.1, 0.0], [0.3, 0.0]]), None)
    assert first == 2 and np.allclose(accelerations, [[10.0, 0.0]])


def test_an_overflowing_path_violates_instead_of_comparing_false() -> None:
    # 1e308 - (-1e308) overflows to inf and inf - inf is NaN; every comparison with NaN is false, so a limit
    # written as "excess > tolerance" would let such a step through.
    names = ["j0"]
    path = np.array([[0.0], [1e308], [-1e308], [1e308]])
    with np.errstate(over="ignore", invalid="ignore"):
        velocity = VelocityLimit(np.array([np.inf]), 0.05, names).violations(path)
        acceleration = AccelerationLimit(np.array([np.inf]), 0.05, names).violations(path, None)
    assert [v.step for v in velocity] == [1, 2, 3]  # |v| = inf: inf - inf is NaN, a violation, even with no limit
    assert [v.step for v in acceleration] == [2, 3]


def _braking() -> BrakingLimit:
    # v_max / (a_max dt) = 1.8 / (10 * 0.05) = 3.6, so n = 4 periods at the velocity limit.
    return BrakingLimit(np.array([-1.0]), np.array([1.0]), np.array([1.8]), np.array([10.0]), 0.05, ["j"])


def test_braking_periods_and_coefficient_match_hand_values() -> None:
    braking = _braking()
    assert braking.periods(np.array([1.8])).tolist() == [4.0]  # ceil(3.6)
    assert braking.periods(np.array([0.9])).tolist() == [2.0]  # ceil(1.8)
    assert braking.periods(np.array([0.0])).tolist() == [1.0]  # at rest: stopped already
    assert braking.coefficient.tolist() == [1.5]  # (n - 1) / 2


@pytest.mark.parametrize(
    ("speed", "distance"),
    [
        # At v_max: v dt (n - 1) / 2 = 1.8 * 0.05 * 3 / 2 = 0.135, the ramp 1.35, 0.9, 0.45, 0 [rad/s] over 4 periods.
        (1.8, 0.135),
        # At v_max / 2: n = 2, the ramp 0.45, 0, so 0.45 * 0.05 = 0.0225.
        (0.9, 0.0225),
        (-1.8, -0.135),
    ],
)
def test_braking_stop_distance_matches_hand_values(speed: float, distance: float) -> None:
    braking = _braking()
    path = np.array([[0.0], [speed * 0.05]])
    assert braking.stop_positions(path)[0] == pytest.approx(speed * 0.05 + distance, abs=1e-12)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_braking_just_inside_passes_and_just_outside_is_rejected(sign: float) -> None:
    braking = _braking()
    step = sign * 1.8 * 0.05  # at the velocity limit, toward the bound
    inside = sign * (1.0 - 0.135 - 1e-4)
    assert braking.violations(np.array([[inside - step], [inside]])) == []
    outside = sign * (1.0 - 0.135 + 1e-4)
    found = braking.violations(np.array([[0.0], [outside - step], [outside]]))
    assert [(v.kind, v.step, v.joint) for v in found] == [(ViolationKind.BRAKING, 2, "j")]
    assert found[0].amount == pytest.approx(1e-4, abs=1e-9)
    # Moving away from the bound, the same waypoint is fine.
    assert braking.violations(np.array([[outside + step], [outside]])) == []


def test_braking_rows_are_the_worst_case_stop() -> None:
    braking = _braking()
    # K = 1: (1 + c) q_1 - c q_0 <= q_max with c = 1.5.
    a_matrix, lower, upper = braking.qp_rows(np.array([0.2]), None, 1)
    assert a_matrix.tolist() == [[2.5]] and lower.tolist() == [-1.0 + 0.3] and upper.tolist() == [1.0 + 0.3]
    # K = 2: the last two waypoints carry 1 + c and -c.
    a_matrix, lower, upper = braking.qp_rows(np.array([0.2]), None, 2)
    assert a_matrix.tolist() == [[-1.5, 2.5]] and lower.tolist() == [-1.0] and upper.tolist() == [1.0]


def test_braking_of_an_overflowing_or_unlimited_step() -> None:
    # An unlimited velocity has no linear row (c = 0), but the exact stop still brakes at a_max.
    unlimited = BrakingLimit(np.array([-1.0]), np.array([1.0]), np.array([np.inf]), np.array([10.0]), 0.05, ["j"])
    assert unlimited.coefficient.tolist() == [0.0]
    # 10 rad/s: n = 20, stop 0.5 + 0.5 * 19 / 2 = 5.25, far beyond the bound.
    assert [v.amount for v in unlimited.violations(np.array([[0.0], [0.5]]))] == [pytest.approx(4.25)]
    with np.errstate(over="ignore", invalid="ignore"):
        found = _braking().violations(np.array([[-1e308], [1e308]]))
    assert [v.kind for v in found] == [ViolationKind.BRAKING]


@pytest.mark.parametrize("blend_s", [None, 0.3])
def test_compiled_limit_pass_agrees_with_the_limit_classes(blend_s: float | None) -> None:
    """The checker's one compiled pass (kinematic/_kernels.limits_pass) says "pass" exactly when no class reports."""
    import safefilter as sf
    from safefilter.kinematic import _kernels
    from safefilter.kinematic.limits import LIMIT_TOLERANCE

    robot = sf.Robot.from_preset("panda", acceleration_blend_s=blend_s) if blend_s else sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(robot, sf.Scene(), sf.JointPosition(dt=0.05))
    rng = np.random.default_rng(11)
    # Paths around the limits of every class, plus the overflowing and unlimited cases.
    specials = [np.inf, -np.inf, np.nan, 1e308, -1e308]
    outcomes = {True: 0, False: 0}
    for trial in range(3000):
        scale = rng.choice([0.001, 0.02, 0.1, 0.2])
        q0 = rng.uniform(robot.lower, robot.upper)
        path = np.vstack([q0, q0 + np.cumsum(rng.normal(0.0, scale, (int(rng.integers(1, 6)), robot.nq)), axis=0)])
        if trial % 50 == 0:
            path[rng.integers(len(path)), rng.integers(robot.nq)] = rng.choice(specials)
        if trial % 7 == 0:  # a waypoint exactly on a bound
            path[-1, 0] = robot.upper[0]
        dq0 = rng.normal(0.0, 1.0, robot.nq) if trial % 2 else None
        with np.errstate(over="ignore", invalid="ignore"):
            reasons = (
                checker.position_limit.violations(path)
                + checker.velocity_limit.violations(path)
                + checker.acceleration_limit.violations(path, dq0)
                + checker.braking_limit.violations(path)
            )
        compiled = _kernels.limits_pass(
            path,
            dq0 if dq0 is not None else np.zeros(robot.nq),
            dq0 is not None,
            checker.position_limit.lower,
            checker.position_limit.upper,
            checker.velocity_limit.velocity_limit,
            checker.acceleration_limit.acceleration_limit,
            checker.velocity_limit.dt,
            checker.acceleration_limit.blend,
            LIMIT_TOLERANCE,
        )
        assert compiled == (not reasons), (trial, path, dq0, reasons)
        outcomes[compiled] += 1
    assert min(outcomes.values()) > 200  # both verdicts are exercised
