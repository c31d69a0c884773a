"""Joint limits, one small class per limit. Each returns the violations of a joint path q_0..q_K.

Velocities and accelerations are finite differences at the control period dt, the first one taken from the
current state:

.. math::

    v_k = \\frac{q_k - q_{k-1}}{dt}, \\qquad a_k = \\frac{v_k - v_{k-1}}{dt}, \\qquad v_0 = \\dot q_0,

so :math:`a_1` is only checked when the current velocity :math:`\\dot q_0` is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safefilter.core import Violation, ViolationKind

# Floating-point slack: a waypoint exactly on a limit is admissible.
_TOLERANCE = 1e-9


def _collect(excess: np.ndarray, kind: ViolationKind, joint_names: list[str], first_step: int) -> list[Violation]:
    over = excess > _TOLERANCE
    if not over.any():
        return []
    steps, joints = np.nonzero(over)
    return [
        Violation(kind, step=int(s) + first_step, joint=joint_names[j], amount=float(excess[s, j]))
        for s, j in zip(steps, joints)
    ]


@dataclass
class PositionLimit:
    """:math:`q_{min} + m \\le q_k \\le q_{max} - m` for every waypoint (margins already applied to the bounds).

    Attributes:
        lower: Lower bounds [rad] or [m], shape (nq,).
        upper: Upper bounds [rad] or [m], shape (nq,).
        joint_names: Names for the reports.
    """

    lower: np.ndarray
    upper: np.ndarray
    joint_names: list[str]

    def excess(self, path: np.ndarray) -> np.ndarray:
        """Overshoot beyond either bound per waypoint and joint (<= 0 inside), shape (K+1, nq)."""
        return np.maximum(self.lower - path, path - self.upper)

    def violations(self, path: np.ndarray) -> list[Violation]:
        """Violations over q_0..q_K; step 0 is the current state."""
        return _collect(self.excess(path), ViolationKind.JOINT_LIMIT, self.joint_names, first_step=0)


@dataclass
class VelocityLimit:
    """:math:`|v_k| \\le \\dot q_{max}` for k = 1..K.

    Attributes:
        velocity_limit: Limits [rad/s] or [m/s], shape (nq,).
        dt: Control period [s].
        joint_names: Names for the reports.
    """

    velocity_limit: np.ndarray
    dt: float
    joint_names: list[str]

    def velocities(self, path: np.ndarray) -> np.ndarray:
        """v_1..v_K, shape (K, nq)."""
        return np.diff(path, axis=0) / self.dt

    def violations(self, path: np.ndarray) -> list[Violation]:
        excess = np.abs(self.velocities(path)) - self.velocity_limit
        return _collect(excess, ViolationKind.VELOCITY_LIMIT, self.joint_names, first_step=1)


@dataclass
class AccelerationLimit:
    """:math:`|a_k| \\le \\ddot q_{max}` for k = 1..K (k = 1 only when the current velocity is known).

    Attributes:
        acceleration_limit: Limits [rad/s^2] or [m/s^2], shape (nq,).
        dt: Control period [s].
        joint_names: Names for the reports.
    """

    acceleration_limit: np.ndarray
    dt: float
    joint_names: list[str]

    def accelerations(self, path: np.ndarray, dq0: np.ndarray | None) -> tuple[np.ndarray, int]:
        """(a_first..a_K, first step index): from a_1 when dq0 is known, else from a_2."""
        velocities = np.diff(path, axis=0) / self.dt
        if dq0 is not None:
            velocities = np.vstack([dq0, velocities])
            return np.diff(velocities, axis=0) / self.dt, 1
        return np.diff(velocities, axis=0) / self.dt, 2

    def violations(self, path: np.ndarray, dq0: np.ndarray | None) -> list[Violation]:
        accelerations, first = self.accelerations(path, dq0)
        excess = np.abs(accelerations) - self.acceleration_limit
        return _collect(excess, ViolationKind.ACCELERATION_LIMIT, self.joint_names, first_step=first)
