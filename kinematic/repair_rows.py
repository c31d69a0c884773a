"""The repair QP's data: its objective, its limit rows, its linearised clearance rows in fixed slots, row names.

The clearance rows of one SQP iteration are written into dense, fixed-size coefficient blocks (one slot per row a
waypoint or a segment may ever get), never into a sparse matrix: the workspace (:mod:`~.repair_qp`) scatters them
into its constant sparsity pattern with one indexed assignment, and an unused slot stays a free row (l = -inf).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sparse

from safefilter.core import Violation
from safefilter.kinematic.collision import CollisionModel
from safefilter.kinematic.limits import AccelerationLimit, BrakingLimit, PositionLimit, VelocityLimit

# Joint-space slack kept inside every linear bound [rad] or [m], so that solver tolerance never breaks a limit.
BOUND_SLACK = 1e-6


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
class ClearanceBlock:
    """The clearance rows of one SQP iteration, in the workspace's fixed slots.

    Slot ``k * R + j`` (R = rows per step) is the j-th row at waypoint k + 1; slot ``K * R + k * Rs + j`` (Rs =
    rows per segment) the j-th row on the segment ending at waypoint k + 1.

    Attributes:
        waypoint: Coefficients of the waypoint slots on q_{k+1}, shape (K, R, nq) [m/rad].
        segment: Coefficients of the segment slots on q_k (index 0; zero for k = 0, where q_0 is fixed) and
            q_{k+1} (index 1), shape (K, Rs, 2, nq) [m/rad].
        lower: Lower bound of every slot, shape (K (R + Rs),) [m]; -inf for an unused slot (no upper bounds).
        rows: The used slots' rows, in the order they were filled.
        slots: The slot of each row in ``rows``.
    """

    waypoint: np.ndarray
    segment: np.ndarray
    lower: np.ndarray
    rows: list[DistanceRow] = field(default_factory=list)
    slots: list[int] = field(default_factory=list)


class RepairRows:
    """Objective and rows of the repair QP over x = (q_1, ..., q_K), for one checker and one set of repair settings.

    Args:
        position: The checker's position limit.
        velocity: The checker's velocity limit.
        acceleration: The checker's acceleration limit.
        braking: The repair's braking limit.
        weights: Per-joint weights W of the deviation, shape (nq,).
        smoothness: :math:`\\lambda_s`, weight of the correction's second differences.
        rows_per_step: R, clearance slots per waypoint.
        segment_rows: Rs, clearance slots per segment.
        activation_m: Pairs closer than margin + this are linearised [m].
        buffer_m: :math:`\\beta`, extra clearance asked of the linearisation [m].
        cache: How many chunk shapes keep their affine map of the limit bounds (least recently used dropped).
    """

    def __init__(
        self,
        position: PositionLimit,
        velocity: VelocityLimit,
        acceleration: AccelerationLimit,
        braking: BrakingLimit,
        weights: np.ndarray,
        smoothness: float,
        rows_per_step: int,
        segment_rows: int,
        activation_m: float,
        buffer_m: float,
        cache: int = 4,
    ) -> None:
        self.limits = (position, velocity, acceleration, braking)
        self.weights = weights
        self.smoothness = smoothness
        self.rows_per_step = rows_per_step
        self.segment_rows = segment_rows
        self.activation_m = activation_m
        self.buffer_m = buffer_m
        self.cache = cache
        self._bounds_maps: OrderedDict[tuple[int, bool], tuple[np.ndarray, ...] | None] = OrderedDict()
        self._finger_cache: tuple | None = None

    # ------------------------------------------------------------------------------------- objective, limits
    def objective(self, waypoints: np.ndarray, target: np.ndarray) -> float:
        """The QP objective at ``waypoints`` (K, nq) for the original ``target`` (K, nq)."""
        correction = waypoints - target
        padded = np.vstack([np.zeros((1, correction.shape[1])), correction])
        second = padded[2:] - 2 * padded[1:-1] + padded[:-2] if len(padded) > 2 else np.zeros((0, padded.shape[1]))
        first = padded[1:2] - 2 * padded[:1]  # the correction of q_1 against the fixed q_0 and q_{-1}
        smooth = (second**2).sum() + (first**2).sum()
        return float((self.weights * correction**2).sum() + self.smoothness * smooth)

    def hessian(self, n_steps: int) -> sparse.csc_matrix:
        """P of :math:`\\tfrac12 c^\\top P c` in the correction c = x - x̂: P = 2 (W + λ_s DᵀD), sparse (K nq, K nq)."""
        nq = len(self.weights)
        # The second difference ending at q_k: c_k - 2 c_{k-1} + c_{k-2}; a 1-step chunk has no sub-diagonals.
        offsets = [offset for offset in (0, 1, 2) if offset < n_steps]
        steps = sparse.diags([(1.0, -2.0, 1.0)[o] for o in offsets], [-o for o in offsets], shape=(n_steps, n_steps))
        difference = sparse.kron(steps, sparse.identity(nq), format="csc")
        weights = sparse.diags(np.tile(self.weights, n_steps))
        return sparse.csc_matrix(2.0 * (weights + self.smoothness * (difference.T @ difference)))

    def limit_blocks(
        self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Rows (A, l, u) of the position, velocity, acceleration and braking limits, in assembly order."""
        return [limit.qp_rows(q0, dq0, n_steps) for limit in self.limits]

    def limit_bounds(
        self,
        a_matrix: sparse.csr_matrix,
        q0: np.ndarray,
        dq0: np.ndarray | None,
        target: np.ndarray,
        fixed: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (l, u) of the limit rows ``a_matrix``, :data:`BOUND_SLACK` inside, for the original ``target``.

        Args:
            a_matrix: The limit rows of the K-step shape (from :meth:`limit_blocks`), sparse.
            q0: The current configuration, shape (nq,).
            dq0: The current velocity, or None.
            target: The original waypoints, shape (K, nq).
            fixed: Joints held at their target (EEDelta's fingers), indices.
        """
        n_steps = target.shape[0]
        affine = self._bounds_map(n_steps, dq0 is not None, len(q0))
        if affine is None:
            lower, upper = self._raw_bounds(q0, dq0, n_steps)
        else:
            offset, by_q0, by_dq0 = affine
            bounds = offset + by_q0 @ q0 + (by_dq0 @ dq0 if dq0 is not None else 0.0)
            lower, upper = bounds[0], bounds[1]
        lower, upper = lower + BOUND_SLACK, upper - BOUND_SLACK
        lower, upper = np.minimum(lower, upper), np.maximum(lower, upper)
        if len(fixed):
            # EEDelta drives the fingers from the gripper command, not from the joints: keep them as commanded, and
            # let their own rows admit that command (the action space already keeps it within the finger limits).
            nq = len(q0)
            for k in range(n_steps):
                lower[k * nq + fixed] = upper[k * nq + fixed] = target[k, fixed]
            only_fixed, rows = self._finger_rows(a_matrix, fixed, n_steps, nq)
            value = rows @ target.ravel()
            lower[only_fixed] = np.minimum(lower[only_fixed], value)
            upper[only_fixed] = np.maximum(upper[only_fixed], value)
        return lower, upper

    def _finger_rows(
        self, a_matrix: sparse.csr_matrix, fixed: np.ndarray, n_steps: int, nq: int
    ) -> tuple[np.ndarray, sparse.csr_matrix]:
        """The limit rows that read only the fixed joints (mask) and those rows, cached for the last matrix.

        The analysis takes a few sparse passes over A; A is the same object for every repair of one chunk shape
        (the QP workspace keeps it), so it is redone only when another matrix comes (held, so its id stays its own).
        """
        key = (n_steps, nq, fixed.tobytes())
        cached = self._finger_cache
        if cached is not None and cached[0] is a_matrix and cached[1] == key:
            return cached[2], cached[3]
        columns = np.zeros(n_steps * nq, dtype=bool)
        for k in range(n_steps):
            columns[k * nq + fixed] = True
        magnitude = abs(a_matrix)
        outside = np.asarray(magnitude[:, ~columns].sum(axis=1)).ravel()
        inside = np.asarray(magnitude[:, columns].sum(axis=1)).ravel()
        only_fixed = (outside == 0) & (inside > 0)
        rows = a_matrix[only_fixed]
        self._finger_cache = (a_matrix, key, only_fixed, rows)
        return only_fixed, rows

    def _raw_bounds(self, q0: np.ndarray, dq0: np.ndarray | None, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        blocks = self.limit_blocks(q0, dq0, n_steps)
        return np.concatenate([b[1] for b in blocks]), np.concatenate([b[2] for b in blocks])

    def _bounds_map(self, n_steps: int, has_dq0: bool, nq: int) -> tuple[np.ndarray, ...] | None:
        """(offset (2, m), by q0 (2, m, nq), by dq0 (2, m, nq)) with bounds = offset + by_q0 q0 + by_dq0 dq0.

        The limit classes' bounds are affine in (q0, dq0) for a fixed shape; the map, read off nq + 1 (2 nq + 1)
        evaluations once per shape, replaces four ``qp_rows`` calls that build their matrices again on every
        repair. It is trusted only if it reproduces a random state's bounds to 1e-9 and every bound is finite;
        otherwise (None) the bounds are evaluated each time.
        """
        key = (n_steps, has_dq0)
        if key in self._bounds_maps:
            self._bounds_maps.move_to_end(key)
            return self._bounds_maps[key]
        zero = np.zeros(nq)

        def bounds(q0: np.ndarray, dq0: np.ndarray) -> np.ndarray:
            return np.array(self._raw_bounds(q0, dq0 if has_dq0 else None, n_steps))

        offset = bounds(zero, zero)
        eye = np.eye(nq)
        by_q0 = np.stack([bounds(e, zero) - offset for e in eye], axis=-1)
        by_dq0 = np.stack([bounds(zero, e) - offset for e in eye], axis=-1) if has_dq0 else np.zeros_like(by_q0)
        rng = np.random.default_rng(0)
        q0, dq0 = rng.normal(size=nq), rng.normal(size=nq)
        expected = bounds(q0, dq0)
        affine: tuple[np.ndarray, ...] | None = (offset, by_q0, by_dq0)
        with np.errstate(invalid="ignore"):
            predicted = offset + by_q0 @ q0 + by_dq0 @ dq0
            if not (np.all(np.isfinite(expected)) and np.allclose(predicted, expected, rtol=0.0, atol=1e-9)):
                affine = None
        self._bounds_maps[key] = affine
        while len(self._bounds_maps) > self.cache:
            self._bounds_maps.popitem(last=False)
        return affine

    # ---------------------------------------------------------------------------------------- clearance
    def n_slots(self, n_steps: int) -> int:
        """Clearance slots of a K-step chunk."""
        return n_steps * (self.rows_per_step + self.segment_rows)

    def clearance(
        self,
        collision: CollisionModel,
        q0: np.ndarray,
        x: np.ndarray,
        segment_hits: list[tuple[int, float, int]],
    ) -> ClearanceBlock:
        """The clearance rows linearised at the waypoints ``x`` (K, nq) and at the sweep's ``segment_hits``.

        Args:
            collision: The checker's collision model (its data is left at the last linearisation point).
            q0: The current configuration, shape (nq,).
            x: Waypoints q_1..q_K, shape (K, nq).
            segment_hits: (segment end k, fraction s, pair) of the rows between waypoints, kept across iterations.
        """
        n_steps, nq = x.shape
        per_step, per_segment = self.rows_per_step, self.segment_rows
        block = ClearanceBlock(
            np.zeros((n_steps, per_step, nq)),
            np.zeros((n_steps, per_segment, 2, nq)),
            np.full(self.n_slots(n_steps), -np.inf),
        )
        if collision.n_pairs == 0:
            return block
        reach = collision.pair_margin + self.activation_m
        required = collision.pair_margin + self.buffer_m
        bounds = collision.sphere_lower_bounds(x)
        for k in range(n_steps):
            candidates = np.nonzero(bounds[k] < reach)[0]
            if len(candidates) == 0:
                continue
            distances = collision.distances(x[k], candidates)
            inside = distances < reach[candidates]
            close = candidates[inside][np.argsort(distances[inside])][:per_step]
            if len(close) == 0:
                continue
            d, gradient, witnesses = collision.distance_gradients(x[k], close)
            n, first = len(close), k * per_step
            block.waypoint[k, :n] = gradient
            block.lower[first : first + n] = required[close] - d + gradient @ x[k]
            for j, pair in enumerate(close.tolist()):
                block.rows.append(_record(collision, k + 1, 1.0, pair, d[j], required[pair], witnesses[j]))
                block.slots.append(first + j)
        used = np.zeros(n_steps, dtype=int)
        path = np.vstack([q0, x])
        for step, s, pair in segment_hits:
            k = step - 1
            if used[k] >= per_segment:
                continue
            q_s = path[k] + s * (path[k + 1] - path[k])
            d, gradient, witnesses = collision.distance_gradients(q_s, np.array([pair]))
            # q(s) = (1 - s) q_{k-1} + s q_k: the row couples both waypoints (q_0 is fixed: its term is a constant).
            constant = gradient[0] @ q_s
            block.segment[k, used[k], 1] = s * gradient[0]
            if k > 0:
                block.segment[k, used[k], 0] = (1.0 - s) * gradient[0]
            else:
                constant -= (1.0 - s) * gradient[0] @ q0
            slot = n_steps * per_step + k * per_segment + used[k]
            used[k] += 1
            block.lower[slot] = required[pair] - d[0] + constant
            block.rows.append(_record(collision, step, s, pair, d[0], required[pair], witnesses[0]))
            block.slots.append(int(slot))
        return block

    def add_segment_hits(
        self, collision: CollisionModel, path: np.ndarray, reasons: list[Violation], hits: list[tuple[int, float, int]]
    ) -> None:
        """Append to ``hits`` a (k, s, pair) for every geometry pair of each sweep hit in ``reasons``, once each.

        A link pair names up to several geometry pairs (the Panda's fingers carry four boxes): all of them get a
        row, where along the segment each comes closest (the sweep reports the first hit, not that point).
        """
        pair_names = collision.pair_names
        for v in reasons:
            if not v.segment or v.pair is None or not v.s:
                continue
            for pair in (i for i, name in enumerate(pair_names) if name == v.pair):
                hit = (v.step, _closest_fraction(collision, path, v.step, pair), pair)
                if hit not in hits:
                    hits.append(hit)

    # -------------------------------------------------------------------------------------------- names
    def labels(
        self,
        indices: np.ndarray,
        n_steps: int,
        has_dq0: bool,
        joint_names: list[str],
        block: ClearanceBlock,
        pair_names: list[tuple[str, str]],
    ) -> list[str]:
        """Names of the QP rows ``indices`` (limit rows first, then the clearance slots); unused slots are left out."""
        nq = len(joint_names)
        names = {slot: row for slot, row in zip(block.slots, block.rows)}
        first_acceleration = 1 if has_dq0 else 2
        # Row offsets of the velocity, acceleration, braking and clearance rows (plain ints: a label is cheap).
        velocity = n_steps * nq
        acceleration = 2 * velocity
        braking = acceleration + (n_steps - first_acceleration + 1) * nq
        clearance = braking + nq
        labels = []
        for index in indices.tolist():
            if index >= clearance:
                row = names.get(index - clearance)
                if row is None:
                    continue
                where = f"step {row.step}" if row.s == 1.0 else f"step {row.step} s={row.s:.3f}"
                labels.append(f"clearance {' vs '.join(pair_names[row.pair])} {where}")
            elif index >= braking:
                labels.append(f"braking {joint_names[index - braking]}")
            else:
                kind, start, first = (
                    ("acceleration", acceleration, first_acceleration)
                    if index >= acceleration
                    else ("velocity", velocity, 1)
                    if index >= velocity
                    else ("position", 0, 1)
                )
                offset = index - start
                labels.append(f"{kind} {joint_names[offset % nq]} step {offset // nq + first}")
        return labels


def _record(
    collision: CollisionModel, step: int, s: float, pair: int, distance: float, required: float, witness: object
) -> DistanceRow:
    """A row's record; the collision model's data still holds the kinematics of its linearisation point."""
    joint_a = int(collision.parent_joint[collision.pair_a[pair]])
    joint_b = int(collision.parent_joint[collision.pair_b[pair]])

    def local(joint: int, point: np.ndarray) -> np.ndarray:
        return point.copy() if joint == 0 else collision.data.oMi[joint].actInv(point)

    return DistanceRow(
        step,
        s,
        int(pair),
        float(distance),
        float(required),
        joint_a,
        joint_b,
        local(joint_a, witness.point_a),  # type: ignore[attr-defined]
        local(joint_b, witness.point_b),  # type: ignore[attr-defined]
        witness.normal.copy(),  # type: ignore[attr-defined]
    )


def _closest_fraction(collision: CollisionModel, path: np.ndarray, step: int, pair: int, samples: int = 9) -> float:
    """Where along segment ``step`` of ``path`` (K+1, nq) the pair comes closest, sampled, rounded to 1e-6."""
    fractions = np.linspace(0.0, 1.0, samples + 2)[1:-1]
    q_a, q_b = path[step - 1], path[step]
    distances = [collision.distances(q_a + s * (q_b - q_a), np.array([pair]))[0] for s in fractions]
    return float(np.round(fractions[int(np.argmin(distances))], 6))
