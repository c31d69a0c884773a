"""Repair by time-scaling: keep a chunk's path, slow the progress along it until every rate limit holds.

A chunk that breaks only velocity, acceleration or braking limits is slowed, not dropped. Its joint waypoints
:math:`q_0, \\dots, q_K` define a path :math:`q(s)`, piecewise linear in the path parameter :math:`s \\in [0, K]`
(:math:`q(k) = q_k`). The retimed chunk's waypoints are :math:`q(s_1), \\dots, q(s_K)` with
:math:`0 \\le s_1 \\le \\dots \\le s_K \\le K`, so it follows the same path and covers :math:`s_K / K` of it. With
:math:`v_k = (q(s_k) - q(s_{k-1})) / dt` and :math:`v_0 = \\dot q_0`, every step satisfies

.. math::

    |v_k| \\le \\dot q_{max}, \\qquad |v_k - v_{k-1}| \\le \\ddot q_{max} T_b, \\qquad
    q_{min} \\le q(s_k) \\le q_{max},

and the last step can brake inside the position limits (:class:`~safefilter.kinematic.limits.BrakingLimit`).

The pass is TOPP-style on the discrete parameter: forward, each step takes the largest increment
:math:`r_k = s_k - s_{k-1} \\le \\rho` that keeps the limits (exact: every limit of a step is a box on its
displacement, and on each linear piece of the path the box is an interval of :math:`r`), and an outer bisection
on the cap :math:`\\rho` lowers the pace until the whole chunk, braking included, is feasible: the cap plays the
backward pass's part, slowing the approach to a corner that the greedy pass would take too fast.
Retiming cannot remove a collision; a chunk that collides goes to the QP repair.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from safefilter.core import State, Verdict, ViolationKind
from safefilter.kinematic.action_space import EEDelta, chunk_from_waypoints, ee_deltas_tracking
from safefilter.kinematic.checker import KinematicChecker

# Bisection steps on the pace cap rho.
_CAP_STEPS = 14
# Joint-space slack inside every bound [rad], so that rounding never breaks a limit.
_SLACK = 1e-9


@dataclass(frozen=True)
class RetimeLimits:
    """The rate limits of one retiming, per joint (the joints the chunk's action drives).

    Attributes:
        velocity: :math:`\\dot q_{max}` [rad/s] or [m/s].
        velocity_change: :math:`\\ddot q_{max} T_b`, the largest velocity change per control period [rad/s].
        lower: Lower position bounds [rad] or [m].
        upper: Upper position bounds [rad] or [m].
        brake_coefficient: :math:`(n - 1) / 2` of the braking ramp at the velocity limit (BrakingLimit).
        dt: Control period [s].
    """

    velocity: np.ndarray
    velocity_change: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    brake_coefficient: np.ndarray
    dt: float

    def scaled(self, factor: float) -> RetimeLimits:
        """The same limits with velocity and velocity change multiplied by ``factor`` (a safety factor)."""
        return RetimeLimits(
            self.velocity * factor,
            self.velocity_change * factor,
            self.lower,
            self.upper,
            self.brake_coefficient,
            self.dt,
        )


@dataclass(frozen=True)
class Timing:
    """A time-scaling of a K-step path.

    Attributes:
        s: :math:`s_1, \\dots, s_K`, shape (K,).
        waypoints: :math:`q(s_1), \\dots, q(s_K)`, shape (K, nq).
        progress: :math:`s_K / K`, the share of the path covered.
    """

    s: np.ndarray
    waypoints: np.ndarray
    progress: float


def path_points(path: np.ndarray, s: np.ndarray) -> np.ndarray:
    """:math:`q(s)` on the piecewise-linear path through ``path`` (K+1, nq), for parameters ``s`` (M,)."""
    n_segments = path.shape[0] - 1
    s = np.clip(s, 0.0, n_segments)
    index = np.minimum(np.floor(s).astype(int), n_segments - 1)
    fraction = (s - index)[:, None]
    return path[index] * (1.0 - fraction) + path[index + 1] * fraction


def _largest_step(
    path: np.ndarray, s_now: float, q_now: np.ndarray, low: np.ndarray, high: np.ndarray, top: float
) -> float | None:
    """The largest :math:`r \\in [0, top]` with :math:`low \\le q(s_{now} + r) - q_{now} \\le high`, or None.

    Exact on the piecewise-linear path: on each linear piece every joint's bounds give an interval of r; the pieces
    are searched from the farthest back, and the first non-empty intersection gives the answer.
    """
    n_segments = path.shape[0] - 1
    end = min(s_now + top, float(n_segments))
    breaks = [s_now, *[float(b) for b in range(int(np.floor(s_now)) + 1, int(np.ceil(end)))], end]
    for a, b in reversed(list(itertools.pairwise(breaks))):
        index = min(int(np.floor(a + 1e-12)), n_segments - 1)
        slope = path[index + 1] - path[index]
        offset = path[index] + slope * (a - index) - q_now
        with np.errstate(divide="ignore", invalid="ignore"):
            t_one, t_two = (low - offset) / slope, (high - offset) / slope
        flat = slope == 0.0
        if np.any(flat & ((offset < low - _SLACK) | (offset > high + _SLACK))):
            continue
        t_low = np.where(flat, -np.inf, np.minimum(t_one, t_two))
        t_high = np.where(flat, np.inf, np.maximum(t_one, t_two))
        lo, hi = max(0.0, float(t_low.max())), min(b - a, float(t_high.min()))
        if lo <= hi + 1e-12:
            return a + hi - s_now
    return None


def _forward(path: np.ndarray, dq0: np.ndarray | None, limits: RetimeLimits, cap: float) -> Timing | None:
    """The greedy forward pass under the pace cap; None when some step has no feasible increment."""
    n_steps, dt = path.shape[0] - 1, limits.dt
    s_now, q_now, v_now = 0.0, path[0], dq0
    s_out = np.empty(n_steps)
    q_out = np.empty((n_steps, path.shape[1]))
    reach = limits.velocity * dt - _SLACK
    for k in range(n_steps):
        # Every limit of this step as a box on the displacement q_{k+1} - q_k.
        low = np.maximum(-reach, limits.lower - q_now)
        high = np.minimum(reach, limits.upper - q_now)
        if v_now is not None:
            change = limits.velocity_change * dt - _SLACK
            low, high = np.maximum(low, v_now * dt - change), np.minimum(high, v_now * dt + change)
        if np.any(low > high):
            return None
        step = _largest_step(path, s_now, q_now, low, high, min(cap, n_steps - s_now))
        if step is None:
            return None
        s_next = s_now + step
        q_next = path_points(path, np.array([s_next]))[0]
        v_now = (q_next - q_now) / dt
        s_now, q_now = s_next, q_next
        s_out[k], q_out[k] = s_now, q_now
    last_step = q_out[-1] - (q_out[-2] if n_steps >= 2 else path[0])
    stop = q_out[-1] + limits.brake_coefficient * last_step
    if np.any(stop < limits.lower - _SLACK) or np.any(stop > limits.upper + _SLACK):
        return None
    return Timing(s_out, q_out, float(s_now / n_steps))


def retime_path(path: np.ndarray, dq0: np.ndarray | None, limits: RetimeLimits) -> Timing | None:
    """The fastest timing found of the path ``path`` (K+1, nq; row 0 the current joints) within ``limits``.

    Args:
        path: Waypoints :math:`q_0, \\dots, q_K` [rad] or [m].
        dq0: Current velocity :math:`\\dot q_0` [rad/s], or None when unknown (the first step's velocity change is
            then unchecked, as in the checker).
        limits: The rate and position limits.

    Returns:
        The timing with the largest progress :math:`s_K / K` found, or None when even standing still breaks a
        limit (the robot moves too fast to stop on this path within one period's velocity change).
    """
    # The cap is an increment of s per step: 1 is the chunk's own pace, never exceeded (a retiming only slows).
    best = _forward(path, dq0, limits, 1.0)
    if best is not None:
        return best  # the greedy pass needs no lower cap
    low, high = 0.0, 1.0
    best = _forward(path, dq0, limits, low)
    if best is None:
        return None
    for _ in range(_CAP_STEPS):
        middle = 0.5 * (low + high)
        timing = _forward(path, dq0, limits, middle)
        if timing is not None:
            low, best = middle, timing
        else:
            high = middle
    return best


#: Violation kinds a retiming can remove (a joint limit only within the repair's radius: the retimed chunk may
#: stop short of the waypoint that overshoots).
RATE_KINDS = (ViolationKind.VELOCITY_LIMIT, ViolationKind.ACCELERATION_LIMIT, ViolationKind.BRAKING)


class Retimer:
    """Time-scaling repair of a checker's rejected chunk, certified by that checker's full check.

    Args:
        checker: The kinematic checker whose limits (and blend time) the retiming keeps, and whose full check
            certifies the result.
        safety_factors: Fractions of the velocity limits tried in turn: the re-executed chunk (EEDelta's IK) may
            differ slightly from the retimed waypoints, so a first try that fails the check is retried slower.
    """

    def __init__(self, checker: KinematicChecker, safety_factors: tuple[float, ...] = (1.0, 0.9, 0.7)) -> None:
        self.checker = checker
        robot = checker.robot
        space = checker.action_space
        # EEDelta drives the fingers from the gripper command (rate-limited by the action space itself).
        self.joints = robot.arm_indices if isinstance(space, EEDelta) else np.arange(robot.nq)
        j = self.joints
        braking = checker.braking_limit
        self.limits = RetimeLimits(
            velocity=robot.velocity_limit[j],
            velocity_change=checker.acceleration_limit.step_limit[j],
            lower=robot.lower[j],
            upper=robot.upper[j],
            brake_coefficient=braking.coefficient[j],
            dt=space.dt,
        )
        self.safety_factors = tuple(float(f) for f in safety_factors)

    def applies(self, verdict: Verdict, joint_radius: float) -> bool:
        """Whether ``verdict`` breaks a velocity or acceleration limit, and otherwise only braking or joint limits
        (these by at most ``joint_radius``).

        A chunk that misses only a joint or braking limit goes to the QP, which moves the waypoints onto the limit
        and keeps the pace; retiming would stop short of it.
        """
        if verdict.waypoints is None or verdict.chunk is None or not verdict.reasons:
            return False
        if not any(v.kind in RATE_KINDS[:2] for v in verdict.reasons):
            return False
        if not np.all(np.isfinite(verdict.waypoints)):
            return False
        for v in verdict.reasons:
            if v.step == 0:
                return False
            if v.kind == ViolationKind.JOINT_LIMIT and (v.amount is None or v.amount > joint_radius):
                return False
            if v.kind not in (*RATE_KINDS, ViolationKind.JOINT_LIMIT):
                return False
        return True

    def retime(self, original: Verdict, state: State) -> Verdict | None:
        """The retimed chunk's verdict (``status="repaired"``, certified), or None when no timing passes the check.

        ``info`` adds ``retimed`` (True), ``progress`` (:math:`s_K / K`), ``s`` and the certified waypoints'
        deviation from the original path, ``path_deviation_rad`` (joint space) and ``path_deviation_m`` (the
        end-effector point).
        """
        assert original.waypoints is not None and original.chunk is not None
        checker = self.checker
        path = np.vstack([state.q, original.waypoints])
        dq0 = None if state.dq is None else state.dq[self.joints]
        for factor in self.safety_factors:
            timing = retime_path(path[:, self.joints], dq0, self.limits.scaled(factor))
            if timing is None:
                return None
            waypoints = path_points(path, timing.s)
            # Each new action takes the gripper command of the original step it is in.
            steps = np.clip(np.ceil(timing.s - 1e-9).astype(int) - 1, 0, len(original.chunk) - 1)
            chunk = self._chunk(state, waypoints, original.chunk[steps])
            verdict = checker.check(chunk, state, complete=True)
            if verdict.passed and verdict.waypoints is not None:
                return self._repaired(original, verdict, chunk, waypoints, timing)
        return None

    def _chunk(self, state: State, waypoints: np.ndarray, template: np.ndarray) -> np.ndarray:
        space, robot = self.checker.action_space, self.checker.robot
        if isinstance(space, EEDelta) and not callable(getattr(space, "chunk_from_waypoints", None)):
            return ee_deltas_tracking(robot, space, state, waypoints, template[:, 6])
        return chunk_from_waypoints(space, robot, state.q, waypoints, template, state.dq)

    def _repaired(
        self, original: Verdict, verdict: Verdict, chunk: np.ndarray, waypoints: np.ndarray, timing: Timing
    ) -> Verdict:
        assert verdict.waypoints is not None
        robot, j = self.checker.robot, self.joints
        deviation_rad = float(np.abs(verdict.waypoints[:, j] - waypoints[:, j]).max())
        deviation_m = max(
            float(np.linalg.norm(robot.frame_pose(a)[:3, 3] - robot.frame_pose(b)[:3, 3]))
            for a, b in zip(verdict.waypoints, waypoints)
        )
        return verdict.repaired(
            chunk,
            dict(verdict.timings),
            {
                "retimed": True,
                "progress": timing.progress,
                "s": timing.s,
                "path_deviation_rad": deviation_rad,
                "path_deviation_m": deviation_m,
                "original_reasons": list(original.reasons),
            },
        )
