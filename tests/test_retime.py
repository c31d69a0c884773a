"""Repair by time-scaling: a too-fast chunk is slowed along its own path, certified, and never sped up."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import safefilter as sf
from safefilter.kinematic.hold import hold_chunk
from safefilter.kinematic.repair import Repair
from safefilter.kinematic.retime import RetimeLimits, path_points, retime_path

K = 5
DT = 0.05


@pytest.fixture(scope="module")
def checker() -> sf.KinematicChecker:
    robot = sf.Robot.from_preset("panda", acceleration_blend_s=0.2)
    return sf.KinematicChecker(robot, sf.Scene(), sf.JointPosition(dt=DT), margin=0.01)


def _distance_to_path(path: np.ndarray, point: np.ndarray) -> float:
    """Shortest joint-space distance from ``point`` to the polyline through ``path`` [rad]."""
    best = np.inf
    for a, b in itertools.pairwise(path):
        segment = b - a
        t = np.clip(np.dot(point - a, segment) / max(np.dot(segment, segment), 1e-300), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(a + t * segment - point)))
    return best


@pytest.mark.parametrize("moving", [False, True])
def test_three_times_the_velocity_limit_is_retimed_on_its_path(checker: sf.KinematicChecker, moving: bool) -> None:
    robot = checker.robot
    q0 = robot.home.copy()
    direction = np.zeros(robot.nq)
    direction[[0, 3]] = (0.8, 0.6)  # shoulder and elbow together: a straight line in joint space
    speed = 3.0 * np.min(robot.velocity_limit[[0, 3]] / np.abs(direction[[0, 3]]))  # 3x the binding joint's limit
    dq0 = direction * (robot.velocity_limit[3] / 0.6 if moving else 0.0)  # at rest, or at the limit already
    state = sf.State(q0, dq=dq0)
    original = np.array([q0 + direction * speed * DT * k for k in range(1, K + 1)])
    verdict = checker.check(original, state)
    assert sf.ViolationKind.VELOCITY_LIMIT in {v.kind for v in verdict.reasons}
    assert max(v.amount for v in verdict.reasons if v.kind == sf.ViolationKind.VELOCITY_LIMIT) > robot.velocity_limit[3]

    repaired = Repair(checker).repair(original, state)

    assert repaired.status == sf.Status.REPAIRED and repaired.info["retimed"]
    waypoints = repaired.waypoints
    path = np.vstack([q0, original])
    # The path is unchanged: every waypoint lies on the original polyline, in order.
    assert max(_distance_to_path(path, q) for q in waypoints) < 1e-9
    s = repaired.info["s"]
    assert np.all(np.diff(np.concatenate([[0.0], s])) >= 0) and s[-1] <= K
    np.testing.assert_allclose(waypoints, path_points(path, s), atol=1e-12)
    assert repaired.info["path_deviation_rad"] < 1e-9
    # Every limit holds (velocity, acceleration at the blend time, braking) and the chunk is certified.
    full = np.vstack([q0, waypoints])
    assert not checker.velocity_limit.violations(full)
    assert not checker.acceleration_limit.violations(full, dq0)
    assert not checker.braking_limit.violations(full)
    assert checker.check(repaired.chunk, state, complete=True).passed
    # It covers at most a third of the path (the limit allows a third of the speed) and makes progress.
    assert 0.05 < repaired.info["progress"] <= 1.0 / 3.0 + 1e-6


def test_a_feasible_path_keeps_its_pace() -> None:
    path = np.linspace(0.0, 0.1, K + 1)[:, None]  # 0.4 rad/s, constant
    limits = RetimeLimits(np.array([1.0]), np.array([10.0]), np.array([-3.0]), np.array([3.0]), np.array([0.0]), DT)
    timing = retime_path(path, np.array([0.4]), limits)
    assert timing is not None
    np.testing.assert_allclose(timing.s, np.arange(1, K + 1), atol=1e-6)
    assert timing.progress == pytest.approx(1.0)


def test_a_robot_too_fast_to_stop_on_the_path_is_not_retimed() -> None:
    # Moving at 1 rad/s against a path that goes the other way: no timing keeps the velocity change per period.
    path = np.linspace(0.0, -0.1, K + 1)[:, None]
    limits = RetimeLimits(np.array([2.0]), np.array([0.1]), np.array([-3.0]), np.array([3.0]), np.array([0.0]), DT)
    assert retime_path(path, np.array([1.0]), limits) is None


def test_a_colliding_chunk_goes_to_the_qp_not_the_retiming(checker: sf.KinematicChecker) -> None:
    repair = Repair(checker)
    collision = sf.Violation(sf.ViolationKind.SCENE_COLLISION, step=2, pair=("panda_link7", "box"), amount=-0.01)
    fast = sf.Violation(sf.ViolationKind.VELOCITY_LIMIT, step=1, joint="panda_joint1", amount=3.0)
    waypoints = np.repeat(checker.robot.home[None], K, axis=0)
    verdict = sf.Verdict.reject([fast, collision], chunk=waypoints, waypoints=waypoints)
    assert not repair._retimer.applies(verdict, repair.joint_radius)
    assert repair._retimer.applies(sf.Verdict.reject([fast], chunk=waypoints, waypoints=waypoints), 0.05)


def test_the_hold_brakes_within_the_acceleration_limit(checker: sf.KinematicChecker) -> None:
    robot = checker.robot
    dq0 = np.zeros(robot.nq)
    dq0[[0, 1]] = (2.0, -2.0)  # joint 2 faster than one period's velocity change (1.5 rad/s) allows to stop
    state = sf.State(robot.home, dq=dq0)
    assert not checker.check(hold_chunk(sf.JointPosition(dt=DT), robot, sf.State(robot.home), K), state).passed
    chunk = hold_chunk(sf.JointPosition(dt=DT), robot, state, 8)
    path = np.vstack([robot.home, chunk])
    assert not checker.acceleration_limit.violations(path, dq0) and not checker.velocity_limit.violations(path)
    velocities = np.diff(path, axis=0) / DT
    np.testing.assert_allclose(velocities[-1], 0.0, atol=1e-12)  # it comes to a stop
    # Along the direction it was moving in: every step is a non-negative multiple of dq0.
    assert np.allclose(velocities[:, 0] + velocities[:, 1], 0.0, atol=1e-12)
    assert np.all(velocities[:, 0] >= 0) and checker.check(chunk[:K], state).passed


@pytest.mark.parametrize("value", [0.0, -0.1, float("nan"), float("inf")])
def test_a_bad_blend_time_is_refused_naming_it(value: float) -> None:
    with pytest.raises(sf.InputError, match="acceleration_blend_s"):
        sf.Robot.from_preset("panda", acceleration_blend_s=value)


def test_the_blend_time_scales_the_acceleration_and_the_braking(checker: sf.KinematicChecker) -> None:
    robot = checker.robot  # T_b = 0.2 s: a velocity change of a_max * 0.2 per period is admissible
    path = np.zeros((2, robot.nq))
    path[1, 0] = 0.99 * robot.acceleration_limit[0] * 0.2 * DT  # from rest to 0.99 a_max T_b in one period
    assert not checker.acceleration_limit.violations(path, np.zeros(robot.nq))
    raw = sf.KinematicChecker(sf.Robot.from_preset("panda"), sf.Scene(), sf.JointPosition(dt=DT))
    assert raw.acceleration_limit.violations(path, np.zeros(robot.nq))  # T_b = dt: four times too fast
    assert checker.robot.model_hash() != raw.robot.model_hash()  # the blend time is part of the model's limits


def test_the_eedelta_hold_brakes_as_its_ik_executes_it() -> None:
    robot = sf.Robot.from_preset("panda", acceleration_blend_s=0.1)
    space = sf.EEDelta(dt=DT)
    checker = sf.KinematicChecker(robot, sf.Scene(), space, margin=0.0)
    fast = np.zeros((1, 7))
    fast[0, :3] = (0.03, 0.02, -0.02)  # 0.8 m/s at the TCP: beyond one period's velocity change to stop from
    q1 = space.waypoints(fast, robot.home, robot, np.zeros(robot.nq))[0]
    state = sf.State(q1, dq=(q1 - robot.home) / DT, obs={"gripper_command": [-1.0]})
    standing = np.zeros((K, 7))
    standing[:, 6] = -1.0
    assert not checker.check(standing, state).passed  # stopping at once breaks the acceleration limit
    hold = hold_chunk(space, robot, state, K)
    assert checker.check(hold, state).passed, checker.check(hold, state).summary()
    path = np.vstack([q1, space.waypoints(hold, q1, robot, state.dq)])
    np.testing.assert_allclose(np.diff(path[-2:], axis=0), 0.0, atol=1e-9)  # at rest by the end
    assert np.all(hold[:, 6] == -1.0)  # the gripper command held
