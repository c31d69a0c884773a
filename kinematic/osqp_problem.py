"""One set-up OSQP problem, behind the calls the repair makes on every solve.

The repair solves thousands of small QPs (n = 45, m = 204 for a K = 5 Panda chunk); its workspace
(:mod:`~.repair_qp`) drives OSQP through this class only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp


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
    """One set-up OSQP problem (``osqp.OSQP``).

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

    def update(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, a_values: np.ndarray | None) -> None:
        """New q, l, u and, unless None, A's values (OSQP then rescales and refactorises)."""
        matrix = {} if a_values is None else {"Ax": a_values}
        self.osqp.update(q=q, l=lower, u=upper, **matrix)

    def update_settings(self, **changes: object) -> None:
        """Change settings (``time_limit``, ``eps_abs``, ...) of the set-up problem."""
        self.osqp.update_settings(**changes)

    def warm_start(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """Start the next solve from x (and y; None keeps the last multipliers)."""
        self.osqp.warm_start(x=x, y=y)

    def solve(self) -> OSQPResult:
        """Solve; never raises for a failed solve (see the status)."""
        result = self.osqp.solve(raise_error=False)
        info = result.info
        return OSQPResult(
            int(info.status_val), str(info.status), int(info.status_polish), int(info.iter), result.x, result.y
        )
