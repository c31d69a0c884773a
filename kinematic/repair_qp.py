"""The repair's QP machinery: checked OSQP settings, and one OSQP workspace per chunk shape.

A workspace holds a sparse problem whose sparsity pattern is fixed at set-up, so that every later solve of the same
shape only updates values (OSQP keeps its factorisation's symbolic part). All matrices are sparse: the memory and
the set-up time of a workspace grow linearly with the chunk length K.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import osqp
import scipy.sparse as sparse

from safefilter.core import InputError, check_int, check_real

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


class QPWorkspace:
    """One OSQP problem of a fixed shape and sparsity: ½ cᵀ P c over the correction c = x - x̂, l <= A x <= u.

    Args:
        hessian: P, sparse (n, n).
        limit_matrix: The limit rows of A, which depend on the shape only, sparse.
        pattern: Where A may ever hold a non-zero (limit rows and every distance row slot), sparse (m, n).
        settings: OSQP settings.
    """

    def __init__(
        self,
        hessian: sparse.spmatrix,
        limit_matrix: sparse.csr_matrix,
        pattern: sparse.spmatrix,
        settings: dict[str, object],
    ) -> None:
        self.hessian = sparse.csc_matrix(hessian)
        self.limit_matrix = limit_matrix
        csc = sparse.csc_matrix(pattern, dtype=np.float64)
        csc.sum_duplicates()
        csc.sort_indices()
        csc.data[:] = 1.0
        self.shape = csc.shape
        self._indptr, self._rows = csc.indptr, csc.indices
        self._columns = np.repeat(np.arange(csc.shape[1]), np.diff(csc.indptr))  # CSC order
        self._pattern = csc.tocsr()
        self.settings = settings
        self.solver: osqp.OSQP | None = None

    def values(self, a_matrix: sparse.spmatrix) -> np.ndarray:
        """A's entries in the pattern's CSC order.

        Raises:
            ValueError: when A has a non-zero outside the pattern (the workspace cannot be reused then).
        """
        coo = sparse.coo_matrix(a_matrix)
        nonzero = coo.data != 0
        inside = np.asarray(self._pattern[coo.row[nonzero], coo.col[nonzero]]).ravel()
        if coo.shape != self.shape or not np.all(inside == 1.0):
            raise ValueError("the QP's sparsity changed; the workspace cannot be reused")
        return np.asarray(sparse.csr_matrix(a_matrix)[self._rows, self._columns], dtype=np.float64).ravel()

    def solve(
        self,
        target: np.ndarray,
        a_matrix: sparse.spmatrix,
        lower: np.ndarray,
        upper: np.ndarray,
        warm: np.ndarray,
        time_limit_s: float,
    ) -> tuple[np.ndarray | None, str]:
        """Solve within ``time_limit_s`` [s].

        Returns:
            (x or None, status), status ``solved``, ``infeasible``, ``time limit`` or OSQP's own.
        """
        values = self.values(a_matrix)
        linear = -(self.hessian @ target)
        lower = np.where(np.isfinite(lower), lower, -np.inf)
        if self.solver is None:
            self.solver = osqp.OSQP()
            a_csc = sparse.csc_matrix((values, self._rows, self._indptr), shape=self.shape)
            self.solver.setup(sparse.triu(self.hessian, format="csc"), linear, a_csc, lower, upper, **self.settings)
        else:
            self.solver.update(q=linear, Ax=values, l=lower, u=upper)
        self.solver.update_settings(time_limit=time_limit_s)
        self.solver.warm_start(x=warm)
        result = self.solver.solve(raise_error=False)
        status = int(result.info.status_val)
        if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            return None, "infeasible"
        if status == osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED:
            return None, "time limit"
        solved = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        if status not in solved or result.x is None or not np.all(np.isfinite(result.x)):
            return None, str(result.info.status)
        # An inaccurate solution is still only a candidate: the full kinematic check decides.
        return np.asarray(result.x, dtype=np.float64), "solved"
