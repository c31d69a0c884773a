"""The kinematic precheck: limits, self and scene collision at waypoints, and the certified sweep between them."""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence

import numpy as np

from safefilter.core import (
    InputError,
    State,
    Status,
    Verdict,
    Violation,
    ViolationKind,
    as_float_array,
    check_int,
    check_real,
)
from safefilter.kinematic import _kernels
from safefilter.kinematic.action_space import ActionSpace, JointPosition
from safefilter.kinematic.collision import CollisionModel
from safefilter.kinematic.limits import (
    LIMIT_TOLERANCE,
    AccelerationLimit,
    BrakingLimit,
    PositionLimit,
    VelocityLimit,
)
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene
from safefilter.kinematic.sweep import SweepBudget, SweepStats, sweep_segments
from safefilter.kinematic.sweep import load_kernels as load_sweep_kernels

# Exact pair-distance evaluations the sweep may spend per check: far more than a policy's chunk needs, and the bound
# that stops a huge step from bisecting for minutes (it is rejected instead).
DEFAULT_SWEEP_MAX_EVALUATIONS = 20_000


class _StartState:
    """Distances at the current state, shared by every candidate chunk checked from it."""

    def __init__(
        self, key: tuple[bytes, int, int], lower_bounds: np.ndarray, centers: np.ndarray, origins: np.ndarray
    ) -> None:
        self.key = key
        self.distance = lower_bounds.copy()
        self.exact = np.zeros(len(lower_bounds), dtype=bool)
        self.centers = centers.copy()
        self.origins = origins.copy()


class KinematicChecker:
    """Decides whether a chunk is kinematically admissible from the current state.

    A chunk passes only when, for its waypoints q_1..q_K (from the action-space model) and the current state q_0:

    - every waypoint lies within the position limits (shrunk by the joint margins);
    - every finite-difference velocity and acceleration, the step from q_0 included, is within its limit;
    - the arm can brake to rest after q_K inside the position limits, under the acceleration limits
      (:class:`~safefilter.kinematic.limits.BrakingLimit`, the repair's own condition; a ``braking`` reason
      otherwise), so that a next chunk always has a feasible stop to fall back on;
    - every collision pair keeps its clearance (``margin`` against the scene, ``self_margin`` between robot
      parts, plus per-link margins) at every waypoint;
    - every segment q_{k-1} -> q_k is certified free beyond that clearance by conservative advancement
      (:mod:`safefilter.kinematic.sweep`), when ``sweep`` is on, within ``sweep_max_evaluations`` exact distance
      evaluations (a segment left open by the bound is rejected with a ``sweep_budget`` reason).

    :meth:`check` stops at the limits: a chunk that breaks a joint, velocity, acceleration or braking limit is rejected
    without the collision stages (its ``flags`` are then all True: its collisions were not evaluated, and its
    ``info["stopped_at"]`` is ``"limits"``), so a hopeless chunk costs microseconds. :meth:`check_path` and
    ``check(..., complete=True)`` evaluate every stage, which is what labelling and cross-checks need.

    Thread safety: the checker caches the start state's distances and owns one Pinocchio Data, so each call holds
    the checker's :attr:`lock`; calls from several threads are serialized, never interleaved.

    Args:
        robot: The robot model.
        scene: The scene; pose changes are picked up at each check without a rebuild.
        action_space: How a chunk maps to joint waypoints.
        margin: Clearance to keep from scene objects [m].
        self_margin: Clearance to keep between robot parts [m].
        sweep: Certify the motion between waypoints.
        sweep_resolution_m: Smallest motion bound worth bisecting [m]; below it an unresolved pair is rejected.
        sweep_max_evaluations: Work bound of the sweep per check, in exact pair-distance evaluations.
        attached_margin: Clearance of an attached (grasped) object from scene objects [m]; default ``margin``. A
            grasped object touches its support when it is picked up and put down, so a gripper application may
            want 0 here while the arm keeps ``margin``.
        object_margins: Clearance to keep from named static scene objects [m], in place of ``margin``: a support
            surface that the fingers must come close to in a tabletop grasp, for example. Unknown names raise
            :class:`~safefilter.InputError` when the collision model is compiled.
    """

    def __init__(
        self,
        robot: Robot,
        scene: Scene | None = None,
        action_space: ActionSpace | None = None,
        margin: float = 0.01,
        self_margin: float = 0.0,
        sweep: bool = True,
        sweep_resolution_m: float = 1e-4,
        attached_margin: float | None = None,
        sweep_max_evaluations: int = DEFAULT_SWEEP_MAX_EVALUATIONS,
        object_margins: Mapping[str, float] | None = None,
    ) -> None:
        margin = check_real(margin, "margin", 0.0)
        self_margin = check_real(self_margin, "self_margin", 0.0)
        sweep_resolution_m = check_real(sweep_resolution_m, "sweep_resolution_m", 0.0, open_minimum=True)
        attached_margin = margin if attached_margin is None else check_real(attached_margin, "attached_margin", 0.0)
        for name, value, kind in (
            ("robot", robot, Robot),
            ("scene", scene, (Scene, type(None))),
            ("action_space", action_space, (ActionSpace, type(None))),
        ):
            if not isinstance(value, kind):
                raise InputError(f"{name}: expected a safefilter {name} object, got {type(value).__name__}")
        if not isinstance(sweep, (bool, np.bool_)):
            raise InputError(f"sweep: expected True or False, got {sweep!r}")
        self.robot = robot
        self.scene = scene if scene is not None else Scene()
        self.action_space = action_space if action_space is not None else JointPosition()
        self.margin = float(margin)
        self.self_margin = float(self_margin)
        self.attached_margin = attached_margin
        self.object_margins = dict(object_margins) if isinstance(object_margins, Mapping) else object_margins
        self.sweep = bool(sweep)
        self.sweep_resolution_m = float(sweep_resolution_m)
        self.sweep_max_evaluations = check_int(sweep_max_evaluations, "sweep_max_evaluations", 1)
        self.lock = threading.RLock()
        dt = self.action_space.dt
        names = robot.joint_names
        self.position_limit = PositionLimit(robot.lower, robot.upper, names)
        self.velocity_limit = VelocityLimit(robot.velocity_limit, dt, names)
        blend = robot.acceleration_blend_s
        self.acceleration_limit = AccelerationLimit(robot.acceleration_limit, dt, names, blend_s=blend)
        self.braking_limit = BrakingLimit(
            robot.lower, robot.upper, robot.velocity_limit, robot.acceleration_limit, dt, names, blend_s=blend
        )
        self._zero_velocity = np.zeros(robot.nq)
        self._collision: CollisionModel | None = None
        self._structure_version = -1
        self._start: _StartState | None = None
        _ = self.collision  # compile the pairs and load the kernels here, not in the first check of a loop
        self._limits_pass(np.vstack([robot.home, robot.home]), None)
        load_sweep_kernels()
        # A compiled action-space model (EEDelta's) loads here too, for the same reason.
        self.action_space.waypoints(np.zeros((1, self.action_space.action_dim(robot))), robot.home, robot)

    # ------------------------------------------------------------------------------------------- plumbing
    @property
    def collision(self) -> CollisionModel:
        """The compiled collision model; rebuilt only when the scene's structure changed."""
        if self._collision is None or self._structure_version != self.scene.structure_version:
            self._collision = CollisionModel(
                self.robot,
                self.scene,
                self.margin,
                self.self_margin,
                self.attached_margin,
                object_margins=self.object_margins,
            )
            self._structure_version = self.scene.structure_version
            self._start = None
        self._collision.sync_poses()
        return self._collision

    def _validate_state(self, state: State) -> State:
        if not isinstance(state, State):
            raise InputError(f"state: expected a safefilter.State, got {type(state).__name__}")
        if state.q.shape != (self.robot.nq,):
            raise InputError(f"state.q: expected shape ({self.robot.nq},) for {self.robot.name}, got {state.q.shape}")
        return state

    def _start_key(self, q0: np.ndarray) -> tuple[bytes, int, int]:
        return (q0.tobytes(), self.scene.structure_version, self.scene.pose_version)

    # ------------------------------------------------------------------------------------------- checking
    def waypoints(self, chunk: object, state: State) -> np.ndarray:
        """The joint waypoints q_1..q_K, shape (K, nq), that the action-space model predicts for ``chunk``."""
        with self.lock:
            state = self._validate_state(state)
            array = self._validate_chunk(chunk)
            return self.action_space.waypoints(array, state.q, self.robot, state.dq)

    def _validate_chunk(self, chunk: object) -> np.ndarray:
        array = self.action_space.validate(chunk, self.robot)
        if array.shape[0] < 1:
            raise InputError("chunk: expected at least one action (K >= 1)")
        return array

    def check(self, chunk: object, state: State, complete: bool = False) -> Verdict:
        """Check one chunk from ``state``. Malformed input raises :class:`~safefilter.InputError`.

        Args:
            chunk: The chunk, shape (K, action_dim).
            state: The current state.
            complete: Evaluate the collision stages even when a limit already fails (labels, cross-checks).
        """
        with self.lock:
            timings: dict[str, float] = {}
            t_start = time.perf_counter()
            state = self._validate_state(state)
            array = self._validate_chunk(chunk)
            t = time.perf_counter()
            timings["validate"] = t - t_start
            waypoints = self.action_space.waypoints(array, state.q, self.robot, state.dq)
            timings["waypoints"] = time.perf_counter() - t
            if not np.all(np.isfinite(waypoints)):
                reason = Violation(
                    ViolationKind.INVALID_INPUT, step=0, detail="the action-space model gave non-finite joints"
                )
                return Verdict.reject([reason], flags=np.ones(len(array), dtype=bool), chunk=array, timings=timings)
            path = np.vstack([state.q, waypoints])
            return self._check_path(array, path, state.dq, timings, t_start, complete)

    def check_many(self, chunks: Sequence[object] | np.ndarray, state: State, complete: bool = False) -> list[Verdict]:
        """Check several candidate chunks from one state; the start-state kinematics are computed once."""
        if isinstance(chunks, np.ndarray) and chunks.ndim != 3:
            raise InputError(f"chunks: expected shape (N, K, action_dim), got {chunks.shape}")
        return [self.check(chunk, state, complete) for chunk in chunks]

    def check_path(self, path: np.ndarray, dq0: np.ndarray | None = None) -> Verdict:
        """Check a joint path q_0..q_K directly (shape (K+1, nq)), bypassing the action space; every stage runs."""
        path = as_float_array(path, "path", (None, self.robot.nq))
        if path.shape[0] < 2:
            raise InputError("path: expected at least two configurations (q_0 and q_1)")
        if dq0 is not None:
            dq0 = as_float_array(dq0, "dq0", (self.robot.nq,))
        with self.lock:
            return self._check_path(None, path, dq0, {}, time.perf_counter(), complete=True)

    def _check_path(
        self,
        chunk: np.ndarray | None,
        path: np.ndarray,
        dq0: np.ndarray | None,
        timings: dict[str, float],
        t_start: float,
        complete: bool,
    ) -> Verdict:
        n_steps = path.shape[0] - 1
        t = time.perf_counter()
        reasons = [] if self._limits_pass(path, dq0) else self._limit_violations(path, dq0)
        timings["limits"] = time.perf_counter() - t

        if reasons and not complete:
            # Rejected already: the collision stages could only add reasons. Their flags are unknown, so they
            # are all set (a label read from this verdict never calls an unchecked step collision-free).
            timings["total"] = time.perf_counter() - t_start
            reasons.sort(key=lambda v: (v.step, v.segment, v.kind.value))
            return Verdict.reject(
                reasons,
                flags=np.ones(n_steps, dtype=bool),
                chunk=chunk,
                timings=timings,
                waypoints=path[1:],
                info={"stopped_at": "limits"},
            )
        t = time.perf_counter()
        collision = self.collision
        flags = np.zeros(n_steps, dtype=bool)
        min_distance = np.inf
        if collision.n_pairs:
            # Huge waypoints overflow the motion bounds to inf or NaN; the comparisons below treat those as open,
            # so the warnings say nothing a caller can act on.
            with np.errstate(over="ignore", invalid="ignore"):
                collision_reasons, min_distance, sweep_time = self._check_collisions(collision, path, flags)
            reasons += collision_reasons
            timings["sweep"] = sweep_time
        timings["collision"] = time.perf_counter() - t - timings.get("sweep", 0.0)
        timings["total"] = time.perf_counter() - t_start
        reasons.sort(key=lambda v: (v.step, v.segment, v.kind.value))
        passed = not reasons
        return Verdict(
            passed=passed,
            status=Status.PASS if passed else Status.REJECT,
            reasons=reasons,
            flags=flags,
            min_distance=float(min_distance),
            timings=timings,
            chunk=chunk,
            waypoints=path[1:],
        )

    def _limits_pass(self, path: np.ndarray, dq0: np.ndarray | None) -> bool:
        """One compiled pass over every limit; the limit classes then only run to name what failed."""
        known = dq0 is not None
        return bool(
            _kernels.limits_pass(
                path,
                dq0 if known else self._zero_velocity,
                known,
                self.position_limit.lower,
                self.position_limit.upper,
                self.velocity_limit.velocity_limit,
                self.acceleration_limit.acceleration_limit,
                self.velocity_limit.dt,
                self.acceleration_limit.blend,
                LIMIT_TOLERANCE,
            )
        )

    def _limit_violations(self, path: np.ndarray, dq0: np.ndarray | None) -> list[Violation]:
        with np.errstate(over="ignore", invalid="ignore"):  # a huge path overflows to inf / NaN: both violate
            reasons = self.position_limit.violations(path)
            reasons += self.velocity_limit.violations(path)
            reasons += self.acceleration_limit.violations(path, dq0)
            reasons += self.braking_limit.violations(path)
        if not reasons:
            # The compiled pass and the classes disagree: fail closed rather than trust either.
            reasons.append(Violation(ViolationKind.INVALID_INPUT, step=0, detail="limit check inconsistent"))
        return reasons

    def _check_collisions(
        self, collision: CollisionModel, path: np.ndarray, flags: np.ndarray
    ) -> tuple[list[Violation], float, float]:
        n_steps = path.shape[0] - 1
        margin = collision.pair_margin
        key = self._start_key(path[0])
        exact = np.zeros((n_steps + 1, collision.n_pairs), dtype=bool)
        if self._start is not None and self._start.key == key:
            start = self._start
            bounds, centers, origins = collision.broadphase(path[1:])
            distance = np.vstack([start.distance, bounds])
            centers = np.concatenate([start.centers, centers], axis=1)
            origins = np.concatenate([start.origins, origins], axis=0)
            exact[0] = start.exact
        else:
            distance, centers, origins = collision.broadphase(path)
            start = self._start = _StartState(key, distance[0], centers[:, :1], origins[:1])
        # The chain bounds first (one product); the start-tightened bounds only when they leave a segment open.
        steps = np.abs(path[1:] - path[:-1])
        motion = collision.pair_motion_bounds(collision.pair_coefficients_for_path(path), steps)
        # Comparisons are written as "not certified free" (not x > m): a NaN bound then opens, never clears.
        chain_open = ~(distance[:-1] + distance[1:] - motion > 2.0 * margin) if self.sweep else None
        if chain_open is not None and chain_open.any():
            # Only where the chain bounds leave a segment open: a tighter bound cannot change a certified entry.
            tight = collision.segment_motion_bounds(path, centers, origins, steps, entries=chain_open)
            motion = np.minimum(motion, tight)  # (K, P); inf where not computed

        # Exact distances only where the sphere bounds cannot decide: the waypoint itself, or a segment into or
        # out of it.
        need = ~(distance >= margin)
        if self.sweep:
            segment_open = ~(distance[:-1] + distance[1:] - motion > 2.0 * margin)
            need[:-1] |= segment_open
            need[1:] |= segment_open
        need[0] &= ~exact[0]
        waypoint, pair = np.nonzero(need)  # row-major: one run per waypoint
        if len(waypoint):
            ends = np.append(np.flatnonzero(waypoint[1:] != waypoint[:-1]) + 1, len(waypoint))
            distance[waypoint, pair] = collision.grouped_distances(path, waypoint, pair, ends)
            exact[waypoint, pair] = True
        start.distance, start.exact = distance[0], exact[0]

        reasons: list[Violation] = []
        in_collision = ~(distance >= margin)
        min_distance = float(distance[1:].min())
        if in_collision.any():
            for k, p in zip(*np.nonzero(in_collision)):
                reasons.append(
                    Violation(
                        collision.pair_kind[p], step=int(k), pair=collision.pair_names[p], amount=float(distance[k, p])
                    )
                )
            flags |= in_collision[1:].any(axis=1)
            # A pair closer than its margin at a waypoint stays closer just past it, by continuity: the segment
            # out of that waypoint is in collision too, whatever its far end.
            carried = in_collision[:-1] & ~in_collision[1:]
            for s, p in zip(*np.nonzero(carried)):
                reasons.append(
                    Violation(
                        collision.pair_kind[p],
                        step=int(s) + 1,
                        pair=collision.pair_names[p],
                        amount=float(distance[s, p]),
                        segment=True,
                        s=0.0,
                        detail="continues from the previous waypoint",
                    )
                )
            flags |= carried.any(axis=1)

        t_sweep = time.perf_counter()
        if self.sweep:
            stats = SweepStats()
            budget = SweepBudget(self.sweep_max_evaluations)
            open_ = ~(distance[:-1] + distance[1:] - motion > 2.0 * margin) & ~in_collision[:-1] & ~in_collision[1:]
            hits = sweep_segments(
                collision, path, open_, distance, motion, self.sweep_resolution_m, stats=stats, budget=budget
            )
            for hit in hits:
                kind = ViolationKind.SWEEP_BUDGET if hit.budget_exhausted else collision.pair_kind[hit.pair]
                if hit.budget_exhausted:
                    detail = f"not certified: the sweep's {self.sweep_max_evaluations} evaluations were spent"
                else:
                    detail = "" if hit.certified_collision else "not certified: lower bound"
                reasons.append(
                    Violation(
                        kind,
                        step=hit.segment + 1,
                        pair=collision.pair_names[hit.pair],
                        amount=hit.distance,
                        segment=True,
                        s=hit.s,
                        detail=detail,
                    )
                )
                flags[hit.segment] = True
            min_distance = min(min_distance, stats.min_distance)
        return _closest_per_link_pair(reasons), min_distance, time.perf_counter() - t_sweep

    def __repr__(self) -> str:
        return (
            f"KinematicChecker({self.robot.name}, objects={len(self.scene)}, action_space={self.action_space}, "
            f"margin={self.margin}, sweep={self.sweep})"
        )


def _closest_per_link_pair(reasons: list[Violation]) -> list[Violation]:
    """One violation per (kind, step, link pair, segment): a link with several geometries reports its closest."""
    closest: dict[tuple[object, ...], Violation] = {}
    for violation in reasons:
        key = (violation.kind, violation.step, violation.pair, violation.segment)
        kept = closest.get(key)
        if kept is None or (violation.amount or 0.0) < (kept.amount or 0.0):
            closest[key] = violation
    return list(closest.values())
