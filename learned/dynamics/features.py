"""Inputs and targets of the learned dynamics model: the state features φ and the residual Δ.

From x_t (``joint_pos`` (nq,), ``ee_pose`` (7,), ``object_poses`` (7 S,), ``goal`` (3,), poses as xyz [m] +
quaternion xyzw) and a chunk a_t..a_{t+K-1} (K, 7), the model predicts the residual Δ that takes x_t to x_{t+K}:

.. math::

    q_{t+K} = q_t + \\Delta_q, \\quad p_{t+K} = p_t + \\Delta_p, \\quad
    R_{t+K} = \\exp([\\Delta_\\omega]_\\times) \\, R_t

for the joints q, every position p and every orientation R (end effector and each object slot). Rotations are
residuals as a world-frame rotation vector Δ_ω, so a predicted quaternion is a unit quaternion by construction (it
is renormalised anyway and its sign is kept on the side of the input's, so a chained rollout stays continuous).
The inputs φ describe orientations by the first two columns of the rotation matrix (continuous, free of the q/−q
ambiguity), and carry each object's position relative to the end effector (what grasping and pushing depend on).
Object slots whose quaternion is zero are padding (the rollout files carry up to four tracked objects): they are
neither learned nor changed. The goal is constant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

#: The chunk's action width (EEDelta: xyz, rotation vector, gripper).
ACTION_DIM = 7
#: A slot whose quaternion norm is below this is padding (padded slots are all zeros).
_VALID_QUAT_NORM = 0.5


def valid_quaternions(quat: np.ndarray) -> np.ndarray:
    """Which rows of ``quat`` (..., 4) are real (non-padding) quaternions."""
    return np.linalg.norm(quat, axis=-1) > _VALID_QUAT_NORM


def _rotation_6d(quat: np.ndarray) -> np.ndarray:
    """First two columns of the rotation matrices of unit quaternions (n, 4) xyzw, flattened to (n, 6)."""
    if len(quat) == 0:
        return np.zeros((0, 6))
    return Rotation.from_quat(quat).as_matrix()[:, :, :2].reshape(len(quat), 6)


def _rotation_delta(quat_from: np.ndarray, quat_to: np.ndarray) -> np.ndarray:
    """World-frame rotation vectors ω (n, 3) [rad] with R_to = exp([ω]×) R_from (the shortest such rotation)."""
    if len(quat_from) == 0:
        return np.zeros((0, 3))
    return (Rotation.from_quat(quat_to) * Rotation.from_quat(quat_from).inv()).as_rotvec()


def _apply_rotation(quat: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions exp([ω]×) R (n, 4) xyzw, on the same side of the sphere as the input ``quat``."""
    if len(quat) == 0:
        return np.zeros((0, 4))
    out = (Rotation.from_rotvec(rotvec) * Rotation.from_quat(quat)).as_quat()
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    # q and -q are the same rotation: keep the sign of the input so that chained predictions do not flip.
    flip = np.sum(out * quat, axis=1) < 0.0
    out[flip] *= -1.0
    return out


@dataclass(frozen=True)
class DynamicsConfig:
    """Shapes and architecture of a :class:`LearnedDynamics`.

    Attributes:
        nq: Joint count of ``joint_pos``.
        n_slots: Object slots S of ``object_poses`` (7 S values: xyz [m] + quaternion xyzw each).
        K: Chunk length.
        hidden: Width of each hidden layer.
        layers: Number of hidden layers.
    """

    nq: int = 9
    n_slots: int = 4
    K: int = 5
    hidden: int = 256
    layers: int = 3

    @property
    def feature_dim(self) -> int:
        # joints, ee xyz + 6D rotation, per slot xyz + 6D + xyz relative to the ee + valid flag, goal, goal - ee, chunk.
        return self.nq + 9 + 13 * self.n_slots + 6 + self.K * ACTION_DIM

    @property
    def target_dim(self) -> int:
        # Δ joints, Δ ee xyz, ee rotation vector, per slot Δ xyz, then per slot rotation vector.
        return self.nq + 6 + 6 * self.n_slots

    def slices(self) -> dict[str, slice]:
        """Where each part of the target vector lies."""
        nq, s = self.nq, self.n_slots
        return {
            "joint": slice(0, nq),
            "ee_pos": slice(nq, nq + 3),
            "ee_rot": slice(nq + 3, nq + 6),
            "slot_pos": slice(nq + 6, nq + 6 + 3 * s),
            "slot_rot": slice(nq + 6 + 3 * s, nq + 6 + 6 * s),
        }


def input_features(
    config: DynamicsConfig,
    joint_pos: np.ndarray,
    ee_pose: np.ndarray,
    object_poses: np.ndarray,
    goal: np.ndarray,
    chunks: np.ndarray,
) -> np.ndarray:
    """The model's input φ (n, feature_dim) for a batch of states and chunks (n, K, 7)."""
    n = len(joint_pos)
    ee_pos = ee_pose[:, :3]
    slots = object_poses.reshape(n, config.n_slots, 7)
    valid = valid_quaternions(slots[..., 3:])
    slot_rot = np.zeros((n, config.n_slots, 6))
    slot_rot[valid] = _rotation_6d(slots[valid][:, 3:])
    relative = (slots[..., :3] - ee_pos[:, None, :]) * valid[..., None]
    return np.concatenate(
        [
            joint_pos,
            ee_pos,
            _rotation_6d(ee_pose[:, 3:]),
            slots[..., :3].reshape(n, -1),
            slot_rot.reshape(n, -1),
            relative.reshape(n, -1),
            valid.astype(np.float64),
            goal,
            goal - ee_pos,
            chunks.reshape(n, -1),
        ],
        axis=1,
    )


def residual_targets(
    config: DynamicsConfig,
    joint_pos: np.ndarray,
    ee_pose: np.ndarray,
    object_poses: np.ndarray,
    next_joint_pos: np.ndarray,
    next_ee_pose: np.ndarray,
    next_object_poses: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Residual targets Δ (n, target_dim) and their mask (1 where learned; padded object slots are 0)."""
    n, s = len(joint_pos), config.n_slots
    cut = config.slices()
    target = np.zeros((n, config.target_dim))
    mask = np.ones((n, config.target_dim))
    target[:, cut["joint"]] = next_joint_pos - joint_pos
    target[:, cut["ee_pos"]] = next_ee_pose[:, :3] - ee_pose[:, :3]
    target[:, cut["ee_rot"]] = _rotation_delta(ee_pose[:, 3:], next_ee_pose[:, 3:])
    slots, next_slots = object_poses.reshape(n, s, 7), next_object_poses.reshape(n, s, 7)
    valid = valid_quaternions(slots[..., 3:]) & valid_quaternions(next_slots[..., 3:])
    slot_pos = np.where(valid[..., None], next_slots[..., :3] - slots[..., :3], 0.0)
    slot_rot = np.zeros((n, s, 3))
    slot_rot[valid] = _rotation_delta(slots[valid][:, 3:], next_slots[valid][:, 3:])
    target[:, cut["slot_pos"]] = slot_pos.reshape(n, -1)
    target[:, cut["slot_rot"]] = slot_rot.reshape(n, -1)
    slot_mask = np.repeat(valid.astype(np.float64), 3, axis=1)
    mask[:, cut["slot_pos"]] = slot_mask
    mask[:, cut["slot_rot"]] = slot_mask
    return target, mask


def apply_residual(
    config: DynamicsConfig, joint_pos: np.ndarray, ee_pose: np.ndarray, object_poses: np.ndarray, delta: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x_{t+K} = x_t ⊕ Δ: add positions, compose rotations; padded object slots stay as they are."""
    n, s = len(joint_pos), config.n_slots
    cut = config.slices()
    next_joint = joint_pos + delta[:, cut["joint"]]
    next_ee = np.concatenate(
        [ee_pose[:, :3] + delta[:, cut["ee_pos"]], _apply_rotation(ee_pose[:, 3:], delta[:, cut["ee_rot"]])], axis=1
    )
    slots = object_poses.reshape(n, s, 7).copy()
    valid = valid_quaternions(slots[..., 3:])
    slot_pos = delta[:, cut["slot_pos"]].reshape(n, s, 3)
    slot_rot = delta[:, cut["slot_rot"]].reshape(n, s, 3)
    slots[..., :3] += slot_pos * valid[..., None]
    slots[valid, 3:] = _apply_rotation(slots[valid][:, 3:], slot_rot[valid])
    return next_joint, next_ee, slots.reshape(n, 7 * s)
