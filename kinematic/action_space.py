"""Action spaces: how a chunk of K actions maps to joint waypoints q_1..q_K.

Each action space has a control period ``dt`` [s] and a scaling from policy outputs to physical units. The
waypoints are what a position-controlled robot is commanded at t0 + k dt; every check runs on them.
"""

from __future__ import annotations

import threading
import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

from safefilter.core import InputError, State, as_float_array, check_int, check_real
from safefilter.kinematic import _ik_kernels
from safefilter.kinematic.chain import compiled_chain
from safefilter.kinematic.robot import Robot


def _check_dt(dt: object) -> float:
    return check_real(dt, "dt", 0.0, open_minimum=True)


def _check_factor(value: object, name: str, nonzero: bool) -> float | np.ndarray:
    """A finite scalar or per-joint vector (a scale or an offset); a scale must have no zero entry.

    Non-finite factors are refused here, at construction: NaN compares false with every limit, so a NaN scale
    would otherwise be caught only by the waypoint guard of the checker.
    """
    if isinstance(value, (bool, np.bool_)):
        raise InputError(f"{name}: expected a finite number or a per-joint vector, got {value!r}")
    if np.ndim(value) == 0:
        number = check_real(value, name)
        if nonzero and number == 0.0:
            raise InputError(f"{name}: expected a non-zero factor, got 0")
        return number
    vector = as_float_array(value, name, (None,))
    if nonzero and np.any(vector == 0.0):
        raise InputError(f"{name}: expected non-zero factors, got a zero entry")
    vector.setflags(write=False)
    return vector


# The DLS steps per action: a few are what a real OSC controller takes per control period; a bound keeps a
# mistyped value from turning one check into minutes of IK.
_MAX_IK_ITERATIONS = 100


# A configuration beyond this [rad] or [m] lies outside every supported joint's range (revolute joints span at most
# a few turns, and continuous joints are not supported).
_RUNAWAY = 100.0


class ActionSpace(ABC):
    """Maps a chunk (K, action_dim) and the current joints q0 to waypoints (K, nq).

    Attributes:
        dt: Control period [s] between consecutive waypoints.
    """

    dt: float

    @abstractmethod
    def action_dim(self, robot: Robot) -> int:
        """Width of one action for ``robot``."""

    @abstractmethod
    def waypoints(self, chunk: np.ndarray, q0: np.ndarray, robot: Robot, dq0: np.ndarray | None = None) -> np.ndarray:
        """Joint waypoints q_1..q_K, shape (K, nq), for a validated chunk."""

    def validate(self, chunk: object, robot: Robot) -> np.ndarray:
        """Check a chunk's shape and values; return it as float64 (K, action_dim)."""
        return as_float_array(chunk, "chunk", (None, self.action_dim(robot)))

    def to_config(self) -> dict[str, object]:
        """A JSON-able description (for checkpoints)."""
        fields = {k: v for k, v in vars(self).items() if not k.startswith("_")}
        return {
            "type": type(self).__name__,
            **{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in fields.items()},
        }


@dataclass
class JointPosition(ActionSpace):
    """Absolute joint targets: :math:`q_k = \\text{offset} + \\text{scale} \\cdot a_k`. Chunk shape (K, nq).

    Attributes:
        dt: Control period [s].
        scale: Multiplies each action (scalar, or per joint).
        offset: Added after scaling [rad] or [m].
    """

    dt: float = 0.05
    scale: float = 1.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        self.dt = _check_dt(self.dt)
        self.scale = _check_factor(self.scale, "scale", nonzero=True)
        self.offset = _check_factor(self.offset, "offset", nonzero=False)

    def action_dim(self, robot: Robot) -> int:
        return robot.nq

    def waypoints(self, chunk: np.ndarray, q0: np.ndarray, robot: Robot, dq0: np.ndarray | None = None) -> np.ndarray:
        return self.offset + self.scale * chunk


@dataclass
class JointDelta(ActionSpace):
    """Joint increments: :math:`q_k = q_{k-1} + \\text{scale} \\cdot a_k`. Chunk shape (K, nq).

    Attributes:
        dt: Control period [s].
        scale: Multiplies each increment.
    """

    dt: float = 0.05
    scale: float = 1.0

    def __post_init__(self) -> None:
        self.dt = _check_dt(self.dt)
        self.scale = _check_factor(self.scale, "scale", nonzero=True)

    def action_dim(self, robot: Robot) -> int:
        return robot.nq

    def waypoints(self, chunk: np.ndarray, q0: np.ndarray, robot: Robot, dq0: np.ndarray | None = None) -> np.ndarray:
        return q0 + np.cumsum(self.scale * chunk, axis=0)


@dataclass
class EEDelta(ActionSpace):
    """LIBERO/OSC-style 7-D end-effector deltas, tracked by damped least-squares differential IK.

    Each action is :math:`a_k = (\\Delta p, \\Delta\\omega, g)`: a translation [m] of the end-effector frame in the
    world frame, an axis-angle rotation [rad] about the end-effector point (world axes), and a gripper command
    (-1 open, +1 closed, LIBERO's convention). The controller model takes the target

    .. math::

        p^* = p(q_{k-1}) + s_t \\Delta p, \\qquad R^* = \\exp(s_r [\\Delta\\omega]_\\times) R(q_{k-1}),

    and runs ``ik_iterations`` damped least-squares steps on the arm joints from :math:`q_{k-1}`:

    .. math::

        q \\leftarrow q + J^\\top (J J^\\top + \\lambda^2 I)^{-1}
        \\begin{bmatrix} p^* - p(q) \\\\ \\log(R^* R(q)^\\top) \\end{bmatrix},

    with :math:`J` the frame Jacobian in the LOCAL_WORLD_ALIGNED frame. The fingers move toward
    :math:`g`'s opening, rate-limited so that they respect their velocity and acceleration limits. Joint limits are
    not clamped: the checker must see an overshoot. The PyBullet tasks use this very model as their low-level
    controller.

    Attributes:
        dt: Control period [s].
        translation_scale: Multiplies the translation part (1.0: actions in metres).
        rotation_scale: Multiplies the rotation part (1.0: actions in radians).
        damping: The damping :math:`\\lambda` [m] of the least-squares step.
        ik_iterations: DLS steps per action.
    """

    dt: float = 0.05
    translation_scale: float = 1.0
    rotation_scale: float = 1.0
    damping: float = 1e-2
    ik_iterations: int = 2

    def __post_init__(self) -> None:
        self.dt = _check_dt(self.dt)
        self.translation_scale = check_real(self.translation_scale, "translation_scale")
        self.rotation_scale = check_real(self.rotation_scale, "rotation_scale")
        self.damping = check_real(self.damping, "damping", 0.0)
        self.ik_iterations = check_int(self.ik_iterations, "ik_iterations", 1, _MAX_IK_ITERATIONS)
        # One Data per thread and robot: two threads mapping chunks at once must not share forward kinematics.
        self._local = threading.local()

    def action_dim(self, robot: Robot) -> int:
        return 7

    def _robot_data(self, robot: Robot) -> pin.Data:
        # A private Data per robot, so that mapping a chunk never disturbs the checker's own kinematics. Keyed by
        # the robot object itself (weakly): an id() could be reused by a later robot with another model.
        cache: weakref.WeakKeyDictionary[Robot, pin.Data] | None = getattr(self._local, "data", None)
        if cache is None:
            cache = self._local.data = weakref.WeakKeyDictionary()
        if robot not in cache:
            cache[robot] = robot.model.createData()
        return cache[robot]

    def __getstate__(self) -> dict[str, object]:
        # Pinocchio Data and thread-locals do not pickle; a copy builds its own on first use.
        return {k: v for k, v in vars(self).items() if k != "_local"}

    def __setstate__(self, state: dict[str, object]) -> None:
        vars(self).update(state)
        self._local = threading.local()

    def gripper_step(self, robot: Robot, q_fingers: np.ndarray, v_fingers: np.ndarray, command: float) -> np.ndarray:
        """Next finger positions for a gripper command, within the finger velocity and acceleration limits."""
        spec = robot.gripper
        assert spec is not None
        idx = robot.gripper_indices
        # min/max rather than np.clip: the same numbers at a fraction of np.clip's call overhead (three per action).
        g = min(max(float(command), -1.0), 1.0)
        target = spec.open_position + (spec.closed_position - spec.open_position) * (g + 1.0) / 2.0
        v_max = robot.velocity_limit[idx]
        a_max = robot.acceleration_limit[idx]
        v_desired = np.minimum(np.maximum((target - q_fingers) / self.dt, -v_max), v_max)
        v = np.minimum(np.maximum(v_desired, v_fingers - a_max * self.dt), v_fingers + a_max * self.dt)
        return q_fingers + v * self.dt

    def waypoints(self, chunk: np.ndarray, q0: np.ndarray, robot: Robot, dq0: np.ndarray | None = None) -> np.ndarray:
        """The controller model's waypoints, compiled (:func:`_ik_kernels.ee_delta_waypoints`) for a chain of 1-dof
        joints, else :meth:`waypoints_pinocchio`. The two agree within 1e-12 rad on chunks within the velocity
        limits (``tests/test_action_space.py``); far beyond them the IK amplifies rounding differently.
        """
        compiled = _compiled_arm(robot)
        if compiled is None:
            return self.waypoints_pinocchio(chunk, q0, robot, dq0)
        chain, frame = compiled
        idx = robot.gripper_indices
        spec = robot.gripper
        fingers = (
            float(spec.open_position) if spec is not None else 0.0,
            float(spec.closed_position) if spec is not None else 0.0,
            np.array(robot.velocity_limit[idx], dtype=np.float64),
            np.array(robot.acceleration_limit[idx], dtype=np.float64),
        )
        controller = (
            float(self.translation_scale),
            float(self.rotation_scale),
            float(self.damping) ** 2,
            int(self.ik_iterations),
            float(self.dt),
            _RUNAWAY,
        )
        v_fingers = np.zeros(len(idx)) if dq0 is None else np.array(dq0[idx], dtype=np.float64)
        out = np.empty((chunk.shape[0], robot.nq))
        # Writable C-contiguous float64 copies: one argument type, so one compiled signature (a read-only state
        # array would be another numba type and compile again in the loop).
        array = np.array(chunk, dtype=np.float64, order="C")
        start = np.array(q0, dtype=np.float64)
        if not _ik_kernels.ee_delta_waypoints(array, start, v_fingers, chain, frame, fingers, controller, out):
            raise np.linalg.LinAlgError("Singular matrix")
        return out

    def waypoints_pinocchio(
        self, chunk: np.ndarray, q0: np.ndarray, robot: Robot, dq0: np.ndarray | None = None
    ) -> np.ndarray:
        """The same controller model through Pinocchio and NumPy: the reference, and the path of robots whose
        joints the compiled chain does not cover."""
        model, data = robot.model, self._robot_data(robot)
        fid, arm = robot.ee_frame_id, robot.arm_indices
        damping = self.damping**2 * np.eye(6)
        out = np.empty((chunk.shape[0], robot.nq))
        q = q0.copy()
        idx = robot.gripper_indices
        v_fingers = np.zeros(len(idx)) if dq0 is None else dq0[idx].copy()
        error = np.empty(6)
        for k, action in enumerate(chunk):
            q_prev = q.copy()
            for iteration in range(self.ik_iterations):
                # computeFrameJacobian runs the forward kinematics of the frame's chain and places data.oMf[fid]:
                # the pose at q comes with the Jacobian, and the first one is the pose the target starts from.
                jacobian = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:, arm]
                pose = data.oMf[fid]
                if iteration == 0:
                    p_target = pose.translation + self.translation_scale * action[:3]
                    r_target = pin.exp3(self.rotation_scale * action[3:6]) @ pose.rotation
                error[:3] = p_target - pose.translation
                error[3:] = pin.log3(r_target @ pose.rotation.T)
                # LAPACK's gesv, as np.linalg.solve calls it, without its per-call error-state set-up.
                _, _, step, info = lapack.dgesv(jacobian @ jacobian.T + damping, error)
                if info != 0:
                    raise np.linalg.LinAlgError("Singular matrix")
                q[arm] += jacobian.T @ step
            if robot.gripper is not None:
                q[idx] = self.gripper_step(robot, q_prev[idx], v_fingers, action[6])
                v_fingers = (q[idx] - q_prev[idx]) / self.dt
            out[k] = q
            if not np.all(np.abs(q) <= _RUNAWAY):
                # The arm has left every joint's range (or the IK diverged): the position check rejects this step
                # whatever follows, and the IK on such angles only costs time, so the rest holds this configuration.
                out[k + 1 :] = q
                break
        return out


# Per robot: the compiled kernel's chain and end-effector description (None: a joint it does not cover). Keyed by the
# robot object, weakly, as the Pinocchio Data above.
_COMPILED_ARMS: weakref.WeakKeyDictionary[Robot, tuple | None] = weakref.WeakKeyDictionary()


def _compiled_arm(robot: Robot) -> tuple | None:
    if robot in _COMPILED_ARMS:
        return _COMPILED_ARMS[robot]
    model = robot.model
    chain = compiled_chain(model)
    compiled = None
    if chain is not None:
        frame = model.frames[robot.ee_frame_id]
        ee_joint = int(frame.parentJoint)
        carries = set(model.supports[ee_joint])  # the joints from the root to the frame's joint
        joint_of_q = {int(model.joints[j].idx_q): j for j in range(1, model.njoints)}
        arm_q = np.array(robot.arm_indices, dtype=np.int64)
        arm_joint = np.array([joint_of_q[i] if joint_of_q[i] in carries else -1 for i in arm_q], dtype=np.int64)
        placement = np.array(frame.placement.homogeneous, dtype=np.float64)
        compiled = (chain, (ee_joint, placement, arm_q, arm_joint, np.array(robot.gripper_indices, dtype=np.int64)))
    _COMPILED_ARMS[robot] = compiled
    return compiled


_ACTION_SPACES: dict[str, type[ActionSpace]] = {
    "JointPosition": JointPosition,
    "JointDelta": JointDelta,
    "EEDelta": EEDelta,
}


def action_space_from_config(config: object) -> ActionSpace:
    """Rebuild an action space from :meth:`ActionSpace.to_config`'s dictionary."""
    if not isinstance(config, dict) or config.get("type") not in _ACTION_SPACES:
        raise InputError(f"action_space: expected a mapping with type in {sorted(_ACTION_SPACES)}, got {config!r}")
    fields = {k: v for k, v in config.items() if k != "type"}
    try:
        return _ACTION_SPACES[config["type"]](**fields)
    except TypeError as error:
        raise InputError(f"action_space: {error}") from None


def ee_deltas_from_waypoints(
    robot: Robot, space: EEDelta, q0: np.ndarray, waypoints: np.ndarray, gripper: np.ndarray
) -> np.ndarray:
    """EEDelta actions whose targets are the end-effector poses of ``waypoints`` (gripper commands kept)."""
    poses = [robot.frame_pose(q) for q in np.vstack([q0, waypoints])]
    actions = np.empty((len(waypoints), 7))
    for k in range(len(waypoints)):
        before, after = poses[k], poses[k + 1]
        actions[k, :3] = (after[:3, 3] - before[:3, 3]) / space.translation_scale
        actions[k, 3:6] = pin.log3(after[:3, :3] @ before[:3, :3].T) / space.rotation_scale
        actions[k, 6] = gripper[k]
    return actions


def ee_deltas_tracking(
    robot: Robot, space: EEDelta, state: State, waypoints: np.ndarray, gripper: np.ndarray
) -> np.ndarray:
    """EEDelta actions whose executed targets reach the end-effector poses of ``waypoints`` one by one.

    Unlike :func:`ee_deltas_from_waypoints`, each delta is taken from the pose that the action space's own IK
    reaches at the previous step, so an IK residual is corrected at the next step instead of carried along.
    """
    actions = np.empty((len(waypoints), 7))
    q, dq = state.q.copy(), None if state.dq is None else state.dq.copy()
    for k, target in enumerate(waypoints):
        actions[k] = ee_deltas_from_waypoints(robot, space, q, target[None], gripper[k : k + 1])[0]
        q_next = space.waypoints(actions[k : k + 1], q, robot, dq)[0]
        dq, q = (q_next - q) / space.dt, q_next
    return actions


def chunk_from_waypoints(
    action_space: ActionSpace,
    robot: Robot,
    q0: np.ndarray,
    waypoints: np.ndarray,
    template: np.ndarray,
    dq0: np.ndarray | None = None,
) -> np.ndarray:
    """Joint waypoints :math:`q_1, \\dots, q_K` as a chunk in ``action_space`` (the inverse of ``waypoints``).

    EEDelta chunks take their gripper commands from ``template`` (K, 7), the chunk being replaced; the arm's
    re-executed IK may differ from ``waypoints`` in the null space, so the result must be checked again. An action
    space with a state-dependent model (e.g. a controller's lag, which needs the start velocity ``dq0``) brings its
    own inverse as a method ``chunk_from_waypoints(robot, q0, waypoints, template, dq0)``.

    Raises:
        InputError: for an action space this function does not know.
    """
    own = getattr(action_space, "chunk_from_waypoints", None)
    if callable(own):
        return own(robot, q0, waypoints, template, dq0)
    if isinstance(action_space, JointPosition):
        return (waypoints - action_space.offset) / action_space.scale
    if isinstance(action_space, JointDelta):
        return np.diff(np.vstack([q0, waypoints]), axis=0) / action_space.scale
    if isinstance(action_space, EEDelta):
        return ee_deltas_from_waypoints(robot, action_space, q0, waypoints, template[:, 6])
    raise InputError(f"action_space: no mapping from waypoints back to {type(action_space).__name__}")
