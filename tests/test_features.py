"""kinematic/features.py: the checker's margins of a chunk, against values computed by hand from the robot model."""

from __future__ import annotations

import numpy as np

import safefilter as sf
from safefilter.kinematic.features import CLEARANCE_CAP_M, FEATURE_NAMES, WORST, chunk_features, features_of_many


def _ramp(robot: sf.Robot, joint: int, speed: float, dt: float, steps: int = 5) -> np.ndarray:
    """JointPosition targets moving ``joint`` from home at ``speed`` [rad/s]."""
    chunk = np.tile(robot.home, (steps, 1))
    chunk[:, joint] += speed * dt * np.arange(1, steps + 1)
    return chunk


def test_each_feature_against_the_robot_model(panda: sf.Robot) -> None:
    checker = sf.KinematicChecker(panda, sf.Scene(), sf.JointPosition(dt=0.05))
    speed = 0.5 * panda.velocity_limit[0]
    chunk = _ramp(panda, 0, speed, 0.05)
    state = sf.State(panda.home, dq=np.zeros(panda.nq))
    verdict = checker.check(chunk, state)
    features = chunk_features(checker, verdict, state)
    assert features.shape == (len(FEATURE_NAMES),) and features.dtype == np.float32
    path = np.vstack([panda.home, chunk])
    span = panda.upper - panda.lower
    expected_position = np.min(np.minimum(path - panda.lower, panda.upper - path) / span)
    assert abs(features[1] - expected_position) < 1e-6
    assert abs(features[2] - 0.5) < 1e-5  # half the velocity limit of joint 1
    # From rest the first step changes joint 1's velocity by `speed` over the blend time T_b.
    blend = checker.acceleration_limit.blend
    ratios = np.abs(np.diff(np.vstack([np.zeros(panda.nq), np.diff(path, axis=0) / 0.05]), axis=0)) / blend
    assert abs(features[3] - np.max(ratios / panda.acceleration_limit)) < 1e-5
    stop = checker.braking_limit.stop_positions(path)
    assert abs(features[4] - np.min(np.minimum(stop - panda.lower, panda.upper - stop) / span)) < 1e-6
    # No collision pairs beyond the robot's own: the clearance is its self distance, capped.
    assert features[0] == np.float32(min(verdict.min_distance, CLEARANCE_CAP_M))


def test_the_clearance_is_the_verdicts_distance_to_the_scene(panda: sf.Robot) -> None:
    ee = panda.frame_pose(panda.home)[:3, 3]
    scene = sf.Scene().add_box("box", size=(0.1, 0.1, 0.1), pose=((ee[0], ee[1], ee[2] - 0.12), (0, 0, 0, 1)))
    checker = sf.KinematicChecker(panda, scene, sf.JointPosition(dt=0.05))
    state = sf.State(panda.home, dq=np.zeros(panda.nq))
    verdict = checker.check(np.tile(panda.home, (5, 1)), state)
    features = chunk_features(checker, verdict, state)
    assert 0.0 < verdict.min_distance < CLEARANCE_CAP_M
    assert abs(features[0] - verdict.min_distance) < 1e-6
    assert features[2] == 0.0 and features[3] == 0.0  # the arm holds still from rest


def test_unlimited_joints_and_failed_models_give_finite_features(panda: sf.Robot) -> None:
    free = sf.Robot.from_preset("panda", velocity_limit=float("inf"), acceleration_limit=float("inf"))
    checker = sf.KinematicChecker(free, sf.Scene(), sf.JointPosition(dt=0.05))
    state = sf.State(free.home, dq=np.zeros(free.nq))
    verdicts = [checker.check(_ramp(free, 0, 1.0, 0.05), state), checker.check(np.tile(free.home, (5, 1)), state)]
    features = features_of_many(checker, verdicts, state)
    assert features.shape == (2, 5) and np.all(np.isfinite(features))
    assert features[0, 2] == 0.0 and features[0, 3] == 0.0  # no limit to approach
    no_waypoints = sf.Verdict.reject([], chunk=None)
    np.testing.assert_array_equal(chunk_features(checker, no_waypoints, state), WORST)
    assert features_of_many(checker, [], state).shape == (0, 5)
