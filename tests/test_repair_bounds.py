"""Repair's bounds (issue 12, items 7 and 9): checked arguments, a bounded workspace cache and chunk length, an early
refusal of chunks far from feasible, and a time limit on every solve."""

from __future__ import annotations

import time

import numpy as np
import osqp
import pytest
from _threads import run_concurrently

import safefilter as sf
from safefilter.eval.bench.repair import near_miss_cases, near_miss_scene, place_obstacle
from safefilter.kinematic.repair import Repair


@pytest.fixture(scope="module")
def checker() -> sf.KinematicChecker:
    return sf.KinematicChecker(sf.Robot.from_preset("panda"), near_miss_scene(), sf.JointPosition(0.05), margin=0.01)


def joint_limit_near_miss(robot: sf.Robot, n_steps: int) -> tuple[np.ndarray, sf.State]:
    """Joint 1 starts 5 mm inside its upper limit and the chunk asks for 10 mm beyond it: a near-miss."""
    q0 = robot.home.copy()
    q0[0] = robot.upper[0] - 0.005
    chunk = np.repeat(q0[None], n_steps, axis=0)
    chunk[:, 0] = robot.upper[0] + 0.01
    return chunk, sf.State(q0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"weights": np.full(9, np.nan)}, "weights"),
        ({"weights": np.ones(8)}, "weights"),
        ({"weights": -np.ones(9)}, "weights"),
        ({"weights": "heavy"}, "weights"),
        ({"osqp_settings": {"max_iter": -5}}, r"osqp_settings\['max_iter'\]"),
        ({"osqp_settings": {"max_iter": 2.5}}, r"osqp_settings\['max_iter'\]"),
        ({"osqp_settings": {"eps_abs": np.nan}}, r"osqp_settings\['eps_abs'\]"),
        ({"osqp_settings": {"alpha": 2.0}}, r"osqp_settings\['alpha'\]"),
        ({"osqp_settings": {"polishing": "yes"}}, r"osqp_settings\['polishing'\]"),
        ({"osqp_settings": {"bogus": 1}}, r"osqp_settings\['bogus'\]: not a supported"),
        ({"osqp_settings": 5}, "osqp_settings"),
        ({"joint_radius": np.nan}, "joint_radius"),
        ({"distance_radius": "0.02"}, "distance_radius"),
        ({"smoothness": np.inf}, "smoothness"),
        ({"max_iterations": 2.5}, "max_iterations"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"max_iterations": 10**6}, "max_iterations"),
        ({"max_rows_per_step": True}, "max_rows_per_step"),
        ({"max_segment_rows": -1}, "max_segment_rows"),
        ({"max_chunk_len": 0}, "max_chunk_len"),
        ({"workspace_cache": 0}, "workspace_cache"),
        ({"time_limit_s": 0.0}, "time_limit_s"),
        ({"time_limit_s": np.nan}, "time_limit_s"),
    ],
)
def test_constructor_arguments_are_checked(checker: sf.KinematicChecker, kwargs: dict, field: str) -> None:
    with pytest.raises(sf.InputError, match=field):
        Repair(checker, **kwargs)


def test_checker_must_be_a_kinematic_checker() -> None:
    with pytest.raises(sf.InputError, match="checker"):
        Repair("panda")  # type: ignore[arg-type]


def test_workspace_cache_keeps_the_most_recent_lengths(checker: sf.KinematicChecker) -> None:
    place_obstacle(checker.scene, None)
    repair = Repair(checker, workspace_cache=2)
    for n_steps in (5, 6, 7, 8, 9, 10):
        chunk, state = joint_limit_near_miss(checker.robot, n_steps)
        assert repair.repair(chunk, state).status == sf.Status.REPAIRED
    assert list(repair._workspaces) == [(9, False), (10, False)]
    # A length used again is repaired the same way from a fresh workspace.
    chunk, state = joint_limit_near_miss(checker.robot, 5)
    assert repair.repair(chunk, state).status == sf.Status.REPAIRED
    assert list(repair._workspaces) == [(10, False), (5, False)]


def test_chunk_longer_than_max_chunk_len_raises_fast(checker: sf.KinematicChecker) -> None:
    place_obstacle(checker.scene, None)
    short = Repair(checker, max_chunk_len=16)
    chunk, state = joint_limit_near_miss(checker.robot, 17)
    with pytest.raises(sf.InputError, match=r"K=17 exceeds the repair's max_chunk_len=16"):
        short.repair(chunk, state)
    assert short.repair(chunk[:16], state).status == sf.Status.REPAIRED
    # The default bound refuses the K = 800 near-miss that used to exhaust memory, before any QP is built.
    chunk, state = joint_limit_near_miss(checker.robot, 800)
    repair = Repair(checker)
    start = time.perf_counter()
    with pytest.raises(sf.InputError, match="max_chunk_len=128"):
        repair.repair(chunk, state)
    assert time.perf_counter() - start < 0.5
    assert not repair._workspaces


@pytest.mark.parametrize("label", ["x 1e30", "x 1e300", "10 rad beyond every limit", "1e308 overflows"])
def test_chunk_far_from_feasible_is_refused_before_the_qp(checker: sf.KinematicChecker, label: str) -> None:
    robot = checker.robot
    place_obstacle(checker.scene, robot.frame_pose(robot.home, "panda_hand"))  # a scene with a close obstacle
    home = np.repeat(robot.home[None], 5, axis=0)
    chunk = {
        "x 1e30": home * 1e30,
        "x 1e300": home * 1e300,
        "10 rad beyond every limit": home + robot.upper + 10.0,
        "1e308 overflows": np.full_like(home, 1e308),
    }[label]
    repair = Repair(checker)
    repair.repair(home + 1e3, sf.State(robot.home))  # warm-up: imports and first-call costs
    elapsed = []
    for _ in range(3):
        start = time.perf_counter()
        verdict = repair.repair(chunk, sf.State(robot.home))
        elapsed.append(time.perf_counter() - start)
    place_obstacle(checker.scene, None)
    assert not verdict.passed and verdict.status == sf.Status.REJECT
    assert verdict.info["repair_failure"] == "not a near-miss"
    assert "beyond the radii" in verdict.info["repair_detail"]
    assert verdict.reasons
    assert min(elapsed) < 0.01
    assert not repair._workspaces  # no QP was set up


def test_time_limit_fails_closed(checker: sf.KinematicChecker) -> None:
    case = next(c for c in near_miss_cases(Repair(checker), 20, seed=3) if c.kind == "collision")
    place_obstacle(checker.scene, case.obstacle_pose)
    hurried = Repair(checker, time_limit_s=1e-9)
    start = time.perf_counter()
    verdict = hurried.repair(case.chunk, case.state)
    assert time.perf_counter() - start < 2.0
    place_obstacle(checker.scene, None)
    assert not verdict.passed and verdict.info["repair_failure"] == "time limit"
    assert "time_limit_s" in verdict.info["repair_detail"]


def test_osqp_exception_is_a_solver_error(checker: sf.KinematicChecker, monkeypatch: pytest.MonkeyPatch) -> None:
    place_obstacle(checker.scene, None)
    chunk, state = joint_limit_near_miss(checker.robot, 5)

    def fail(*args: object, **kwargs: object) -> None:
        raise osqp.OSQPException(2)

    monkeypatch.setattr("safefilter.kinematic.repair_qp.QPWorkspace.solve", fail)
    verdict = Repair(checker).repair(chunk, state)
    assert not verdict.passed and verdict.info["repair_failure"] == "solver error"
    assert "OSQPException" in verdict.info["repair_detail"]


def test_concurrent_repairs_give_the_sequential_results(checker: sf.KinematicChecker) -> None:
    repair = Repair(checker)
    place_obstacle(checker.scene, None)
    cases = [joint_limit_near_miss(checker.robot, n) for n in (4, 5, 6)]
    expected = [repair.repair(chunk, state).chunk for chunk, state in cases]
    results = run_concurrently(lambda i: [repair.repair(c, s).chunk for _ in range(3) for c, s in cases], 3)
    assert sorted(results) == [0, 1, 2]
    # OSQP warm-starts each solve from the last one, so repeated repairs agree to solver precision, not bit for bit;
    # a race on the shared collision model would move waypoints by millimetres.
    for chunks in results.values():
        for j, chunk in enumerate(chunks):
            np.testing.assert_allclose(chunk, expected[j % len(cases)], rtol=0.0, atol=1e-9)
            assert checker.check(chunk, cases[j % len(cases)][1]).passed
