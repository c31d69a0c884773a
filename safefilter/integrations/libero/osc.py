"""LIBERO's ``OSC_POSE`` actions as safefilter's :class:`~safefilter.EEDelta`, calibrated on what MuJoCo executes.

An OSC action of ±1 nominally asks for ±0.05 m of grip-site translation and ±0.5 rad of rotation per 20 Hz step,
but robosuite's operational-space controller (kp 150, kd 24.5) moves the arm only part of the way within the step
and lags behind. The filter's joint waypoints must follow the arm, not the nominal target: the calibrated action
space scales the deltas by the gains measured here,

.. math::

    s_t = 0.05\\,g_t, \\qquad s_r = 0.5\\,g_r, \\qquad
    g_t = \\frac{\\sum_k \\Delta p_k \\cdot 0.05\\,a^{p}_k}{\\sum_k \\|0.05\\,a^{p}_k\\|^2},

the least-squares ratio of the executed grip-site displacement :math:`\\Delta p_k` to the commanded one over random
chunks (:math:`g_r` likewise for the rotation vector). :func:`measure` then predicts each executed chunk's joint
waypoints from its first state with both action spaces and reports the error against MuJoCo.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from safefilter.core import check_int
from safefilter.kinematic.action_space import EEDelta, ee_deltas_from_waypoints
from safefilter.kinematic.robot import Robot

#: The OSC_POSE controller's output limits: an action of ±1 is ±0.05 m and ±0.5 rad per step.
OSC_TRANSLATION_M = 0.05
OSC_ROTATION_RAD = 0.5


def osc_action_space(translation_gain: float = 1.0, rotation_gain: float = 1.0) -> EEDelta:
    """LIBERO's 7-D OSC actions as an :class:`~safefilter.EEDelta` (gains 1: the nominal scale)."""
    return EEDelta(
        dt=0.05,
        translation_scale=OSC_TRANSLATION_M * translation_gain,
        rotation_scale=OSC_ROTATION_RAD * rotation_gain,
    )


@dataclass
class LaggedOscDelta(EEDelta):
    """OSC actions through a first-order lag: each step's end-effector motion keeps a share of the last one's.

    .. math::

        d_k = \\alpha\\, d_{k-1} + \\beta \\, S a_k, \\qquad S = \\mathrm{diag}(0.05\\,I_3, 0.5\\,I_3),

    per 6-D motion :math:`d` (translation [m], rotation vector [rad]) with :math:`\\alpha, \\beta` fitted for
    translation and rotation apart (:func:`measure`); :math:`d_{-1} = J(q_0)\\,\\dot q_0\\,\\Delta t` comes from the
    state's velocity. The waypoints then track :math:`d_k` as :class:`~safefilter.EEDelta` with unit scales.

    Attributes:
        lag: :math:`(\alpha_t, \alpha_r)`.
        gain: :math:`(\beta_t, \beta_r)`.
    """

    lag: tuple[float, float] = (0.0, 0.0)
    gain: tuple[float, float] = (1.0, 1.0)

    def _carried(self, robot: Robot, q0: np.ndarray, dq0: np.ndarray | None) -> np.ndarray:
        """:math:`d_{-1} = J(q_0)\\,\\dot q_0\\,\\Delta t`, the motion the arm carries into the chunk (zero at rest)."""
        if dq0 is None:
            return np.zeros(6)
        model, data = robot.model, self._robot_data(robot)
        pin.framesForwardKinematics(model, data, q0)
        jacobian = pin.computeFrameJacobian(model, data, q0, robot.ee_frame_id, pin.LOCAL_WORLD_ALIGNED)
        return jacobian[:, robot.arm_indices] @ dq0[robot.arm_indices] * self.dt

    def _coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """Per 6-D component: :math:`\\alpha`, and :math:`\\beta S`."""
        alpha = np.repeat(np.asarray(self.lag, dtype=np.float64), 3)
        gain = np.repeat(np.asarray(self.gain, dtype=np.float64), 3) * np.repeat(
            [OSC_TRANSLATION_M, OSC_ROTATION_RAD], 3
        )
        return alpha, gain

    def waypoints(self, chunk: np.ndarray, q0: np.ndarray, robot: Robot, dq0: np.ndarray | None = None) -> np.ndarray:
        # The controller clips its input to [-1, 1] (robosuite's OSC input range): so does the model.
        effective = np.clip(np.array(chunk, dtype=np.float64), -1.0, 1.0)
        alpha, gain = self._coefficients()
        motion = self._carried(robot, q0, dq0)
        for k in range(len(effective)):
            motion = alpha * motion + gain * effective[k, :6]
            effective[k, :6] = motion
        return super().waypoints(effective, q0, robot, dq0)

    def chunk_from_waypoints(
        self, robot: Robot, q0: np.ndarray, waypoints: np.ndarray, template: np.ndarray, dq0: np.ndarray | None = None
    ) -> np.ndarray:
        """The OSC actions whose lagged motion reaches ``waypoints``' end-effector poses (the lag inverted):

        .. math::

            a_k = \\frac{d_k - \\alpha\\, d_{k-1}}{\\beta S}

        with :math:`d_k` the end-effector motion between consecutive waypoints. Gripper commands come from
        ``template``. An action beyond ±1 is clipped by the controller, so the result must be checked again.
        """
        unit = EEDelta(dt=self.dt, damping=self.damping, ik_iterations=self.ik_iterations)
        motions = ee_deltas_from_waypoints(robot, unit, q0, waypoints, template[:, 6])
        alpha, gain = self._coefficients()
        previous = self._carried(robot, q0, dq0)
        chunk = motions.copy()
        for k in range(len(chunk)):
            chunk[k, :6] = (motions[k, :6] - alpha * previous) / gain
            previous = motions[k, :6]
        return chunk


#: The lag model fitted by ``safefilter libero-calibrate --chunks 200`` on LIBERO-Spatial task 0 (docs/libero.md):
#: :math:`(\alpha_t, \alpha_r)` and :math:`(\beta_t, \beta_r)`.
CALIBRATED_LAG = (0.585, 0.552)
CALIBRATED_LAG_GAIN = (0.111, 0.108)


def calibrated_osc_delta() -> LaggedOscDelta:
    """The OSC actions as the checker predicts them: :class:`LaggedOscDelta` with the calibrated lag and gains."""
    return LaggedOscDelta(dt=0.05, lag=CALIBRATED_LAG, gain=CALIBRATED_LAG_GAIN)


@dataclass
class OscCalibration:
    """What :func:`measure` found. Errors: mean and max over chunks, at the chunk's last waypoint."""

    chunks: int
    translation_gain: float
    rotation_gain: float
    lag: tuple[float, float]
    lag_gain: tuple[float, float]
    nominal_ee_error_mm: tuple[float, float]
    calibrated_ee_error_mm: tuple[float, float]
    lagged_ee_error_mm: tuple[float, float]
    nominal_joint_error_rad: tuple[float, float]
    calibrated_joint_error_rad: tuple[float, float]
    lagged_joint_error_rad: tuple[float, float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _random_chunk(rng: np.random.Generator, K: int) -> np.ndarray:
    """A policy-like chunk: a constant direction plus per-step noise, gripper open."""
    chunk = np.zeros((K, 7))
    chunk[:, :3] = np.clip(rng.normal(0.0, 0.4, 3) + rng.normal(0.0, 0.1, (K, 3)), -1.0, 1.0)
    chunk[:, 3:6] = np.clip(rng.normal(0.0, 0.15, 3) + rng.normal(0.0, 0.05, (K, 3)), -1.0, 1.0)
    chunk[:, 6] = -1.0
    return chunk


def _rollout(
    env: Any, robot: Robot, chunks: list[np.ndarray], reset: Callable[[], Any] | None, reset_every: int
) -> tuple[list[np.ndarray], list[bool]]:
    """Execute the chunks, resetting every ``reset_every`` (so the arm stays in the task's workspace).

    Returns:
        The executed joints q_0..q_K of each chunk, and whether each chunk starts at rest (first, or after a reset).
    """
    from safefilter.integrations.libero.scene import robot_q
    from safefilter.integrations.libero.suite import mujoco_handles

    model, data = mujoco_handles(env)
    paths, fresh = [], []
    for i, chunk in enumerate(chunks):
        if reset is not None and i > 0 and i % reset_every == 0:
            reset()
        fresh.append(i == 0 or (reset is not None and i % reset_every == 0))
        path = [robot_q(model, data)]
        for action in chunk:
            env.step(action)
            path.append(robot_q(model, data))
        paths.append(np.stack(path))
    return paths, fresh


def _motions(robot: Robot, paths: list[np.ndarray]) -> np.ndarray:
    """The executed 6-D grip-site motion of every step of the consecutive paths, (steps, 6)."""
    out = []
    for path in paths:
        for before, after in itertools.pairwise(path):
            a, b = robot.frame_pose(before), robot.frame_pose(after)
            out.append(np.concatenate([b[:3, 3] - a[:3, 3], pin.log3(b[:3, :3] @ a[:3, :3].T)]))
    return np.array(out)


def _commands(chunks: list[np.ndarray]) -> np.ndarray:
    """The nominal 6-D motion S a_k of every step, (steps, 6) [m], [rad]."""
    return np.concatenate(chunks)[:, :6] * np.repeat([OSC_TRANSLATION_M, OSC_ROTATION_RAD], 3)


def _gains(motions: np.ndarray, commands: np.ndarray) -> tuple[float, float]:
    """Least-squares ratio of executed to commanded motion, for translation and rotation apart."""
    t, r = slice(0, 3), slice(3, 6)
    ratio = [float(np.sum(motions[:, a] * commands[:, a]) / max(np.sum(commands[:, a] ** 2), 1e-12)) for a in (t, r)]
    return ratio[0], ratio[1]


def _lag_fit(motions: np.ndarray, commands: np.ndarray, fresh: list[bool], K: int) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares (α, β) of d_k = α d_{k-1} + β S a_k, for translation and rotation apart."""
    previous = np.vstack([np.zeros((1, 6)), motions[:-1]])
    for i, at_rest in enumerate(fresh):
        if at_rest:  # the step before a chunk that starts at rest moved nothing
            previous[i * K] = 0.0
    lag, gain = np.zeros(2), np.zeros(2)
    for part, axes in enumerate((slice(0, 3), slice(3, 6))):
        design = np.stack([previous[:, axes].ravel(), commands[:, axes].ravel()], axis=1)
        (lag[part], gain[part]), *_ = np.linalg.lstsq(design, motions[:, axes].ravel(), rcond=None)
    return lag, gain


def _errors(
    robot: Robot, space: EEDelta, chunks: list[np.ndarray], paths: list[np.ndarray], velocities: list[np.ndarray]
) -> tuple[tuple[float, float], tuple[float, float]]:
    ee, joints = [], []
    for chunk, path, dq0 in zip(chunks, paths, velocities):
        predicted = space.waypoints(space.validate(chunk, robot), path[0], robot, dq0)
        ee.append(1e3 * np.linalg.norm(robot.frame_pose(predicted[-1])[:3, 3] - robot.frame_pose(path[-1])[:3, 3]))
        joints.append(float(np.max(np.abs(predicted[-1, :7] - path[-1, :7]))))
    return (float(np.mean(ee)), float(np.max(ee))), (float(np.mean(joints)), float(np.max(joints)))


def measure(
    env: Any,
    robot: Robot,
    chunks: int = 40,
    K: int = 5,
    seed: int = 0,
    reset: Callable[[], Any] | None = None,
    reset_every: int = 10,
) -> OscCalibration:
    """Fit the OSC gains on random chunks from the env's current state, then measure the action spaces.

    Half of the chunks fit the gains, the other half measure the errors (each chunk predicted from its executed
    first state, open loop over its K steps). ``reset()`` (e.g. back to the task's init state) runs every
    ``reset_every`` chunks, so that the random walk stays where the task's motions are. The env is stepped; reset
    it afterwards.
    """
    check_int(chunks, "chunks", 2)
    rng = np.random.default_rng(seed)
    drawn = [_random_chunk(rng, check_int(K, "K", 1)) for _ in range(chunks)]
    paths, fresh = _rollout(env, robot, drawn, reset, check_int(reset_every, "reset_every", 1))
    half = chunks // 2
    motions, commands = _motions(robot, paths[:half]), _commands(drawn[:half])
    g_t, g_r = _gains(motions, commands)
    lag, gain = _lag_fit(motions, commands, fresh[:half], K)
    lagged_space = LaggedOscDelta(dt=0.05, lag=(float(lag[0]), float(lag[1])), gain=(float(gain[0]), float(gain[1])))
    # The velocity at each chunk's start: its last step, as State.dq = (q_t - q_{t-1}) / dt (zero after a reset).
    velocities = [
        np.zeros(robot.nq) if fresh[i] else (paths[i - 1][-1] - paths[i - 1][-2]) / 0.05 for i in range(half, chunks)
    ]
    rest = (drawn[half:], paths[half:], velocities)
    at_rest = [np.zeros_like(v) for v in velocities]  # the constant-scale models ignore the arm's motion
    nominal = _errors(robot, osc_action_space(), drawn[half:], paths[half:], at_rest)
    calibrated = _errors(robot, osc_action_space(g_t, g_r), drawn[half:], paths[half:], at_rest)
    lagged = _errors(robot, lagged_space, *rest)
    return OscCalibration(
        chunks=chunks - half,
        translation_gain=g_t,
        rotation_gain=g_r,
        lag=(float(lag[0]), float(lag[1])),
        lag_gain=(float(gain[0]), float(gain[1])),
        nominal_ee_error_mm=nominal[0],
        calibrated_ee_error_mm=calibrated[0],
        lagged_ee_error_mm=lagged[0],
        nominal_joint_error_rad=nominal[1],
        calibrated_joint_error_rad=calibrated[1],
        lagged_joint_error_rad=lagged[1],
    )


def policy_chunk_errors(episodes: Iterable[Any], robot: Robot, K: int = 5) -> dict[str, dict[str, float]]:
    """The prediction error of each action-space model on the chunks a policy executed in recorded episodes.

    Each executed chunk :math:`a_t..a_{t+K-1}` (t = 0, K, 2K, ...) is predicted from the measured state at t, as the
    filter does in the loop (``joint_pos`` and ``joint_vel`` of the rollout file), and compared at its last
    waypoint with the recorded joints at t + K.

    Returns:
        Model name -> ``chunks`` and the grip-site error's ``mean_mm``, ``p50_mm``, ``p95_mm``, ``max_mm``, and the
        largest joint error's ``mean_rad``: for the nominal scale, and for the calibrated lag model.
    """
    models: dict[str, EEDelta] = {"nominal": osc_action_space(), "lagged": calibrated_osc_delta()}
    errors: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in models}
    for episode in episodes:
        q, dq = episode.obs["joint_pos"], episode.obs["joint_vel"]
        for t in range(0, episode.length - K + 1, K):
            chunk = episode.actions[t : t + K]
            end = robot.frame_pose(q[t + K])[:3, 3]
            for name, space in models.items():
                predicted = space.waypoints(space.validate(chunk, robot), q[t], robot, dq[t])[-1]
                errors[name][0].append(1e3 * float(np.linalg.norm(robot.frame_pose(predicted)[:3, 3] - end)))
                errors[name][1].append(float(np.max(np.abs(predicted[:7] - q[t + K][:7]))))
    report = {}
    for name, (ee, joints) in errors.items():
        ee_mm = np.asarray(ee)
        report[name] = {
            "chunks": len(ee),
            "mean_mm": float(np.mean(ee_mm)) if len(ee) else float("nan"),
            "p50_mm": float(np.percentile(ee_mm, 50)) if len(ee) else float("nan"),
            "p95_mm": float(np.percentile(ee_mm, 95)) if len(ee) else float("nan"),
            "max_mm": float(np.max(ee_mm)) if len(ee) else float("nan"),
            "mean_rad": float(np.mean(joints)) if len(joints) else float("nan"),
        }
    return report
