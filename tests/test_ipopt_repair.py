"""The casadi/IPOPT reference of the repair: its kinematics, and the OSQP repair's optimality gap against it."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import safefilter as sf
from safefilter.eval.bench.repair import near_miss_cases, near_miss_scene, place_obstacle
from safefilter.kinematic.reference.ipopt_repair import CasadiKinematics, IpoptReference
from safefilter.kinematic.repair import Repair


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_casadi_kinematics_match_pinocchio(name: str, rng: np.random.Generator) -> None:
    robot = sf.Robot.from_preset(name)
    kinematics = CasadiKinematics(robot.model)
    data = robot.model.createData()
    for _ in range(10):
        q = rng.uniform(robot.lower, robot.upper)
        pin.forwardKinematics(robot.model, data, q)
        out = kinematics.function(q)
        for j in range(robot.model.njoints):
            placement = np.array(out[j]).ravel()
            np.testing.assert_allclose(placement[:9].reshape(3, 3, order="F"), data.oMi[j].rotation, atol=1e-12)
            np.testing.assert_allclose(placement[9:], data.oMi[j].translation, atol=1e-12)


def test_osqp_repair_is_near_the_ipopt_optimum() -> None:
    robot = sf.Robot.from_preset("panda")
    scene = near_miss_scene()
    checker = sf.KinematicChecker(robot, scene, sf.JointPosition(0.05), margin=0.01)
    repair = Repair(checker, retime=False)  # the QP against IPOPT: no time-scaling pass first
    reference = IpoptReference(repair)
    gaps = []
    for case in near_miss_cases(repair, 16, seed=11):
        place_obstacle(scene, case.obstacle_pose)
        original = checker.check(case.chunk, case.state)
        verdict = repair.repair(case.chunk, case.state, verdict=original)
        if verdict.status != sf.Status.REPAIRED:
            continue
        solution = reference.solve(case.state, original.waypoints, verdict.info["repair"].rows)
        assert solution.solved, solution.status
        assert solution.solve_s > 0 and solution.total_s >= solution.solve_s
        # IPOPT meets the same linear rows (limits, braking) as the QP.
        a_matrix, lower, upper = repair.linear_rows(
            case.state.q, case.state.dq, 5, original.waypoints, np.zeros(0, int)
        )
        values = a_matrix @ solution.waypoints.ravel()
        assert np.all(values >= lower - 1e-6) and np.all(values <= upper + 1e-6)
        osqp_objective = repair.objective(verdict.waypoints, original.waypoints)
        gaps.append((osqp_objective - solution.objective) / max(solution.objective, 1e-12))
    assert len(gaps) >= 10
    assert abs(float(np.median(gaps))) <= 0.05
