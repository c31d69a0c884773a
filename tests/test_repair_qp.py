"""The repair's OSQP workspace (issue 17): the warm, cached path against a cold solve, the reuse of A's
factorisation, the KKT check of the loose first pass, and solver faults that still fail closed."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf
from safefilter.eval.bench.repair import near_miss_cases, near_miss_scene, place_obstacle
from safefilter.kinematic import osqp_problem
from safefilter.kinematic.osqp_problem import OSQPProblem, OSQPResult
from safefilter.kinematic.repair import Repair


@pytest.fixture(scope="module")
def setup() -> tuple[sf.KinematicChecker, list]:
    checker = sf.KinematicChecker(sf.Robot.from_preset("panda"), near_miss_scene(), sf.JointPosition(0.05), margin=0.01)
    cases = near_miss_cases(Repair(checker, retime=False), 24, seed=5)
    return checker, cases


def _repairs(repair: Repair, checker: sf.KinematicChecker, cases: list) -> list[sf.Verdict]:
    verdicts = []
    for case in cases:
        place_obstacle(checker.scene, case.obstacle_pose)
        verdicts.append(repair.repair(case.chunk, case.state))
    place_obstacle(checker.scene, None)
    return verdicts


def test_warm_repairs_equal_cold_ones(setup: tuple) -> None:
    """One workspace kept across all the cases (factorisation and warm starts reused) against a fresh set-up per QP."""
    checker, cases = setup
    assert {c.kind for c in cases} == {"joint", "velocity", "acceleration", "collision"}
    warm = _repairs(Repair(checker, retime=False), checker, cases)
    cold = _repairs(Repair(checker, retime=False, warm_start=False), checker, cases)
    for case, w, c in zip(cases, warm, cold):
        assert w.status == c.status == sf.Status.REPAIRED, case.kind
        # Both are the polished optimum of the same QP (or ADMM's to eps 1e-6 after a second pass).
        np.testing.assert_allclose(w.waypoints, c.waypoints, rtol=0.0, atol=1e-6)
        assert w.info["active_constraints"] == c.info["active_constraints"]


def test_the_compiled_calls_and_the_public_api_agree(setup: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    checker, cases = setup
    fast = _repairs(Repair(checker, retime=False), checker, cases[:8])
    # An osqp without the compiled solver's calls: the problem drives the public wrapper instead.
    monkeypatch.setattr(osqp_problem, "_CORE_CALLS", (*osqp_problem._CORE_CALLS, "not_in_this_osqp"))
    public = Repair(checker, retime=False)
    slow = _repairs(public, checker, cases[:8])
    assert all(w.solver.core is None for w in public._workspaces.values())
    for a, b in zip(fast, slow):
        assert a.status == b.status == sf.Status.REPAIRED
        np.testing.assert_allclose(a.waypoints, b.waypoints, rtol=0.0, atol=1e-9)


def test_an_unchanged_a_keeps_its_factorisation(setup: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    checker, cases = setup
    case = next(c for c in cases if c.kind == "joint")
    repair = Repair(checker, retime=False)
    first = _repairs(repair, checker, [case])[0]
    sent: list[bool] = []
    update = OSQPProblem.update

    def spy(self: OSQPProblem, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, a_values: object) -> None:
        sent.append(a_values is not None)
        update(self, q, lower, upper, a_values)

    monkeypatch.setattr(OSQPProblem, "update", spy)
    again = _repairs(repair, checker, [case])[0]
    assert sent and not any(sent)  # the same clearance rows: only q, l and u were sent
    np.testing.assert_allclose(again.waypoints, first.waypoints, rtol=0.0, atol=1e-12)


def _first_qp(repair: Repair, checker: sf.KinematicChecker, case: object) -> tuple:
    """The first QP of the repair of ``case``: (workspace, target, A values, l, u)."""
    place_obstacle(checker.scene, case.obstacle_pose)
    state = case.state
    target = checker.check(case.chunk, state, complete=True).waypoints
    n_steps = target.shape[0]
    workspace = repair._workspaces.get_or_build(n_steps, state.dq is not None)
    _, lower, upper = repair._linear_rows(state.q, state.dq, n_steps, target, np.zeros(0, dtype=int))
    block = repair._rows.clearance(checker.collision, state.q, target, [])
    lower = np.concatenate([lower, block.lower])
    upper = np.concatenate([upper, np.full(len(block.lower), np.inf)])
    return workspace, target.ravel(), workspace.values(block), lower, upper


def test_the_kkt_check_refuses_what_is_not_the_optimum(setup: tuple) -> None:
    checker, cases = setup
    repair = Repair(checker, retime=False)
    checked = 0
    for case in cases:
        workspace, target, values, lower, upper = _first_qp(repair, checker, case)
        solution = workspace.solve(target, values, lower, upper, target, 1.0)
        if solution.passes == 2:  # polishing missed at the loose tolerance (about 1 QP in 10 on the bench)
            continue
        assert solution.status == "solved" and solution.rows is not None
        x, y = solution.x, solution.y
        assert workspace._kkt_rows(target, values, lower, upper, x, y) is not None
        if np.abs(y).max() > 1e-6:
            flipped = y.copy()
            active = int(np.argmax(np.abs(y)))
            flipped[active] = -flipped[active]  # a multiplier pushing the wrong way: not a KKT point
            assert workspace._kkt_rows(target, values, lower, upper, x, flipped) is None
        assert workspace._kkt_rows(target, values, lower, upper, x + 1e-6, y) is None  # off stationarity
        assert workspace._kkt_rows(target, values, lower, upper, np.full_like(x, np.nan), y) is None
        checked += 1
    place_obstacle(checker.scene, None)
    assert checked >= len(cases) // 2


def _returning(x: float, status_val: int = 1) -> object:
    def solve(self: OSQPProblem) -> OSQPResult:
        n, m = self.osqp.n, self.osqp.m
        return OSQPResult(status_val, "solved", 1, 7, np.full(n, x), np.zeros(m))

    return solve


def test_non_finite_solver_output_fails_closed(setup: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    checker, cases = setup
    case = next(c for c in cases if c.kind == "collision")
    monkeypatch.setattr(OSQPProblem, "solve", _returning(np.nan))
    for warm_start in (True, False):
        verdict = _repairs(Repair(checker, retime=False, warm_start=warm_start), checker, [case])[0]
        # "Solved", "polished", but NaN: the KKT check refuses it, the second pass returns NaN again.
        assert not verdict.passed and verdict.status == sf.Status.REJECT
        assert verdict.info["repair_failure"] == "not converged" and verdict.reasons


def test_a_wrong_solution_is_never_returned(setup: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """A solver that claims success with a wrong x: the full check, not the solver, decides."""
    checker, cases = setup
    case = next(c for c in cases if c.kind == "collision")
    monkeypatch.setattr(OSQPProblem, "solve", _returning(0.0))  # every joint at 0: far from the chunk
    verdict = _repairs(Repair(checker, retime=False), checker, [case])[0]
    assert verdict.status != sf.Status.REPAIRED and not verdict.passed


def test_a_solver_exception_drops_the_problem_and_fails_closed(setup: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    checker, cases = setup
    joint = [c for c in cases if c.kind == "joint"][:2]
    repair = Repair(checker, retime=False)
    expected = _repairs(Repair(checker, retime=False, warm_start=False), checker, joint)
    _repairs(repair, checker, joint[:1])  # the workspace now holds a set-up problem
    (workspace,) = repair._workspaces.values()
    assert workspace.solver is not None

    def explode(self: OSQPProblem) -> OSQPResult:
        raise ValueError("KKT factorisation failed")

    with monkeypatch.context() as patch:
        patch.setattr(OSQPProblem, "solve", explode)
        verdict = _repairs(repair, checker, joint[1:])[0]
    assert not verdict.passed and verdict.info["repair_failure"] == "solver error"
    assert "KKT factorisation failed" in verdict.info["repair_detail"]
    assert workspace.solver is None  # half-updated: never warm-started from
    # The next repair sets the problem up afresh and gives the cold result.
    again = _repairs(repair, checker, joint)
    for a, b in zip(again, expected):
        assert a.status == b.status == sf.Status.REPAIRED
        np.testing.assert_allclose(a.waypoints, b.waypoints, rtol=0.0, atol=1e-6)


def test_time_limit_of_the_second_pass_fails_closed(setup: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """A first pass that used up the budget: no second pass, a time-limit failure."""
    checker, cases = setup
    case = next(c for c in cases if c.kind == "acceleration")
    solve = OSQPProblem.solve

    def slow_and_unverified(self: OSQPProblem) -> OSQPResult:
        result = solve(self)
        result.status_polish = -1  # polishing "failed": the second pass would run
        clock[0] += 10.0
        return result

    clock = [0.0]

    class Clock:  # the workspace's clock only: each solve "takes" 10 s
        @staticmethod
        def perf_counter() -> float:
            return clock[0]

    monkeypatch.setattr(OSQPProblem, "solve", slow_and_unverified)
    monkeypatch.setattr("safefilter.kinematic.repair_qp.time", Clock)
    verdict = _repairs(Repair(checker, retime=False, time_limit_s=5.0), checker, [case])[0]
    assert not verdict.passed and verdict.info["repair_failure"] == "time limit"
