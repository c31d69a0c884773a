"""The repair's QP machinery: checked OSQP settings, and one OSQP workspace per chunk shape.

A workspace holds a sparse problem whose sparsity pattern is fixed at set-up (the limit rows, and a slot for every
clearance row a waypoint or segment may get), so that every later solve of the same shape only updates values: the
clearance rows are scattered into A's CSC values with one indexed assignment, and OSQP keeps its factorisation's
symbolic part. All matrices are sparse: the memory and the set-up time of a workspace grow linearly with the chunk
length K.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sparse

from safefilter.core import InputError, check_int, check_real
from safefilter.kinematic.repair_rows import ClearanceBlock

_INFEASIBLE = (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)
_SOLVED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)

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
        iterations: ADMM iterations.
        y: OSQP's multipliers at the solution, or None.
    """

    x: np.ndarray | None
    status: str
    iterations: int = 0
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
    """

    def __init__(
        self,
        hessian: sparse.spmatrix,
        limit_matrix: sparse.spmatrix,
        n_steps: int,
        rows_per_step: int,
        segment_rows: int,
        settings: dict[str, object],
    ) -> None:
        self.hessian = sparse.csc_matrix(hessian)
        self._hessian_upper = sparse.triu(self.hessian, format="csc")
        self.limit_matrix = sparse.csr_matrix(limit_matrix)
        self.settings = settings
        self._layout(n_steps, rows_per_step, segment_rows)
        self.solver: osqp.OSQP | None = None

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
        """Solve for x̂ = ``target`` with A's ``values``, within ``time_limit_s`` [s], warm-started from ``warm``.

        Returns:
            The solution; its x is None unless the status is ``solved`` (finite, and an inaccurate one still only a
            candidate: the full kinematic check decides).
        """
        linear = -(self.hessian @ target)
        lower = np.where(np.isfinite(lower), lower, -np.inf)
        if self.solver is None:
            self.solver = osqp.OSQP()
            matrix = sparse.csc_matrix((values, self._indices, self._indptr), shape=self.shape)
            self.solver.setup(self._hessian_upper, linear, matrix, lower, upper, **self.settings)
        else:
            self.solver.update(q=linear, Ax=values, l=lower, u=upper)
        self.solver.update_settings(time_limit=time_limit_s)
        self.solver.warm_start(x=warm)
        result = self.solver.solve(raise_error=False)
        iterations, status = int(result.info.iter), int(result.info.status_val)
        if status in _INFEASIBLE:
            return QPSolution(None, "infeasible", iterations)
        if status == osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED:
            return QPSolution(None, "time limit", iterations)
        if status not in _SOLVED or result.x is None or not np.all(np.isfinite(result.x)):
            return QPSolution(None, str(result.info.status), iterations)
        return QPSolution(np.array(result.x, dtype=np.float64), "solved", iterations, y=result.y)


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
