"""The repair's QP machinery: checked OSQP settings, and one OSQP workspace per chunk shape.

A workspace holds a sparse problem whose sparsity pattern is fixed at set-up (the limit rows, and a slot for every
clearance row a waypoint or segment may get), so that every later solve of the same shape only updates values:
OSQP is set up once, keeps its factorisation when A has not changed (a chunk with no clearance row), and starts
from the last solution. All matrices are sparse: the memory and the set-up time of a workspace grow linearly with
the chunk length K.

Each solve runs in two passes. ADMM first stops at the loose tolerance :data:`LOOSE_EPS` and OSQP's polishing
solves the equality-constrained QP of the active set that ADMM guessed, exactly; that solution is kept only when
it satisfies the KKT conditions (primal feasibility, stationarity, the sign of every multiplier), which for this
strictly convex QP make it the optimum. Otherwise ADMM resumes from where it stopped down to the settings' own
tolerance (``eps_abs``, ``eps_rel``), as a single pass would have.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sparse

from safefilter.core import InputError, check_int, check_real
from safefilter.kinematic.osqp_problem import OSQPProblem
from safefilter.kinematic.repair_rows import ClearanceBlock

#: The first pass's eps_abs and eps_rel. On the QPs of ``safefilter bench repair`` ADMM stops after a median 10
#: iterations instead of 45 at 1e-6, and about 9 polished guesses in 10 pass the KKT check (docs/performance.md,
#: "Repair"); a looser eps sends more QPs to the second pass, a tighter one costs more iterations in the first.
LOOSE_EPS = 1e-3
# KKT tolerances of a polished solution (it is exact to about 1e-12; a wrong active-set guess misses by >= 1e-6):
# how far A x may leave [l, u], which multipliers count as zero, and the largest |P (x - x̂) + Aᵀ y|.
_KKT_PRIMAL = 1e-9
_KKT_MULTIPLIER = 1e-9
_KKT_STATIONARITY = 1e-9
_INFEASIBLE = (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)
_SOLVED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
# Outcomes a second pass cannot change: infeasibility is decided by eps_prim_inf, not by eps_abs / eps_rel.
_FINAL = (*_INFEASIBLE, osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)

_BOOL_SETTINGS = frozenset(
    {"verbose", "polishing", "warm_starting", "adaptive_rho", "scaled_termination", "check_dualgap"}
)
# Integer settings and their smallest admissible value.
_INT_SETTINGS = {
    "max_iter": 1,
    "polish_refine_iter": 0,
    "scaling": 0,
    "check_termination": 0,
    "adaptive_rho_interval": 0,
}
# Real settings: (minimum, minimum excluded, maximum or None, maximum excluded).
_REAL_SETTINGS = {
    "eps_abs": (0.0, False, None, False),
    "eps_rel": (0.0, False, None, False),
    "eps_prim_inf": (0.0, True, None, False),
    "eps_dual_inf": (0.0, True, None, False),
    "rho": (0.0, True, None, False),
    "sigma": (0.0, True, None, False),
    "alpha": (0.0, True, 2.0, True),
    "delta": (0.0, True, None, False),
    "time_limit": (0.0, True, None, False),
    "adaptive_rho_tolerance": (1.0, False, None, False),
    "adaptive_rho_fraction": (0.0, True, 1.0, False),
}


def check_osqp_settings(settings: object) -> dict[str, object]:
    """Validate extra OSQP settings: only known keys, each of its type and range.

    Args:
        settings: A mapping of OSQP setting name to value, or None.

    Returns:
        The settings as a plain dict.

    Raises:
        InputError: naming ``osqp_settings[key]`` for an unknown key or a value of the wrong type or range.
    """
    if settings is None:
        return {}
    if not isinstance(settings, Mapping):
        raise InputError(f"osqp_settings: expected a mapping of setting name to value, got {type(settings).__name__}")
    checked: dict[str, object] = {}
    for key, value in settings.items():
        name = f"osqp_settings[{key!r}]"
        if key in _BOOL_SETTINGS:
            if not isinstance(value, (bool, np.bool_)):
                raise InputError(f"{name}: expected a bool, got {value!r}")
            checked[key] = bool(value)
        elif key in _INT_SETTINGS:
            checked[key] = check_int(value, name, minimum=_INT_SETTINGS[key])
        elif key in _REAL_SETTINGS:
            low, open_low, high, open_high = _REAL_SETTINGS[key]
            checked[key] = check_real(value, name, low, high, open_minimum=open_low, open_maximum=open_high)
        else:
            known = sorted(_BOOL_SETTINGS | set(_INT_SETTINGS) | set(_REAL_SETTINGS))
            raise InputError(f"{name}: not a supported OSQP setting; expected one of {known}")
    return checked


@dataclass
class QPSolution:
    """One solve's outcome.

    Attributes:
        x: The solution, or None.
        status: ``solved``, ``infeasible``, ``time limit`` or OSQP's own status.
        iterations: ADMM iterations of both passes.
        passes: 1, or 2 when the first pass's polished solution failed the KKT check and ADMM resumed.
        rows: A x at the solution when the KKT check computed it, else None.
        y: OSQP's multipliers at the solution, or None.
    """

    x: np.ndarray | None
    status: str
    iterations: int = 0
    passes: int = 1
    rows: np.ndarray | None = None
    y: np.ndarray | None = None


class QPWorkspace:
    """One OSQP problem of a fixed shape and sparsity: ½ cᵀ P c over the correction c = x - x̂, l <= A x <= u.

    A stacks the limit rows and the clearance slots of :class:`~safefilter.kinematic.repair_rows.ClearanceBlock`.

    Args:
        hessian: P, sparse (n, n), n = K nq.
        limit_matrix: The limit rows of A, which depend on the shape only, sparse (m_limit, n).
        n_steps: K.
        rows_per_step: R, clearance slots per waypoint.
        segment_rows: Rs, clearance slots per segment.
        settings: OSQP settings.
        warm: Keep the OSQP problem between solves (update its values, warm-start from the last solution); False
            sets up a fresh one for every solve, started from OSQP's default point (the cold reference).
    """

    def __init__(
        self,
        hessian: sparse.spmatrix,
        limit_matrix: sparse.spmatrix,
        n_steps: int,
        rows_per_step: int,
        segment_rows: int,
        settings: dict[str, object],
        warm: bool = True,
    ) -> None:
        self.hessian = sparse.csc_matrix(hessian)
        self._hessian_upper = sparse.triu(self.hessian, format="csc")
        self.limit_matrix = sparse.csr_matrix(limit_matrix)
        self.settings = settings
        self.warm = warm
        self._eps = {"eps_abs": settings.get("eps_abs", 1e-3), "eps_rel": settings.get("eps_rel", 1e-3)}
        tight = max(float(v) for v in self._eps.values())  # type: ignore[arg-type]
        # Polishing is what makes the loose pass exact; without it (or at a looser eps) one pass is all there is.
        self.two_pass = bool(settings.get("polishing", False)) and tight < LOOSE_EPS
        self._loose = {"eps_abs": LOOSE_EPS, "eps_rel": LOOSE_EPS} if self.two_pass else self._eps
        self._layout(n_steps, rows_per_step, segment_rows)
        self.solver: OSQPProblem | None = None
        self._sent = self._base[:-1].copy()  # the A values the OSQP problem holds

    def _layout(self, n_steps: int, per_step: int, per_segment: int) -> None:
        """A's CSC structure, and where each clearance coefficient lands in its value array."""
        n = self.hessian.shape[0]
        nq = n // n_steps
        limit = self.limit_matrix.tocoo()
        m_limit = limit.shape[0]
        k, j, c = np.ogrid[:n_steps, :per_step, :nq]
        waypoint_rows = np.broadcast_to(m_limit + k * per_step + j, (n_steps, per_step, nq))
        waypoint_cols = np.broadcast_to(k * nq + c, (n_steps, per_step, nq))
        k, j, side, c = np.ogrid[:n_steps, :per_segment, :2, :nq]
        shape = (n_steps, per_segment, 2, nq)
        segment_rows = np.broadcast_to(m_limit + n_steps * per_step + k * per_segment + j, shape)
        segment_step = np.broadcast_to(k - 1 + side, shape)  # the waypoint index the coefficient multiplies
        segment_cols = segment_step * nq + c
        used = segment_step >= 0  # the segment from q_0 has no q_0 column: q_0 is fixed
        rows = np.concatenate([limit.row, waypoint_rows.ravel(), segment_rows[used]])
        cols = np.concatenate([limit.col, waypoint_cols.ravel(), segment_cols[used]])
        order = np.lexsort((rows, cols))  # CSC: by column, then by row
        self.shape = (m_limit + n_steps * (per_step + per_segment), n)
        self._indices = rows[order].astype(np.int64)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))]).astype(np.int64)
        self._columns = cols[order].astype(np.int64)
        position = np.empty(len(order), dtype=np.int64)
        position[order] = np.arange(len(order))
        nnz = len(order)
        # One spare value at the end takes the segment coefficients on the fixed q_0 (always zero), so that both
        # blocks scatter with one assignment each.
        self._base = np.zeros(nnz + 1)
        self._base[position[: limit.nnz]] = limit.data
        self._waypoint_at = position[limit.nnz : limit.nnz + waypoint_rows.size].reshape(waypoint_rows.shape)
        self._segment_at = np.full(shape, nnz, dtype=np.int64)
        self._segment_at[used] = position[limit.nnz + waypoint_rows.size :]
        self._matrix = sparse.csc_matrix((self._base[:-1].copy(), self._indices, self._indptr), shape=self.shape)

    def values(self, block: ClearanceBlock) -> np.ndarray:
        """A's values in CSC order: the limit rows' and ``block``'s coefficients.

        Raises:
            ValueError: when the block does not have this workspace's slots.
        """
        if block.waypoint.shape != self._waypoint_at.shape or block.segment.shape != self._segment_at.shape:
            raise ValueError(
                f"clearance block of shape {block.waypoint.shape} / {block.segment.shape}; the workspace has "
                f"{self._waypoint_at.shape} / {self._segment_at.shape}"
            )
        data = self._base.copy()
        data[self._waypoint_at] = block.waypoint
        data[self._segment_at] = block.segment
        return data[:-1]

    def constraint_values(self, values: np.ndarray, x: np.ndarray) -> np.ndarray:
        """A x for A with ``values`` (from :meth:`values`)."""
        self._matrix.data = values
        return self._matrix @ x

    def solve(
        self,
        target: np.ndarray,
        values: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        warm: np.ndarray,
        time_limit_s: float,
    ) -> QPSolution:
        """Solve for x̂ = ``target`` with A's ``values``, within ``time_limit_s`` [s], from ``warm`` when warm.

        Returns:
            The solution; its x is None unless the status is ``solved`` (finite, and an inaccurate one still only a
            candidate: the full kinematic check decides).

        Raises:
            Whatever OSQP raises; the problem is then dropped, and the next solve sets up a fresh one.
        """
        try:
            t_start = time.perf_counter()
            linear = -(self.hessian @ target)
            lower = np.where(np.isfinite(lower), lower, -np.inf)
            solver = self._problem(linear, values, lower, upper, warm, time_limit_s)
            result = solver.solve()
            iterations, passes = result.iterations, 1
            if self.two_pass and result.status_val == osqp.SolverStatus.OSQP_SOLVED and result.status_polish == 1:
                rows = self._kkt_rows(target, values, lower, upper, result.x, result.y)
                if rows is not None:
                    return QPSolution(np.array(result.x, dtype=np.float64), "solved", iterations, rows=rows, y=result.y)
            if self.two_pass and result.status_val not in _FINAL:
                remaining_s = time_limit_s - (time.perf_counter() - t_start)
                if remaining_s <= 0:
                    return QPSolution(None, "time limit", iterations)
                # The second pass resumes ADMM from the first one's iterate, to the settings' own tolerance.
                solver.update_settings(**self._eps, time_limit=remaining_s)
                if result.x is not None and result.y is not None and np.isfinite(np.r_[result.x, result.y]).all():
                    solver.warm_start(result.x, result.y)
                result = solver.solve()
                solver.update_settings(**self._loose)
                iterations, passes = iterations + result.iterations, 2
            status = result.status_val
            if status in _INFEASIBLE:
                return QPSolution(None, "infeasible", iterations, passes)
            if status == osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED:
                return QPSolution(None, "time limit", iterations, passes)
            if status not in _SOLVED or result.x is None or not np.all(np.isfinite(result.x)):
                return QPSolution(None, result.status, iterations, passes)
            return QPSolution(np.array(result.x, dtype=np.float64), "solved", iterations, passes, y=result.y)
        except BaseException:
            # An exception may leave OSQP's data half updated: never warm-start from it.
            self.solver = None
            raise

    def _problem(
        self,
        linear: np.ndarray,
        values: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        warm: np.ndarray,
        time_limit_s: float,
    ) -> OSQPProblem:
        """The OSQP problem with this data: the kept one updated and warm-started, or (cold) a fresh one."""
        if self.solver is None or not self.warm:
            matrix = sparse.csc_matrix((values, self._indices, self._indptr), shape=self.shape)
            settings = {**self.settings, **self._loose, "time_limit": time_limit_s}
            solver = OSQPProblem(self._hessian_upper, linear, matrix, lower, upper, settings)
            self._sent = values.copy()
            if self.warm:
                self.solver = solver
            return solver
        solver = self.solver
        # Same A (no clearance row changed): OSQP keeps its scaling and KKT factorisation.
        changed = not np.array_equal(values, self._sent)
        solver.update(linear, lower, upper, values if changed else None)
        if changed:
            self._sent = values.copy()
        solver.update_settings(time_limit=time_limit_s)
        solver.warm_start(warm)
        return solver

    def _kkt_rows(
        self,
        target: np.ndarray,
        values: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
    ) -> np.ndarray | None:
        """A x if the KKT conditions hold at (x, y), else None: with P positive definite they hold at the optimum only.

        OSQP's multiplier y_i is negative when row i sits on its lower bound, positive on its upper bound, and zero
        for an inactive row.
        """
        if x is None or y is None:
            return None
        # No separate finiteness test: a NaN or inf in x or y makes the stationarity residual NaN, which fails it.
        rows = self.constraint_values(values, x)
        inside_lower, inside_upper = rows - lower, upper - rows
        if inside_lower.min() < -_KKT_PRIMAL or inside_upper.min() < -_KKT_PRIMAL:
            return None
        wrong_sign = ((y < -_KKT_MULTIPLIER) & (inside_lower > _KKT_PRIMAL)) | (
            (y > _KKT_MULTIPLIER) & (inside_upper > _KKT_PRIMAL)
        )
        if wrong_sign.any():
            return None
        # Aᵀ y from the CSC arrays: scipy's transpose product costs four times as much on these small problems.
        dual = np.bincount(self._columns, weights=values * y[self._indices], minlength=self.shape[1])
        stationarity = self.hessian @ (x - target) + dual
        return rows if np.max(np.abs(stationarity)) <= _KKT_STATIONARITY else None


class WorkspaceCache(OrderedDict[tuple[int, bool], QPWorkspace]):
    """The workspaces of the recently used shapes (K, dq0 known), least recently used first.

    Args:
        size: How many are kept; beyond it the least recently used one is freed.
        build: Builds the workspace of a shape on its first use.
    """

    def __init__(self, size: int, build: Callable[[int, bool], QPWorkspace]) -> None:
        super().__init__()
        self.size = size
        self._build = build

    def get_or_build(self, n_steps: int, has_dq0: bool) -> QPWorkspace:
        """The workspace of this shape, now the most recently used."""
        key = (n_steps, has_dq0)
        workspace = self.pop(key, None)
        if workspace is None:
            workspace = self._build(n_steps, has_dq0)
        self[key] = workspace
        while len(self) > self.size:
            self.popitem(last=False)
        return workspace
