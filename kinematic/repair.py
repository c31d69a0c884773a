"""Repair of near-miss chunks: project the whole K-step chunk onto the feasible set with one sparse QP (OSQP).

The problem, over the waypoints :math:`x = (q_1, \\dots, q_K)` with :math:`q_0` fixed:

.. math::

    \\min_x \\; \\sum_k \\|q_k - \\hat q_k\\|_W^2 + \\lambda_s \\sum_k \\|\\Delta^2 (q_k - \\hat q_k)\\|^2

subject to the position, velocity and acceleration limits (linear in x and coupling consecutive waypoints), a
braking-feasible end state, and for every close pair (at waypoints and at the sweep's hits between them) the
linearised clearance :math:`d(q) + \\nabla d \\cdot (q' - q) \\ge m + \\beta`. It is solved sequentially: re-linearise
at the new solution and re-solve, warm-starting OSQP, until the full kinematic check (certified sweep included)
passes or M iterations are spent. See ``docs/repair.md``; the rows are built in :mod:`~.repair_rows`, the OSQP
workspace (one per chunk shape, kept across iterations and across chunks) is :mod:`~.repair_qp`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sparse

from safefilter.core import (
    InputError,
    State,
    Verdict,
    Violation,
    ViolationKind,
    as_float_array,
    check_int,
    check_real,
)
from safefilter.kinematic.action_space import EEDelta, chunk_from_waypoints
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.limits import BrakingLimit
from safefilter.kinematic.repair_qp import QPWorkspace, WorkspaceCache, check_osqp_settings
from safefilter.kinematic.repair_rows import DistanceRow, RepairRows
from safefilter.kinematic.retime import Retimer

# The longest chunk repaired by default: above the chunk lengths policies emit, and short enough that a near-miss
# repair of it, the first one of its length included (its workspace is built then), stays well under a second.
_DEFAULT_MAX_CHUNK_LEN = 128
# Upper bounds of the work settings: each multiplies the work of one repair.
_MAX_ITERATIONS = 100
_MAX_ROWS = 64


@dataclass
class RepairReport:
    """What the repair did (kept in ``Verdict.info["repair"]``)."""

    iterations: int = 0
    solver_iterations: int = 0  # OSQP's ADMM iterations, summed over the SQP iterations
    second_passes: int = 0  # QP solves whose loose, polished first pass failed the KKT check (repair_qp)
    deviation_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    deviation_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    active_constraints: list[str] = field(default_factory=list)
    objective: float = 0.0
    rows: list[DistanceRow] = field(default_factory=list)


class Repair:
    """Repairs near-miss chunks; never returns a repair that the full kinematic check has not passed.

    Every call does a bounded amount of work: at most ``max_iterations`` QP solves of a chunk of at most
    ``max_chunk_len`` steps, each solve within OSQP's ``max_iter`` and the time left of ``time_limit_s``.

    Args:
        checker: The kinematic checker whose verdict the repair must satisfy.
        joint_radius: Largest joint-limit overshoot that is repaired, :math:`\\delta_q` [rad] or [m].
        velocity_fraction: Largest velocity overshoot repaired, as a fraction of the limit.
        acceleration_fraction: Largest acceleration overshoot repaired, as a fraction of the limit.
        distance_radius: Largest clearance shortfall repaired, :math:`\\delta_d` [m] (penetration included).
        max_iterations: M, the SQP iterations (at most 100).
        weights: Per-joint weights W of the deviation (default 1), positive and finite.
        smoothness: :math:`\\lambda_s`, weight of the correction's second differences.
        activation_m: Pairs closer than margin + this are linearised [m].
        linearization_buffer_m: :math:`\\beta`, extra clearance asked of the linearisation [m].
        max_rows_per_step: Distance rows per waypoint (fixed, so that the QP's sparsity never changes).
        max_segment_rows: Distance rows per segment, for the sweep's between-waypoint hits.
        osqp_settings: Extra OSQP settings (known keys only, see :func:`check_osqp_settings`).
        max_chunk_len: Longest chunk K the repair takes; a longer one raises :class:`~safefilter.InputError`.
        workspace_cache: How many QP workspaces (one per chunk length) are kept, least recently used dropped.
        time_limit_s: Wall-clock budget of one repair's QP solves [s]; when it is spent the repair fails.
        retime: Try a time-scaling first (:class:`~safefilter.kinematic.retime.Retimer`) when the chunk breaks
            only velocity, acceleration or braking limits (and joint limits within ``joint_radius``), whatever
            the size of the overshoot: the path is kept and the progress along it slowed.
        warm_start: Keep each chunk length's OSQP problem (set up once, its factorisation reused while A is
            unchanged) and start every solve from the last solution; False sets up every QP afresh and solves it
            from OSQP's default start (the cold reference of the tests and ``safefilter bench repair``).
    """

    def __init__(
        self,
        checker: KinematicChecker,
        joint_radius: float = 0.05,
        velocity_fraction: float = 0.25,
        acceleration_fraction: float = 0.5,
        distance_radius: float = 0.02,
        max_iterations: int = 5,
        weights: np.ndarray | None = None,
        smoothness: float = 1e-3,
        activation_m: float = 0.02,
        linearization_buffer_m: float = 4e-3,
        max_rows_per_step: int = 8,
        max_segment_rows: int = 4,
        osqp_settings: dict[str, object] | None = None,
        max_chunk_len: int = _DEFAULT_MAX_CHUNK_LEN,
        workspace_cache: int = 4,
        time_limit_s: float = 1.0,
        retime: bool = True,
        warm_start: bool = True,
    ) -> None:
        if not isinstance(checker, KinematicChecker):
            raise InputError(f"checker: expected a KinematicChecker, got {type(checker).__name__}")
        self.checker = checker
        self.robot = checker.robot
        self.joint_radius = check_real(joint_radius, "joint_radius", 0.0)
        self.velocity_fraction = check_real(velocity_fraction, "velocity_fraction", 0.0)
        self.acceleration_fraction = check_real(acceleration_fraction, "acceleration_fraction", 0.0)
        self.distance_radius = check_real(distance_radius, "distance_radius", 0.0)
        self.smoothness = check_real(smoothness, "smoothness", 0.0)
        self.activation_m = check_real(activation_m, "activation_m", 0.0)
        self.linearization_buffer_m = check_real(linearization_buffer_m, "linearization_buffer_m", 0.0)
        self.max_iterations = check_int(max_iterations, "max_iterations", 1, _MAX_ITERATIONS)
        self.max_rows_per_step = check_int(max_rows_per_step, "max_rows_per_step", 1, _MAX_ROWS)
        self.max_segment_rows = check_int(max_segment_rows, "max_segment_rows", 0, _MAX_ROWS)
        self.max_chunk_len = check_int(max_chunk_len, "max_chunk_len", 1)
        self.workspace_cache = check_int(workspace_cache, "workspace_cache", 1)
        self.time_limit_s = check_real(time_limit_s, "time_limit_s", 0.0, open_minimum=True)
        nq = self.robot.nq
        self.weights = np.ones(nq) if weights is None else as_float_array(weights, "weights", (nq,))
        if np.any(self.weights <= 0):
            raise InputError(f"weights: expected {nq} positive values, got {self.weights.tolist()}")
        self.osqp_settings = {
            "verbose": False,
            # Polishing recovers the active set's exact solution; the certificate check decides in any case.
            "eps_abs": 1e-6,
            "eps_rel": 1e-6,
            "polishing": True,
            "max_iter": 4000,
            "warm_starting": True,
            # Residuals every 5 ADMM iterations, not OSQP's 25: the loose first pass (repair_qp.LOOSE_EPS) stops
            # after a median 10 instead of 25 iterations on the bench; a check costs less than an iteration here.
            "check_termination": 5,
        }
        self.osqp_settings.update(check_osqp_settings(osqp_settings))
        robot = self.robot
        self.braking = BrakingLimit(
            robot.lower,
            robot.upper,
            robot.velocity_limit,
            robot.acceleration_limit,
            checker.action_space.dt,
            robot.joint_names,
            blend_s=robot.acceleration_blend_s,
        )
        self.retime = bool(retime)
        self.warm_start = bool(warm_start)
        self._retimer = Retimer(checker)
        self._rows = RepairRows(
            checker.position_limit,
            checker.velocity_limit,
            checker.acceleration_limit,
            self.braking,
            self.weights,
            self.smoothness,
            self.max_rows_per_step,
            self.max_segment_rows,
            self.activation_m,
            self.linearization_buffer_m,
            cache=self.workspace_cache,
        )
        # A workspace holds a factorised QP, so only a few are kept.
        self._workspaces = WorkspaceCache(self.workspace_cache, self._new_workspace)

    # ------------------------------------------------------------------------------------------- near-miss
    def beyond_radii(self, verdict: Verdict) -> list[Violation]:
        """The violations of ``verdict`` too large to repair (empty for a near-miss)."""
        robot, checker = self.robot, self.checker
        far = []
        for violation in verdict.reasons:
            amount = violation.amount if violation.amount is not None else np.inf
            if violation.kind in (ViolationKind.JOINT_LIMIT, ViolationKind.BRAKING):  # both overshoot a bound
                ok = amount <= self.joint_radius
            elif violation.kind == ViolationKind.VELOCITY_LIMIT:
                index = robot.joint_names.index(violation.joint)  # type: ignore[arg-type]
                ok = amount <= self.velocity_fraction * robot.velocity_limit[index]
            elif violation.kind == ViolationKind.ACCELERATION_LIMIT:
                index = robot.joint_names.index(violation.joint)  # type: ignore[arg-type]
                ok = amount <= self.acceleration_fraction * robot.acceleration_limit[index]
            elif violation.kind in (ViolationKind.SELF_COLLISION, ViolationKind.SCENE_COLLISION):
                margin = checker.collision.margin_of(violation.pair)  # type: ignore[arg-type]
                ok = violation.step > 0 and margin - amount <= self.distance_radius
            else:
                ok = False
            if not ok or violation.step == 0:
                far.append(violation)
        return far

    # ---------------------------------------------------------------------------------------------- repair
    def repair(self, chunk: object, state: State, verdict: Verdict | None = None) -> Verdict:
        """Repair ``chunk`` from ``state``; holds the checker's lock (the QP rows read its collision model).

        Args:
            chunk: The chunk, in the checker's action space.
            state: The current state.
            verdict: The checker's verdict on this very chunk and state, when the caller has it (the layered
                filter does); it is recomputed otherwise.

        Returns:
            ``status="pass"`` with the chunk unchanged when it is already admissible; ``status="repaired"`` with
            the repaired chunk in ``.chunk`` once the repair has passed the full kinematic check; otherwise a
            rejection whose ``info["repair_failure"]`` says why (``not a near-miss``, ``infeasible``,
            ``not converged``, ``failed re-check``, ``time limit`` or ``solver error``) and whose reasons are the
            original ones.

        Raises:
            InputError: for a malformed chunk or state, or a chunk longer than ``max_chunk_len`` (naming both).
        """
        with self.checker.lock:
            return self._repair_locked(chunk, state, verdict)

    def _repair_locked(self, chunk: object, state: State, verdict: Verdict | None) -> Verdict:
        t_start = time.perf_counter()
        array = self.checker.action_space.validate(chunk, self.robot)
        if array.shape[0] > self.max_chunk_len:
            raise InputError(
                f"chunk: length K={array.shape[0]} exceeds the repair's max_chunk_len={self.max_chunk_len}"
            )
        original = verdict if verdict is not None and verdict.waypoints is not None else None
        if original is None or original.passed or original.chunk is None:
            original = self.checker.check(array, state)
        if self.retime and self._retimer.applies(original, self.joint_radius):
            if original.info.get("stopped_at") == "limits":  # a collision would rule the retiming out
                original = self.checker.check(array, state, complete=True)
            if self._retimer.applies(original, self.joint_radius):
                timed = self._retimer.retime(original, state)
                if timed is not None:
                    timed.timings["repair"] = time.perf_counter() - t_start
                    return timed
        # A check that stopped at the limits skipped the collision stages. The QP does not need their reasons (it
        # linearises every pair near the clipped target itself, and each candidate gets the complete check), so
        # they are not computed here: a limit near-miss that also collides deeply fails at its candidates' check.
        if original.passed:
            return original
        if far := self.beyond_radii(original):
            return self._fail(
                original, "not a near-miss", f"{len(far)} violation(s) beyond the radii: {far[0]}", t_start
            )
        try:
            return self._repair(original, state, t_start)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError, osqp.OSQPException) as error:
            return self._fail(original, "solver error", f"{type(error).__name__}: {error}", t_start)

    def _fail(self, original: Verdict, reason: str, detail: str, t_start: float, **info: object) -> Verdict:
        timings = dict(original.timings)
        timings["repair"] = time.perf_counter() - t_start
        return Verdict.reject(
            list(original.reasons),
            flags=original.flags,
            min_distance=original.min_distance,
            timings=timings,
            chunk=original.chunk,
            waypoints=original.waypoints,
            info={"repair_failure": reason, "repair_detail": detail, **info},
        )

    def _repair(self, original: Verdict, state: State, t_start: float) -> Verdict:
        assert original.waypoints is not None and original.chunk is not None
        checker, robot = self.checker, self.robot
        q0, dq0 = state.q, state.dq
        target = original.waypoints
        n_steps, nq = target.shape
        workspace = self._workspaces.get_or_build(n_steps, dq0 is not None)
        fixed = robot.gripper_indices if isinstance(checker.action_space, EEDelta) else np.zeros(0, dtype=int)
        _, linear_l, linear_u = self._linear_rows(q0, dq0, n_steps, target, fixed)
        upper = np.concatenate([linear_u, np.full(self._rows.n_slots(n_steps), np.inf)])  # clearance: l only
        segment_hits: list[tuple[int, float, int]] = []  # (segment end k, s, pair), kept across iterations
        x = np.clip(target, robot.lower, robot.upper)
        report = RepairReport()
        verdict = original
        for iteration in range(1, self.max_iterations + 1):
            report.iterations = iteration
            remaining_s = self.time_limit_s - (time.perf_counter() - t_start)
            if remaining_s <= 0:
                return self._fail(original, "time limit", f"time_limit_s={self.time_limit_s} spent", t_start)
            block = self._rows.clearance(checker.collision, q0, x, segment_hits)
            values = workspace.values(block)
            lower = np.concatenate([linear_l, block.lower])
            solution = workspace.solve(target.ravel(), values, lower, upper, x.ravel(), remaining_s)
            report.solver_iterations += solution.iterations
            report.second_passes += solution.passes - 1
            if solution.status == "infeasible":
                return self._fail(original, "infeasible", "the linearised QP has no solution", t_start)
            if solution.status == "time limit":
                return self._fail(original, "time limit", f"OSQP stopped at time_limit_s={self.time_limit_s}", t_start)
            if solution.x is None:
                return self._fail(original, "not converged", f"OSQP status: {solution.status}", t_start)
            x = solution.x.reshape(n_steps, nq)
            report.rows = block.rows
            candidate = self._candidate_chunk(x, state, original.chunk)
            verdict = checker.check(candidate, state, complete=True)  # collision rows even past a limit
            braking = self.braking.violations(np.vstack([q0, verdict.waypoints]))
            if verdict.passed and not braking:
                row_values = solution.rows
                if row_values is None:
                    row_values = workspace.constraint_values(values, solution.x)
                active = np.nonzero((row_values <= lower + 1e-6) | (row_values >= upper - 1e-6))[0]
                report.active_constraints = self._rows.labels(
                    active, n_steps, dq0 is not None, robot.joint_names, block, checker.collision.pair_names
                )
                return self._repaired(original, verdict, candidate, report, t_start)
            self._rows.add_segment_hits(
                checker.collision, np.vstack([q0, verdict.waypoints]), verdict.reasons, segment_hits
            )
            if self.beyond_radii(verdict):
                break
        return self._fail(
            original,
            "failed re-check" if verdict.reasons else "not converged",
            f"after {report.iterations} iteration(s): {verdict.reasons[0] if verdict.reasons else 'braking'}",
            t_start,
            repair_iterations=report.iterations,
        )

    def _repaired(
        self, original: Verdict, verdict: Verdict, candidate: np.ndarray, report: RepairReport, t_start: float
    ) -> Verdict:
        assert original.waypoints is not None and verdict.waypoints is not None
        deviation = verdict.waypoints - original.waypoints
        report.deviation_max = np.abs(deviation).max(axis=0)
        report.deviation_rms = np.sqrt((deviation**2).mean(axis=0))
        report.objective = self.objective(verdict.waypoints, original.waypoints)
        timings = dict(verdict.timings)
        timings["repair"] = time.perf_counter() - t_start
        return verdict.repaired(
            candidate,
            timings,
            {
                "repair": report,
                "original_reasons": list(original.reasons),
                "deviation_max": report.deviation_max,
                "deviation_rms": report.deviation_rms,
                "active_constraints": report.active_constraints,
                "iterations": report.iterations,
            },
        )

    # ------------------------------------------------------------------------------------------- QP parts
    def objective(self, waypoints: np.ndarray, target: np.ndarray) -> float:
        """The QP objective at ``waypoints`` (the quantity the casadi reference also minimises)."""
        return self._rows.objective(waypoints, target)

    def hessian(self, n_steps: int) -> np.ndarray:
        """P of the QP objective :math:`\\tfrac12 c^\\top P c` in the correction c = x - x̂: P = 2 (W + λ_s DᵀD).

        D takes the second differences of c, with q_0 (and q_{-1}) fixed; dense, for references and tests.
        """
        return self._rows.hessian(n_steps).toarray()

    def linear_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int, target: np.ndarray, fixed: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The limit and braking rows (A, l, u) of the QP, A dense (for references and tests)."""
        a_matrix, lower, upper = self._linear_rows(q0, dq0, n_steps, target, fixed)
        return a_matrix.toarray(), lower, upper

    def _linear_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int, target: np.ndarray, fixed: np.ndarray
    ) -> tuple[sparse.csr_matrix, np.ndarray, np.ndarray]:
        """:meth:`linear_rows`, A sparse; A depends on the shape only and comes from the workspace."""
        a_matrix = self._workspaces.get_or_build(n_steps, dq0 is not None).limit_matrix
        return a_matrix, *self._rows.limit_bounds(a_matrix, q0, dq0, target, fixed)

    def _candidate_chunk(self, x: np.ndarray, state: State, original_chunk: np.ndarray) -> np.ndarray:
        """The repaired waypoints expressed in the checker's action space."""
        return chunk_from_waypoints(self.checker.action_space, self.robot, state.q, x, original_chunk, state.dq)

    def _new_workspace(self, n_steps: int, has_dq0: bool) -> QPWorkspace:
        """The QP of one (K, dq0-known) shape: its sparsity never changes, so OSQP is set up once per shape."""
        probe_dq0 = np.zeros(self.robot.nq) if has_dq0 else None
        blocks = self._rows.limit_blocks(self.robot.home, probe_dq0, n_steps)
        return QPWorkspace(
            self._rows.hessian(n_steps),
            sparse.csr_matrix(np.vstack([b[0] for b in blocks])),
            n_steps,
            self.max_rows_per_step,
            self.max_segment_rows,
            self.osqp_settings,
            warm=self.warm_start,
        )
