"""Repair of near-miss chunks: project the whole K-step chunk onto the feasible set with one sparse QP (OSQP).

The problem, over the waypoints :math:`x = (q_1, \\dots, q_K)` with :math:`q_0` fixed:

.. math::

    \\min_x \\; \\sum_k \\|q_k - \\hat q_k\\|_W^2 + \\lambda_s \\sum_k \\|\\Delta^2 (q_k - \\hat q_k)\\|^2

subject to the position, velocity and acceleration limits (linear in x and coupling consecutive waypoints), a
braking-feasible end state, and for every close pair (at waypoints and at the sweep's hits between them) the
linearised clearance :math:`d(q) + \\nabla d \\cdot (q' - q) \\ge m + \\beta`. It is solved sequentially: re-linearise
at the new solution and re-solve, warm-starting OSQP, until the full kinematic check (certified sweep included)
passes or M iterations are spent. See ``docs/repair.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import pinocchio as pin
import scipy.sparse as sparse

from safefilter.core import InputError, State, Status, Verdict, Violation, ViolationKind
from safefilter.kinematic.action_space import EEDelta
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.limits import BrakingLimit

# Joint-space slack kept inside every linear bound [rad] or [m], so that solver tolerance never breaks a limit.
_BOUND_SLACK = 1e-6


@dataclass(frozen=True)
class DistanceRow:
    """One linearised clearance constraint, with what the nonlinear reference needs to restate it.

    Attributes:
        step: Waypoint (``s`` = 1) or segment end k.
        s: Fraction along the segment q_{k-1} -> q_k where the pair was linearised (1.0 at the waypoint).
        pair: Pair index in the collision model.
        distance: Signed distance at the linearisation point [m].
        required: Clearance the row asks for, margin + buffer [m].
        joint_a: Parent joint of geometry a (0: fixed in the world).
        joint_b: Parent joint of geometry b.
        local_a: Witness point on a, in its joint frame [m].
        local_b: Witness point on b, in its joint frame [m].
        normal: Unit normal from a to b at the linearisation point, world frame.
    """

    step: int
    s: float
    pair: int
    distance: float
    required: float
    joint_a: int
    joint_b: int
    local_a: np.ndarray
    local_b: np.ndarray
    normal: np.ndarray


@dataclass
class RepairReport:
    """What the repair did (kept in ``Verdict.info["repair"]``)."""

    iterations: int = 0
    deviation_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    deviation_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    active_constraints: list[str] = field(default_factory=list)
    objective: float = 0.0
    rows: list[DistanceRow] = field(default_factory=list)


class Repair:
    """Repairs near-miss chunks; never returns a repair that the full kinematic check has not passed.

    Args:
        checker: The kinematic checker whose verdict the repair must satisfy.
        joint_radius: Largest joint-limit overshoot that is repaired, :math:`\\delta_q` [rad] or [m].
        velocity_fraction: Largest velocity overshoot repaired, as a fraction of the limit.
        acceleration_fraction: Largest acceleration overshoot repaired, as a fraction of the limit.
        distance_radius: Largest clearance shortfall repaired, :math:`\\delta_d` [m] (penetration included).
        max_iterations: M, the SQP iterations.
        weights: Per-joint weights W of the deviation (default 1).
        smoothness: :math:`\\lambda_s`, weight of the correction's second differences.
        activation_m: Pairs closer than margin + this are linearised [m].
        linearization_buffer_m: :math:`\\beta`, extra clearance asked of the linearisation [m].
        max_rows_per_step: Distance rows per waypoint (fixed, so that the QP's sparsity never changes).
        max_segment_rows: Distance rows per segment, for the sweep's between-waypoint hits.
        osqp_settings: Extra OSQP settings.
    """

    def __init__(
        self,
        checker: KinematicChecker,
        joint_radius: float = 0.05,
        velocity_fraction: float = 0.25,
        acceleration_fraction: float = 0.5,
        distance_radius: float = 0.02,
        max_iterations: int = 5,
        weights: np.ndarray | None = None,
        smoothness: float = 1e-3,
        activation_m: float = 0.02,
        linearization_buffer_m: float = 4e-3,
        max_rows_per_step: int = 8,
        max_segment_rows: int = 4,
        osqp_settings: dict[str, object] | None = None,
    ) -> None:
        for name, value in (
            ("joint_radius", joint_radius),
            ("velocity_fraction", velocity_fraction),
            ("acceleration_fraction", acceleration_fraction),
            ("distance_radius", distance_radius),
            ("smoothness", smoothness),
            ("activation_m", activation_m),
            ("linearization_buffer_m", linearization_buffer_m),
        ):
            if not np.isfinite(value) or value < 0:
                raise InputError(f"{name}: expected a finite value >= 0, got {value}")
        if max_iterations < 1 or max_rows_per_step < 1 or max_segment_rows < 0:
            raise InputError("max_iterations and max_rows_per_step: expected >= 1; max_segment_rows >= 0")
        self.checker = checker
        self.robot = checker.robot
        self.joint_radius = float(joint_radius)
        self.velocity_fraction = float(velocity_fraction)
        self.acceleration_fraction = float(acceleration_fraction)
        self.distance_radius = float(distance_radius)
        self.max_iterations = int(max_iterations)
        nq = self.robot.nq
        self.weights = np.ones(nq) if weights is None else np.asarray(weights, dtype=np.float64)
        if self.weights.shape != (nq,) or np.any(self.weights <= 0):
            raise InputError(f"weights: expected {nq} positive values")
        self.smoothness = float(smoothness)
        self.activation_m = float(activation_m)
        self.linearization_buffer_m = float(linearization_buffer_m)
        self.max_rows_per_step = int(max_rows_per_step)
        self.max_segment_rows = int(max_segment_rows)
        self.osqp_settings = {
            "verbose": False,
            # Polishing recovers the active set's exact solution; the certificate check decides in any case.
            "eps_abs": 1e-6,
            "eps_rel": 1e-6,
            "polishing": True,
            "max_iter": 4000,
            "warm_starting": True,
        }
        self.osqp_settings.update(osqp_settings or {})
        robot = self.robot
        self.braking = BrakingLimit(
            robot.lower,
            robot.upper,
            robot.velocity_limit,
            robot.acceleration_limit,
            checker.action_space.dt,
            robot.joint_names,
        )
        self._workspaces: dict[tuple[int, bool], _Workspace] = {}
        self._limit_matrices: dict[tuple[int, bool], np.ndarray] = {}

    # ------------------------------------------------------------------------------------------- near-miss
    def beyond_radii(self, verdict: Verdict) -> list[Violation]:
        """The violations of ``verdict`` too large to repair (empty for a near-miss)."""
        robot, checker = self.robot, self.checker
        far = []
        for violation in verdict.reasons:
            amount = violation.amount if violation.amount is not None else np.inf
            if violation.kind == ViolationKind.JOINT_LIMIT:
                ok = amount <= self.joint_radius
            elif violation.kind == ViolationKind.VELOCITY_LIMIT:
                index = robot.joint_names.index(violation.joint)  # type: ignore[arg-type]
                ok = amount <= self.velocity_fraction * robot.velocity_limit[index]
            elif violation.kind == ViolationKind.ACCELERATION_LIMIT:
                index = robot.joint_names.index(violation.joint)  # type: ignore[arg-type]
                ok = amount <= self.acceleration_fraction * robot.acceleration_limit[index]
            elif violation.kind in (ViolationKind.SELF_COLLISION, ViolationKind.SCENE_COLLISION):
                is_self = violation.kind == ViolationKind.SELF_COLLISION
                margin = checker.self_margin if is_self else checker.margin
                ok = violation.step > 0 and margin - amount <= self.distance_radius
            else:
                ok = False
            if not ok or violation.step == 0:
                far.append(violation)
        return far

    # ---------------------------------------------------------------------------------------------- repair
    def repair(self, chunk: object, state: State, verdict: Verdict | None = None) -> Verdict:
        """Repair ``chunk`` from ``state``.

        Args:
            chunk: The chunk, in the checker's action space.
            state: The current state.
            verdict: The checker's verdict on this very chunk and state, when the caller has it (the layered
                filter does); it is recomputed otherwise.

        Returns:
            ``status="pass"`` with the chunk unchanged when it is already admissible; ``status="repaired"`` with
            the repaired chunk in ``.chunk`` once the repair has passed the full kinematic check; otherwise a
            rejection whose ``info["repair_failure"]`` says why (``not a near-miss``, ``infeasible``,
            ``not converged``, ``failed re-check`` or ``solver error``) and whose reasons are the original ones.
        """
        t_start = time.perf_counter()
        original = verdict if verdict is not None and verdict.waypoints is not None else None
        if original is not None and original.info.get("stopped_at") == "limits":
            # The check stopped at the limits; a limit far beyond its radius refuses the repair before the
            # collision stages run (a 1e30 chunk costs microseconds), otherwise the rows need every reason.
            far = self.beyond_radii(original)
            if far:
                return self._fail(
                    original, "not a near-miss", f"{len(far)} violation(s) beyond the radii: {far[0]}", t_start
                )
            original = None
        if original is None or original.passed or original.chunk is None:
            original = self.checker.check(chunk, state, complete=True)
        if original.passed:
            return original
        far = self.beyond_radii(original)
        if far:
            return self._fail(
                original, "not a near-miss", f"{len(far)} violation(s) beyond the radii: {far[0]}", t_start
            )
        try:
            return self._repair(original, state, t_start)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError) as error:
            return self._fail(original, "solver error", f"{type(error).__name__}: {error}", t_start)

    def _fail(self, original: Verdict, reason: str, detail: str, t_start: float, **info: object) -> Verdict:
        timings = dict(original.timings)
        timings["repair"] = time.perf_counter() - t_start
        return Verdict.reject(
            list(original.reasons),
            flags=original.flags,
            min_distance=original.min_distance,
            timings=timings,
            chunk=original.chunk,
            waypoints=original.waypoints,
            info={"repair_failure": reason, "repair_detail": detail, **info},
        )

    def _repair(self, original: Verdict, state: State, t_start: float) -> Verdict:
        assert original.waypoints is not None and original.chunk is not None
        checker, robot = self.checker, self.robot
        q0, dq0 = state.q, state.dq
        target = original.waypoints
        n_steps, nq = target.shape
        workspace = self._workspace(n_steps, dq0 is not None)
        fixed = robot.gripper_indices if isinstance(checker.action_space, EEDelta) else np.zeros(0, dtype=int)
        linear_a, linear_l, linear_u = self.linear_rows(q0, dq0, n_steps, target, fixed)
        segment_rows: list[tuple[int, float, int]] = []  # (segment end k, s, pair), kept across iterations
        x = np.clip(target, robot.lower, robot.upper)
        report = RepairReport()
        verdict = original
        for iteration in range(1, self.max_iterations + 1):
            report.iterations = iteration
            distance_a, distance_l, distance_u, rows = self._distance_rows(q0, x, segment_rows, n_steps)
            a_matrix = np.vstack([linear_a, distance_a])
            lower = np.concatenate([linear_l, distance_l])
            upper = np.concatenate([linear_u, distance_u])
            solution, status = workspace.solve(target.ravel(), a_matrix, lower, upper, x.ravel())
            if status == "infeasible":
                return self._fail(original, "infeasible", "the linearised QP has no solution", t_start)
            if solution is None:
                return self._fail(original, "not converged", f"OSQP status: {status}", t_start)
            x = solution.reshape(n_steps, nq)
            report.rows = rows
            candidate = self._candidate_chunk(x, state, original.chunk)
            verdict = checker.check(candidate, state, complete=True)  # collision rows even past a limit
            braking = self.braking.violations(np.vstack([q0, verdict.waypoints]))
            if verdict.passed and not braking:
                return self._repaired(
                    original, verdict, candidate, x, report, a_matrix, lower, upper, dq0 is not None, t_start
                )
            # A link pair names up to several geometry pairs (the Panda's fingers carry four boxes): all of them
            # get a row at the sweep's hit.
            pair_names = checker.collision.pair_names
            path = np.vstack([q0, verdict.waypoints])
            for v in verdict.reasons:
                if not v.segment or v.pair is None or not v.s:
                    continue
                for pair in (i for i, name in enumerate(pair_names) if name == v.pair):
                    s_hit = self._closest_fraction(path, v.step, pair)
                    if (v.step, s_hit, pair) not in segment_rows:
                        segment_rows.append((v.step, s_hit, pair))
            if self.beyond_radii(verdict):
                break
        return self._fail(
            original,
            "failed re-check" if verdict.reasons else "not converged",
            f"after {report.iterations} iteration(s): {verdict.reasons[0] if verdict.reasons else 'braking'}",
            t_start,
            repair_iterations=report.iterations,
        )

    def _repaired(
        self,
        original: Verdict,
        verdict: Verdict,
        candidate: np.ndarray,
        x: np.ndarray,
        report: RepairReport,
        a_matrix: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        verdict_has_dq0: bool,
        t_start: float,
    ) -> Verdict:
        assert original.waypoints is not None and verdict.waypoints is not None
        deviation = verdict.waypoints - original.waypoints
        report.deviation_max = np.abs(deviation).max(axis=0)
        report.deviation_rms = np.sqrt((deviation**2).mean(axis=0))
        report.objective = self.objective(verdict.waypoints, original.waypoints)
        values = a_matrix @ x.ravel()
        active = np.nonzero((values <= lower + 1e-6) | (values >= upper - 1e-6))[0]
        labels = self._labels(x.shape[0], verdict_has_dq0, report.rows)
        report.active_constraints = [labels[i] for i in active if labels[i]]
        timings = dict(verdict.timings)
        timings["repair"] = time.perf_counter() - t_start
        return Verdict(
            passed=True,
            status=Status.REPAIRED,
            reasons=[],
            flags=verdict.flags,
            min_distance=verdict.min_distance,
            timings=timings,
            chunk=candidate,
            waypoints=verdict.waypoints,
            info={
                "repair": report,
                "original_reasons": list(original.reasons),
                "deviation_max": report.deviation_max,
                "deviation_rms": report.deviation_rms,
                "active_constraints": report.active_constraints,
                "iterations": report.iterations,
            },
        )

    # ------------------------------------------------------------------------------------------- QP parts
    def objective(self, waypoints: np.ndarray, target: np.ndarray) -> float:
        """The QP objective at ``waypoints`` (the quantity the casadi reference also minimises)."""
        correction = waypoints - target
        padded = np.vstack([np.zeros((1, correction.shape[1])), correction])
        second = padded[2:] - 2 * padded[1:-1] + padded[:-2] if len(padded) > 2 else np.zeros((0, padded.shape[1]))
        first = padded[1:2] - 2 * padded[:1]  # the correction of q_1 against the fixed q_0 and q_{-1}
        smooth = (second**2).sum() + (first**2).sum()
        return float((self.weights * correction**2).sum() + self.smoothness * smooth)

    def hessian(self, n_steps: int) -> np.ndarray:
        """P of the QP objective :math:`\\tfrac12 c^\\top P c` in the correction c = x - x̂: P = 2 (W + λ_s DᵀD).

        D takes the second differences of the correction, with q_0 (and q_{-1}) fixed at zero correction.
        """
        nq = self.robot.nq
        n = n_steps * nq
        difference = np.zeros((n, n))
        for k in range(n_steps):
            for offset, weight in ((0, 1.0), (1, -2.0), (2, 1.0)):
                index = k - offset
                if index >= 0:
                    difference[k * nq : (k + 1) * nq, index * nq : (index + 1) * nq] = weight * np.eye(nq)
        return 2.0 * (np.diag(np.tile(self.weights, n_steps)) + self.smoothness * difference.T @ difference)

    def _limit_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The limit classes' rows, bounds tightened by the slack. A depends on the shape only, so it is cached."""
        checker = self.checker
        blocks = [
            checker.position_limit.qp_rows(q0, dq0, n_steps),
            checker.velocity_limit.qp_rows(q0, dq0, n_steps),
            checker.acceleration_limit.qp_rows(q0, dq0, n_steps),
            self.braking.qp_rows(q0, dq0, n_steps),
        ]
        key = (n_steps, dq0 is not None)
        if key not in self._limit_matrices:
            self._limit_matrices[key] = np.vstack([b[0] for b in blocks])
        lower = np.concatenate([b[1] for b in blocks]) + _BOUND_SLACK
        upper = np.concatenate([b[2] for b in blocks]) - _BOUND_SLACK
        return self._limit_matrices[key].copy(), lower, upper

    def linear_rows(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int, target: np.ndarray, fixed: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a_matrix, lower, upper = self._limit_rows(q0, dq0, n_steps)
        lower, upper = np.minimum(lower, upper), np.maximum(lower, upper)
        if len(fixed):
            # EEDelta drives the fingers from the gripper command, not from the joints: keep them as commanded, and
            # let their own rows admit that command (the action space already keeps it within the finger limits).
            nq = len(q0)
            columns = np.zeros(n_steps * nq, dtype=bool)
            for k in range(n_steps):
                columns[k * nq + fixed] = True
                lower[k * nq + fixed] = upper[k * nq + fixed] = target[k, fixed]
            only_fixed = ~np.any(a_matrix[:, ~columns] != 0, axis=1) & np.any(a_matrix[:, columns] != 0, axis=1)
            value = a_matrix[only_fixed] @ target.ravel()
            lower[only_fixed] = np.minimum(lower[only_fixed], value)
            upper[only_fixed] = np.maximum(upper[only_fixed], value)
        return a_matrix, lower, upper

    def _distance_rows(
        self, q0: np.ndarray, x: np.ndarray, segment_rows: list[tuple[int, float, int]], n_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[DistanceRow]]:
        """Fixed-size block of linearised clearance rows; unused rows are left free (l = -inf)."""
        collision = self.checker.collision
        nq = self.robot.nq
        n_rows = n_steps * (self.max_rows_per_step + self.max_segment_rows)
        a_matrix = np.zeros((n_rows, n_steps * nq))
        lower = np.full(n_rows, -np.inf)
        upper = np.full(n_rows, np.inf)
        rows: list[DistanceRow] = []
        if collision.n_pairs == 0:
            return a_matrix, lower, upper, rows
        path = np.vstack([q0, x])
        bounds = collision.sphere_lower_bounds(x)
        reach = collision.pair_margin + self.activation_m
        for k in range(n_steps):
            candidates = np.nonzero(bounds[k] < reach)[0]
            if len(candidates) == 0:
                continue
            distances = collision.distances(x[k], candidates)
            close = candidates[distances < reach[candidates]]
            close = close[np.argsort(distances[distances < reach[candidates]])][: self.max_rows_per_step]
            if len(close) == 0:
                continue
            d, gradient, witnesses = collision.distance_gradients(x[k], close)
            for j, pair in enumerate(close):
                row = k * self.max_rows_per_step + j
                required = collision.pair_margin[pair] + self.linearization_buffer_m
                a_matrix[row, k * nq : (k + 1) * nq] = gradient[j]
                lower[row] = required - d[j] + gradient[j] @ x[k]
                rows.append(self._row(k + 1, 1.0, int(pair), float(d[j]), float(required), witnesses[j]))
        base = n_steps * self.max_rows_per_step
        used = [0] * n_steps
        for step, s, pair in segment_rows:
            k = step - 1
            if used[k] >= self.max_segment_rows:
                continue
            q_s = path[k] + s * (path[k + 1] - path[k])
            d, gradient, witnesses = collision.distance_gradients(q_s, np.array([pair]))
            required = collision.pair_margin[pair] + self.linearization_buffer_m
            record = self._row(step, s, pair, float(d[0]), float(required), witnesses[0])
            row = base + k * self.max_segment_rows + used[k]
            used[k] += 1
            # q(s) = (1 - s) q_{k-1} + s q_k: the row couples both waypoints (q_0 is fixed).
            a_matrix[row, k * nq : (k + 1) * nq] = s * gradient[0]
            constant = gradient[0] @ q_s
            if k > 0:
                a_matrix[row, (k - 1) * nq : k * nq] = (1.0 - s) * gradient[0]
            else:
                constant -= (1.0 - s) * gradient[0] @ q0
            lower[row] = required - d[0] + constant
            rows.append(record)
        return a_matrix, lower, upper, rows

    def _row(self, step: int, s: float, pair: int, distance: float, required: float, witness: object) -> DistanceRow:
        """Record a row; the collision model's data still holds the kinematics of its linearisation point."""
        collision = self.checker.collision
        joint_a, joint_b = (
            int(collision.parent_joint[collision.pair_a[pair]]),
            int(collision.parent_joint[collision.pair_b[pair]]),
        )

        def local(joint: int, point: np.ndarray) -> np.ndarray:
            return point.copy() if joint == 0 else collision.data.oMi[joint].actInv(point)

        return DistanceRow(
            step,
            s,
            int(pair),
            distance,
            required,
            joint_a,
            joint_b,
            local(joint_a, witness.point_a),
            local(joint_b, witness.point_b),
            witness.normal.copy(),  # type: ignore[attr-defined]
        )

    def _closest_fraction(self, path: np.ndarray, step: int, pair: int, samples: int = 9) -> float:
        """Where along segment ``step`` the pair comes closest (sampled): the sweep reports the first hit, not it."""
        collision = self.checker.collision
        fractions = np.linspace(0.0, 1.0, samples + 2)[1:-1]
        q_a, q_b = path[step - 1], path[step]
        distances = [collision.distances(q_a + s * (q_b - q_a), np.array([pair]))[0] for s in fractions]
        return float(np.round(fractions[int(np.argmin(distances))], 6))

    def _candidate_chunk(self, x: np.ndarray, state: State, original_chunk: np.ndarray) -> np.ndarray:
        """The repaired waypoints expressed in the checker's action space."""
        space = self.checker.action_space
        name = type(space).__name__
        if name == "JointPosition":
            return (x - space.offset) / space.scale  # type: ignore[attr-defined]
        if name == "JointDelta":
            return np.diff(np.vstack([state.q, x]), axis=0) / space.scale  # type: ignore[attr-defined]
        if isinstance(space, EEDelta):
            return ee_deltas_from_waypoints(self.robot, space, state.q, x, original_chunk[:, 6])
        raise InputError(f"action_space: the repair cannot map waypoints back to {name}")

    def _labels(self, n_steps: int, has_dq0: bool, rows: list[DistanceRow]) -> list[str]:
        """A name for every QP row, in assembly order (for the report of active constraints)."""
        names, labels = self.robot.joint_names, []
        for kind in ("position", "velocity"):
            labels += [f"{kind} {joint} step {k}" for k in range(1, n_steps + 1) for joint in names]
        first = 1 if has_dq0 else 2
        labels += [f"acceleration {joint} step {k}" for k in range(first, n_steps + 1) for joint in names]
        labels += [f"braking {joint}" for joint in names]
        pair_names = self.checker.collision.pair_names
        slots = [""] * (n_steps * (self.max_rows_per_step + self.max_segment_rows))
        used = [0] * (2 * n_steps)
        for row in rows:
            name = " vs ".join(pair_names[row.pair])
            if row.s == 1.0:
                index = (row.step - 1) * self.max_rows_per_step + used[row.step - 1]
                used[row.step - 1] += 1
                slots[index] = f"clearance {name} step {row.step}"
            else:
                k = row.step - 1
                index = n_steps * self.max_rows_per_step + k * self.max_segment_rows + used[n_steps + k]
                used[n_steps + k] += 1
                slots[index] = f"clearance {name} step {row.step} s={row.s:.3f}"
        return labels + slots

    def _workspace(self, n_steps: int, has_dq0: bool) -> _Workspace:
        key = (n_steps, has_dq0)
        if key not in self._workspaces:
            self._workspaces[key] = _Workspace(self, n_steps, has_dq0)
        return self._workspaces[key]


def ee_deltas_from_waypoints(
    robot: object, space: EEDelta, q0: np.ndarray, waypoints: np.ndarray, gripper: np.ndarray
) -> np.ndarray:
    """EEDelta actions whose targets are the end-effector poses of ``waypoints`` (gripper commands kept)."""
    from safefilter.kinematic.robot import Robot

    assert isinstance(robot, Robot)
    poses = [robot.frame_pose(q) for q in np.vstack([q0, waypoints])]
    actions = np.empty((len(waypoints), 7))
    for k in range(len(waypoints)):
        before, after = poses[k], poses[k + 1]
        actions[k, :3] = (after[:3, 3] - before[:3, 3]) / space.translation_scale
        actions[k, 3:6] = pin.log3(after[:3, :3] @ before[:3, :3].T) / space.rotation_scale
        actions[k, 6] = gripper[k]
    return actions


class _Workspace:
    """An OSQP workspace for one (K, dq0-known) shape: its sparsity never changes, so it is set up once."""

    def __init__(self, repair: Repair, n_steps: int, has_dq0: bool) -> None:
        nq = repair.robot.nq
        n = n_steps * nq
        self.hessian = repair.hessian(n_steps)
        probe_q0 = repair.robot.home
        probe_dq0 = np.zeros(nq) if has_dq0 else None
        linear_a, _, _ = repair.linear_rows(probe_q0, probe_dq0, n_steps, np.zeros((n_steps, nq)), np.zeros(0, int))
        n_distance = n_steps * (repair.max_rows_per_step + repair.max_segment_rows)
        pattern = np.vstack([linear_a != 0, np.zeros((n_distance, n), dtype=bool)])
        # Distance rows may touch the whole block of their waypoint and the one before it.
        for k in range(n_steps):
            for j in range(repair.max_rows_per_step):
                pattern[len(linear_a) + k * repair.max_rows_per_step + j, k * nq : (k + 1) * nq] = True
            for j in range(repair.max_segment_rows):
                row = len(linear_a) + n_steps * repair.max_rows_per_step + k * repair.max_segment_rows + j
                pattern[row, max(0, k - 1) * nq : (k + 1) * nq] = True
        self.pattern = pattern
        rows, columns = np.nonzero(pattern.T)  # column-major: CSC order
        self._columns, self._rows = rows, columns
        self.settings = repair.osqp_settings
        self.solver: osqp.OSQP | None = None
        self.n = n

    def _csc(self, a_matrix: np.ndarray) -> sparse.csc_matrix:
        data = a_matrix[self._rows, self._columns]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(self._columns, minlength=self.n))])
        return sparse.csc_matrix((data, self._rows, indptr), shape=a_matrix.shape)

    def solve(
        self, target: np.ndarray, a_matrix: np.ndarray, lower: np.ndarray, upper: np.ndarray, warm: np.ndarray
    ) -> tuple[np.ndarray | None, str]:
        """Solve; returns (x or None, status) with status ``solved``, ``infeasible`` or OSQP's own."""
        if a_matrix.shape != self.pattern.shape or np.any(a_matrix[~self.pattern] != 0):
            raise ValueError("the QP's sparsity changed; the workspace cannot be reused")
        linear = -self.hessian @ target
        lower = np.where(np.isfinite(lower), lower, -np.inf)
        if self.solver is None:
            self.solver = osqp.OSQP()
            self.solver.setup(
                sparse.csc_matrix(np.triu(self.hessian)), linear, self._csc(a_matrix), lower, upper, **self.settings
            )
        else:
            self.solver.update(q=linear, Ax=a_matrix[self._rows, self._columns], l=lower, u=upper)
        self.solver.warm_start(x=warm)
        result = self.solver.solve(raise_error=False)
        status = int(result.info.status_val)
        if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            return None, "infeasible"
        solved = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        if status not in solved or result.x is None or not np.all(np.isfinite(result.x)):
            return None, str(result.info.status)
        # An inaccurate solution is still only a candidate: the full kinematic check decides.
        return np.asarray(result.x, dtype=np.float64), "solved"
