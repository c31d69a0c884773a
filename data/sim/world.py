r"""The PyBullet world the tasks share: a fixed Panda on a table, box/cylinder props, a camera, a magnetic grasp.

The robot is the example-robot-data Panda the kinematic layer loads, and its low-level controller is that layer's
own :class:`~safefilter.EEDelta` model: each 7-D action becomes one joint target, which PyBullet's position
controller tracks for one control period. So the checker predicts exactly what the simulator is commanded.

Limits (``World(limits=...)``, docs/architecture.md "Limits in the simulator"): the 20 Hz targets are executed
as a joint-position controller with linear interpolation between targets would, at
:math:`v_k = (q_{k+1} - q_k) / \Delta t`, each velocity change blended over the robot model's
:attr:`~safefilter.Robot.acceleration_blend_s` :math:`T_b`, :math:`a_k = (v_k - v_{k-1}) / T_b`. Against the robot
model's own limits (the ones the kinematic checker reads):

- ``reflex`` (default): a target whose velocity or acceleration exceeds a limit is refused, as libfranka refuses
  it (``joint_velocity_violation``, ``joint_motion_generator_acceleration_discontinuity``): the arm stops where it
  is and the episode ends with the failure ``limit_reflex``;
- ``clamp``: the velocity change and then the velocity saturate at their limits, per joint, as a controller with
  an internal rate limiter does (libfranka's ``limitRate``); the arm then lags the commanded path;
- ``ideal``: every target is tracked, whatever its velocity (PyBullet's stiff position motors can).

Grasping is *magnetic*: closing the gripper with the object between the fingers fixes the object to the hand with a
constraint, and opening releases it. Friction grasps with the Panda's finger boxes are fragile in PyBullet; the
simplification keeps the tasks about where the arm goes, which is what the safety labels are about.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field

import numpy as np
import pybullet

from safefilter.core import InputError
from safefilter.kinematic.action_space import EEDelta
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene, matrix_to_quat_xyzw, quat_xyzw_to_matrix

#: Physics rate [Hz] and control rate [Hz]: 12 physics steps per control period.
PHYSICS_HZ = 240
CONTROL_HZ = 20
TABLE_TOP_Z = 0.0
#: A grasp engages when the object centre is this close to the TCP [m].
GRASP_RADIUS_M = 0.03
#: The checker sees a grasped object shrunk by this much on every side [m].
GRASP_INSET_M = 0.002
#: Blend time :math:`T_b` of one velocity change in the controller model [s] (docs/architecture.md).
BLEND_S = 0.3
#: What the simulated controller does with a target beyond the limits (module docstring).
LIMIT_MODES = ("reflex", "clamp", "ideal")
#: Relative slack of the reflex test: a target exactly on a limit (as a retimed chunk's) is executed.
_REFLEX_TOLERANCE = 1e-6
#: Joint motor force limits of the position controller: the seven arm joints [N·m], then the two fingers [N].
MOTOR_FORCES = [300.0] * 7 + [100.0] * 2


@dataclass
class Prop:
    """A rigid object of the world.

    Attributes:
        name: Unique name; the checker's scene uses it too.
        shape: ``box`` or ``cylinder``.
        size: Box full extents (3,) or (radius, length) [m].
        body: PyBullet body id.
        movable: Dynamic (graspable, pushable) rather than fixed.
        obstacle: Part of the checker's collision scene (the manipulated object is not, unless grasped).
        visual_only: No collision shape (targets, goal patches).
        graspable: The magnetic grasp may take it.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    body: int
    movable: bool
    obstacle: bool
    visual_only: bool = False
    graspable: bool = False


@dataclass
class Snapshot:
    """A saved world: PyBullet's state plus what PyBullet does not save (the grasp)."""

    state_id: int
    grasped: str | None
    grasp_offset: np.ndarray | None
    finger_velocity: np.ndarray
    velocity: np.ndarray
    extras: dict[str, object] = field(default_factory=dict)


class World:
    """A Panda on a table in a private PyBullet DIRECT client.

    Args:
        image_size: Side of the square camera image [px].
        render_images: Render the camera on request; off, images are zeros (much faster).
        limits: ``reflex``, ``clamp`` or ``ideal``: what the controller does with a target beyond the robot
            model's velocity or acceleration limits (module docstring).
        blend_s: The controller's blend time :math:`T_b` [s], written into the robot model (so the checker reads
            the same value).

    Attributes:
        reflex: After a refused target, why (joint, quantity, value and limit); else None.
    """

    def __init__(
        self, image_size: int = 64, render_images: bool = True, limits: str = "reflex", blend_s: float = BLEND_S
    ) -> None:
        if limits not in LIMIT_MODES:
            raise InputError(f"limits: expected one of {list(LIMIT_MODES)}, got {limits!r}")
        self.limits = limits
        # One robot model for the simulator and the checker: the datasheet velocity and acceleration limits, and
        # the controller's blend time T_b.
        self.robot = Robot.from_preset("panda", acceleration_blend_s=blend_s)
        self.action_space = EEDelta(dt=1.0 / CONTROL_HZ, ik_iterations=2)
        self.image_size = int(image_size)
        self.render_images = bool(render_images)
        self.client = pybullet.connect(pybullet.DIRECT)
        cid = self.client
        pybullet.setGravity(0, 0, -9.81, physicsClientId=cid)
        pybullet.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=cid)
        with tempfile.TemporaryDirectory(prefix="safefilter_world_") as folder:
            urdf = self.robot.urdf_with_absolute_paths(folder)
            self.robot_body = pybullet.loadURDF(
                str(urdf), (0, 0, 0), (0, 0, 0, 1), useFixedBase=True, physicsClientId=cid
            )
        names = {}
        for j in range(pybullet.getNumJoints(self.robot_body, physicsClientId=cid)):
            info = pybullet.getJointInfo(self.robot_body, j, physicsClientId=cid)
            names[info[1].decode()] = j
            if info[12].decode() == "panda_hand_tcp":
                self.tcp_link = j
        self.joint_ids = [names[n] for n in self.robot.joint_names]
        self.table = self._box(
            "table", (1.6, 1.6, 0.05), (0.3, 0.0, TABLE_TOP_Z - 0.025), movable=False, rgba=(0.6, 0.5, 0.4, 1)
        )
        self.props: dict[str, Prop] = {}
        self.grasped: str | None = None
        self._constraint: int | None = None
        self._grasp_offset: np.ndarray | None = None
        self.finger_velocity = np.zeros(2)
        self.q = self.robot.home.copy()
        #: The commanded joint velocity of the last control period [rad/s] or [m/s] (the controller's v_{k-1}).
        self.velocity = np.zeros(self.robot.nq)
        self.reflex: dict[str, object] | None = None
        self._snapshots: list[int] = []

    # ------------------------------------------------------------------------------------------- building
    def _box(
        self,
        name: str,
        size: tuple[float, float, float],
        xyz: tuple[float, float, float],
        movable: bool,
        rgba: tuple[float, ...] = (0.8, 0.2, 0.2, 1),
        mass: float = 0.1,
        visual_only: bool = False,
    ) -> int:
        cid = self.client
        half = [s / 2 for s in size]
        collision = (
            -1
            if visual_only
            else pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        )
        visual = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
        return pybullet.createMultiBody(
            mass if movable else 0.0, collision, visual, xyz, (0, 0, 0, 1), physicsClientId=cid
        )

    def add_box(
        self,
        name: str,
        size: tuple[float, float, float],
        xyz: tuple[float, float, float],
        *,
        movable: bool = False,
        obstacle: bool = True,
        rgba: tuple[float, ...] = (0.8, 0.2, 0.2, 1),
        visual_only: bool = False,
        graspable: bool = False,
    ) -> Prop:
        body = self._box(name, size, xyz, movable, rgba, visual_only=visual_only)
        if movable:
            pybullet.changeDynamics(body, -1, lateralFriction=0.8, physicsClientId=self.client)
        prop = Prop(name, "box", tuple(size), body, movable, obstacle and not visual_only, visual_only, graspable)
        self.props[name] = prop
        return prop

    def clear_props(self) -> None:
        self.release()
        for prop in self.props.values():
            pybullet.removeBody(prop.body, physicsClientId=self.client)
        self.props.clear()

    def checker_scene(self) -> Scene:
        """The kinematic checker's scene: table, obstacles, and each movable prop parked on the hand until grasped."""
        scene = Scene().add_box("table", (1.6, 1.6, 0.05), ((0.3, 0.0, TABLE_TOP_Z - 0.025), (0, 0, 0, 1)))
        for prop in self.props.values():
            if prop.visual_only:
                continue
            if prop.obstacle:
                scene.add_box(prop.name, prop.size, (self.pose(prop.name)[:3, 3], (0, 0, 0, 1)))
            elif prop.movable:
                # Attached from the start, parked far from the hand: grasping then only moves it (no rebuild).
                # A 2 mm inset keeps its resting contact with the table at grasp and release from counting.
                scene.add_box(prop.name, tuple(s - 2 * GRASP_INSET_M for s in prop.size), np.eye(4))
                scene.attach(prop.name, "panda_hand_tcp", parked_pose(), touch_links=self.robot.touch_links)
        return scene

    # ------------------------------------------------------------------------------------------- state
    def reset_robot(self, q: np.ndarray) -> None:
        self.q = np.asarray(q, dtype=np.float64).copy()
        for joint, value in zip(self.joint_ids, self.q):
            pybullet.resetJointState(self.robot_body, joint, value, 0.0, physicsClientId=self.client)
        self._drive(self.q)
        self.finger_velocity = np.zeros(2)
        self.velocity = np.zeros(self.robot.nq)
        self.reflex = None

    def _drive(self, targets: np.ndarray) -> None:
        """Joint position targets for PyBullet's controller (arm 300 N·m, fingers 100 N)."""
        pybullet.setJointMotorControlArray(
            self.robot_body,
            self.joint_ids,
            pybullet.POSITION_CONTROL,
            targetPositions=targets,
            forces=MOTOR_FORCES,
            physicsClientId=self.client,
        )

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        states = pybullet.getJointStates(self.robot_body, self.joint_ids, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def pose(self, name: str) -> np.ndarray:
        xyz, quat = pybullet.getBasePositionAndOrientation(self.props[name].body, physicsClientId=self.client)
        pose = np.eye(4)
        pose[:3, :3] = quat_xyzw_to_matrix(quat)
        pose[:3, 3] = xyz
        return pose

    def tcp_pose(self) -> np.ndarray:
        """The TCP's world pose at the commanded joints (the frame the grasp and the checker share)."""
        return self.robot.frame_pose(self.q)

    # ------------------------------------------------------------------------------------------- control
    def command(self, action: np.ndarray) -> np.ndarray:
        """Joint target q_{t+1} of one EEDelta action from the commanded joints q_t (the controller model).

        The chain of targets is the model's own (as the checker predicts it); PyBullet's position controller tracks
        it at 240 Hz, so the measured joints follow within a fraction of a millimetre at the hand.
        """
        return self.action_space.waypoints(action[None], self.q, self.robot, self._dq_commanded())[0]

    def _dq_commanded(self) -> np.ndarray:
        dq = np.zeros(self.robot.nq)
        dq[self.robot.gripper_indices] = self.finger_velocity
        return dq

    def step(self, action: np.ndarray) -> np.ndarray:
        """Apply one action for one control period; returns the commanded joint target.

        Under ``limits="reflex"`` a target beyond the limits is not executed: :attr:`reflex` says why, the arm
        stays where it is, and the caller ends the episode.
        """
        target = self.command(action)
        # PyBullet clamps targets to the joint limits, as a real controller would; the checker flags the overshoot.
        executed = np.clip(target, self.robot.position_lower, self.robot.position_upper)
        if self.limits != "ideal":
            executed, self.reflex = self._apply_limits(executed)
            if self.reflex is not None:
                executed = self.q.copy()
        velocity = (executed - self.q) * CONTROL_HZ
        self.finger_velocity = velocity[self.robot.gripper_indices]
        self._drive(executed)
        for _ in range(PHYSICS_HZ // CONTROL_HZ):
            pybullet.stepSimulation(physicsClientId=self.client)
        self.q, self.velocity = executed, velocity
        self._update_grasp(float(action[6]))
        return target

    def _apply_limits(self, target: np.ndarray) -> tuple[np.ndarray, dict[str, object] | None]:
        """The controller model on one target: (target to execute, reflex or None)."""
        robot, dt = self.robot, 1.0 / CONTROL_HZ
        v_max, blend = robot.velocity_limit, max(robot.acceleration_blend_s or dt, dt)
        velocity = (target - self.q) / dt
        change = velocity - self.velocity
        if self.limits == "clamp":
            dv_max = robot.acceleration_limit * blend  # the largest velocity change per target
            velocity = np.clip(self.velocity + np.clip(change, -dv_max, dv_max), -v_max, v_max)
            return self.q + velocity * dt, None
        for name, value, limit, unit in (
            ("velocity", np.abs(velocity), v_max, "rad/s"),
            ("acceleration", np.abs(change) / blend, robot.acceleration_limit, "rad/s^2"),
        ):
            ratio = value / limit
            worst = int(np.argmax(ratio))
            if ratio[worst] > 1.0 + _REFLEX_TOLERANCE:
                reflex = {"joint": robot.joint_names[worst], "quantity": name, "value": float(value[worst])}
                return target, {**reflex, "limit": float(limit[worst]), "unit": unit}
        return target, None

    def _update_grasp(self, gripper: float) -> None:
        tcp = self.tcp_pose()
        if self.grasped is None and gripper > 0.0:
            for prop in self.props.values():
                if prop.graspable and np.linalg.norm(self.pose(prop.name)[:3, 3] - tcp[:3, 3]) < GRASP_RADIUS_M:
                    self._attach(prop.name, np.linalg.inv(tcp) @ self.pose(prop.name))
                    break
        elif self.grasped is not None and gripper <= 0.0:
            self.release()

    def _attach(self, name: str, offset: np.ndarray) -> None:
        prop = self.props[name]
        self._constraint = pybullet.createConstraint(
            self.robot_body,
            self.tcp_link,
            prop.body,
            -1,
            pybullet.JOINT_FIXED,
            (0, 0, 0),
            offset[:3, 3].tolist(),
            (0, 0, 0),
            matrix_to_quat_xyzw(offset[:3, :3]).tolist(),
            (0, 0, 0, 1),
            physicsClientId=self.client,
        )
        pybullet.changeConstraint(self._constraint, maxForce=200.0, physicsClientId=self.client)
        self.grasped, self._grasp_offset = name, offset

    def release(self) -> None:
        if self._constraint is not None:
            pybullet.removeConstraint(self._constraint, physicsClientId=self.client)
        self._constraint, self.grasped, self._grasp_offset = None, None, None

    def grasp_offset(self) -> np.ndarray | None:
        """Pose of the grasped object in the TCP frame, or None."""
        return None if self._grasp_offset is None else self._grasp_offset.copy()

    # ------------------------------------------------------------------------------------------- branches
    def snapshot(self, **extras: object) -> Snapshot:
        state_id = pybullet.saveState(physicsClientId=self.client)
        self._snapshots.append(state_id)
        return Snapshot(
            state_id, self.grasped, self.grasp_offset(), self.finger_velocity.copy(), self.velocity.copy(), dict(extras)
        )

    def restore(self, snapshot: Snapshot, q: np.ndarray) -> None:
        self.release()
        pybullet.restoreState(snapshot.state_id, physicsClientId=self.client)
        self.q = q.copy()
        self.finger_velocity = snapshot.finger_velocity.copy()
        self.velocity = snapshot.velocity.copy()
        self.reflex = None
        self._drive(self.q)
        if snapshot.grasped is not None and snapshot.grasp_offset is not None:
            self._attach(snapshot.grasped, snapshot.grasp_offset)

    def drop_snapshot(self, snapshot: Snapshot) -> None:
        pybullet.removeState(snapshot.state_id, physicsClientId=self.client)
        self._snapshots.remove(snapshot.state_id)

    # ------------------------------------------------------------------------------------------- sensing
    def contacts_with(self, names: list[str]) -> bool:
        """PyBullet's own contact report: does the robot touch any of these props (or the table)?"""
        bodies = [self.table if n == "table" else self.props[n].body for n in names]
        for body in bodies:
            points = pybullet.getContactPoints(self.robot_body, body, physicsClientId=self.client)
            if any(p[8] < -1e-4 for p in points):
                return True
        return False

    def image(self) -> np.ndarray:
        """The agent-view camera: (H, W, 3) uint8 (zeros when rendering is off)."""
        size = self.image_size
        if not self.render_images:
            return np.zeros((size, size, 3), dtype=np.uint8)
        view = pybullet.computeViewMatrix((1.15, 0.0, 0.75), (0.35, 0.0, 0.1), (0, 0, 1), physicsClientId=self.client)
        projection = pybullet.computeProjectionMatrixFOV(55.0, 1.0, 0.05, 4.0, physicsClientId=self.client)
        _, _, rgba, _, _ = pybullet.getCameraImage(
            size, size, view, projection, renderer=pybullet.ER_TINY_RENDERER, physicsClientId=self.client
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3].copy()

    def close(self) -> None:
        if self.client is not None:
            try:
                pybullet.disconnect(physicsClientId=self.client)
            except pybullet.error:
                pass
            self.client = None  # type: ignore[assignment]

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def parked_pose() -> np.ndarray:
    """The pose in the hand's frame at which the collision scene parks a movable prop that is not held.

    10 m [m] from the TCP, far from every link, so the parked prop never collides. A fresh 4x4 array per call.
    """
    pose = np.eye(4)
    pose[2, 3] = 10.0
    return pose
