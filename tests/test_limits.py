"""Limit classes against hand-computed finite differences."""

from __future__ import annotations

import numpy as np

from safefilter.core import ViolationKind
from safefilter.kinematic.limits import AccelerationLimit, PositionLimit, VelocityLimit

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
