"""The repair QP's rows (issue 17): the affine map of the limit bounds, the clearance slots' place in A's CSC values,
and the names of the rows."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sparse

import safefilter as sf
from safefilter.eval.bench.repair import near_miss_scene
from safefilter.kinematic.repair import Repair
from safefilter.kinematic.repair_rows import BOUND_SLACK, ClearanceBlock, DistanceRow


@pytest.fixture(scope="module")
def repair() -> Repair:
    checker = sf.KinematicChecker(sf.Robot.from_preset("panda"), near_miss_scene(), sf.JointPosition(0.05), margin=0.01)
    return Repair(checker, retime=False)


@pytest.mark.parametrize("n_steps", [1, 2, 5, 12])
@pytest.mark.parametrize("with_velocity", [False, True])
def test_the_affine_bounds_equal_the_limit_rows(
    repair: Repair, rng: np.random.Generator, n_steps: int, with_velocity: bool
) -> None:
    robot, none = repair.robot, np.zeros(0, dtype=int)
    matrix = repair._workspaces.get_or_build(n_steps, with_velocity).limit_matrix
    for _ in range(10):
        q0 = robot.home + rng.normal(0.0, 0.5, robot.nq)
        dq0 = rng.normal(0.0, 1.0, robot.nq) if with_velocity else None
        target = q0 + np.cumsum(rng.normal(0.0, 0.05, (n_steps, robot.nq)), axis=0)
        lower, upper = repair._rows.limit_bounds(matrix, q0, dq0, target, none)
        blocks = repair._rows.limit_blocks(q0, dq0, n_steps)
        np.testing.assert_allclose(lower, np.concatenate([b[1] for b in blocks]) + BOUND_SLACK, rtol=0, atol=1e-12)
        np.testing.assert_allclose(upper, np.concatenate([b[2] for b in blocks]) - BOUND_SLACK, rtol=0, atol=1e-12)
    assert repair._rows._bounds_maps[(n_steps, with_velocity)] is not None


def test_bounds_that_are_not_affine_are_evaluated_each_time(repair: Repair, monkeypatch: pytest.MonkeyPatch) -> None:
    rows = Repair(repair.checker, retime=False)._rows
    velocity = rows.limits[1]
    qp_rows = type(velocity).qp_rows

    def squared(self: object, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int) -> tuple:
        a_matrix, lower, upper = qp_rows(self, q0, dq0, n_steps)  # type: ignore[arg-type]
        return a_matrix, lower - q0 @ q0, upper + q0 @ q0  # bounds quadratic in q0

    monkeypatch.setattr(type(velocity), "qp_rows", squared)
    robot, none = repair.robot, np.zeros(0, dtype=int)
    q0 = robot.home + 0.1
    target = np.repeat(q0[None], 4, axis=0)
    matrix = sparse.csr_matrix(np.vstack([b[0] for b in rows.limit_blocks(q0, None, 4)]))
    lower, _ = rows.limit_bounds(matrix, q0, None, target, none)
    assert rows._bounds_maps[(4, False)] is None
    np.testing.assert_allclose(lower, np.concatenate([b[1] for b in rows.limit_blocks(q0, None, 4)]) + BOUND_SLACK)


def test_clearance_coefficients_land_in_their_rows_and_columns(repair: Repair, rng: np.random.Generator) -> None:
    n_steps, nq = 4, repair.robot.nq
    per_step, per_segment = repair.max_rows_per_step, repair.max_segment_rows
    workspace = repair._workspaces.get_or_build(n_steps, True)
    block = ClearanceBlock(
        rng.normal(size=(n_steps, per_step, nq)),
        rng.normal(size=(n_steps, per_segment, 2, nq)),
        np.zeros(n_steps * (per_step + per_segment)),
    )
    block.segment[0, :, 0] = 0.0  # the segment from q_0: q_0 is fixed, it has no column
    values = workspace.values(block)
    a_matrix = sparse.csc_matrix((values, workspace._indices, workspace._indptr), shape=workspace.shape).toarray()
    m_limit = workspace.limit_matrix.shape[0]
    np.testing.assert_array_equal(a_matrix[:m_limit], workspace.limit_matrix.toarray())
    expected = np.zeros((n_steps * (per_step + per_segment), n_steps * nq))
    for k in range(n_steps):
        for j in range(per_step):
            expected[k * per_step + j, k * nq : (k + 1) * nq] = block.waypoint[k, j]
        for j in range(per_segment):
            row = n_steps * per_step + k * per_segment + j
            expected[row, k * nq : (k + 1) * nq] = block.segment[k, j, 1]
            if k > 0:
                expected[row, (k - 1) * nq : k * nq] = block.segment[k, j, 0]
    np.testing.assert_array_equal(a_matrix[m_limit:], expected)
    with pytest.raises(ValueError, match="clearance block"):
        workspace.values(ClearanceBlock(block.waypoint[:2], block.segment[:2], block.lower))


def test_every_row_has_its_name(repair: Repair) -> None:
    n_steps, names = 3, repair.robot.joint_names
    nq = len(names)
    pair_names = repair.checker.collision.pair_names
    row = DistanceRow(2, 1.0, 0, 0.005, 0.014, 0, 1, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    between = DistanceRow(3, 0.5, 1, 0.007, 0.014, 0, 1, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    per_step, per_segment = repair.max_rows_per_step, repair.max_segment_rows
    block = ClearanceBlock(
        np.zeros((n_steps, per_step, nq)),
        np.zeros((n_steps, per_segment, 2, nq)),
        np.full(n_steps * (per_step + per_segment), -np.inf),
        [row, between],
        [1 * per_step, n_steps * per_step + 2 * per_segment],
    )
    for has_dq0, first in ((True, 1), (False, 2)):
        expected = [f"position {j} step {k}" for k in range(1, n_steps + 1) for j in names]
        expected += [f"velocity {j} step {k}" for k in range(1, n_steps + 1) for j in names]
        expected += [f"acceleration {j} step {k}" for k in range(first, n_steps + 1) for j in names]
        expected += [f"braking {j}" for j in names]
        clearance = [""] * (n_steps * (per_step + per_segment))
        clearance[block.slots[0]] = f"clearance {' vs '.join(pair_names[0])} step 2"
        clearance[block.slots[1]] = f"clearance {' vs '.join(pair_names[1])} step 3 s=0.500"
        expected += clearance
        labels = repair._rows.labels(np.arange(len(expected)), n_steps, has_dq0, names, block, pair_names)
        assert labels == [label for label in expected if label]  # unused slots have no name


def test_a_one_step_chunk_has_its_hessian_and_is_repaired(repair: Repair) -> None:
    """K = 1 used to fail as a "solver error": the second-difference operator had diagonals outside a 1x1 matrix."""
    robot = repair.robot
    np.testing.assert_allclose(repair.hessian(1), 2.0 * (1.0 + repair.smoothness) * np.eye(robot.nq))
    q0 = robot.home.copy()
    q0[0] = robot.upper[0] - 0.005
    chunk = q0[None].copy()
    chunk[0, 0] = robot.upper[0] + 0.01  # 10 mm beyond joint 1's limit
    verdict = repair.repair(chunk, sf.State(q0))
    assert verdict.status == sf.Status.REPAIRED, verdict.info.get("repair_detail")
    assert repair.checker.check(verdict.chunk, sf.State(q0)).passed
