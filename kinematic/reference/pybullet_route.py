"""An independent second collision engine (PyBullet), for cross-checks of the kinematic checker.

:class:`PyBulletReference` rebuilds a :class:`~safefilter.Robot` and a :class:`~safefilter.Scene` in a private
PyBullet world and answers the same questions as the checker's collision layer, over the *same* pair set, by dense
sampling instead of certified sweeping. It serves two purposes:

- ground truth for :func:`safefilter.eval.crosscheck.crosscheck`, which compares the checker's collision verdicts
  with it on random chunks;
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
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pybullet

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

    def check_path(
        self,
        path: np.ndarray,
        resolution_m: float = 0.01,
        max_distance: float = 0.05,
        samples_per_segment: int | None = None,
    ) -> ReferenceResult:
        """Check a joint path q_0..q_K by dense sampling of each straight joint-space segment.

        Each segment q_{k-1} -> q_k is cut into n = max(1, ceil(travel / resolution_m)) equal joint steps, where
        travel is the largest path length of any link origin (see :meth:`travel`), or into n =
        ``samples_per_segment`` when given; the samples at fractions 1/n, ..., 1 are checked, so q_0 itself is not.
        Joint limits are not checked.

        Args:
            path: Joint path, shape (K+1, nq).
            resolution_m: Largest Cartesian motion of any link origin between consecutive samples [m].
            samples_per_segment: A fixed number of samples per segment instead (``resolution_m`` is then unused).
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
        if samples_per_segment is not None and samples_per_segment < 1:
            raise ValueError(f"samples_per_segment: expected >= 1, got {samples_per_segment}")
        n_steps = path.shape[0] - 1
        flags = np.zeros(n_steps, dtype=bool)
        best, best_pair, samples = math.inf, None, 0
        for k in range(n_steps):
            q_a, q_b = path[k], path[k + 1]
            n = samples_per_segment or max(1, math.ceil(self.travel(q_a, q_b) / resolution_m))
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
