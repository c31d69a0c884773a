"""OSQP repair of near-miss chunks: certificates, failure reasons, QP rows and distance Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.eval.bench.repair import near_miss_cases, near_miss_scene, place_obstacle
from safefilter.kinematic.limits import BrakingLimit
from safefilter.kinematic.repair import Repair


@pytest.fixture(scope="module")
def setup() -> tuple[sf.KinematicChecker, Repair, list]:
    robot = sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(robot, near_miss_scene(), sf.JointPosition(0.05), margin=0.01)
    repair = Repair(checker, retime=False)  # the QP itself (test_retime.py: the time-scaling pass)
    cases = near_miss_cases(repair, 40, seed=3)
    return checker, repair, cases


def test_cases_cover_every_kind(setup: tuple) -> None:
    _, _, cases = setup
    assert {c.kind for c in cases} == {"joint", "velocity", "acceleration", "collision"}


def test_every_repair_passes_the_full_check(setup: tuple) -> None:
    checker, repair, cases = setup
    repaired = 0
    for case in cases:
        place_obstacle(checker.scene, case.obstacle_pose)
        verdict = repair.repair(case.chunk, case.state)
        if verdict.status == sf.Status.REPAIRED:
            repaired += 1
            recheck = checker.check(verdict.chunk, case.state)
            assert recheck.passed, recheck.summary()
            assert not repair.braking.violations(np.vstack([case.state.q, recheck.waypoints]))
            if verdict.info.get("retimed"):  # a rate-only violation: slowed along its path (test_retime.py)
                assert 0.0 < verdict.info["progress"] <= 1.0 and verdict.info["path_deviation_rad"] < 1e-9
                continue
            assert verdict.info["iterations"] >= 1
            assert verdict.info["deviation_max"].shape == (checker.robot.nq,)
            assert np.all(verdict.info["deviation_rms"] <= verdict.info["deviation_max"] + 1e-12)
            assert verdict.info["active_constraints"]
        else:
            assert not verdict.passed and verdict.info["repair_failure"]
    assert repaired >= 0.95 * len(cases)


def test_feasible_chunk_is_returned_unchanged(setup: tuple) -> None:
    checker, repair, _ = setup
    place_obstacle(checker.scene, None)
    robot = checker.robot
    chunk = np.repeat(robot.home[None], 5, axis=0)
    verdict = repair.repair(chunk, sf.State(robot.home))
    assert verdict.status == sf.Status.PASS
    np.testing.assert_array_equal(verdict.chunk, chunk)


def test_repair_is_idempotent(setup: tuple) -> None:
    checker, repair, cases = setup
    for case in cases[:12]:
        place_obstacle(checker.scene, case.obstacle_pose)
        first = repair.repair(case.chunk, case.state)
        if first.status != sf.Status.REPAIRED:
            continue
        second = repair.repair(first.chunk, case.state)
        assert second.status == sf.Status.PASS
        np.testing.assert_array_equal(second.chunk, first.chunk)


def test_target_inside_an_obstacle_fails_with_its_reason(setup: tuple) -> None:
    checker, repair, _ = setup
    robot = checker.robot
    hand = robot.frame_pose(robot.home, "panda_hand")
    place_obstacle(checker.scene, hand)  # the obstacle sits on the hand: deep penetration
    verdict = repair.repair(np.repeat(robot.home[None], 5, axis=0), sf.State(robot.home))
    assert not verdict.passed and verdict.status == sf.Status.REJECT
    assert verdict.info["repair_failure"] == "not a near-miss"
    assert "beyond the radii" in verdict.info["repair_detail"]
    assert verdict.reasons  # the original reasons are kept
    place_obstacle(checker.scene, None)


def test_infeasible_near_miss_fails_cleanly(setup: tuple) -> None:
    """At 0.99 v_max toward joint 1's limit, even braking at a_max overshoots it by 10 mm: a near-miss (every
    violation within the radii) that no chunk can repair, so the QP is infeasible."""
    checker, repair, _ = setup
    robot = checker.robot
    place_obstacle(checker.scene, None)
    dt, a_max, v0 = 0.05, robot.acceleration_limit[0], 0.99 * robot.velocity_limit[0]
    steps, v = [], v0
    for _ in range(5):  # the discrete stop at full deceleration: v_k = max(v_{k-1} - a_max dt, 0)
        v = max(v - a_max * dt, 0.0)
        steps.append(v * dt)
    q0 = robot.home.copy()
    q0[0] = robot.upper[0] - sum(steps) + 0.01
    dq0 = np.zeros(robot.nq)
    dq0[0] = v0
    chunk = np.repeat(q0[None], 5, axis=0)
    chunk[:, 0] = q0[0] + np.cumsum(steps)
    state = sf.State(q0, dq=dq0)
    assert not repair.beyond_radii(checker.check(chunk, state, complete=True))  # a near-miss by the radii
    verdict = repair.repair(chunk, state)
    assert not verdict.passed and verdict.info["repair_failure"] == "infeasible"


def test_solver_failures_never_pass(setup: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    checker, _, cases = setup
    case = next(c for c in cases if c.kind == "collision")
    place_obstacle(checker.scene, case.obstacle_pose)
    starved = Repair(checker, osqp_settings={"max_iter": 1, "polishing": False})
    verdict = starved.repair(case.chunk, case.state)
    # One OSQP iteration cannot converge: the solver says so, and the repair reports it.
    assert not verdict.passed and verdict.info["repair_failure"] == "not converged"
    assert verdict.info["repair_detail"] == "OSQP status: maximum iterations reached"

    broken = Repair(checker)

    def explode(*args: object, **kwargs: object) -> None:
        raise RuntimeError("solver crashed")

    monkeypatch.setattr("safefilter.kinematic.repair_qp.QPWorkspace.solve", explode)
    verdict = broken.repair(case.chunk, case.state)
    assert not verdict.passed and verdict.info["repair_failure"] == "solver error"
    assert "solver crashed" in verdict.info["repair_detail"]


def test_larger_margin_never_allows_more_motion(setup: tuple) -> None:
    checker, _, cases = setup
    robot = checker.robot
    wide = sf.KinematicChecker(robot, checker.scene, checker.action_space, margin=0.02)
    compared = 0
    for case in [c for c in cases if c.kind == "collision"][:6]:
        place_obstacle(checker.scene, case.obstacle_pose)
        narrow_result = Repair(checker).repair(case.chunk, case.state)
        wide_result = Repair(wide, distance_radius=0.03).repair(case.chunk, case.state)
        if wide_result.passed:
            # Whatever the wider margin admits, the narrower margin admits too ...
            assert checker.check(wide_result.chunk, case.state).passed
        if narrow_result.status == sf.Status.REPAIRED and wide_result.status == sf.Status.REPAIRED:
            # ... and it had to move at least as far from the original to get there.
            narrow = np.linalg.norm(narrow_result.info["deviation_max"])
            wide_dev = np.linalg.norm(wide_result.info["deviation_max"])
            assert wide_dev >= narrow - 1e-6
            compared += 1
    assert compared >= 2


@pytest.mark.parametrize("with_velocity", [False, True])
def test_qp_rows_agree_with_violations(setup: tuple, rng: np.random.Generator, with_velocity: bool) -> None:
    """A x in [l, u] exactly when the limit classes report no violation."""
    checker, _repair, _ = setup
    robot = checker.robot
    for _ in range(40):
        q0 = np.clip(robot.home + rng.normal(0, 0.3, robot.nq), robot.lower, robot.upper)
        dq0 = rng.normal(0, 0.5, robot.nq) * robot.velocity_limit / 2 if with_velocity else None
        path = np.vstack([q0, q0 + np.cumsum(rng.normal(0, 0.04, (5, robot.nq)), axis=0)])
        for limit in (checker.position_limit, checker.velocity_limit, checker.acceleration_limit):
            a_matrix, lower, upper = limit.qp_rows(q0, dq0, 5)
            values = a_matrix @ path[1:].ravel()
            inside = bool(np.all(values >= lower - 1e-9) and np.all(values <= upper + 1e-9))
            found = limit.violations(path, dq0) if limit is checker.acceleration_limit else limit.violations(path)
            found = [v for v in found if v.step > 0]
            assert inside == (not found)


def test_braking_limit_rows_and_violations(panda: sf.Robot) -> None:
    braking = BrakingLimit(
        panda.lower, panda.upper, panda.velocity_limit, panda.acceleration_limit, 0.05, panda.joint_names
    )
    q0 = panda.home.copy()
    path = np.vstack([q0, q0])
    assert not braking.violations(path)
    moving = path.copy()
    moving[1, 0] = panda.upper[0] - 0.01
    moving[0, 0] = moving[1, 0] - 0.1  # 2 rad/s toward the limit, 1 cm away: cannot stop
    assert [v.joint for v in braking.violations(moving)] == ["panda_joint1"]
    a_matrix, _lower, upper = braking.qp_rows(moving[0], None, 1)
    value = a_matrix @ moving[1]
    assert value[0] > upper[0]


def test_distance_jacobians_match_finite_differences(panda: sf.Robot, rng: np.random.Generator) -> None:
    """Separated, penetrating and face-to-face (near-degenerate witness) pairs."""
    ee = panda.frame_pose(panda.home, "panda_hand")
    rotation = ee[:3, :3]
    cases = {  # box centre in the hand frame [m], box side [m]
        "separated": (np.array([0.12, 0.0, 0.0]), 0.06),
        "penetrating": (np.array([0.0, 0.0, 0.10]), 0.14),
        "face to face": (np.array([0.0, 0.0, 0.17]), 0.06),
    }
    for label, (offset, side) in cases.items():
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation, ee[:3, 3] + rotation @ offset  # aligned with the hand: faces parallel
        scene = sf.Scene().add_box("box", (side, side, side), pose)
        model = sf.KinematicChecker(panda, scene).collision
        pairs = np.array([i for i, (_, b) in enumerate(model.pair_names) if b == "box"])
        q = panda.home.copy()
        distances, gradients, _ = model.distance_gradients(q, pairs)
        closest = int(np.argmin(distances))
        # GJK/EPA distances are accurate to about 1e-7 m, so the difference step must be far larger than that.
        eps = 1e-4
        forward, backward = np.zeros(panda.nq), np.zeros(panda.nq)
        d0 = model.distances(q, pairs[closest : closest + 1])[0]
        for i in range(panda.nq):
            step = np.zeros(panda.nq)
            step[i] = eps
            forward[i] = (model.distances(q + step, pairs[closest : closest + 1])[0] - d0) / eps
            backward[i] = (d0 - model.distances(q - step, pairs[closest : closest + 1])[0]) / eps
        if label == "penetrating":
            assert distances[closest] < 0
        # Where the witness points are unique the distance is smooth and both one-sided differences meet the
        # gradient; where they are not (parallel faces) it has a kink, and the gradient is a one-sided derivative.
        low, high = np.minimum(forward, backward), np.maximum(forward, backward)
        assert np.all(gradients[closest] >= low - 2e-3) and np.all(gradients[closest] <= high + 2e-3), label
        smooth = np.abs(forward - backward) < 1e-3
        np.testing.assert_allclose(gradients[closest][smooth], 0.5 * (forward + backward)[smooth], atol=2e-3)


def test_ee_delta_repair_maps_back_to_actions(panda: sf.Robot) -> None:
    space = sf.EEDelta(dt=0.05, ik_iterations=3)
    fingertips = panda.frame_pose(panda.home)[:3, 3]
    # A plate 2.5 cm below the TCP (about 1.5 cm below the finger pads): lowering 1 cm comes inside the 10 mm margin.
    scene = sf.Scene().add_box("plate", (0.3, 0.3, 0.02), (fingertips + [0.0, 0.0, -0.035], (0, 0, 0, 1)))
    checker = sf.KinematicChecker(panda, scene, space, margin=0.01)
    repair = Repair(checker)
    chunk = np.tile([0.0, 0.0, -0.002, 0.0, 0.0, 0.0, -1.0], (5, 1))
    original = checker.check(chunk, sf.State(panda.home))
    assert not original.passed
    verdict = repair.repair(chunk, sf.State(panda.home))
    assert verdict.status == sf.Status.REPAIRED, verdict.info
    assert verdict.chunk.shape == (5, 7)
    np.testing.assert_array_equal(verdict.chunk[:, 6], chunk[:, 6])  # the gripper commands are kept
    assert checker.check(verdict.chunk, sf.State(panda.home)).passed
