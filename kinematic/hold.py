"""The safe hold: stay where the robot is, or, moving too fast to stop at once, brake along its last step.

The scheduler executes the hold when no candidate is admissible, so the hold has to be executable by the robot's
controller whatever the state: a robot moving faster than one period's velocity change allows cannot stop at once
(the acceleration limit at the controller's blend time, :attr:`~safefilter.Robot.acceleration_blend_s`, forbids
it), and brakes over several periods instead.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from safefilter.core import InputError, State
from safefilter.kinematic.action_space import ActionSpace, EEDelta, JointDelta, JointPosition, chunk_from_waypoints
from safefilter.kinematic.robot import Robot

#: Shares of the allowed velocity change per period tried in turn by the braking hold: the action space
#: re-executes the ramp (EEDelta through its IK, which may not reproduce the last step's null-space motion), so a
#: ramp on the limit itself could land beyond it; gentler ramps are tried when the first one does.
BRAKING_SHARES = (0.9, 0.7, 0.5)


def hold_chunk(action_space: ActionSpace, robot: Robot, state: State, n_steps: int) -> np.ndarray:
    """The safe hold as a chunk in ``action_space``: stand still, or brake when the robot cannot stop at once.

    Standing still (a robot at rest, or slow enough to stop within one period):

    - :class:`~safefilter.JointPosition`: :math:`q_0` repeated, :math:`a_k = (q_0 - \\text{offset}) / \\text{scale}`;
    - :class:`~safefilter.JointDelta`: zero increments;
    - :class:`~safefilter.EEDelta`: zero translation and rotation (the DLS step on a zero error is zero), and the
      gripper command whose finger target is the current opening,

      .. math::

          g = 2 \\frac{\\bar q_f - q_\\text{open}}{q_\\text{closed} - q_\\text{open}} - 1 ,

      with :math:`\\bar q_f` the mean finger position (0 for a robot without a gripper), or, when
      ``state.obs`` has ``gripper_command``, that last command repeated.

    Braking: the robot keeps the direction of its last step and lowers its speed by a common factor each period,
    by a share :math:`\\sigma` (:data:`BRAKING_SHARES`) of what the acceleration limit allows, until it stands
    still:

    .. math::

        v_k = f_k \\, \\dot q_0, \\qquad
        f_k = f_{k-1} \\max\\Big(0, 1 - \\min_j \\frac{\\sigma \\, \\ddot q_{max,j} T_b}{f_{k-1} |\\dot q_{0,j}|}\\Big).

    Joint action spaces command :math:`q_k = q_{k-1} + v_k dt`; EEDelta scales the end-effector step of the last
    period by :math:`f_k` (so its IK repeats the last step's joint motion, scaled). The first share whose chunk,
    as the action space executes it, keeps the velocity and acceleration limits is returned, else the one closest
    to them. Holding is the conservative choice, not always an admissible one: the braking path is the one the
    robot was on, and a robot already inside a margin stays there; the scheduler checks the hold.

    Args:
        action_space: The filter's action space.
        robot: The robot.
        state: The current state (``state.dq``, when known, decides whether it must brake).
        n_steps: K, the chunk length.

    Raises:
        InputError: for an action space this function does not know, or ``n_steps < 1``.
    """
    if n_steps < 1:
        raise InputError(f"n_steps: expected >= 1, got {n_steps}")
    standing = _standing_hold(action_space, robot, state, n_steps)
    dt = action_space.dt
    joints = robot.arm_indices if isinstance(action_space, EEDelta) else np.arange(robot.nq)
    change = robot.acceleration_limit[joints] * max(robot.acceleration_blend_s or dt, dt)
    if state.dq is None or not np.all(np.isfinite(state.dq)):
        return standing
    speed = np.abs(state.dq[joints])
    if np.all(speed <= BRAKING_SHARES[0] * change):
        return standing
    best, best_excess = standing, _rate_excess(action_space, robot, state, standing, joints, change)
    for share in BRAKING_SHARES:
        factors = braking_factors(speed, share * change, n_steps)
        chunk = _braking_chunk(action_space, robot, state, factors, standing)
        excess = _rate_excess(action_space, robot, state, chunk, joints, change)
        if excess <= 0.0:
            return chunk
        if excess < best_excess:
            best, best_excess = chunk, excess
    return best


def hold_chunks(action_space: ActionSpace, robot: Robot, state: State, n_steps: int) -> list[np.ndarray]:
    """The hold of :func:`hold_chunk` first, then the alternatives to take when it is not admissible.

    An EEDelta hold that repeats the last gripper command keeps moving fingers that were closing or opening, and
    a finger can run into what lies beside it (a bin wall the gripper straddles). The alternative is the same
    motion with the fingers held at their current opening: the gripper command of :func:`hold_chunk`'s opening
    rule, which brakes them within their acceleration limit. It trades a firm grasp for clearance: fingers stalled
    on a held object stop squeezing it. For other action spaces, and when the two coincide, the list holds
    :func:`hold_chunk` alone.
    """
    first = hold_chunk(action_space, robot, state, n_steps)
    chunks = [first]
    if isinstance(action_space, EEDelta) and "gripper_command" in state.obs:
        held = first.copy()
        held[:, 6] = _opening_command(robot, state.q)
        if not np.array_equal(held, first):
            chunks.append(held)
    return chunks


def braking_factors(speed: np.ndarray, change: np.ndarray, n_steps: int) -> np.ndarray:
    """:math:`f_1, \\dots, f_K`: the common speed factor per period, each period's change at most ``change``.

    Args:
        speed: :math:`|\\dot q_0|` per joint [rad/s] or [m/s].
        change: The velocity change allowed per period, per joint [rad/s] or [m/s].
        n_steps: K.
    """
    factors = np.empty(n_steps)
    factor = 1.0
    for k in range(n_steps):
        current = factor * speed
        moving = current > 0
        ratio = float(np.min(change[moving] / current[moving])) if moving.any() else 1.0
        factor *= max(0.0, 1.0 - ratio)
        factors[k] = factor
    return factors


def _braking_chunk(
    action_space: ActionSpace, robot: Robot, state: State, factors: np.ndarray, standing: np.ndarray
) -> np.ndarray:
    assert state.dq is not None
    dt = action_space.dt
    if isinstance(action_space, EEDelta):
        # The end-effector step of the last period, scaled: the IK then repeats that period's joint motion.
        previous = state.q.copy()
        previous[robot.arm_indices] -= state.dq[robot.arm_indices] * dt
        before, now = robot.frame_pose(previous), robot.frame_pose(state.q)
        translation = (now[:3, 3] - before[:3, 3]) / action_space.translation_scale
        rotation = pin.log3(now[:3, :3] @ before[:3, :3].T) / action_space.rotation_scale
        chunk = standing.copy()
        chunk[:, :3] = factors[:, None] * translation
        chunk[:, 3:6] = factors[:, None] * rotation
        return chunk
    velocity = state.dq.copy()
    waypoints = state.q + np.cumsum(factors[:, None] * velocity[None] * dt, axis=0)
    return chunk_from_waypoints(action_space, robot, state.q, waypoints, standing, state.dq)


def _rate_excess(
    action_space: ActionSpace, robot: Robot, state: State, chunk: np.ndarray, joints: np.ndarray, change: np.ndarray
) -> float:
    """How far the executed chunk exceeds the velocity or velocity-change limits, relative (<= 0: within)."""
    assert state.dq is not None
    dt = action_space.dt
    path = np.vstack([state.q, action_space.waypoints(chunk, state.q, robot, state.dq)])[:, joints]
    velocity = np.diff(path, axis=0) / dt
    steps = np.diff(np.vstack([state.dq[joints], velocity]), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        over = max(
            float(np.max(np.abs(velocity) / robot.velocity_limit[joints])),
            float(np.max(np.abs(steps) / change)),
        )
    return over - 1.0 if np.isfinite(over) else np.inf


def _standing_hold(action_space: ActionSpace, robot: Robot, state: State, n_steps: int) -> np.ndarray:
    q0 = state.q
    if isinstance(action_space, JointPosition):
        action = (q0 - action_space.offset) / action_space.scale
        return np.tile(action, (n_steps, 1))
    if isinstance(action_space, JointDelta):
        return np.zeros((n_steps, robot.nq))
    if isinstance(action_space, EEDelta):
        chunk = np.zeros((n_steps, 7))
        if "gripper_command" in state.obs:
            # A controller whose grasp follows the command (e.g. a magnetic or binary gripper) is held by
            # repeating the last command, which the finger opening cannot tell.
            chunk[:, 6] = float(state.obs["gripper_command"][0])
        else:
            chunk[:, 6] = _opening_command(robot, q0)
        return chunk
    raise InputError(f"action_space: no safe hold is defined for {type(action_space).__name__}")


def _opening_command(robot: Robot, q: np.ndarray) -> float:
    """The gripper command whose finger target is the current mean opening (0 without a gripper)."""
    spec = robot.gripper
    if spec is None or spec.closed_position == spec.open_position:
        return 0.0
    opening = float(np.mean(q[robot.gripper_indices]))
    command = 2.0 * (opening - spec.open_position) / (spec.closed_position - spec.open_position) - 1.0
    return float(np.clip(command, -1.0, 1.0))
