"""The LIBERO robot and scene in safefilter's terms: joints in the Panda convention, scene boxes in the base frame.

The LIBERO Panda (robosuite ``MountedPanda``) is example-robot-data's Panda on a base at (−0.66, 0, 0.912) m in the
world, unrotated; its joints ``robot0_joint1..7`` are ``qpos[0:7]`` and its fingers ``qpos[7:9]``, the second one
with the opposite sign. safefilter's :class:`~safefilter.Robot` has its base at the origin, so the scene is
expressed in the robot's base frame:

.. math::

    {}^{b}T_{g} = ({}^{w}T_{b})^{-1} \\, {}^{w}T_{g}

for every collision geom g of the scene. Every LIBERO object, fixture and the table is a set of boxes (a bowl is 40,
a plate 10); the floor plane lies 0.912 m below the base, beyond the arm's reach under the table, and is left out.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safefilter.core import InputError
from safefilter.kinematic.scene import Scene

#: Bodies of the robot, its gripper and its pedestal: not part of the scene.
ROBOT_BODY_PREFIXES = ("robot0_", "gripper0_", "mount0_")
ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("gripper0_finger_joint1", "gripper0_finger_joint2")
BASE_BODY = "robot0_base"
_BOX, _PLANE = 6, 0  # mujoco.mjtGeom.mjGEOM_BOX, mjGEOM_PLANE


def _joint_ids(model: Any) -> list[int]:
    import mujoco

    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in (*ARM_JOINTS, *FINGER_JOINTS)]
    if min(ids) < 0:
        raise InputError("model: not a LIBERO Panda (robot0_joint1..7 and gripper0_finger_joint1/2 expected)")
    return ids


def _qpos_addresses(model: Any) -> np.ndarray:
    return np.asarray(model.jnt_qposadr[_joint_ids(model)], dtype=np.int64)


def robot_q(model: Any, data: Any) -> np.ndarray:
    """The 9 joint positions in safefilter's Panda convention [rad], [m]: arm, then both fingers positive."""
    q = np.array(data.qpos[_qpos_addresses(model)], dtype=np.float64)
    q[8] = -q[8]
    return q


def robot_dq(model: Any, data: Any) -> np.ndarray:
    """The 9 joint velocities in safefilter's Panda convention [rad/s], [m/s] (MuJoCo's ``qvel``)."""
    dq = np.array(data.qvel[np.asarray(model.jnt_dofadr[_joint_ids(model)], dtype=np.int64)], dtype=np.float64)
    dq[8] = -dq[8]
    return dq


def set_robot_q(model: Any, data: Any, q: np.ndarray) -> None:
    """Write safefilter-convention joints into MuJoCo's ``qpos`` (call ``mj_forward`` afterwards)."""
    q = np.asarray(q, dtype=np.float64).copy()
    q[8] = -q[8]
    data.qpos[_qpos_addresses(model)] = q


def base_transform(model: Any, data: Any) -> np.ndarray:
    """The world pose of the robot's base, 4 × 4 (after ``mj_forward`` or ``mj_kinematics``)."""
    import mujoco

    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BASE_BODY)
    if body < 0:
        raise InputError(f"model: no body {BASE_BODY!r}")
    transform = np.eye(4)
    transform[:3, :3] = np.asarray(data.xmat[body]).reshape(3, 3)
    transform[:3, 3] = data.xpos[body]
    return transform


class MujocoScene:
    """The scene boxes of a LIBERO MuJoCo model as a :class:`~safefilter.Scene`, in the robot's base frame.

    Build it once after a reset (the objects settled), then call :meth:`sync` after every simulator step: it moves
    the boxes whose geoms moved and never rebuilds the checker's collision model.

    Args:
        model: The ``mujoco.MjModel``.
        data: The ``mujoco.MjData``, with current kinematics.
        exclude_bodies: Objects left out of the scene (by the name of their ``<name>_main`` body tree): the object
            the task moves, which the gripper must touch.

    Raises:
        InputError: for a collision geom of a type other than box (or the floor plane).
    """

    def __init__(self, model: Any, data: Any, exclude_bodies: tuple[str, ...] = ()) -> None:
        import mujoco

        self.model = model
        self._base_inverse = np.linalg.inv(base_transform(model, data))
        self.scene = Scene()
        self.geom_ids: list[int] = []
        self.names: list[str] = []
        for g in range(model.ngeom):
            body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g])) or ""
            if body.startswith(ROBOT_BODY_PREFIXES) or not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue
            if any(body.startswith(f"{obj}_") for obj in exclude_bodies):
                continue
            kind = int(model.geom_type[g])
            if kind == _PLANE:
                continue
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"{body}:geom{g}"
            if kind != _BOX:
                raise InputError(f"model: scene geom {name!r} is of MuJoCo type {kind}, only boxes are read")
            self.scene.add_box(name, 2.0 * np.asarray(model.geom_size[g]), self._pose(data, g))
            self.geom_ids.append(g)
            self.names.append(name)
        self._poses = np.stack([self._pose(data, g) for g in self.geom_ids]) if self.geom_ids else np.zeros((0, 4, 4))

    def _pose(self, data: Any, g: int) -> np.ndarray:
        world = np.eye(4)
        world[:3, :3] = np.asarray(data.geom_xmat[g]).reshape(3, 3)
        world[:3, 3] = data.geom_xpos[g]
        return self._base_inverse @ world

    def sync(self, data: Any, tolerance_m: float = 1e-6) -> int:
        """Move the boxes that moved more than ``tolerance_m`` [m] (or the same in rotation); returns how many."""
        moved = 0
        for i, g in enumerate(self.geom_ids):
            pose = self._pose(data, g)
            if np.max(np.abs(pose - self._poses[i])) > tolerance_m:
                self.scene.set_pose(self.names[i], pose)
                self._poses[i] = pose
                moved += 1
        return moved
