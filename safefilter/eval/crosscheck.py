"""The kinematic checker against a second engine: random chunks, both verdicts, every disagreement kept for replay.

:func:`crosscheck` draws random chunks among random boxes and compares the checker's collision verdicts with
:class:`~safefilter.kinematic.reference.pybullet_route.PyBulletReference`'s densely sampled ones.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from safefilter.core import COLLISION_KINDS, State
from safefilter.kinematic.action_space import JointPosition
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.reference.pybullet_route import PyBulletReference
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene


@dataclass
class CrossCheckCase:
    """One chunk on which the two engines disagree, with what it takes to replay it.

    Attributes:
        index: Chunk number in the run.
        path: Joint path q_0..q_K, shape (K+1, nq).
        scene: ``Scene.to_dict()`` of the scene at check time (``Scene.from_dict`` rebuilds it).
        safefilter_collides: The checker's collision verdict.
        safefilter_min_distance: The checker's ``Verdict.min_distance`` [m].
        safefilter_reasons: The checker's collision violations, as text.
        reference_min_distance: The reference's smallest sampled distance [m].
        reference_pair: The pair that reached it.
        reference_steps: The reference's step flags.
    """

    index: int
    path: np.ndarray
    scene: dict[str, Any]
    safefilter_collides: bool
    safefilter_min_distance: float
    safefilter_reasons: list[str]
    reference_min_distance: float
    reference_pair: tuple[str, str] | None
    reference_steps: np.ndarray


@dataclass
class CrossCheckReport:
    """Agreement between the checker's collision verdicts and the dense PyBullet reference.

    Attributes:
        robot: Preset name.
        n_chunks: Chunks compared.
        tolerance_m: Penetration depth [m] beyond which a checker pass is an unsafe pass.
        both_collide: Both engines found a collision.
        both_free: Neither did.
        conservative_rejects: The checker rejected (collision), the reference found the chunk free.
        missed: The checker passed, the reference found a collision (any depth).
        unsafe_passes: Of ``missed``, those whose reference penetration is deeper than ``tolerance_m``.
        step_agreement: Fraction of steps whose collision flags agree. Lower than the chunk agreement mostly
            because the checker does not flag step k+1 when a collision at waypoint k lasts into the next segment
            (it skips the sweep of a pair that already collides at an end).
        worst_missed_depth: Deepest reference penetration [m] among ``missed`` chunks (0 when none).
        reference_samples: Reference samples per chunk, mean.
        safefilter_time_s: Checker time per chunk, mean [s].
        reference_time_s: Reference time per chunk, mean [s].
        unsafe_cases: Replayable records of the unsafe passes.
        missed_cases: Replayable records of every missed chunk.
        reject_cases: Replayable records of the conservative rejects (the first 20).
    """

    robot: str
    n_chunks: int
    tolerance_m: float
    both_collide: int = 0
    both_free: int = 0
    conservative_rejects: int = 0
    missed: int = 0
    unsafe_passes: int = 0
    step_agreement: float = 1.0
    worst_missed_depth: float = 0.0
    reference_samples: float = 0.0
    safefilter_time_s: float = 0.0
    reference_time_s: float = 0.0
    unsafe_cases: list[CrossCheckCase] = field(default_factory=list)
    missed_cases: list[CrossCheckCase] = field(default_factory=list)
    reject_cases: list[CrossCheckCase] = field(default_factory=list)

    @property
    def agreement(self) -> float:
        """Fraction of chunks whose collision verdicts agree."""
        return (self.both_collide + self.both_free) / self.n_chunks if self.n_chunks else 1.0

    @property
    def collision_rate(self) -> float:
        """Fraction of chunks that the reference finds colliding."""
        return (self.both_collide + self.missed) / self.n_chunks if self.n_chunks else 0.0

    def __str__(self) -> str:
        n = max(self.n_chunks, 1)
        rows = [
            ("chunks", f"{self.n_chunks}"),
            ("agreement", f"{100 * self.agreement:.1f} %"),
            ("step agreement", f"{100 * self.step_agreement:.1f} %"),
            ("reference collision rate", f"{100 * self.collision_rate:.1f} %"),
            ("both collide", f"{self.both_collide} ({100 * self.both_collide / n:.1f} %)"),
            ("both free", f"{self.both_free} ({100 * self.both_free / n:.1f} %)"),
            ("conservative rejects", f"{self.conservative_rejects} ({100 * self.conservative_rejects / n:.1f} %)"),
            ("missed (any depth)", f"{self.missed} (worst depth {1e3 * self.worst_missed_depth:.2f} mm)"),
            (f"unsafe passes (> {1e3 * self.tolerance_m:.1f} mm)", f"{self.unsafe_passes}"),
            ("reference samples / chunk", f"{self.reference_samples:.0f}"),
            ("safefilter time / chunk", f"{1e3 * self.safefilter_time_s:.2f} ms"),
            ("reference time / chunk", f"{1e3 * self.reference_time_s:.1f} ms"),
        ]
        width = max(len(label) for label, _ in rows)
        lines = [f"cross-check {self.robot}: safefilter vs PyBullet (dense)"]
        lines += [f"  {label:<{width}}  {value}" for label, value in rows]
        return "\n".join(lines)


def _random_chunk(rng: np.random.Generator, robot: Robot, q0: np.ndarray, k: int) -> np.ndarray:
    """K random-walk waypoints from q0, clipped to the limits.

    Step sizes are log-uniform over 0.01..0.4 rad per waypoint (prismatic joints: that fraction of their range), so
    most chunks move a little and some sweep a link 0.2-0.5 m between two waypoints: enough to tunnel through a
    thin box that no waypoint touches.
    """
    sigma = math.exp(rng.uniform(math.log(0.01), math.log(0.4)))
    scale = np.where(robot.is_prismatic(), robot.upper - robot.lower, 1.0)
    steps = sigma * scale * rng.standard_normal((k, robot.nq))
    return np.clip(q0 + np.cumsum(steps, axis=0), robot.lower, robot.upper)


def _collision_free(checker: KinematicChecker, q: np.ndarray) -> bool:
    verdict = checker.check_path(np.vstack([q, q]))
    return not any(v.kind in COLLISION_KINDS for v in verdict.reasons)


def _place_obstacles(
    rng: np.random.Generator, robot: Robot, scene: Scene, names: list[str], path: np.ndarray, frames: list[int]
) -> None:
    """Move each obstacle next to a link origin at a random point of the path, so that a fair share collide."""
    model, data = robot.model, robot.data
    for name in names:
        k = int(rng.integers(0, path.shape[0] - 1))
        q = path[k] + rng.uniform(0.2, 1.0) * (path[k + 1] - path[k])
        pin.framesForwardKinematics(model, data, q)
        centre = data.oMf[int(rng.choice(frames))].translation
        direction = rng.standard_normal(3)
        offset = direction / np.linalg.norm(direction) * rng.uniform(0.1, 0.4)
        axis = rng.standard_normal(3)
        rotation = pin.exp3(axis / np.linalg.norm(axis) * rng.uniform(0, math.pi))
        pose = np.eye(4)
        pose[:3, :3] = rotation
        pose[:3, 3] = centre + offset
        scene.set_pose(name, pose)


def crosscheck(
    robot_name: str,
    n_chunks: int,
    seed: int,
    n_boxes: int = 10,
    tolerance_m: float = 0.005,
    K: int = 5,
    *,
    n_obstacles: int = 2,
    chunks_per_scene: int | None = None,
    resolution_m: float = 0.002,
) -> CrossCheckReport:
    """Compare the checker's collision verdicts with the dense PyBullet reference on random chunks.

    Each scene is a table with ``n_boxes`` random boxes (``Scene.table_with_boxes``) plus ``n_obstacles`` thin
    boxes (5-20 mm thick, 5-30 cm wide) that are moved, before each chunk, next to a link of the robot at a random
    point of that chunk's path; one PyBullet world serves all the chunks of a scene. Each chunk starts at a
    uniformly random configuration that the checker finds collision-free, and holds K random-walk waypoints
    (:func:`_random_chunk`). The checker runs with margins 0, the sweep on, and velocity and acceleration limits
    that never bind; waypoints are clipped to the position limits, so only collision verdicts are compared.

    Args:
        robot_name: A preset (``panda`` or ``ur5``).
        n_chunks: Chunks to compare.
        seed: Seed of everything random.
        n_boxes: Random boxes on the table per scene.
        tolerance_m: A checker pass on a chunk that the reference finds penetrating deeper than this [m] is an
            unsafe pass; shallower misses come from the engines' 1 mm margin differences.
        K: Waypoints per chunk.
        n_obstacles: Thin boxes placed along each chunk's path.
        chunks_per_scene: Chunks per scene; default ``max(5, ceil(n_chunks / 20))``.
        resolution_m: The reference's sampling resolution [m] (link-origin travel between samples).

    Returns:
        The report; ``unsafe_cases`` and ``missed_cases`` hold what it takes to replay each disagreement.
    """
    rng = np.random.default_rng(seed)
    robot = Robot.from_preset(robot_name, velocity_limit=1e6, acceleration_limit=1e6)
    per_scene = chunks_per_scene or max(5, math.ceil(n_chunks / 20))
    frames = sorted({g.parentFrame for g in robot.collision_model.geometryObjects if g.parentJoint != 0})
    report = CrossCheckReport(robot=robot_name, n_chunks=0, tolerance_m=tolerance_m)
    steps_agree = steps_total = 0
    sf_time = ref_time = samples = 0.0
    while report.n_chunks < n_chunks:
        scene = Scene.table_with_boxes(n_boxes, seed=int(rng.integers(2**31)))
        obstacles = [f"obstacle{i}" for i in range(n_obstacles)]
        for name in obstacles:
            size = rng.uniform(0.05, 0.30, size=3)
            size[rng.integers(3)] = rng.uniform(0.005, 0.02)
            # Parked far away until a chunk needs it: structure (not pose) changes would rebuild both engines.
            scene.add_box(name, size, ((10.0, 10.0, 10.0), (0, 0, 0, 1)))
        checker = KinematicChecker(robot, scene, JointPosition(dt=0.05), margin=0.0, self_margin=0.0)
        with PyBulletReference(robot, scene, margin=0.0, self_margin=0.0) as reference:
            for _ in range(min(per_scene, n_chunks - report.n_chunks)):
                while True:
                    q0 = rng.uniform(robot.lower, robot.upper)
                    path = np.vstack([q0, _random_chunk(rng, robot, q0, K)])
                    _place_obstacles(rng, robot, scene, obstacles, path, frames)
                    if _collision_free(checker, q0):
                        break
                t = time.perf_counter()
                verdict = checker.check(path[1:], State(q=q0), complete=True)  # collisions even past a limit
                sf_time += time.perf_counter() - t
                truth = reference.check_path(path, resolution_m=resolution_m)
                ref_time += truth.elapsed_s
                samples += truth.samples

                collision_reasons = [v for v in verdict.reasons if v.kind in COLLISION_KINDS]
                sf_collides = bool(collision_reasons)
                steps_agree += int(np.sum(verdict.flags == truth.step_flags))
                steps_total += K
                case = CrossCheckCase(
                    index=report.n_chunks,
                    path=path,
                    scene=scene.to_dict(),
                    safefilter_collides=sf_collides,
                    safefilter_min_distance=verdict.min_distance,
                    safefilter_reasons=[str(v) for v in collision_reasons],
                    reference_min_distance=truth.min_distance,
                    reference_pair=truth.closest_pair,
                    reference_steps=truth.step_flags,
                )
                if sf_collides and truth.collides:
                    report.both_collide += 1
                elif not sf_collides and not truth.collides:
                    report.both_free += 1
                elif sf_collides:
                    report.conservative_rejects += 1
                    if len(report.reject_cases) < 20:
                        report.reject_cases.append(case)
                else:
                    report.missed += 1
                    report.missed_cases.append(case)
                    report.worst_missed_depth = max(report.worst_missed_depth, -truth.min_distance)
                    if truth.min_distance < -tolerance_m:
                        report.unsafe_passes += 1
                        report.unsafe_cases.append(case)
                report.n_chunks += 1
    if report.n_chunks:
        report.step_agreement = steps_agree / steps_total
        report.safefilter_time_s = sf_time / report.n_chunks
        report.reference_time_s = ref_time / report.n_chunks
        report.reference_samples = samples / report.n_chunks
    return report
