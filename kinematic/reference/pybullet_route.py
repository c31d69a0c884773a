"""An independent second collision engine (PyBullet), and a cross-check of the kinematic checker against it.

:class:`PyBulletReference` rebuilds a :class:`~safefilter.Robot` and a :class:`~safefilter.Scene` in a private
PyBullet world and answers the same questions as the checker's collision layer, over the *same* pair set, by dense
sampling instead of certified sweeping. It serves two purposes:

- ground truth for :func:`crosscheck`, which compares the checker's collision verdicts with it on random chunks;
- the baseline of a benchmark: the way a user would check a chunk without safefilter (sample densely, query
  PyBullet at every sample).

Known, deliberate differences between the two engines:

- PyBullet adds a 1 mm collision margin around each convex hull, so hull distances come out about 1 mm smaller
  than coal's (PyBullet is the more conservative there); it rounds box and cylinder edges by the same margin, so
  distances to edges and corners come out up to about 0.7 mm larger (PyBullet is the less conservative there).
- Sampling can miss a contact shallower than the motion between two samples; the certified sweep cannot.
- Attached objects are ignored: the reference world holds only the robot and the static objects.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
import pybullet

from safefilter.core import COLLISION_KINDS, State
from safefilter.kinematic.action_space import JointPosition
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene, SceneObject, matrix_to_quat_xyzw

# Each segment's travel is measured along this many sub-steps, so that an arc counts for its length, not its chord.
_TRAVEL_SUBSTEPS = 8


@dataclass
class ReferenceResult:
    """The reference engine's verdict on a joint path.

    Attributes:
        collides: True when some sample is closer than its pair's threshold.
        min_distance: Smallest signed distance [m] over all samples after q_0 and all pairs (negative is
            penetration); clipped at the query radius ``max_distance``.
        step_flags: K booleans; entry k-1 is True when a sample in (q_{k-1}, q_k] is closer than its threshold.
        samples: Number of configurations evaluated.
        closest_pair: ``(name_a, name_b)`` of the pair that reached ``min_distance``, or None.
        elapsed_s: Wall time of the check [s].
    """

    collides: bool
    min_distance: float
    step_flags: np.ndarray
    samples: int
    closest_pair: tuple[str, str] | None = None
    elapsed_s: float = 0.0


class PyBulletReference:
    """A robot and the static objects of a scene, in a private PyBullet world, with safefilter's pair set.

    Pairs, in order: the robot's self pairs (``robot.self_pairs``, mapped from geometries to links and
    deduplicated, because PyBullet collides links, not geometries), then every robot link that carries collision
    geometry and is not fixed to the world against every static scene object. Attached objects are ignored.

    Args:
        robot: The robot; its URDF is loaded with a fixed base at the origin, like the Pinocchio model.
        scene: The scene; only objects with ``attached_to is None`` are built.
        margin: Clearance to keep from scene objects [m].
        self_margin: Clearance to keep between robot parts [m].

    Attributes:
        robot: The robot.
        scene: The scene.
        pair_names: ``(link_a, link_b)`` for self pairs, ``(link, object)`` for scene pairs.
        pair_is_self: True for self pairs, shape (P,).
        pair_threshold: Distance each pair must keep [m] (margin plus the links' ``link_margin``), shape (P,).
    """

    def __init__(self, robot: Robot, scene: Scene, margin: float = 0.0, self_margin: float = 0.0) -> None:
        self.robot = robot
        self.scene = scene
        self._client: int | None = None
        self._client = pybullet.connect(pybullet.DIRECT)
        try:
            self._build(robot, scene, margin, self_margin)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------------------------------- building
    def _build(self, robot: Robot, scene: Scene, margin: float, self_margin: float) -> None:
        cid = self._client
        # The rewritten URDF is only read while loading: mesh paths in it are absolute, so the folder can go.
        with tempfile.TemporaryDirectory(prefix="safefilter_pybullet_") as folder:
            urdf = robot.urdf_with_absolute_paths(folder)
            self._body = pybullet.loadURDF(
                str(urdf), basePosition=(0, 0, 0), baseOrientation=(0, 0, 0, 1), useFixedBase=True, physicsClientId=cid
            )
        link_index = {pybullet.getBodyInfo(self._body, physicsClientId=cid)[0].decode(): -1}
        joint_index: dict[str, int] = {}
        for j in range(pybullet.getNumJoints(self._body, physicsClientId=cid)):
            info = pybullet.getJointInfo(self._body, j, physicsClientId=cid)
            joint_index[info[1].decode()] = j
            link_index[info[12].decode()] = j
        missing = [name for name in robot.joint_names if name not in joint_index]
        if missing:
            raise ValueError(f"PyBullet model of {robot.name} lacks the joints {missing}")
        self._joint_ids = [joint_index[name] for name in robot.joint_names]
        self._link_index = link_index

        # safefilter adds per-geometry margins; a PyBullet link holds all its geometries, so take the largest.
        link_margin: dict[str, float] = {}
        for link, extra in zip(robot.geometry_links, robot.link_margin):
            link_margin[link] = max(link_margin.get(link, 0.0), float(extra))

        names: list[tuple[str, str]] = []
        is_self: list[bool] = []
        threshold: list[float] = []
        self._self_links: list[tuple[int, int]] = []
        seen: set[frozenset[str]] = set()
        for a, b in robot.self_pairs:
            la, lb = robot.geometry_links[a], robot.geometry_links[b]
            key = frozenset((la, lb))
            if la == lb or key in seen:
                continue
            seen.add(key)
            self._self_links.append((link_index[la], link_index[lb]))
            names.append((la, lb))
            is_self.append(True)
            threshold.append(self_margin + link_margin[la] + link_margin[lb])

        moving_links: list[str] = []
        for link, geometry in zip(robot.geometry_links, robot.collision_model.geometryObjects):
            if geometry.parentJoint != 0 and link not in moving_links:
                moving_links.append(link)
        self._objects: list[tuple[SceneObject, int]] = []
        for obj in scene:
            if obj.attached_to is None:
                self._objects.append((obj, self._build_object(obj)))
        # PyBullet answers one query per (robot, object) for all links at once; this maps its answers to pairs.
        self._scene_slot: list[dict[int, int]] = []
        for obj, _ in self._objects:
            slots: dict[int, int] = {}
            for link in moving_links:
                slots[link_index[link]] = len(names)
                names.append((link, obj.name))
                is_self.append(False)
                threshold.append(margin + link_margin[link])
            self._scene_slot.append(slots)
        self.pair_names = names
        self.pair_is_self = np.array(is_self, dtype=bool)
        self.pair_threshold = np.array(threshold, dtype=np.float64)
        self._pose_version = scene.pose_version

    def _build_object(self, obj: SceneObject) -> int:
        cid = self._client
        params = obj.params
        if obj.shape == "box":
            shape = pybullet.createCollisionShape(
                pybullet.GEOM_BOX, halfExtents=[0.5 * s for s in params["size"]], physicsClientId=cid
            )
        elif obj.shape == "sphere":
            shape = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=params["radius"], physicsClientId=cid)
        elif obj.shape in ("cylinder", "capsule"):
            kind = pybullet.GEOM_CYLINDER if obj.shape == "cylinder" else pybullet.GEOM_CAPSULE
            shape = pybullet.createCollisionShape(
                kind, radius=params["radius"], height=params["length"], physicsClientId=cid
            )
        elif obj.shape == "mesh":
            shape = pybullet.createCollisionShape(
                pybullet.GEOM_MESH, fileName=params["path"], meshScale=[params["scale"]] * 3, physicsClientId=cid
            )
        else:
            raise ValueError(f"scene object {obj.name!r}: unsupported shape {obj.shape!r}")
        if shape < 0:
            raise ValueError(f"scene object {obj.name!r}: PyBullet could not build its {obj.shape} shape")
        return pybullet.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=shape,
            basePosition=obj.pose[:3, 3].tolist(),
            baseOrientation=matrix_to_quat_xyzw(obj.pose[:3, :3]).tolist(),
            physicsClientId=cid,
        )

    def sync_poses(self) -> None:
        """Move the static objects to the scene's current poses (no rebuild; only poses may have changed)."""
        if self._pose_version == self.scene.pose_version:
            return
        for obj, body in self._objects:
            pybullet.resetBasePositionAndOrientation(
                body,
                obj.pose[:3, 3].tolist(),
                matrix_to_quat_xyzw(obj.pose[:3, :3]).tolist(),
                physicsClientId=self._client,
            )
        self._pose_version = self.scene.pose_version

    def close(self) -> None:
        """Disconnect the private PyBullet client; safe to call twice."""
        client, self._client = getattr(self, "_client", None), None
        if client is not None:
            try:
                pybullet.disconnect(physicsClientId=client)
            except pybullet.error:
                pass

    def __del__(self) -> None:
        # At interpreter shutdown the pybullet module may already be gone; leaking a DIRECT client then is harmless.
        try:
            self.close()
        except Exception:
            pass

    def __enter__(self) -> PyBulletReference:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------- queries
    @property
    def n_pairs(self) -> int:
        return len(self.pair_names)

    def set_configuration(self, q: np.ndarray) -> None:
        """Place the robot at joint positions q [rad] or [m], shape (nq,)."""
        for joint, value in zip(self._joint_ids, q):
            pybullet.resetJointState(self._body, joint, float(value), physicsClientId=self._client)

    def pair_distances(self, q: np.ndarray, max_distance: float = 1.0) -> np.ndarray:
        """Signed distance [m] of every pair at q (negative is penetration), shape (P,).

        Args:
            q: Joint positions, shape (nq,).
            max_distance: Query radius [m]; pairs farther apart than it report ``max_distance``.
        """
        self.sync_poses()
        self.set_configuration(q)
        cid, body = self._client, self._body
        out = np.full(self.n_pairs, float(max_distance))
        closest = pybullet.getClosestPoints
        for i, (la, lb) in enumerate(self._self_links):
            points = closest(body, body, max_distance, linkIndexA=la, linkIndexB=lb, physicsClientId=cid)
            if points:
                out[i] = min(out[i], min(point[8] for point in points))
        for (_, obj_body), slots in zip(self._objects, self._scene_slot):
            for point in closest(body, obj_body, max_distance, physicsClientId=cid):
                slot = slots.get(point[3])
                # Links fixed to the world (the base) are no pair: no motion changes their distance.
                if slot is not None and point[8] < out[slot]:
                    out[slot] = point[8]
        return out

    def min_distance(self, q: np.ndarray, max_distance: float = 1.0) -> float:
        """Smallest signed distance [m] over all pairs at q, clipped at ``max_distance``."""
        if self.n_pairs == 0:
            return math.inf
        return float(self.pair_distances(q, max_distance).min())

    def travel(self, q_a: np.ndarray, q_b: np.ndarray) -> float:
        """Largest Cartesian path length [m] of any link origin (the end effector's included) from q_a to q_b.

        Taking every link origin, not only the end effector, keeps the sampling dense where an elbow sweeps
        while the hand barely moves. Each path length is summed over a few sub-steps so that an arc is not
        measured by its chord.
        """
        model, data = self.robot.model, self.robot.data
        frames = self._body_frames()
        previous = None
        total = np.zeros(len(frames))
        for s in np.linspace(0.0, 1.0, _TRAVEL_SUBSTEPS + 1):
            pin.framesForwardKinematics(model, data, q_a + s * (q_b - q_a))
            positions = np.array([data.oMf[f].translation for f in frames])
            if previous is not None:
                total += np.linalg.norm(positions - previous, axis=1)
            previous = positions
        return float(total.max())

    def _body_frames(self) -> list[int]:
        if not hasattr(self, "_frames"):
            model = self.robot.model
            self._frames = [i for i, f in enumerate(model.frames) if f.type == pin.FrameType.BODY]
            self._frames.append(self.robot.ee_frame_id)
        return self._frames

    def check_path(self, path: np.ndarray, resolution_m: float = 0.01, max_distance: float = 0.05) -> ReferenceResult:
        """Check a joint path q_0..q_K by dense sampling of each straight joint-space segment.

        Each segment q_{k-1} -> q_k is cut into n = max(1, ceil(travel / resolution_m)) equal joint steps, where
        travel is the largest path length of any link origin (see :meth:`travel`); the samples at fractions
        1/n, ..., 1 are checked, so q_0 itself is not. Joint limits are not checked.

        Args:
            path: Joint path, shape (K+1, nq).
            resolution_m: Largest Cartesian motion of any link origin between consecutive samples [m].
            max_distance: Query radius [m]; larger values make ``min_distance`` meaningful farther out, and the
                check slower.

        Returns:
            The verdict, per-step flags and the smallest distance found.
        """
        t_start = time.perf_counter()
        path = np.asarray(path, dtype=np.float64)
        if path.ndim != 2 or path.shape[0] < 2 or path.shape[1] != self.robot.nq:
            raise ValueError(f"path: expected shape (K+1, {self.robot.nq}) with K >= 1, got {path.shape}")
        if resolution_m <= 0:
            raise ValueError(f"resolution_m: expected a value > 0 [m], got {resolution_m}")
        n_steps = path.shape[0] - 1
        flags = np.zeros(n_steps, dtype=bool)
        best, best_pair, samples = math.inf, None, 0
        for k in range(n_steps):
            q_a, q_b = path[k], path[k + 1]
            n = max(1, math.ceil(self.travel(q_a, q_b) / resolution_m))
            for i in range(1, n + 1):
                distances = self.pair_distances(q_a + (i / n) * (q_b - q_a), max_distance)
                samples += 1
                if self.n_pairs == 0:
                    continue
                if np.any(distances < self.pair_threshold):
                    flags[k] = True
                j = int(np.argmin(distances))
                if distances[j] < best:
                    best, best_pair = float(distances[j]), self.pair_names[j]
        return ReferenceResult(
            collides=bool(flags.any()),
            min_distance=best,
            step_flags=flags,
            samples=samples,
            closest_pair=best_pair,
            elapsed_s=time.perf_counter() - t_start,
        )


# ------------------------------------------------------------------------------------------------ cross-check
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
                verdict = checker.check(path[1:], State(q=q0))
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
