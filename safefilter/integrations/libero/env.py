"""A LIBERO task as an environment of the suite: the same observations, step information and snapshots as
:class:`~safefilter.data.sim.env.TaskEnv`, so that rollouts, labels and the closed loop run on it unchanged.

Everything is read from MuJoCo's own state, in the robot's base frame (the checker's frame):

- ``joint_pos`` / ``joint_vel``: ``qpos`` / ``qvel`` of the 9 joints in safefilter's Panda convention (robosuite's
  observations lag ``qpos`` by one or two substeps);
- ``ee_pose``: the grip site ``gripper0_grip_site``, position and xyzw quaternion;
- ``object_poses``: the target bowl, the plate, then the other objects and the fixtures in LIBERO's order,
  :data:`MAX_OBJECTS` poses padded with zeros;
- ``goal``: the plate's position; ``agentview_rgb``: zeros (no renderer: LIBERO's cameras are not read).

Failure events, from MuJoCo's contacts and the measured joints (they end the episode, as in the PyBullet suite):

- ``collision``: a robot geom touches a scene geom — except a gripper geom on the target bowl or on the plate,
  which is the task;
- ``drop``: the lifted bowl leaves the fingers anywhere but above the plate;
- ``limit_reflex``: a measured joint velocity beyond the robot model's limit (a real Panda aborts the motion);
- ``joint_limit``: a measured joint outside its limits.

Success is LIBERO's own goal predicate, ``On(akita_black_bowl_1, plate_1)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from safefilter.core import InputError, State, check_int
from safefilter.integrations.libero.osc import calibrated_osc_delta
from safefilter.integrations.libero.robot import libero_panda
from safefilter.integrations.libero.scene import (
    ROBOT_BODY_PREFIXES,
    MujocoScene,
    base_transform,
    robot_dq,
    robot_q,
)
from safefilter.integrations.libero.suite import SPATIAL, get_suite, make_env, mujoco_handles, reset_to_init
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.scene import matrix_to_quat_xyzw

#: Object poses in the observation: LIBERO-Spatial scenes hold 5 objects and 2 fixtures (cabinet, stove).
MAX_OBJECTS = 7
#: The bowl every LIBERO-Spatial task moves, and where it goes.
TARGET_OBJECT = "akita_black_bowl_1"
PLACE_OBJECT = "plate_1"
#: Init states per task that a reset may use (the seed of an episode is its init state's index).
INIT_STATES = 50
#: Episode step limit at 20 Hz (LIBERO's own evaluation of the spatial suite allows 220).
MAX_STEPS = 300
#: The bowl counts as lifted this far above where it rested [m], and as dropped when it then leaves the fingers'
#: reach (:data:`HOLD_RADIUS_M`) while more than :data:`OVER_PLATE_M` from the plate, horizontally.
LIFTED_M = 0.02
HOLD_RADIUS_M = 0.08
OVER_PLATE_M = 0.06
GRIP_SITE = "gripper0_grip_site"
#: How far MuJoCo's soft finger limits let a pressed finger pass its range [m].
FINGER_SLACK_M = 0.002
#: The table's collision box, and the clearance the filters keep from it [m] in place of their margin: the
#: scripted grasp pinches the bowl's rim with the fingertips a few millimetres above the table top, so a 1 cm margin
#: rejects every grasp (docs/libero.md, "False rejections of the grasp").
TABLE_GEOM = "table_collision"
TABLE_MARGIN_M = 0.002


@dataclass(frozen=True)
class LiberoTask:
    """A LIBERO task as a suite family: what rollout files and reports name it by."""

    name: str
    instruction: str
    index: int


def task_name(index: int, suite: str = SPATIAL) -> str:
    """``libero_spatial_3`` for task 3 of the spatial suite."""
    return f"{suite}_{index}"


def parse_task_name(name: str, suite: str = SPATIAL) -> int:
    """The task index of :func:`task_name`'s ``name``; raises :class:`InputError` naming ``family``."""
    prefix = f"{suite}_"
    digits = name[len(prefix) :] if name.startswith(prefix) else ""
    if not digits.isdigit() or not 0 <= int(digits) < 10:
        raise InputError(f"family: expected a LIBERO task name {prefix}0 .. {prefix}9, got {name!r}")
    return int(digits)


class LiberoEnv:
    """One LIBERO-Spatial task, stepped by 7-D OSC actions, seen as the suite's environments are.

    Args:
        task: Task index (0-9) or :func:`task_name`.
        max_steps: Episode step limit.
        settle_steps: No-op steps after the reset to an init state (:data:`~.suite.SETTLE_STEPS`).
    """

    def __init__(self, task: int | str, max_steps: int = MAX_STEPS, settle_steps: int = 10) -> None:
        import mujoco

        self._mujoco = mujoco
        index = parse_task_name(task) if isinstance(task, str) else check_int(task, "task", 0, 9)
        self.suite = get_suite(SPATIAL)
        info = self.suite.get_task(index)
        self.family = LiberoTask(task_name(index), info.language, index)
        self.task_id = index
        self.max_steps = check_int(max_steps, "max_steps", 1)
        self.settle_steps = check_int(settle_steps, "settle_steps", 0)
        self.env = make_env(index, self.suite)
        self.model, self.data = mujoco_handles(self.env)
        self.robot = libero_panda()
        #: The chunk → joint-waypoint model of the OSC (what the checker predicts).
        self.chunk_space = calibrated_osc_delta()
        self.checker: KinematicChecker | None = None
        self._scene: MujocoScene | None = None
        self.steps = 0
        self.hold_image = False  # the suite's protocol; nothing is rendered here
        self._gripper = self.env.robots[0].gripper
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE)
        self._robot_geoms, self._gripper_geoms = self._robot_geom_sets()
        self._objects = self._object_order()
        #: Each observed object's footprint: the largest horizontal reach of its boxes from its origin [m].
        self.footprints_m = tuple(self._footprint(name) for name in self._objects)
        #: The gripper may touch these: the bowl it moves and the plate it puts the bowl on.
        self._bowl_geoms, self._plate_geoms = self._body_geoms(TARGET_OBJECT), self._body_geoms(PLACE_OBJECT)
        self._rest_z = 0.0
        self._lifted = False

    @property
    def instruction(self) -> str:
        return self.family.instruction

    @property
    def q(self) -> np.ndarray:
        """The measured joints [rad], [m] (a copy)."""
        return robot_q(self.model, self.data)

    # --------------------------------------------------------------------------------------------- protocol
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """Reset to init state ``seed`` (0-49) of the task; the seed also seeds robosuite's reset noise."""
        init = check_int(0 if seed is None else seed, "seed", 0, INIT_STATES - 1)
        reset_to_init(self.env, self.suite, self.task_id, init, settle_steps=self.settle_steps, seed=init)
        self._mujoco.mj_kinematics(self.model, self.data)
        self._base_inverse = np.linalg.inv(base_transform(self.model, self.data))
        scene = MujocoScene(self.model, self.data, exclude_bodies=(TARGET_OBJECT,))
        self._scene = scene
        self.checker = KinematicChecker(self.robot, scene.scene, self.chunk_space, margin=0.0)
        self.steps = 0
        self._rest_z = float(self._object_pose(TARGET_OBJECT)[2, 3])
        self._lifted = False
        return self._observation(), {"task": self.family.name, "instruction": self.instruction}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        """One 20 Hz OSC step; the information of :meth:`TaskEnv.step <safefilter.data.sim.env.TaskEnv.step>`."""
        assert self.checker is not None, "reset() first"
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,) or not np.all(np.isfinite(action)):
            raise InputError(f"action: expected 7 finite values, got shape {action.shape}")
        q_before = self.q
        self.env.step(np.clip(action, -1.0, 1.0))
        self.steps += 1
        self._mujoco.mj_kinematics(self.model, self.data)
        self._scene.sync(self.data)
        q, dq = self.q, self._dq()
        verdict = self.checker.check_path(np.vstack([q_before, q]))
        contact = self._robot_contact()
        failure = ""
        if np.any(np.abs(dq) > self.robot.velocity_limit + 1e-9):
            failure = "limit_reflex"
        elif contact:
            failure = "collision"
        elif self._beyond_limits(q):
            failure = "joint_limit"
        elif self._dropped():
            failure = "drop"
        success = not failure and bool(self.env.check_success())
        terminated = bool(failure) or success
        truncated = not terminated and self.steps >= self.max_steps
        info = {
            "collision": bool(verdict.flags[0]),
            # The suite's name for the simulator's own contact report (the d flags are compared with it).
            "pybullet_contact": contact,
            "mujoco_contact": contact,
            "failure": failure,
            "success": success,
            "commanded": q,
            "min_distance": verdict.min_distance,
            "reasons": verdict.reasons,
            "reflex": None,
        }
        return self._observation(), float(success), terminated, truncated, info

    def filter_state(
        self, obs: dict[str, np.ndarray], with_image: bool, gripper_command: float, q_previous: np.ndarray
    ) -> State:
        """The filter's view: measured joints and velocities (the OSC's motion carries over into the next chunk)."""
        if with_image:
            raise InputError("state.image: the LIBERO environment renders no camera (a state-only verifier is needed)")
        extras = {key: obs[key] for key in ("ee_pose", "object_poses", "goal", "joint_vel")}
        extras["gripper_command"] = np.array([gripper_command])
        return State(
            q=self._fingers_into_limits(obs["joint_pos"]),
            dq=obs["joint_vel"].copy(),
            instruction=self.instruction,
            t=self.steps,
            obs=extras,
        )

    def snapshot(self) -> tuple[object, ...]:
        """MuJoCo's full integration state, the gripper's rate-limited command and the episode's counters."""
        mujoco = self._mujoco
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        inner = self.env.env
        return (
            state,
            np.array(self._gripper.current_action, copy=True),
            self.steps,
            self._lifted,
            inner.timestep,
            inner.cur_time,
        )

    def restore(self, saved: tuple[object, ...], drop: bool = False) -> None:
        """Return to a :meth:`snapshot` (``drop`` is the suite's protocol: a snapshot here is plain memory)."""
        state, gripper, steps, lifted, timestep, cur_time = saved
        mujoco = self._mujoco
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)
        self._gripper.current_action = np.array(gripper, copy=True)
        self.steps, self._lifted = int(steps), bool(lifted)  # type: ignore[arg-type]
        inner = self.env.env
        inner.timestep, inner.cur_time, inner.done = timestep, cur_time, False
        self._scene.sync(self.data)

    def render(self) -> np.ndarray:
        return np.zeros((64, 64, 3), dtype=np.uint8)

    def close(self) -> None:
        self.env.close()

    # --------------------------------------------------------------------------------------------- helpers
    def _dq(self) -> np.ndarray:
        return robot_dq(self.model, self.data)

    @property
    def object_margins_m(self) -> dict[str, float]:
        """The clearances [m] that a filter's checker keeps from named scene objects instead of its margin."""
        return {TABLE_GEOM: TABLE_MARGIN_M} if self._scene is not None and TABLE_GEOM in self._scene.names else {}

    def _fingers_into_limits(self, q: np.ndarray) -> np.ndarray:
        """The measured joints with the fingers clipped into their range when within :data:`FINGER_SLACK_M` of it.

        MuJoCo's soft limits let a finger pressed against the bowl pass its range by up to a millimetre; the
        checker would then reject every chunk for a joint limit that the simulator itself tolerates.
        """
        q = np.array(q, dtype=np.float64, copy=True)
        fingers = np.asarray(self.robot.gripper_indices)
        lower, upper = self.robot.lower[fingers], self.robot.upper[fingers]
        inside = (q[fingers] >= lower - FINGER_SLACK_M) & (q[fingers] <= upper + FINGER_SLACK_M)
        q[fingers] = np.where(inside, np.clip(q[fingers], lower, upper), q[fingers])
        return q

    def _beyond_limits(self, q: np.ndarray) -> bool:
        """An arm joint beyond its limits; the fingers only by :data:`FINGER_SLACK_M` (the bowl pushes them)."""
        slack = np.full(self.robot.nq, 1e-6)
        slack[self.robot.gripper_indices] = FINGER_SLACK_M
        return bool(np.any(q < self.robot.lower - slack) or np.any(q > self.robot.upper + slack))

    def _robot_geom_sets(self) -> tuple[frozenset[int], frozenset[int]]:
        mujoco, model = self._mujoco, self.model
        robot, gripper = set(), set()
        for g in range(model.ngeom):
            body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g])) or ""
            if body.startswith(ROBOT_BODY_PREFIXES[:2]):
                robot.add(g)
            if body.startswith("gripper0_"):
                gripper.add(g)
        return frozenset(robot), frozenset(gripper)

    def _root(self, body: int) -> int:
        while self.model.body_parentid[body] != 0:
            body = int(self.model.body_parentid[body])
        return body

    def _body_geoms(self, obj: str) -> frozenset[int]:
        """The geoms of the object ``obj``'s body tree."""
        mujoco, model = self._mujoco, self.model
        root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{obj}_main")
        if root < 0:
            raise InputError(f"task: LIBERO object {obj!r} not in the scene")
        return frozenset(g for g in range(model.ngeom) if self._root(int(model.geom_bodyid[g])) == root)

    def _object_order(self) -> list[str]:
        inner = self.env.env
        names = [*inner.objects_dict, *inner.fixtures_dict]
        for required in (TARGET_OBJECT, PLACE_OBJECT):
            if required not in names:
                raise InputError(f"task: LIBERO object {required!r} not in the scene {names}")
        rest = [n for n in names if n not in (TARGET_OBJECT, PLACE_OBJECT)]
        return [TARGET_OBJECT, PLACE_OBJECT, *rest][:MAX_OBJECTS]

    def _footprint(self, obj: str) -> float:
        mujoco, model, data = self._mujoco, self.model, self.data
        mujoco.mj_kinematics(model, data)
        origin = data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{obj}_main")]
        reach = 0.0
        for g in self._body_geoms(obj):
            if int(model.geom_type[g]) != 6:  # boxes only (every LIBERO object's collision geometry)
                continue
            corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * model.geom_size[g]
            points = data.geom_xpos[g] + corners @ np.asarray(data.geom_xmat[g]).reshape(3, 3).T
            reach = max(reach, float(np.max(np.linalg.norm(points[:, :2] - origin[:2], axis=1))))
        return reach

    def _object_pose(self, obj: str) -> np.ndarray:
        mujoco = self._mujoco
        body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"{obj}_main")
        world = np.eye(4)
        world[:3, :3] = np.asarray(self.data.xmat[body]).reshape(3, 3)
        world[:3, 3] = self.data.xpos[body]
        return self._base_inverse @ world

    def _robot_contact(self) -> bool:
        """A robot geom in contact with the scene, the gripper on the bowl or the plate excepted."""
        data = self.data
        bowl, plate = self._bowl_geoms, self._plate_geoms
        for i in range(data.ncon):
            g1, g2 = int(data.contact[i].geom1), int(data.contact[i].geom2)
            r1, r2 = g1 in self._robot_geoms, g2 in self._robot_geoms
            if r1 == r2:
                continue  # robot-robot (the simulator's own business) or scene-scene
            robot_geom, other = (g1, g2) if r1 else (g2, g1)
            if robot_geom in self._gripper_geoms and (other in bowl or other in plate):
                continue
            return True
        return False

    def _grip_site(self) -> np.ndarray:
        world = np.eye(4)
        world[:3, :3] = np.asarray(self.data.site_xmat[self._site]).reshape(3, 3)
        world[:3, 3] = self.data.site_xpos[self._site]
        return self._base_inverse @ world

    def _dropped(self) -> bool:
        bowl = self._object_pose(TARGET_OBJECT)[:3, 3]
        held = np.linalg.norm(bowl - self._grip_site()[:3, 3]) < HOLD_RADIUS_M
        lifted_now = bowl[2] > self._rest_z + LIFTED_M and held
        dropped = self._lifted and not held
        plate = self._object_pose(PLACE_OBJECT)[:3, 3]
        self._lifted = lifted_now or (self._lifted and held)
        return bool(dropped and np.linalg.norm(bowl[:2] - plate[:2]) > OVER_PLATE_M)

    def _observation(self) -> dict[str, np.ndarray]:
        site = self._grip_site()
        poses = np.zeros(7 * MAX_OBJECTS)
        for i, name in enumerate(self._objects):
            pose = self._object_pose(name)
            poses[7 * i : 7 * i + 3] = pose[:3, 3]
            poses[7 * i + 3 : 7 * i + 7] = matrix_to_quat_xyzw(pose[:3, :3])
        return {
            "agentview_rgb": np.zeros((64, 64, 3), dtype=np.uint8),
            "joint_pos": self.q,
            "joint_vel": self._dq(),
            "ee_pose": np.concatenate([site[:3, 3], matrix_to_quat_xyzw(site[:3, :3])]),
            "object_poses": poses,
            "goal": poses[7:10].copy(),
        }
