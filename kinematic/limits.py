"""Joint limits, one small class per limit. Each returns the violations of a joint path q_0..q_K.

The controller model (docs/architecture.md, "Limits in the simulator"): the targets q_k arrive every control
period dt and the controller interpolates linearly between them, so the joint moves at the velocity
:math:`v_k = (q_k - q_{k-1}) / dt` over period k; each velocity change at a target is blended linearly over the
blend time :math:`T_b \\ge dt` (a linear-segment, parabolic-blend interpolator), so the acceleration is

.. math::

    v_k = \\frac{q_k - q_{k-1}}{dt}, \\qquad a_k = \\frac{v_k - v_{k-1}}{T_b}, \\qquad v_0 = \\dot q_0,

with :math:`T_b = dt` the raw second difference. :math:`a_1` is only checked when the current velocity
:math:`\\dot q_0` is known.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from safefilter.core import Violation, ViolationKind

#: Floating-point slack: a waypoint exactly on a limit is admissible.
LIMIT_TOLERANCE = 1e-9


def _collect(excess: np.ndarray, kind: ViolationKind, joint_names: list[str], first_step: int) -> list[Violation]:
    # "Not within tolerance" rather than "over it": a NaN excess (inf - inf from an overflowing path) is a violation.
    over = ~(excess <= LIMIT_TOLERANCE)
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

    def qp_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:math:`q_{min} \\le q_k \\le q_{max}` as rows (A, l, u) on x."""
        nq = len(self.lower)
        return _identity(n_steps * nq), np.tile(self.lower, n_steps), np.tile(self.upper, n_steps)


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

    def qp_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:math:`|q_k - q_{k-1}| \\le \\dot q_{max} dt` for k = 1..K, as rows (A, l, u) on x."""
        nq = len(q0)
        bound = np.tile(self.velocity_limit * self.dt, n_steps)
        shift = np.zeros(n_steps * nq)
        shift[:nq] = q0
        return _difference_rows(n_steps, nq, 1), shift - bound, shift + bound


@dataclass
class AccelerationLimit:
    """:math:`|a_k| \\le \\ddot q_{max}` for k = 1..K (k = 1 only when the current velocity is known).

    Attributes:
        acceleration_limit: Limits [rad/s^2] or [m/s^2], shape (nq,).
        dt: Control period [s].
        joint_names: Names for the reports.
        blend_s: :math:`T_b`, the blend time of one velocity change [s]; None: dt.
    """

    acceleration_limit: np.ndarray
    dt: float
    joint_names: list[str]
    blend_s: float | None = None

    @property
    def blend(self) -> float:
        """:math:`T_b` [s]."""
        return self.dt if self.blend_s is None else max(float(self.blend_s), self.dt)

    @property
    def step_limit(self) -> np.ndarray:
        """The largest velocity change per target, :math:`\\ddot q_{max} T_b` [rad/s] or [m/s]."""
        return self.acceleration_limit * self.blend

    def accelerations(self, path: np.ndarray, dq0: np.ndarray | None) -> tuple[np.ndarray, int]:
        """(a_first..a_K, first step index): from a_1 when dq0 is known, else from a_2."""
        velocities = np.diff(path, axis=0) / self.dt
        if dq0 is not None:
            velocities = np.vstack([dq0, velocities])
            return np.diff(velocities, axis=0) / self.blend, 1
        return np.diff(velocities, axis=0) / self.blend, 2

    def violations(self, path: np.ndarray, dq0: np.ndarray | None) -> list[Violation]:
        accelerations, first = self.accelerations(path, dq0)
        excess = np.abs(accelerations) - self.acceleration_limit
        return _collect(excess, ViolationKind.ACCELERATION_LIMIT, self.joint_names, first_step=first)

    def qp_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:math:`|q_k - 2 q_{k-1} + q_{k-2}| \\le \\ddot q_{max} T_b dt`, with :math:`q_{-1} = q_0 - \\dot q_0 dt`.

        Rows for k = 1..K when dq0 is known, k = 2..K otherwise (as in :meth:`violations`).
        """
        nq = len(q0)
        bound = np.tile(self.acceleration_limit * self.blend * self.dt, n_steps)
        # Second differences ending at q_1 and q_2 involve the fixed q_0 and q_{-1} = q_0 - dq0 dt.
        constant = np.zeros(n_steps * nq)
        if dq0 is not None:
            constant[:nq] = -2.0 * q0 + (q0 - dq0 * self.dt)
        if n_steps >= 2:
            constant[nq : 2 * nq] = q0
        rows = _difference_rows(n_steps, nq, 2)
        first = 0 if dq0 is not None else nq  # without dq0 the acceleration at step 1 is unknown
        return rows[first:], (-bound - constant)[first:], (bound - constant)[first:]


# ------------------------------------------------------------------------------------------------ QP rows
# The repair QP's variable is x = [q_1; ...; q_K] (K nq entries, q_0 fixed). Each limit gives rows A x in [l, u].


@functools.lru_cache(maxsize=64)
def _identity(n: int) -> np.ndarray:
    eye = np.eye(n)
    eye.flags.writeable = False
    return eye


@functools.lru_cache(maxsize=64)
def _difference_rows(n_steps: int, nq: int, order: int) -> np.ndarray:
    """Rows of the first (order 1) or second (order 2) differences ending at q_1..q_K, with q_0 (and q_{-1}) left
    out: their terms go to the bounds. Cached and read-only: the repair calls these on every chunk."""
    weights = (1.0, -1.0) if order == 1 else (1.0, -2.0, 1.0)
    rows = np.zeros((n_steps * nq, n_steps * nq))
    eye = np.eye(nq)
    for k in range(n_steps):
        for offset, weight in enumerate(weights):
            if k - offset >= 0:
                rows[k * nq : (k + 1) * nq, (k - offset) * nq : (k - offset + 1) * nq] = weight * eye
    rows.flags.writeable = False
    return rows


@dataclass
class BrakingLimit:
    """From the last waypoint the robot can still stop inside its position limits, within its acceleration limits.

    Braking from :math:`v_K = (q_K - q_{K-1})/dt` with the velocity ramped down linearly to zero over
    :math:`n_K = \\lceil |v_K| / (\\ddot q_{max} T_b) \\rceil` periods lowers it by
    :math:`|v_K| / n_K \\le \\ddot q_{max} T_b` per period (within the acceleration limit at blend time
    :math:`T_b`), never exceeds :math:`|v_K|`, and travels
    :math:`v_K dt (n_K - 1) / 2`. :meth:`violations` (the checker's test) asks that this stop stays inside:

    .. math::

        q_{min} \\le q_K + \\frac{n_K - 1}{2} (q_K - q_{K-1}) \\le q_{max}.

    The repair needs rows linear in the waypoints, so :meth:`qp_rows` takes the worst case
    :math:`n = \\lceil \\dot q_{max} / (\\ddot q_{max} T_b) \\rceil \\ge n_K` (since :math:`|v_K| \\le \\dot q_{max}`):
    its stop lies beyond the exact one on the same ray from :math:`q_K`, so a chunk meeting the rows passes
    :meth:`violations`. Each joint brakes on its own, in the direction of its last step; the stopping motion is not
    checked for collisions.

    Attributes:
        lower: Lower position bounds [rad] or [m].
        upper: Upper position bounds [rad] or [m].
        velocity_limit: [rad/s] or [m/s].
        acceleration_limit: [rad/s^2] or [m/s^2].
        dt: Control period [s].
        joint_names: Names for the reports.
        blend_s: :math:`T_b` [s] (see :class:`AccelerationLimit`); None: dt.
    """

    lower: np.ndarray
    upper: np.ndarray
    velocity_limit: np.ndarray
    acceleration_limit: np.ndarray
    dt: float
    joint_names: list[str]
    blend_s: float | None = None

    def periods(self, speed: np.ndarray) -> np.ndarray:
        """:math:`\\lceil |v| / (\\ddot q_{max} T_b) \\rceil` per joint (at least 1): the ramp from ``speed``."""
        blend = self.dt if self.blend_s is None else max(float(self.blend_s), self.dt)
        with np.errstate(over="ignore", invalid="ignore"):
            return np.maximum(np.ceil(np.abs(speed) / (self.acceleration_limit * blend)), 1.0)

    @property
    def coefficient(self) -> np.ndarray:
        """:math:`(n - 1) / 2` per joint at the velocity limit (0 for an unlimited velocity: no linear bound)."""
        periods = self.periods(self.velocity_limit)
        return np.where(np.isfinite(periods), (periods - 1.0) / 2.0, 0.0)

    def stop_positions(self, path: np.ndarray) -> np.ndarray:
        """Where each joint comes to rest after the path, braking from its own last velocity, shape (nq,)."""
        step = path[-1] - path[-2]
        # Capped at the velocity limit so that the exact stop never lies beyond the repair's rows; a faster step
        # is a velocity violation already, and an overflowing one gives inf or NaN, both a violation below.
        speed = np.minimum(np.abs(step) / self.dt, self.velocity_limit)
        speed = np.where(np.isnan(step), np.inf, speed)
        return path[-1] + (self.periods(speed) - 1.0) / 2.0 * step

    def violations(self, path: np.ndarray) -> list[Violation]:
        """The joints whose stop after q_K leaves the position limits, at step K with the overshoot as amount."""
        stop = self.stop_positions(path)
        excess = np.maximum(self.lower - stop, stop - self.upper)[None]
        return _collect(excess, ViolationKind.BRAKING, self.joint_names, first_step=path.shape[0] - 1)

    def qp_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stop condition above as rows (A, l, u) on x."""
        nq = len(q0)
        c = self.coefficient
        row = np.zeros((nq, n_steps * nq))
        row[:, (n_steps - 1) * nq :] = np.diag(1.0 + c)
        constant = np.zeros(nq)
        if n_steps >= 2:
            row[:, (n_steps - 2) * nq : (n_steps - 1) * nq] = -np.diag(c)
        else:
            constant = -c * q0
        return row, self.lower - constant, self.upper - constant
