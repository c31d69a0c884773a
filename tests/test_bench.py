"""The benches' shared plumbing and the policy-like chunks they (and the demo) start from."""

from __future__ import annotations

import re

import numpy as np

import safefilter as sf
from safefilter.eval.bench.kinematic import latency, policy_like_cases
from safefilter.eval.bench.report import machine_description, percentiles_ms, report_title
from safefilter.eval.bench.wide import run_wide, wide_cases, wide_robot, wide_scene


def test_report_title_and_percentiles() -> None:
    assert re.fullmatch(
        r"# safefilter bench repair \(\d{4}-\d{2}-\d{2}, .+ cores, Python \d+\.\d+\.\d+\)", report_title("repair")
    )
    assert report_title("data").endswith(f"{machine_description()})")
    times = np.full(100, 2e-3)
    times[-1] = 1.0  # one slow call: in the 99th percentile, not in the median
    assert percentiles_ms(times) == "p50   2.000 ms   p99  11.980 ms"


def test_policy_like_cases_start_free_and_stay_within_the_speed_fraction() -> None:
    robot = sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(robot, sf.Scene.table_with_boxes(3, seed=0), sf.JointPosition(dt=0.05), margin=0.01)
    cases = policy_like_cases(checker, 12, K=4, seed=5, speed_fraction=0.3)
    assert len(cases) == 12
    again = policy_like_cases(checker, 12, K=4, seed=5, speed_fraction=0.3)
    for case, same in zip(cases, again):
        assert case.chunk.shape == (4, robot.nq)
        np.testing.assert_array_equal(case.chunk, same.chunk)  # seeded
        assert checker.check(case.state.q[None], sf.State(case.state.q)).passed  # collision-free start
        path = np.vstack([case.state.q, case.chunk])
        speed = np.abs(np.diff(path, axis=0)) / 0.05
        assert np.all(speed <= 0.3 * robot.velocity_limit + 1e-9)
        np.testing.assert_array_equal(case.chunk[:, robot.gripper_indices], path[:-1, robot.gripper_indices])
    times, verdicts = latency(checker, cases)
    assert times.shape == (12,) and np.all(times > 0) and len(verdicts) == 12


def test_wide_cases_are_wide_seeded_and_start_free() -> None:
    robot = wide_robot("ur10")
    scene = wide_scene(np.random.default_rng(0), 2)
    checker = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
    cases = wide_cases(checker, 6, seed=3)
    again = wide_cases(checker, 6, seed=3)
    fastest = 0.0
    for case, same in zip(cases, again):
        np.testing.assert_array_equal(case.chunk, same.chunk)
        speed = np.abs(np.diff(np.vstack([case.state.q, case.chunk]), axis=0)) / 0.05
        assert np.all(speed <= 0.9 * robot.velocity_limit + 1e-9)
        fastest = max(fastest, float(np.max(speed / robot.velocity_limit)))
        for name, pose in case.poses.items():
            scene.set_pose(name, pose)
        assert checker.check(case.state.q[None], sf.State(case.state.q)).passed  # free among its obstacles
    assert fastest > 0.6  # wide: some joint moves near 0.9 of its limit


def test_wide_run_has_no_false_pass_against_dense_pybullet() -> None:
    run = run_wide("panda", 24, seed=1)
    assert len(run.ours) == len(run.theirs) == 24
    assert run.false_passes == 0
    assert 0 < run.passed < 24  # both verdicts occur: the obstacles are in the way of some chunks
