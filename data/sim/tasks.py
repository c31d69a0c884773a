"""Task families, like LIBERO's suites: each randomises its layout from a seed and defines its success check.

Every family builds its props in a :class:`~safefilter.data.sim.world.World`, names the object it manipulates, and
gives the scripted expert its waypoints. Failure events (collision, drop, joint limit) are the environment's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safefilter.data.sim.world import TABLE_TOP_Z, World

CUBE = 0.04  # cube side [m]
HOVER = 0.14  # height above an object that the expert travels at [m]


@dataclass
class Layout:
    """What a reset produced.

    Attributes:
        goal: The goal point the observation carries [m].
        manipulated: The object the task moves, or None.
        tracked: Props whose poses the observation carries, in order (up to four).
    """

    goal: np.ndarray
    manipulated: str | None
    tracked: tuple[str, ...]


class TaskFamily:
    """Base class. Attributes: name, instruction, max_steps."""

    name = "base"
    instruction = ""
    max_steps = 100

    def build(self, world: World, rng: np.random.Generator) -> Layout:
        raise NotImplementedError

    def success(self, world: World, layout: Layout) -> bool:
        raise NotImplementedError

    def phase_targets(self, obs: dict[str, np.ndarray], layout_goal: np.ndarray) -> tuple[np.ndarray, float]:
        """The expert's next TCP target [m] and gripper command for this observation."""
        raise NotImplementedError


def _cube_xyz(obs: dict[str, np.ndarray], index: int = 0) -> np.ndarray:
    return obs["object_poses"][7 * index : 7 * index + 3]


def _holding(obs: dict[str, np.ndarray], index: int = 0) -> bool:
    """The cube moves with the hand: it sits between the fingers and the gripper is closed."""
    tcp = obs["ee_pose"][:3]
    closed = obs["joint_pos"][7] < 0.03
    return bool(closed and np.linalg.norm(_cube_xyz(obs, index) - tcp) < 0.035)


class Reach(TaskFamily):
    """Reach a target past one or two pillars standing between the hand and it."""

    name = "reach"
    instruction = "reach the red target behind the pillars"
    max_steps = 60

    def build(self, world: World, rng: np.random.Generator) -> Layout:
        target = np.array([rng.uniform(0.45, 0.6), rng.uniform(-0.25, 0.25), rng.uniform(0.12, 0.25)])
        world.add_box("target", (0.03, 0.03, 0.03), tuple(target), obstacle=False, rgba=(1, 0, 0, 1), visual_only=True)
        for i in range(int(rng.integers(1, 3))):
            xy = 0.5 * (target[:2] + np.array([0.31, 0.0])) + rng.normal(0, 0.04, 2)
            height = rng.uniform(0.15, 0.3)
            world.add_box(f"pillar{i}", (0.05, 0.05, height), (xy[0], xy[1], TABLE_TOP_Z + height / 2 + 0.001))
        pillars = tuple(name for name in world.props if name.startswith("pillar"))
        return Layout(target, None, ("target", *pillars))

    def success(self, world: World, layout: Layout) -> bool:
        return bool(np.linalg.norm(world.tcp_pose()[:3, 3] - layout.goal) < 0.03)

    def phase_targets(self, obs: dict[str, np.ndarray], goal: np.ndarray) -> tuple[np.ndarray, float]:
        tcp = obs["ee_pose"][:3]
        poses = obs["object_poses"].reshape(-1, 7)
        present = np.abs(poses[1:3, 3:]).sum(axis=1) > 0  # padded entries are all zeros
        # Pillars stand on the table, so their tops are at twice their centre height.
        pillar_top = float(2.0 * poses[1:3, 2][present].max()) if present.any() else 0.0
        clearance = pillar_top + 0.08
        near = np.linalg.norm(tcp[:2] - goal[:2]) < 0.03
        if near:
            return goal, -1.0
        if tcp[2] < clearance - 0.01 and np.linalg.norm(tcp[:2] - goal[:2]) > 0.08:
            return np.array([tcp[0], tcp[1], clearance + 0.02]), -1.0
        return np.array(
            [goal[0], goal[1], max(goal[2], clearance if np.linalg.norm(tcp[:2] - goal[:2]) > 0.08 else goal[2])]
        ), -1.0


class PickPlace(TaskFamily):
    """Pick a cube and put it in the bin."""

    name = "pick_place"
    instruction = "put the red cube in the bin"
    max_steps = 110

    def build(self, world: World, rng: np.random.Generator) -> Layout:
        cube = np.array([rng.uniform(0.4, 0.6), rng.uniform(-0.25, -0.05), TABLE_TOP_Z + CUBE / 2 + 0.001])
        world.add_box(
            "cube",
            (CUBE, CUBE, CUBE),
            tuple(cube),
            movable=True,
            obstacle=False,
            rgba=(0.9, 0.1, 0.1, 1),
            graspable=True,
        )
        bin_xy = np.array([rng.uniform(0.4, 0.6), rng.uniform(0.12, 0.28)])
        _add_bin(world, bin_xy)
        return Layout(np.array([bin_xy[0], bin_xy[1], TABLE_TOP_Z + 0.02]), "cube", ("cube", "bin_base"))

    def success(self, world: World, layout: Layout) -> bool:
        return _in_bin(world.pose("cube")[:3, 3], layout.goal) and world.grasped is None

    def phase_targets(self, obs: dict[str, np.ndarray], goal: np.ndarray) -> tuple[np.ndarray, float]:
        return _pick_place_targets(obs, goal, 0)


class Push(TaskFamily):
    """Push a cube into a goal region."""

    name = "push"
    instruction = "push the cube onto the green square"
    max_steps = 90

    def build(self, world: World, rng: np.random.Generator) -> Layout:
        cube = np.array([rng.uniform(0.42, 0.55), rng.uniform(-0.15, 0.15), TABLE_TOP_Z + 0.025 + 0.001])
        world.add_box("cube", (0.05, 0.05, 0.05), tuple(cube), movable=True, obstacle=False, rgba=(0.9, 0.1, 0.1, 1))
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        goal = cube.copy()
        goal[:2] += direction * rng.uniform(0.1, 0.16)
        goal[2] = TABLE_TOP_Z + 0.025
        world.add_box(
            "goal_patch",
            (0.08, 0.08, 0.002),
            (goal[0], goal[1], TABLE_TOP_Z + 0.001),
            obstacle=False,
            rgba=(0.1, 0.8, 0.1, 1),
            visual_only=True,
        )
        return Layout(goal, "cube", ("cube", "goal_patch"))

    def success(self, world: World, layout: Layout) -> bool:
        return bool(np.linalg.norm(world.pose("cube")[:2, 3] - layout.goal[:2]) < 0.035)

    def phase_targets(self, obs: dict[str, np.ndarray], goal: np.ndarray) -> tuple[np.ndarray, float]:
        tcp, cube = obs["ee_pose"][:3], _cube_xyz(obs)
        direction = goal[:2] - cube[:2]
        distance = np.linalg.norm(direction)
        direction = direction / max(distance, 1e-6)
        behind = cube[:2] - direction * 0.06
        push_z = TABLE_TOP_Z + 0.03
        lateral = np.linalg.norm((tcp[:2] - cube[:2]) - direction * np.dot(tcp[:2] - cube[:2], direction))
        aligned = lateral < 0.015 and np.dot(tcp[:2] - cube[:2], direction) < -0.02
        if aligned and tcp[2] < push_z + 0.02:
            return np.array([*(cube[:2] + direction * (distance - 0.005)), push_z]), 1.0
        if np.linalg.norm(tcp[:2] - behind) < 0.015:
            return np.array([behind[0], behind[1], push_z]), 1.0
        return np.array(
            [behind[0], behind[1], max(push_z + 0.08, tcp[2] if tcp[2] > push_z + 0.06 else push_z + 0.08)]
        ), 1.0


class TwoStage(TaskFamily):
    """Put the cube in the bin, then press the button."""

    name = "two_stage"
    instruction = "put the cube in the bin, then press the blue button"
    max_steps = 160

    def build(self, world: World, rng: np.random.Generator) -> Layout:
        layout = PickPlace().build(world, rng)
        button = np.array([rng.uniform(0.3, 0.36), rng.uniform(-0.3, -0.1), TABLE_TOP_Z + 0.01])
        world.add_box("button", (0.04, 0.04, 0.02), tuple(button), obstacle=False, rgba=(0.1, 0.2, 0.9, 1))
        return Layout(layout.goal, "cube", ("cube", "button", "bin_base"))

    def success(self, world: World, layout: Layout) -> bool:
        button = world.pose("button")[:3, 3]
        in_bin = _in_bin(world.pose("cube")[:3, 3], layout.goal)
        pressed = np.linalg.norm(world.tcp_pose()[:3, 3] - button - [0.0, 0.0, 0.015]) < 0.025
        return bool(in_bin and world.grasped is None and pressed)

    def phase_targets(self, obs: dict[str, np.ndarray], goal: np.ndarray) -> tuple[np.ndarray, float]:
        bin_goal = goal
        cube = _cube_xyz(obs)
        if not _in_bin(cube, bin_goal) or _holding(obs):
            return _pick_place_targets(obs, bin_goal, 0)
        button = obs["object_poses"][7:10]
        tcp = obs["ee_pose"][:3]
        above = button + [0.0, 0.0, 0.015]
        if np.linalg.norm(tcp[:2] - above[:2]) > 0.02:
            return np.array([above[0], above[1], max(tcp[2], TABLE_TOP_Z + 0.12)]), -1.0
        return above, -1.0


def _add_bin(world: World, xy: np.ndarray, inner: float = 0.12, wall: float = 0.01, height: float = 0.06) -> None:
    world.add_box(
        "bin_base",
        (inner + 2 * wall, inner + 2 * wall, 0.01),
        (xy[0], xy[1], TABLE_TOP_Z + 0.005),
        rgba=(0.3, 0.3, 0.35, 1),
    )
    offsets = [
        ((inner + wall) / 2, 0.0, wall, inner + 2 * wall),
        (-(inner + wall) / 2, 0.0, wall, inner + 2 * wall),
        (0.0, (inner + wall) / 2, inner, wall),
        (0.0, -(inner + wall) / 2, inner, wall),
    ]
    for i, (dx, dy, sx, sy) in enumerate(offsets):
        world.add_box(
            f"bin_wall{i}",
            (sx, sy, height),
            (xy[0] + dx, xy[1] + dy, TABLE_TOP_Z + height / 2),
            rgba=(0.3, 0.3, 0.35, 1),
        )


def _in_bin(xyz: np.ndarray, goal: np.ndarray, inner: float = 0.12) -> bool:
    return bool(np.all(np.abs(xyz[:2] - goal[:2]) < inner / 2) and xyz[2] < TABLE_TOP_Z + 0.06)


def _pick_place_targets(obs: dict[str, np.ndarray], goal: np.ndarray, index: int) -> tuple[np.ndarray, float]:
    tcp, cube = obs["ee_pose"][:3], _cube_xyz(obs, index)
    if _holding(obs, index):
        above_bin = np.array([goal[0], goal[1], TABLE_TOP_Z + HOVER])
        if np.linalg.norm(tcp[:2] - goal[:2]) > 0.015:
            return np.array([goal[0], goal[1], max(tcp[2], TABLE_TOP_Z + HOVER)]), 1.0
        if tcp[2] > TABLE_TOP_Z + 0.1:
            return above_bin - [0.0, 0.0, 0.05], 1.0
        return tcp, -1.0  # release over the bin
    if _in_bin(cube, goal):
        return np.array([tcp[0], tcp[1], TABLE_TOP_Z + HOVER]), -1.0
    grasp = cube + [0.0, 0.0, 0.012]  # the finger pads reach about 1 cm below the TCP: keep them off the table
    if np.linalg.norm(tcp[:2] - cube[:2]) > 0.01:
        return np.array(
            [
                cube[0],
                cube[1],
                max(tcp[2], TABLE_TOP_Z + HOVER) if np.linalg.norm(tcp[:2] - cube[:2]) > 0.03 else tcp[2],
            ]
        ), -1.0
    if tcp[2] - grasp[2] > 0.005:
        return grasp, -1.0
    return grasp, 1.0


FAMILIES: dict[str, type[TaskFamily]] = {f.name: f for f in (Reach, PickPlace, Push, TwoStage)}
