"""Certified collision check of the straight joint-space segment between two waypoints.

Conservative advancement: if every point of geometry g moves at most :math:`M_g = \\sum_j r_{j,g} |\\Delta q_j|`
along the segment, a pair's signed distance can drop by at most :math:`M = M_a + M_b` between the segment's ends.
With end distances :math:`d_0` and :math:`d_1`, the distance at fraction s is at least
:math:`\\max(d_0 - sM, d_1 - (1-s)M)`, whose minimum over s is

.. math::

    \\underline{d} = \\frac{d_0 + d_1 - M}{2}.

A pair is certified on the segment when :math:`\\underline{d} > m` (its margin). Otherwise the segment is bisected,
midpoints first (level by level), each half with half the bound, until every pair is certified, a midpoint is found
closer than m (a collision), or the bound falls below ``resolution_m`` (then the pair is reported as not certified,
never passed).

The bisection's work grows with the motion bound M (a step of 1e5 rad needs millions of midpoints), so each check
carries a :class:`SweepBudget` of exact pair-distance evaluations. A pair still open when the budget is spent is
reported as not certified (``budget_exhausted``), never passed: the sweep fails closed in bounded time. The bounds
are compared as "not certified free" (``not d > m``), so a NaN bound opens a pair instead of clearing it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safefilter.kinematic.collision import CollisionModel


@dataclass(frozen=True)
class SegmentHit:
    """A pair that the sweep could not clear on a segment.

    Attributes:
        pair: Pair index.
        s: Fraction along the segment where it was found, in (0, 1).
        distance: Exact signed distance there [m] when ``certified_collision``; else the certified lower bound.
        certified_collision: True when a configuration closer than the margin was found; False when the bound
            could not be resolved above the margin within ``resolution_m`` or the budget.
        budget_exhausted: True when the pair was left open because the :class:`SweepBudget` was spent.
    """

    pair: int
    s: float
    distance: float
    certified_collision: bool
    budget_exhausted: bool = False


@dataclass
class SweepStats:
    """What the sweep saw across segments: the smallest distance evaluated at a midpoint [m]."""

    min_distance: float = np.inf


@dataclass
class SweepBudget:
    """The sweep's work bound across the segments of one check.

    Attributes:
        max_evaluations: Exact pair-distance evaluations allowed (one pair at one midpoint counts one).
        used: Evaluations spent so far.
    """

    max_evaluations: int
    used: int = 0

    @property
    def exhausted(self) -> bool:
        """True once no further evaluation is allowed."""
        return self.used >= self.max_evaluations


def sweep_segment(
    collision: CollisionModel,
    q_start: np.ndarray,
    q_end: np.ndarray,
    pairs: np.ndarray,
    d_start: np.ndarray,
    d_end: np.ndarray,
    motion: np.ndarray,
    resolution_m: float = 1e-4,
    stats: SweepStats | None = None,
    budget: SweepBudget | None = None,
) -> list[SegmentHit]:
    """Certify ``pairs`` on the segment q_start -> q_end, or report where they may collide.

    Args:
        collision: The compiled collision model.
        q_start: Configuration at s = 0.
        q_end: Configuration at s = 1.
        pairs: Pair indices to certify (those the end distances alone did not clear).
        d_start: Their signed distances (or lower bounds) at s = 0 [m].
        d_end: Their signed distances (or lower bounds) at s = 1 [m].
        motion: Their motion bounds M over the whole segment [m].
        resolution_m: Smallest bound M worth bisecting [m].
        stats: Collects the smallest midpoint distance across calls.
        budget: The work bound shared by the check's segments; unbounded when None.

    Returns:
        One :class:`SegmentHit` per pair that is not certified free; empty when the segment is certified.
    """
    stats = stats if stats is not None else SweepStats()
    margin = collision.pair_margin[pairs]
    found = np.zeros(len(pairs), dtype=bool)  # pairs already reported on this segment
    hits: list[SegmentHit] = []
    # Each interval: (s_lo, s_hi, positions into `pairs`, d_lo, d_hi).
    level = [(0.0, 1.0, np.arange(len(pairs)), d_start, d_end)]
    while level:
        next_level = []
        for s_lo, s_hi, index, d_lo, d_hi in level:
            keep = ~found[index]
            index, d_lo, d_hi = index[keep], d_lo[keep], d_hi[keep]
            bound = motion[index] * (s_hi - s_lo)
            open_ = ~(d_lo + d_hi - bound > 2.0 * margin[index])
            if not open_.any():
                continue
            unresolved = open_ & (bound < resolution_m)
            s_mid = 0.5 * (s_lo + s_hi)
            for i in np.nonzero(unresolved)[0]:
                lower = 0.5 * (d_lo[i] + d_hi[i] - bound[i])
                hits.append(SegmentHit(int(pairs[index[i]]), s_mid, float(lower), False))
                found[index[i]] = True
            todo = open_ & ~unresolved
            if not todo.any():
                continue
            index, d_lo, d_hi = index[todo], d_lo[todo], d_hi[todo]
            if budget is not None:
                if budget.used + len(index) > budget.max_evaluations:
                    for i in range(len(index)):
                        lower = 0.5 * (d_lo[i] + d_hi[i] - motion[index[i]] * (s_hi - s_lo))
                        hits.append(SegmentHit(int(pairs[index[i]]), s_mid, float(lower), False, True))
                    found[index] = True
                    budget.used = budget.max_evaluations
                    continue
                budget.used += len(index)
            d_mid = collision.distances(q_start + s_mid * (q_end - q_start), pairs[index])
            stats.min_distance = min(stats.min_distance, float(d_mid.min()))
            colliding = ~(d_mid >= margin[index])
            for i in np.nonzero(colliding)[0]:
                hits.append(SegmentHit(int(pairs[index[i]]), s_mid, float(d_mid[i]), True))
                found[index[i]] = True
            next_level.append((s_lo, s_mid, index, d_lo, d_mid))
            next_level.append((s_mid, s_hi, index, d_mid, d_hi))
        level = next_level
    return hits
