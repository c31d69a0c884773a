"""Collision pairs, a bounding-sphere broadphase, exact coal distances and per-geometry motion bounds.

:class:`CollisionModel` compiles a robot and a scene into one Pinocchio ``GeometryModel`` once; checking then only
runs forward kinematics, vectorised sphere bounds, and coal distances on the pairs that the bounds cannot clear.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from safefilter.core import InputError, ViolationKind
from safefilter.kinematic import _kernels
from safefilter.kinematic.chain import compiled_chain
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene


@dataclass(frozen=True)
class WitnessPoints:
    """The closest points of one pair at one configuration.

    Attributes:
        distance: Signed distance [m]; negative is penetration depth.
        point_a: Closest point on geometry a, world frame [m].
        point_b: Closest point on geometry b, world frame [m].
        normal: Unit vector from a to b, world frame.
    """

    distance: float
    point_a: np.ndarray
    point_b: np.ndarray
    normal: np.ndarray


class CollisionModel:
    """Robot and scene geometry compiled into one pair set.

    Pairs, in order: the robot's self pairs; each moving robot geometry against each static scene object; each
    attached object against each static object and against the robot geometries it may not touch. Pairs whose two
    geometries are both fixed in the world are left out: no motion can change them.

    Attributes:
        geometry_model: Robot geometries followed by the scene objects.
        pair_a: First geometry of each pair, shape (P,).
        pair_b: Second geometry of each pair, shape (P,).
        pair_margin: Clearance each pair must keep [m], shape (P,): ``margin`` for robot against scene,
            ``attached_margin`` (default ``margin``) for an attached object against the scene, ``self_margin``
            between robot parts and for an attached object against the robot. A static object named in
            ``object_margins`` keeps its own clearance from the robot instead of ``margin`` (and from an attached
            object where that is smaller than ``attached_margin``).
        pair_kind: ``self_collision`` or ``scene_collision`` per pair.
        pair_names: ``(name_a, name_b)`` per pair, robot geometries named by their link.
        sphere_center: Bounding-sphere centres in each geometry's parent-joint frame [m], shape (G, 3).
        sphere_radius: Bounding-sphere radii [m], shape (G,).
        parent_joint: Parent joint of each geometry, shape (G,).
    """

    def __init__(
        self,
        robot: Robot,
        scene: Scene,
        margin: float,
        self_margin: float,
        attached_margin: float | None = None,
        object_margins: Mapping[str, float] | None = None,
    ) -> None:
        self.robot = robot
        self.scene = scene
        model = robot.model
        self.data = model.createData()
        geometry_model = robot.collision_model.copy()
        geometry_model.removeAllCollisionPairs()
        n_robot = geometry_model.ngeoms
        names = list(robot.geometry_links)
        link_margin = list(robot.link_margin)
        self.scene_ids: dict[str, int] = {}
        attached: list[tuple[int, str, tuple[str, ...]]] = []
        for obj in scene:
            if obj.attached_to is None:
                placement = pin.SE3(obj.pose)
                parent_joint, parent_frame = 0, 0
            else:
                if not model.existFrame(obj.attached_to):
                    raise InputError(f"scene object {obj.name!r}: attached_to link {obj.attached_to!r} is not a frame")
                parent_frame = int(model.getFrameId(obj.attached_to))
                frame = model.frames[parent_frame]
                parent_joint = int(frame.parentJoint)
                placement = frame.placement * pin.SE3(obj.pose)
            gid = geometry_model.addGeometryObject(
                pin.GeometryObject(obj.name, parent_joint, parent_frame, placement, obj.geometry)
            )
            self.scene_ids[obj.name] = gid
            names.append(obj.name)
            link_margin.append(0.0)
            if obj.attached_to is not None:
                attached.append((gid, obj.attached_to, obj.touch_links))
        self.geometry_model = geometry_model
        self.n_robot = n_robot
        objects = geometry_model.geometryObjects
        self.parent_joint = np.array([g.parentJoint for g in objects], dtype=int)
        self.geometry_names = names

        pairs: list[tuple[int, int, ViolationKind, float]] = []
        for a, b in robot.self_pairs:
            pairs.append((a, b, ViolationKind.SELF_COLLISION, self_margin))
        static = [gid for gid in self.scene_ids.values() if self.parent_joint[gid] == 0]
        own = _object_margins(object_margins, {names[o] for o in static})
        for g in range(n_robot):
            if self.parent_joint[g] != 0:
                pairs.extend((g, o, ViolationKind.SCENE_COLLISION, own.get(names[o], margin)) for o in static)
        held_margin = margin if attached_margin is None else attached_margin
        for gid, link, touch in attached:
            pairs.extend(
                (gid, o, ViolationKind.SCENE_COLLISION, min(held_margin, own.get(names[o], held_margin)))
                for o in static
            )
            allowed = {link, *touch, *robot.touch_links}
            for g in range(n_robot):
                if robot.geometry_links[g] not in allowed:
                    pairs.append((g, gid, ViolationKind.SELF_COLLISION, self_margin))
        self.pair_a = np.array([p[0] for p in pairs], dtype=int)
        self.pair_b = np.array([p[1] for p in pairs], dtype=int)
        self.pair_kind = [p[2] for p in pairs]
        self.pair_is_self = np.array([p[2] is ViolationKind.SELF_COLLISION for p in pairs], dtype=bool)
        margins = np.array(link_margin)
        self.pair_margin = np.array([p[3] for p in pairs], dtype=np.float64).reshape(-1)
        if len(pairs):
            self.pair_margin = self.pair_margin + margins[self.pair_a] + margins[self.pair_b]
        self.pair_names = [(names[a], names[b]) for a, b, _, _ in pairs]
        self._margin_of: dict[tuple[str, str], float] = {}
        for pair, value in zip(self.pair_names, self.pair_margin.tolist(), strict=True):
            self._margin_of[pair] = max(value, self._margin_of.get(pair, 0.0))
        for a, b, _, _ in pairs:
            geometry_model.addCollisionPair(pin.CollisionPair(int(a), int(b)))
        self.geometry_data = geometry_model.createData()
        for request in self.geometry_data.distanceRequests:
            request.enable_signed_distance = True

        centers, radii = [], []
        # Each geometry's bounding-sphere centre in its own frame, kept: a scene object's `geometry` is a clone.
        self._aabb_center = np.array([np.asarray(g.geometry.aabb_center, dtype=np.float64) for g in objects])
        for g, aabb_center in zip(objects, self._aabb_center):
            local = g.placement.act(aabb_center)
            centers.append(local)
            radii.append(float(g.geometry.aabb_radius))
        self.sphere_center = np.array(centers).reshape(-1, 3)
        self.sphere_radius = np.array(radii)
        self._pair_radius = self.sphere_radius[self.pair_a] + self.sphere_radius[self.pair_b]
        self._sphere_center_h = np.hstack([self.sphere_center, np.ones((len(radii), 1))])
        # Pairs against a static object also get a sphere-to-box bound in the object's frame: far tighter than
        # two spheres for large flat objects such as a table top.
        self._box_pairs = np.nonzero(self.parent_joint[self.pair_b] == 0)[0]
        self._box_row = np.full(len(self.pair_a), -1, dtype=np.int64)  # each pair's row in _pair_box, or -1
        self._box_row[self._box_pairs] = np.arange(len(self._box_pairs))
        self._box_rotation = np.zeros((len(objects), 3, 3))
        self._box_translation = np.zeros((len(objects), 3))
        self._box_center = np.zeros((len(objects), 3))
        self._box_half = np.zeros((len(objects), 3))
        for gid, g in enumerate(objects):
            box = g.geometry.aabb_local
            self._box_center[gid] = 0.5 * (np.array(box.min_) + np.array(box.max_))
            self._box_half[gid] = 0.5 * (np.array(box.max_) - np.array(box.min_))
        self._placements = np.tile(np.eye(4), (1, model.njoints, 1, 1))
        self._chain = compiled_chain(model)
        # Without the compiled chain the axes are unknown (zero): the motion bounds then measure from joint origins.
        self._local_axes = self._chain[3].copy() if self._chain is not None else np.zeros((model.njoints, 3))
        self._build_motion_bounds()
        self._pose_version = -1
        self._object_versions: dict[int, int] = {}
        self.sync_poses()
        # Load the compiled kernels now (once per process), not inside the first control-loop check.
        path = np.vstack([robot.home, robot.home])
        _, centers, origins = self.broadphase(path)
        self.segment_motion_bounds(path, centers, origins)
        first = np.zeros(min(1, self.n_pairs), dtype=np.int64)
        self.interval_bounds(path, np.zeros(1, dtype=np.int64), np.full(1, 0.5), first, first)

    # ----------------------------------------------------------------------------------------- motion bounds
    def _build_motion_bounds(self) -> None:
        """Coefficients r_{j,g} with max displacement of any point of geometry g <= sum_j r_{j,g} |dq_j|.

        For a revolute joint j above geometry g, a point p of g moves at most |p - o_j| |dq_j|, and
        |p - o_j| <= (chain of joint offsets from j to g's joint, plus prismatic travel) + |centre| + radius.
        A prismatic joint moves every point below it by exactly |dq_j|.
        """
        model = self.robot.model
        n_geometries, nq = len(self.parent_joint), self.robot.nq
        prismatic = self.robot.is_prismatic()
        self._prismatic = np.nonzero(prismatic)[0]
        chain_length = np.zeros((n_geometries, nq))
        travel_index = np.zeros((len(self._prismatic), n_geometries, nq))
        chain = np.zeros((n_geometries, nq), dtype=bool)
        below_index = np.zeros((n_geometries, nq, nq), dtype=bool)
        offset = np.array([np.linalg.norm(model.jointPlacements[j].translation) for j in range(model.njoints)])
        for g in range(n_geometries):
            joint = int(self.parent_joint[g])
            below: list[int] = []
            while joint > 0:
                iq = model.joints[joint].idx_q
                chain[g, iq] = True
                if not prismatic[iq]:
                    chain_length[g, iq] = sum(offset[k] for k in below)
                    for k in below:
                        kq = model.joints[k].idx_q
                        if prismatic[kq]:
                            travel_index[list(self._prismatic).index(kq), g, iq] = 1.0
                for k in below:
                    below_index[g, iq, model.joints[k].idx_q] = True
                below.append(joint)
                joint = int(model.parents[joint])
        self._chain_length = chain_length
        self._revolute_chain = chain & ~prismatic
        self._prismatic_chain = (chain & prismatic).astype(np.float64)
        self._below = below_index.astype(np.float64)
        self._revolute_q = ~prismatic
        self._joint_of_q = np.array([j for j in range(1, model.njoints)], dtype=int)
        self._travel_index = travel_index
        limits = np.maximum(np.abs(self.robot.position_lower), np.abs(self.robot.position_upper))
        self._limit_travel = limits[self._prismatic]
        # Joints above both geometries of a pair move them together and leave their distance unchanged, so a
        # pair's bound only sums the joints on one chain and not on the other.
        self._pair_mask_a = (chain[self.pair_a] & ~chain[self.pair_b]).astype(np.float64)
        self._pair_mask_b = (chain[self.pair_b] & ~chain[self.pair_a]).astype(np.float64)
        self._refresh_motion_base()

    def _refresh_motion_base(self) -> None:
        """The part of the coefficients that depends on each geometry's reach from its joint (cheap, vectorised)."""
        reach = np.linalg.norm(self.sphere_center, axis=1) + self.sphere_radius
        self._motion_base = self._revolute_chain * (reach[:, None] + self._chain_length) + self._prismatic_chain
        self.motion_coefficients = self.motion_coefficients_for(self._limit_travel)
        self.pair_coefficients = self.pair_coefficients_for(self.motion_coefficients)

    def motion_coefficients_for(self, travel: np.ndarray) -> np.ndarray:
        """Motion-bound coefficients (G, nq) given the largest |q| of each prismatic joint [m]."""
        if len(travel) == 0:
            return self._motion_base.copy()
        return self._motion_base + np.tensordot(travel, self._travel_index, axes=1)

    def pair_coefficients_for(self, coefficients: np.ndarray) -> np.ndarray:
        """Per-pair bound coefficients (P, nq): a pair's distance shrinks by at most ``coefficients @ |dq|``."""
        return coefficients[self.pair_a] * self._pair_mask_a + coefficients[self.pair_b] * self._pair_mask_b

    def coefficients_for_path(self, path: np.ndarray) -> np.ndarray:
        """Per-geometry coefficients (G, nq) valid along ``path`` (its prismatic joints may leave their limits)."""
        if len(self._prismatic) == 0:
            return self.motion_coefficients
        travel = np.abs(path[:, self._prismatic]).max(axis=0)
        if np.all(travel <= self._limit_travel):
            return self.motion_coefficients
        return self.motion_coefficients_for(np.maximum(travel, self._limit_travel))

    def pair_coefficients_for_path(self, path: np.ndarray) -> np.ndarray:
        """Per-pair coefficients (P, nq) valid along ``path``."""
        coefficients = self.coefficients_for_path(path)
        if coefficients is self.motion_coefficients:
            return self.pair_coefficients  # the usual case: every prismatic joint within its limits
        return self.pair_coefficients_for(coefficients)

    # ------------------------------------------------------------------------------------------ evaluation
    @property
    def n_pairs(self) -> int:
        return len(self.pair_a)

    def margin_of(self, pair: tuple[str, str]) -> float:
        """The clearance [m] that the pair named ``(name_a, name_b)`` (as in a violation) must keep.

        An unknown pair gets ``inf``: a caller that weighs a violation by its depth then treats it as too deep.
        """
        return self._margin_of.get(pair, float("inf"))

    def sync_poses(self) -> None:
        """Copy the scene's current object poses into the compiled model (no rebuild)."""
        if self._pose_version == self.scene.pose_version:
            return
        model = self.robot.model
        moved_attached = False
        for obj in self.scene:
            gid = self.scene_ids[obj.name]
            if self._object_versions.get(gid) == obj.version:
                continue
            self._object_versions[gid] = obj.version
            if obj.attached_to is None:
                rotation, translation = obj.pose[:3, :3], obj.pose[:3, 3]
                self.geometry_model.geometryObjects[gid].placement = pin.SE3(obj.pose)
                center = rotation @ self._aabb_center[gid] + translation
                self.sphere_center[gid] = center
                self._sphere_center_h[gid, :3] = center
                self._box_rotation[gid] = rotation
                self._box_translation[gid] = translation + rotation @ self._box_center[gid]
            else:
                frame = model.frames[model.getFrameId(obj.attached_to)]
                placement = frame.placement * pin.SE3(obj.pose)
                self.geometry_model.geometryObjects[gid].placement = placement
                self.sphere_center[gid] = placement.act(self._aabb_center[gid])
                self._sphere_center_h[gid, :3] = self.sphere_center[gid]
                moved_attached = True
        if moved_attached:
            # An attached object's reach from its joint enters the motion bounds; static objects do not.
            self._refresh_motion_base()
        # Gathered per pair once per pose change, not once per check.
        b = self.pair_b[self._box_pairs]
        self._pair_box = (
            self._box_pairs,
            self._box_rotation[b].copy(),
            self._box_translation[b].copy(),
            self._box_half[b].copy(),
        )
        self._pose_version = self.scene.pose_version

    def _placement_buffer(self, n: int) -> np.ndarray:
        """The (>= n, J, 4, 4) placement buffer, joint 0 the identity in every row."""
        if self._placements.shape[0] < n:
            self._placements = np.tile(np.eye(4), (n, self.robot.model.njoints, 1, 1))
        return self._placements

    def joint_placements(self, configurations: np.ndarray) -> np.ndarray:
        """World placements (S, J, 4, 4) of every joint for configurations (S, nq), joint 0 (the world) included."""
        n, njoints = configurations.shape[0], self.robot.model.njoints
        self._placement_buffer(n)
        if self._chain is not None:
            _kernels.joint_placements(configurations, *self._chain, self._placements)
            return self._placements[:n]
        model, data = self.robot.model, self.data
        # One `homogeneous` read per joint is the cheapest way out of Pinocchio (cheaper than FK in NumPy).
        for s in range(n):
            pin.forwardKinematics(model, data, configurations[s])
            placements, oMi = self._placements[s], data.oMi
            for j in range(1, njoints):
                placements[j] = oMi[j].homogeneous
        return self._placements[:n]

    def broadphase(self, configurations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pair lower bounds (S, P) [m], bounding-sphere centres (3, S, G) and joint origins (S, J, 3).

        See :meth:`sphere_lower_bounds` for what the bounds prove.
        """
        placements = self.joint_placements(configurations)
        return _kernels.sphere_bounds(
            placements,
            self.parent_joint,
            self._sphere_center_h,
            self.pair_a,
            self.pair_b,
            self.sphere_radius,
            self._pair_radius,
            *self._pair_box,
        )

    def interval_bounds(
        self, path: np.ndarray, segment: np.ndarray, fraction: np.ndarray, config: np.ndarray, pair: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Configurations on the segments of a path, and the broadphase bound of listed pairs there.

        :math:`q_m = q_{k_m} + s_m (q_{k_m + 1} - q_{k_m})` for ``k = segment`` and ``s = fraction``; entry i is the
        bound of pair ``pair[i]`` at :math:`q_{config[i]}`, bitwise the value of
        ``broadphase(q)[0][config, pair]``, but only the listed pairs' spheres are placed (the sweep's midpoints).

        Returns:
            ``(q (M, nq), bounds (n,) [m])``.
        """
        box = self._pair_box
        geometry = (self.parent_joint, self._sphere_center_h, self.pair_a, self.pair_b, self.sphere_radius)
        geometry += (self._pair_radius, self._box_row, box[1], box[2], box[3])
        if self._chain is not None:
            placements = self._placement_buffer(len(segment))
            return _kernels.interval_bounds(path, segment, fraction, config, pair, self._chain, placements, geometry)
        q = path[segment] + fraction[:, None] * (path[segment + 1] - path[segment])
        return q, _kernels.listed_pair_bounds(self.joint_placements(q), config, pair, geometry)

    def sphere_lower_bounds(self, configurations: np.ndarray) -> np.ndarray:
        """Lower bounds on every pair's signed distance [m], from bounding spheres and object boxes.

        A bound at or above a pair's margin proves the pair clear by that much. A bound below it proves nothing for
        a penetrating pair (the sphere-to-box bound may then exceed the signed distance) and must be resolved with
        :meth:`distances`, as the checker does.

        Args:
            configurations: One configuration (nq,) or a batch (S, nq).

        Returns:
            Shape (P,) or (S, P).
        """
        bounds = self.broadphase(np.atleast_2d(configurations))[0]
        return bounds[0] if configurations.ndim == 1 else bounds

    def place(self, q: np.ndarray) -> None:
        """Forward kinematics and world placements of every geometry at q."""
        pin.forwardKinematics(self.robot.model, self.data, q)
        pin.updateGeometryPlacements(self.robot.model, self.data, self.geometry_model, self.geometry_data)

    def distances(self, q: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        """Exact signed distances [m] of the given pair indices at q (coal GJK/EPA)."""
        self.place(q)
        return _fail_closed(self._placed_distances(pairs.tolist()))

    def grouped_distances(
        self, configurations: np.ndarray, config: np.ndarray, pairs: np.ndarray, ends: np.ndarray
    ) -> np.ndarray:
        """Exact signed distances [m] of pair ``pairs[i]`` at ``configurations[config[i]]``, placing once per run.

        The entries come in runs of one configuration each, run r ending before index ``ends[r]`` (as
        ``np.nonzero`` of a (configuration, pair) mask gives them): :meth:`distances` for every run, in one call.
        """
        pair_list, values, begin = pairs.tolist(), [], 0
        for end in ends.tolist():
            self.place(configurations[config[begin]])
            values += self._placed_distances(pair_list[begin:end])
            begin = end
        return _fail_closed(values)

    def _placed_distances(self, pairs: list[int]) -> list[float]:
        geometry_model, geometry_data = self.geometry_model, self.geometry_data
        return [pin.computeDistance(geometry_model, geometry_data, pair).min_distance for pair in pairs]

    def witness_points(self, q: np.ndarray, pair: int) -> WitnessPoints:
        """Signed distance and closest points of one pair at q."""
        self.place(q)
        result = pin.computeDistance(self.geometry_model, self.geometry_data, int(pair))
        point_a = np.array(result.getNearestPoint1())
        point_b = np.array(result.getNearestPoint2())
        normal = np.array(result.normal)
        return WitnessPoints(float(result.min_distance), point_a, point_b, normal)

    def distance_gradients(
        self, q: np.ndarray, pairs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, list[WitnessPoints]]:
        """Signed distances, their gradients in q, and witness points of the given pairs at q.

        With witness points :math:`p_a, p_b` and unit normal :math:`n` (from a to b, :math:`p_b - p_a = d\\,n`), each
        point moving with its geometry's parent joint,

        .. math::

            \nabla_q d = n^\top (J_b(p_b) - J_a(p_a)), \\qquad J_x(p) = J^v_x - [p - o_x]_\times J^\\omega_x,

        where :math:`(J^v_x, J^\\omega_x)` is the parent joint's Jacobian in LOCAL_WORLD_ALIGNED and :math:`o_x` its
        origin. Objects fixed in the world have :math:`J_x = 0`.

        Returns:
            (distances (n,), gradients (n, nq), witness points).
        """
        model, data = self.robot.model, self.data
        self.place(q)
        pin.computeJointJacobians(model, data, q)
        jacobians: dict[int, np.ndarray] = {}

        def normal_row(joint: int, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
            """:math:`n^\\top J_x(p) = n^\\top J^v - (n \\times (p - o))^\\top J^\\omega`: one cross product of
            3-vectors instead of one per column."""
            if joint == 0:
                return np.zeros(model.nv)
            if joint not in jacobians:
                jacobians[joint] = pin.getJointJacobian(model, data, joint, pin.LOCAL_WORLD_ALIGNED)
            jacobian = jacobians[joint]
            lx, ly, lz = (point - data.oMi[joint].translation).tolist()
            nx, ny, nz = normal.tolist()
            moment = np.array([ny * lz - nz * ly, nz * lx - nx * lz, nx * ly - ny * lx])
            return normal @ jacobian[:3] - moment @ jacobian[3:]

        distances = np.empty(len(pairs))
        gradients = np.empty((len(pairs), model.nv))
        witnesses = []
        for i, pair in enumerate(pairs.tolist()):
            result = pin.computeDistance(self.geometry_model, self.geometry_data, pair)
            witness = WitnessPoints(
                float(result.min_distance),
                np.array(result.getNearestPoint1()),
                np.array(result.getNearestPoint2()),
                np.array(result.normal),
            )
            a, b = self.pair_a[pair], self.pair_b[pair]
            row_a = normal_row(int(self.parent_joint[a]), witness.point_a, witness.normal)
            row_b = normal_row(int(self.parent_joint[b]), witness.point_b, witness.normal)
            distances[i] = witness.distance
            gradients[i] = row_b - row_a
            witnesses.append(witness)
        return distances, gradients, witnesses

    def segment_motion_bounds(
        self,
        path: np.ndarray,
        centers: np.ndarray,
        origins: np.ndarray,
        steps: np.ndarray | None = None,
        entries: np.ndarray | None = None,
    ) -> np.ndarray:
        """Per-pair motion bounds M (K, P) [m] of each segment, tightened by the configuration at its start.

        A revolute joint j's coefficient r_{j,g} bounds |p - o_j| over the segment. Besides the chain bound of
        :meth:`motion_coefficients_for`, it is bounded by the distance at the segment's start plus how far p can
        move relative to o_j, which only the joints below j can do:

        .. math::

            |p(s) - o_j(s)| \\le |c_g(0) - o_j(0)| + \\rho_g + \\sum_{i \\text{ below } j} r_{i,g} |\\Delta q_i|.

        Args:
            path: q_0..q_K, shape (K+1, nq).
            centers: Bounding-sphere centres at q_0..q_K, shape (3, K+1, G) (from :meth:`broadphase`).
            origins: Joint origins at q_0..q_K, shape (K+1, J, 3).
            steps: :math:`|q_k - q_{k-1}|`, shape (K, nq), when the caller has it (computed here otherwise).
            entries: The (segment, pair) entries to bound, (K, P) bool; the others read inf. Default: all.
        """
        # The joint axes at each segment's start: one compiled forward kinematics over q_0..q_{K-1} (the buffer
        # it writes is the broadphase's, whose results are copies).
        placements = self.joint_placements(path[:-1])
        return _kernels.segment_motion_bounds(
            np.abs(path[1:] - path[:-1]) if steps is None else steps,
            centers,
            origins,
            self.coefficients_for_path(path),
            self._below,
            self._revolute_q,
            self._joint_of_q,
            self.sphere_radius,
            self.pair_a,
            self.pair_b,
            self._pair_mask_a,
            self._pair_mask_b,
            placements,
            self._local_axes,
            np.ones((len(path) - 1, self.n_pairs), dtype=bool) if entries is None else entries,
        )

    @staticmethod
    def pair_motion_bounds(pair_coefficients: np.ndarray, dq_abs: np.ndarray) -> np.ndarray:
        """Bound on how much each pair's distance can shrink along straight joint segments [m].

        Args:
            pair_coefficients: Per-pair coefficients (P, nq).
            dq_abs: |q_b - q_a| of each segment, shape (nq,) or (S, nq).

        Returns:
            Shape (P,) or (S, P).
        """
        return dq_abs @ pair_coefficients.T


def _object_margins(margins: Mapping[str, float] | None, static_names: set[str]) -> dict[str, float]:
    """Validated per-object clearances [m]; every name must be a static object of the scene."""
    if margins is None:
        return {}
    if not isinstance(margins, Mapping):
        raise InputError(f"object_margins: expected a mapping of object name to clearance [m], got {margins!r}")
    own: dict[str, float] = {}
    for name, value in margins.items():
        if name not in static_names:
            raise InputError(f"object_margins: {name!r} is not a static object of the scene")
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise InputError(f"object_margins[{name!r}]: expected a clearance [m], got {value!r}")
        if not np.isfinite(value) or value < 0:
            raise InputError(f"object_margins[{name!r}]: expected a finite clearance >= 0 [m], got {value!r}")
        own[name] = float(value)
    return own


def _fail_closed(distances: list[float]) -> np.ndarray:
    """A distance that could not be computed (NaN) counts as a collision (-inf), never as clearance.

    A list test, not np.where: the calls carry one to a few pairs, where NumPy's per-call cost dominates.
    """
    return np.array([d if d == d else -np.inf for d in distances], dtype=np.float64)
