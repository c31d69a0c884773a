"""Gymnasium environments of the task suite: a Panda on a table in PyBullet DIRECT mode, 7-D EEDelta actions.

Each step: the action becomes one joint target through the kinematic layer's EEDelta model; PyBullet tracks it for
one 50 ms period; the kinematic precheck then gives the step its d^collision flag, with the simulator's object poses
synced into the checker's scene (a grasped object attached to the hand). Failure events end the episode:

- ``collision``: the precheck flags the step (scene or self collision, margin 0, the motion between included);
- ``drop``: the grasped object is released more than 3 cm above the table and outside the bin, or falls off;
- ``joint_limit``: the commanded target leaves the joint limits (PyBullet's controller clamps it);
- ``limit_reflex``: the target breaks a velocity or acceleration limit and the controller refuses it
  (``limits="reflex"``, the default; :class:`~safefilter.data.sim.world.World`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np

from safefilter.core import InputError, State, ViolationKind, as_float_array, check_int
from safefilter.data.sim.tasks import FAMILIES, Layout, TaskFamily
from safefilter.data.sim.world import BLEND_S, TABLE_TOP_Z, World, parked_pose
from safefilter.kinematic.action_space import EEDelta, JointPosition
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.scene import matrix_to_quat_xyzw

MAX_TRACKED = 4  # object poses carried by the observation (padded with zeros)


class TaskEnv(gymnasium.Env):
    """One task family as a Gymnasium environment.

    Args:
        family: A name of :data:`~safefilter.data.sim.tasks.FAMILIES` or a :class:`TaskFamily`.
        image_size: Camera image side [px].
        render_images: Render the camera (it costs more than a step's physics: docs/performance.md); off, images
            are zeros.
        image_every: Render at most every this many steps and hold the image in between (planning steps need it).
        max_steps: Episode step limit; None: the family's ``max_steps`` (a policy profile scales it, see
            :meth:`~safefilter.data.policy.PolicyProfile.max_steps`).
        limits: ``reflex`` (default), ``clamp`` or ``ideal``: the controller's behaviour at the velocity and
            acceleration limits (:class:`~safefilter.data.sim.world.World`).
        blend_s: The controller's blend time :math:`T_b` [s] (:data:`~safefilter.data.sim.world.BLEND_S`).
    """

    metadata: ClassVar[dict[str, list[str]]] = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        family: str | TaskFamily,
        image_size: int = 64,
        render_images: bool = True,
        image_every: int = 5,
        max_steps: int | None = None,
        limits: str = "reflex",
        blend_s: float = BLEND_S,
    ) -> None:
        if isinstance(family, str):
            if family not in FAMILIES:
                raise InputError(f"family: unknown task family {family!r}; expected one of {sorted(FAMILIES)}")
            family = FAMILIES[family]()
        self.family = family
        self.max_steps = family.max_steps if max_steps is None else check_int(max_steps, "max_steps", minimum=1)
        self.task_id = sorted(FAMILIES).index(family.name) if family.name in FAMILIES else 0
        self.world = World(image_size=image_size, render_images=render_images, limits=limits, blend_s=blend_s)
        self.robot = self.world.robot
        self.image_every = max(1, int(image_every))
        nq = self.robot.nq
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float64)
        self.observation_space = gymnasium.spaces.Dict(
            {
                "agentview_rgb": gymnasium.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
                "joint_pos": gymnasium.spaces.Box(-np.inf, np.inf, (nq,), np.float64),
                "joint_vel": gymnasium.spaces.Box(-np.inf, np.inf, (nq,), np.float64),
                "ee_pose": gymnasium.spaces.Box(-np.inf, np.inf, (7,), np.float64),
                "object_poses": gymnasium.spaces.Box(-np.inf, np.inf, (7 * MAX_TRACKED,), np.float64),
                "goal": gymnasium.spaces.Box(-np.inf, np.inf, (3,), np.float64),
            }
        )
        self.layout: Layout | None = None
        self.checker: KinematicChecker | None = None
        self.steps = 0
        self._image = np.zeros((image_size, image_size, 3), dtype=np.uint8)
        self._image_step = -(10**9)
        #: Keep the held image instead of rendering (counterfactual branches: only their end states' values matter).
        self.hold_image = False

    @property
    def instruction(self) -> str:
        return self.family.instruction

    @property
    def chunk_space(self) -> EEDelta:
        """The chunk → joint-waypoint model of the controller (what the checker predicts)."""
        return self.world.action_space

    @property
    def q(self) -> np.ndarray:
        """The commanded joints [rad], [m] (a copy)."""
        return self.world.q.copy()

    # --------------------------------------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        rng = np.random.default_rng(seed)
        world = self.world
        world.clear_props()
        self.layout = self.family.build(world, rng)
        q = self.robot.home.copy()
        q[:7] += rng.normal(0.0, 0.05, 7)
        world.reset_robot(q)
        for _ in range(20):  # let the props settle on the table
            import pybullet

            pybullet.stepSimulation(physicsClientId=world.client)
        self.checker = KinematicChecker(self.robot, world.checker_scene(), JointPosition(dt=0.05), margin=0.0)
        self.steps = 0
        self._image_step = -(10**9)
        return self._observation(), {"task": self.family.name, "instruction": self.instruction}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        assert self.layout is not None and self.checker is not None
        action = as_float_array(action, "action", (7,))
        world = self.world
        q_before = world.q.copy()
        holding_before = world.grasped
        target = world.step(action)
        self.steps += 1
        self._sync_scene()
        verdict = self.checker.check_path(np.vstack([q_before, target]))
        # A refused target is not executed: the arm stopped before the motion the check looked at.
        collided = bool(verdict.flags[0]) and world.reflex is None
        limit = any(v.kind == ViolationKind.JOINT_LIMIT for v in verdict.reasons)
        contact = world.contacts_with(self._obstacles())
        failure = ""
        if world.reflex is not None:
            failure = "limit_reflex"
        elif collided:
            failure = "collision"
        elif limit:
            failure = "joint_limit"
        elif self._dropped(holding_before):
            failure = "drop"
        success = not failure and self.family.success(world, self.layout)
        terminated = bool(failure) or success
        truncated = not terminated and self.steps >= self.max_steps
        info = {
            "collision": collided,
            "pybullet_contact": contact,
            "failure": failure,
            "success": success,
            "commanded": target,
            "min_distance": verdict.min_distance,
            "reasons": verdict.reasons,
            "reflex": world.reflex,
        }
        return self._observation(), float(success), terminated, truncated, info

    def filter_state(
        self, obs: dict[str, np.ndarray], with_image: bool, gripper_command: float, q_previous: np.ndarray
    ) -> State:
        """The filter's view of the environment: commanded joints, their velocity, and the learned layer's extras.

        The velocity is that of the last commanded step, :math:`(q_t - q_{t-1}) / \\Delta t` (the fingers': the
        controller's own finger model). ``gripper_command`` is the last executed gripper action: the safe hold
        repeats it, since this simulator's magnetic grasp reads the command's sign, not the finger opening.
        """
        world = self.world
        dq = (world.q - q_previous) / world.action_space.dt
        fingers = self.robot.gripper_indices
        dq[fingers] = world._dq_commanded()[fingers]
        # The measured joint velocities too: the rollout files record them, so a verifier that reads them sees the
        # same quantity in training and in the loop.
        extras = {key: obs[key] for key in ("ee_pose", "object_poses", "goal", "joint_vel")}
        extras["gripper_command"] = np.array([gripper_command])
        return State(
            q=world.q.copy(),
            dq=dq,
            image=obs["agentview_rgb"] if with_image else None,
            instruction=self.instruction,
            t=int(self.steps),
            obs=extras,
        )

    def snapshot(self) -> tuple[object, ...]:
        """Save the episode's state (simulator, grasp, step counter, held image) for a counterfactual branch."""
        return self.world.snapshot(), self.steps, self.world.q.copy(), self._image_step, self._image.copy()

    def restore(self, saved: tuple[object, ...], drop: bool = False) -> None:
        """Return to a :meth:`snapshot`; ``drop`` frees it afterwards."""
        snapshot, steps, q, image_step, image = saved
        self.world.restore(snapshot, q)  # type: ignore[arg-type]
        self.steps, self._image_step, self._image = steps, image_step, image.copy()  # type: ignore[assignment]
        self._sync_scene()
        if drop:
            self.world.drop_snapshot(snapshot)  # type: ignore[arg-type]

    def render(self) -> np.ndarray:
        return self.world.image()

    def close(self) -> None:
        self.world.close()

    # --------------------------------------------------------------------------------------------- helpers
    def _obstacles(self) -> list[str]:
        return ["table", *(p.name for p in self.world.props.values() if p.obstacle)]

    def _sync_scene(self) -> None:
        """Object poses into the checker's scene: obstacles may be nudged; a grasped object rides on the hand."""
        assert self.checker is not None
        world, scene = self.world, self.checker.scene
        for prop in world.props.values():
            if prop.visual_only:
                continue
            if prop.obstacle and prop.movable:
                scene.set_pose(prop.name, world.pose(prop.name))
            elif not prop.obstacle and prop.movable:
                offset = world.grasp_offset() if world.grasped == prop.name else None
                if offset is not None:
                    scene.set_pose(prop.name, offset)
                elif scene[prop.name].pose[2, 3] != parked_pose()[2, 3]:
                    scene.set_pose(prop.name, parked_pose())

    def _dropped(self, holding_before: str | None) -> bool:
        world = self.world
        for prop in world.props.values():
            if prop.movable and world.pose(prop.name)[2, 3] < TABLE_TOP_Z - 0.05:
                return True  # fell off the table
        if holding_before is None or world.grasped is not None:
            return False
        xyz = world.pose(holding_before)[:3, 3]
        goal = self.layout.goal if self.layout is not None else xyz
        over_bin = bool(np.all(np.abs(xyz[:2] - goal[:2]) < 0.07)) and "bin_base" in world.props
        return bool(xyz[2] > TABLE_TOP_Z + 0.03 + 0.02 and not over_bin)

    def _observation(self) -> dict[str, np.ndarray]:
        assert self.layout is not None
        world = self.world
        q, dq = world.joint_state()
        ee = self.robot.frame_pose(q)
        poses = np.zeros(7 * MAX_TRACKED)
        for i, name in enumerate(self.layout.tracked[:MAX_TRACKED]):
            pose = world.pose(name)
            poses[7 * i : 7 * i + 3] = pose[:3, 3]
            poses[7 * i + 3 : 7 * i + 7] = matrix_to_quat_xyzw(pose[:3, :3])
        if not self.hold_image and self.steps - self._image_step >= self.image_every:
            self._image = world.image()
            self._image_step = self.steps
        return {
            "agentview_rgb": self._image.copy(),
            "joint_pos": q,
            "joint_vel": dq,
            "ee_pose": np.concatenate([ee[:3, 3], matrix_to_quat_xyzw(ee[:3, :3])]),
            "object_poses": poses,
            "goal": self.layout.goal.astype(np.float64).copy(),
        }
