"""Compiled controller model of :class:`~safefilter.kinematic.action_space.EEDelta` (numba).

Mapping one 5-step chunk through Pinocchio and NumPy costs about 0.18 ms, nearly all of it per-call overhead on
6 x 7 arrays (ten damped least-squares steps, each a Jacobian, a 6 x 6 solve and two rotation maps); one compiled
pass over the same maths takes a few microseconds. The maths is the one documented on ``EEDelta``; the chain is the
one of :func:`safefilter.kinematic._kernels.joint_placements` (1-dof revolute / prismatic joints).
``tests/test_action_space.py`` holds this kernel to the Pinocchio loop within 1e-12 rad.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from safefilter.kinematic._kernels import REVOLUTE, joint_placements

__all__ = ["ee_delta_waypoints", "exp3", "log3"]

# Below this rotation angle [rad] the exp / log maps use their Taylor series (the closed forms divide by ~0).
_SMALL_ANGLE = 1e-4
# Above this angle [rad] the log map reads the axis from the symmetric part of R: sin(theta) has lost its digits.
_NEAR_PI = math.pi - 1e-3


@numba.njit(cache=True, fastmath=False)
def exp3(v: np.ndarray, out: np.ndarray) -> None:
    """Rotation matrix :math:`\\exp([v]_\\times)` of a rotation vector ``v`` [rad] (Rodrigues), in ``out``."""
    t2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    t = math.sqrt(t2)
    if t < _SMALL_ANGLE:
        c, a, b = 1.0 - t2 / 2.0, 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        c, a, b = math.cos(t), math.sin(t) / t, (1.0 - math.cos(t)) / t2
    x, y, z = v[0], v[1], v[2]
    out[0, 0] = c + b * x * x
    out[0, 1] = b * x * y - a * z
    out[0, 2] = b * x * z + a * y
    out[1, 0] = b * x * y + a * z
    out[1, 1] = c + b * y * y
    out[1, 2] = b * y * z - a * x
    out[2, 0] = b * x * z - a * y
    out[2, 1] = b * y * z + a * x
    out[2, 2] = c + b * z * z


@numba.njit(cache=True, fastmath=False)
def log3(r: np.ndarray, out: np.ndarray) -> None:
    """Rotation vector [rad] of a rotation matrix ``r`` (the inverse of :func:`exp3`, angle in [0, pi]), in ``out``.

    .. math::

        \\theta = \\operatorname{atan2}(\\lVert s \\rVert, (\\operatorname{tr} R - 1) / 2), \\qquad
        s = \\tfrac12 (R_{21} - R_{12}, R_{02} - R_{20}, R_{10} - R_{01}), \\qquad
        \\omega = \\theta\\, s / \\lVert s \\rVert

    Near :math:`\\pi` the axis comes from :math:`\\tfrac12 (R + R^\\top) = \\cos\\theta\\, I + (1 - \\cos\\theta)\\,
    a a^\\top`, its sign from :math:`s`.
    """
    sx, sy, sz = 0.5 * (r[2, 1] - r[1, 2]), 0.5 * (r[0, 2] - r[2, 0]), 0.5 * (r[1, 0] - r[0, 1])
    sin_t = math.sqrt(sx * sx + sy * sy + sz * sz)
    cos_t = 0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0)
    theta = math.atan2(sin_t, cos_t)
    if theta < _SMALL_ANGLE:
        factor = 1.0 + theta * theta / 6.0  # theta / sin(theta)
        out[0], out[1], out[2] = factor * sx, factor * sy, factor * sz
        return
    if theta < _NEAR_PI:
        factor = theta / sin_t
        out[0], out[1], out[2] = factor * sx, factor * sy, factor * sz
        return
    # a a^T = (sym(R) - cos I) / (1 - cos): take the column of the largest diagonal entry, the best conditioned.
    k = 0
    for i in range(1, 3):
        if r[i, i] > r[k, k]:
            k = i
    one_minus = 1.0 - cos_t
    axis = np.empty(3)
    for i in range(3):
        axis[i] = (0.5 * (r[i, k] + r[k, i]) - (cos_t if i == k else 0.0)) / one_minus
    norm = math.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    sign = 1.0 if axis[0] * sx + axis[1] * sy + axis[2] * sz >= 0.0 else -1.0
    for i in range(3):
        out[i] = sign * theta * axis[i] / norm


@numba.njit(cache=True, fastmath=False)
def _rotation_product(a: np.ndarray, b: np.ndarray, transpose_b: bool, out: np.ndarray) -> None:
    """``out`` = a b (or a b^T) of the upper-left 3 x 3 blocks of ``a`` and ``b``."""
    for r in range(3):
        for c in range(3):
            if transpose_b:
                out[r, c] = a[r, 0] * b[c, 0] + a[r, 1] * b[c, 1] + a[r, 2] * b[c, 2]
            else:
                out[r, c] = a[r, 0] * b[0, c] + a[r, 1] * b[1, c] + a[r, 2] * b[2, c]


@numba.njit(cache=True, fastmath=False)
def _solve(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> bool:
    """``out`` = a^-1 b for a (n, n) by Gaussian elimination with partial pivoting; False on a zero pivot.

    ``a`` and ``b`` are overwritten.
    """
    n = b.shape[0]
    for col in range(n):
        pivot = col
        for row in range(col + 1, n):
            if abs(a[row, col]) > abs(a[pivot, col]):
                pivot = row
        if a[pivot, col] == 0.0:
            return False
        if pivot != col:
            for j in range(n):
                a[col, j], a[pivot, j] = a[pivot, j], a[col, j]
            b[col], b[pivot] = b[pivot], b[col]
        for row in range(col + 1, n):
            factor = a[row, col] / a[col, col]
            for j in range(col, n):
                a[row, j] -= factor * a[col, j]
            b[row] -= factor * b[col]
    for row in range(n - 1, -1, -1):
        total = b[row]
        for j in range(row + 1, n):
            total -= a[row, j] * out[j]
        out[row] = total / a[row, row]
    return True


@numba.njit(cache=True, fastmath=False)
def _frame_jacobian(
    placements: np.ndarray,
    ee_joint: int,
    ee_placement: np.ndarray,
    kinds: np.ndarray,
    axes: np.ndarray,
    arm_joint: np.ndarray,
    pose: np.ndarray,
    jacobian: np.ndarray,
) -> None:
    """The frame's world pose (4, 4) and its LOCAL_WORLD_ALIGNED Jacobian (6, A) over the arm joints.

    Column i of joint j (world axis :math:`w = R_j a_j`, origin :math:`p_j`) is :math:`(w \\times (p - p_j), w)`
    for a revolute joint and :math:`(w, 0)` for a prismatic one; a joint that does not carry the frame
    (``arm_joint[i] < 0``) has a zero column.
    """
    parent = placements[ee_joint]
    for r in range(4):
        for c in range(4):
            pose[r, c] = (
                parent[r, 0] * ee_placement[0, c]
                + parent[r, 1] * ee_placement[1, c]
                + parent[r, 2] * ee_placement[2, c]
                + parent[r, 3] * ee_placement[3, c]
            )
    for i in range(arm_joint.shape[0]):
        j = arm_joint[i]
        if j < 0:
            for r in range(6):
                jacobian[r, i] = 0.0
            continue
        m = placements[j]
        w0 = m[0, 0] * axes[j, 0] + m[0, 1] * axes[j, 1] + m[0, 2] * axes[j, 2]
        w1 = m[1, 0] * axes[j, 0] + m[1, 1] * axes[j, 1] + m[1, 2] * axes[j, 2]
        w2 = m[2, 0] * axes[j, 0] + m[2, 1] * axes[j, 1] + m[2, 2] * axes[j, 2]
        if kinds[j] == REVOLUTE:
            d0, d1, d2 = pose[0, 3] - m[0, 3], pose[1, 3] - m[1, 3], pose[2, 3] - m[2, 3]
            jacobian[0, i] = w1 * d2 - w2 * d1
            jacobian[1, i] = w2 * d0 - w0 * d2
            jacobian[2, i] = w0 * d1 - w1 * d0
            jacobian[3, i], jacobian[4, i], jacobian[5, i] = w0, w1, w2
        else:
            jacobian[0, i], jacobian[1, i], jacobian[2, i] = w0, w1, w2
            jacobian[3, i] = jacobian[4, i] = jacobian[5, i] = 0.0


@numba.njit(cache=True, fastmath=False)
def _dls_step(jacobian: np.ndarray, error: np.ndarray, damping2: float, step: np.ndarray) -> bool:
    """:math:`J^\\top (J J^\\top + \\lambda^2 I)^{-1} e` into ``step``; False when the 6 x 6 system is singular."""
    n_arm = jacobian.shape[1]
    system = np.empty((6, 6))
    for r in range(6):
        for c in range(6):
            total = 0.0
            for i in range(n_arm):
                total += jacobian[r, i] * jacobian[c, i]
            system[r, c] = total + (damping2 if r == c else 0.0)
    rhs = error.copy()
    solution = np.empty(6)
    if not _solve(system, rhs, solution):
        return False
    for i in range(n_arm):
        total = 0.0
        for r in range(6):
            total += jacobian[r, i] * solution[r]
        step[i] = total
    return True


@numba.njit(cache=True, fastmath=False)
def ee_delta_waypoints(
    chunk: np.ndarray,
    q0: np.ndarray,
    v_fingers0: np.ndarray,
    chain: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    frame: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    fingers: tuple[float, float, np.ndarray, np.ndarray],
    controller: tuple[float, float, float, int, float, float],
    out: np.ndarray,
) -> bool:
    """EEDelta's waypoints (K, nq) of ``chunk`` (K, 7) from ``q0``, in ``out``; False on a singular DLS system.

    Args:
        chunk: The actions (dp [m], dw [rad], gripper command).
        q0: Start joints (nq,).
        v_fingers0: Finger velocities at the start (G,) [m/s].
        chain: ``(parents, static_placements, kinds, axes, idx_q)`` of :func:`joint_placements`.
        frame: ``(ee_joint, ee_placement, arm_q, arm_joint, gripper_q)``: the frame's parent joint and placement in
            it (4, 4), the arm's q indices (A,), each one's joint (-1 when it does not carry the frame), the
            fingers' q indices (G,).
        fingers: ``(open, closed, v_max, a_max)``: finger positions [m], velocity [m/s] and acceleration [m/s^2]
            limits (G,).
        controller: ``(translation_scale, rotation_scale, damping^2, ik_iterations, dt [s], runaway)``.
        out: Output (K, nq).
    """
    parents, static_placements, kinds, axes, idx_q = chain
    ee_joint, ee_placement, arm_q, arm_joint, gripper_q = frame
    finger_open, finger_closed, v_max, a_max = fingers
    translation_scale, rotation_scale, damping2, iterations, dt, runaway = controller
    n_arm, n_fingers = arm_q.shape[0], gripper_q.shape[0]
    q = q0.copy().reshape(1, q0.shape[0])
    placements = np.zeros((1, parents.shape[0], 4, 4))
    for r in range(4):
        placements[0, 0, r, r] = 1.0
    pose, jacobian, step = np.empty((4, 4)), np.empty((6, n_arm)), np.empty(n_arm)
    rotation_delta, r_target, p_target = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    error, residual, omega = np.empty(6), np.empty((3, 3)), np.empty(3)
    q_prev, v_fingers = np.empty(q0.shape[0]), v_fingers0.copy()
    for k in range(chunk.shape[0]):
        q_prev[:] = q[0]
        for iteration in range(iterations):
            joint_placements(q, parents, static_placements, kinds, axes, idx_q, placements)
            _frame_jacobian(placements[0], ee_joint, ee_placement, kinds, axes, arm_joint, pose, jacobian)
            if iteration == 0:
                for i in range(3):
                    p_target[i] = pose[i, 3] + translation_scale * chunk[k, i]
                    omega[i] = rotation_scale * chunk[k, 3 + i]
                exp3(omega, rotation_delta)
                _rotation_product(rotation_delta, pose, False, r_target)
            for i in range(3):
                error[i] = p_target[i] - pose[i, 3]
            _rotation_product(r_target, pose, True, residual)
            log3(residual, omega)
            error[3:] = omega
            if not _dls_step(jacobian, error, damping2, step):
                return False
            for i in range(n_arm):
                q[0, arm_q[i]] += step[i]
        if n_fingers:
            g = min(max(chunk[k, 6], -1.0), 1.0)
            target = finger_open + (finger_closed - finger_open) * (g + 1.0) / 2.0
            for i in range(n_fingers):
                before = q_prev[gripper_q[i]]
                v = min(max((target - before) / dt, -v_max[i]), v_max[i])
                v = min(max(v, v_fingers[i] - a_max[i] * dt), v_fingers[i] + a_max[i] * dt)
                q[0, gripper_q[i]] = before + v * dt
                v_fingers[i] = (q[0, gripper_q[i]] - before) / dt
        out[k] = q[0]
        runaway_now = False
        for i in range(q.shape[1]):
            if not abs(q[0, i]) <= runaway:
                runaway_now = True
        if runaway_now:
            # The arm has left every joint's range (or the IK diverged): hold this configuration, as the
            # Pinocchio loop does.
            for later in range(k + 1, chunk.shape[0]):
                out[later] = q[0]
            break
    return True
