"""One set-up OSQP problem, with the calls made on every solve going to OSQP's compiled solver where it is exposed.

The repair solves thousands of small QPs (n = 45, m = 204 for a K = 5 Panda chunk), so the Python wrapper's fixed
cost per call is measurable next to the solve itself (see :class:`OSQPProblem`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp

_OSQP_INFINITY = float(osqp.constant("OSQP_INFTY"))
# What the compiled solver of osqp 1.1.3 (``OSQP._solver``) offers the per-solve calls.
_CORE_CALLS = ("update_data_vec", "update_data_mat", "update_settings", "warm_start", "solve", "info", "solution")


@dataclass
class OSQPResult:
    """What one OSQP solve returned (x and y are copies)."""

    status_val: int
    status: str
    status_polish: int
    iterations: int
    x: np.ndarray | None
    y: np.ndarray | None


class OSQPProblem:
    """One set-up OSQP problem; the calls made on every solve go to the compiled solver where it is exposed.

    The Python wrapper of ``osqp.OSQP`` (1.1.3) copies its whole info struct into a namespace on every ``solve``,
    imports its constants module on every ``update`` and walks every setting on ``update_settings``: 43 µs of a
    0.9 ms repair on the bench (paired A/B over 1000 cases). ``OSQP._solver`` and ``OSQP.settings`` take the same
    calls directly; with an osqp that does not expose them, the public API is used.

    Args:
        hessian_upper: The upper triangle of P, sparse CSC (n, n).
        linear: q, shape (n,).
        a_matrix: A, sparse CSC (m, n); its sparsity is fixed from here on.
        lower: l, shape (m,) (-inf: none).
        upper: u, shape (m,) (inf: none).
        settings: OSQP settings.
    """

    def __init__(
        self,
        hessian_upper: object,
        linear: np.ndarray,
        a_matrix: object,
        lower: np.ndarray,
        upper: np.ndarray,
        settings: dict[str, object],
    ) -> None:
        self.osqp = osqp.OSQP()
        self.osqp.setup(hessian_upper, linear, a_matrix, lower, upper, **settings)
        core = getattr(self.osqp, "_solver", None)
        usable = core is not None and hasattr(self.osqp, "settings") and all(hasattr(core, n) for n in _CORE_CALLS)
        self.core = core if usable else None

    def update(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, a_values: np.ndarray | None) -> None:
        """New q, l, u and, unless None, A's values (OSQP then rescales and refactorises)."""
        if self.core is None:
            matrix = {} if a_values is None else {"Ax": a_values}
            self.osqp.update(q=q, l=lower, u=upper, **matrix)
            return
        lower, upper = np.maximum(lower, -_OSQP_INFINITY), np.minimum(upper, _OSQP_INFINITY)
        self.core.update_data_vec(q=q, l=lower, u=upper)
        if a_values is not None:
            self.core.update_data_mat(P_x=None, P_i=None, A_x=a_values, A_i=None)

    def update_settings(self, **changes: object) -> None:
        """Change settings (``time_limit``, ``eps_abs``, ...) of the set-up problem."""
        if self.core is None:
            self.osqp.update_settings(**changes)
            return
        for key, value in changes.items():
            setattr(self.osqp.settings, key, value)
        self.core.update_settings(self.osqp.settings)

    def warm_start(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """Start the next solve from x (and y; None keeps the last multipliers)."""
        (self.osqp if self.core is None else self.core).warm_start(x, y)

    def solve(self) -> OSQPResult:
        """Solve; never raises for a failed solve (see the status)."""
        if self.core is None:
            result = self.osqp.solve(raise_error=False)
            info, x, y = result.info, result.x, result.y
        else:
            self.core.solve()
            info, x, y = self.core.info, self.core.solution.x, self.core.solution.y
        return OSQPResult(int(info.status_val), str(info.status), int(info.status_polish), int(info.iter), x, y)
