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

from safefilter.kinematic import _kernels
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
        segment: Index s of the segment q_s -> q_{s+1}.
    """

    pair: int
    s: float
    distance: float
    certified_collision: bool
    budget_exhausted: bool = False
    segment: int = 0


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


def sweep_segments(
    collision: CollisionModel,
    path: np.ndarray,
    open_: np.ndarray,
    distance: np.ndarray,
    motion: np.ndarray,
    resolution_m: float = 1e-4,
    stats: SweepStats | None = None,
    budget: SweepBudget | None = None,
) -> list[SegmentHit]:
    """Certify the open (segment, pair) entries of a path, or report where they may collide.

    All segments are bisected together, level by level, as flat arrays: one level's intervals of every segment
    and pair are tested in one vectorised pass, and their midpoints are placed once each. Before coal runs at a
    midpoint, the broadphase's sphere and box bounds there are tried: a pair whose bound alone already certifies
    both halves of its interval (:math:`\\underline{d}_{mid} > 2m + M w / 2 - \\min(d_{lo}, d_{hi})` for an
    interval of width w) takes the bound, which is a valid lower bound, and costs no exact evaluation.

    Args:
        collision: The compiled collision model.
        path: q_0..q_K, shape (K+1, nq).
        open_: The (segment, pair) entries the end distances did not clear, shape (K, P) bool.
        distance: Signed distances (or lower bounds) at q_0..q_K [m], shape (K+1, P).
        motion: Motion bounds M of each segment and pair [m], shape (K, P).
        resolution_m: Smallest bound M worth bisecting [m].
        stats: Collects the smallest exact midpoint distance.
        budget: The work bound of the check, in exact pair-distance evaluations; unbounded when None.

    Returns:
        One :class:`SegmentHit` per (segment, pair) that is not certified free; empty when all are certified.
    """
    stats = stats if stats is not None else SweepStats()
    pair_margin = collision.pair_margin
    found = np.zeros(open_.shape, dtype=bool)  # (segment, pair) already reported
    hits: list[SegmentHit] = []
    # Contiguous copies: np.nonzero's strided views would make numba compile the level kernel a second time.
    segment, pair = (np.ascontiguousarray(index) for index in np.nonzero(open_))
    # One row per interval: its segment, pair, start fraction, width and end distances.
    s_lo, width = np.zeros(len(segment)), np.ones(len(segment))
    d_lo, d_hi = distance[segment, pair], distance[segment + 1, pair]
    while len(segment):
        level = (segment, pair, s_lo, width, d_lo, d_hi)
        (unresolved, unresolved_bound, segment, pair, s_lo, width, d_lo, d_hi, bound, mid_segment, mid_s, inverse) = (
            _kernels.sweep_select(*level, motion, pair_margin, found, resolution_m)
        )
        if len(unresolved):
            # Rare: a pair that no bisection resolves above its margin (a graze, or a NaN bound).
            l_segment, l_pair, l_s, l_width, l_lo, l_hi = (a[unresolved] for a in level)
            lower = 0.5 * (l_lo + l_hi - unresolved_bound)
            every = np.ones(len(unresolved), dtype=bool)
            _report(hits, found, l_segment, l_pair, l_s + 0.5 * l_width, lower, every, certified=False)
            keep = ~found[segment, pair]
            segment, pair, s_lo, width, d_lo, d_hi, bound, inverse = (
                a[keep] for a in (segment, pair, s_lo, width, d_lo, d_hi, bound, inverse)
            )
        if not len(segment):
            break
        # The midpoints and the open pairs' broadphase bounds there (only those pairs' spheres are placed).
        q_mid, d_mid = collision.interval_bounds(path, mid_segment, mid_s, inverse, pair)
        exact_index, ends = _kernels.sweep_exact(d_mid, bound, d_lo, d_hi, pair, pair_margin, inverse)
        if budget is not None and budget.used + len(exact_index) > budget.max_evaluations:
            lower = 0.5 * (d_lo + d_hi - bound)
            exact = np.zeros(len(segment), dtype=bool)
            exact[exact_index] = True
            s_mid = s_lo + 0.5 * width
            _report(hits, found, segment, pair, s_mid, lower, exact, certified=False, budget_exhausted=True)
            budget.used = budget.max_evaluations
            exact_index = exact_index[:0]
        elif budget is not None:
            budget.used += len(exact_index)
        if len(exact_index):
            evaluated = collision.grouped_distances(q_mid, inverse[exact_index], pair[exact_index], ends)
            d_mid[exact_index] = evaluated
            stats.min_distance = min(stats.min_distance, float(evaluated.min()))
            closer = ~(evaluated >= pair_margin[pair[exact_index]])
            if closer.any():
                colliding = np.zeros(len(segment), dtype=bool)
                colliding[exact_index[closer]] = True
                _report(hits, found, segment, pair, s_lo + 0.5 * width, d_mid, colliding, certified=True)
        # Both halves of every bisected interval; a reported pair drops out at the next level.
        segment, pair, s_lo, width, d_lo, d_hi = _kernels.sweep_children(segment, pair, s_lo, width, d_lo, d_hi, d_mid)
    return hits


def load_kernels() -> None:
    """Load (or, on a cold numba cache, compile) the sweep's level kernels with the argument types it passes.

    A checker calls this when it is built, so that the first check of a control loop that needs the sweep does not
    spend seconds compiling.
    """
    open_ = np.ones((1, 1), dtype=bool)
    segment, pair = (np.ascontiguousarray(index) for index in np.nonzero(open_))
    level = (segment, pair, np.zeros(1), np.ones(1), np.zeros(1), np.zeros(1))
    motion, pair_margin = np.ones((1, 1)), np.zeros(1)
    selected = _kernels.sweep_select(*level, motion, pair_margin, np.zeros((1, 1), dtype=bool), 1e-4)
    kept = selected[2:8]  # the bisected intervals' (segment, pair, s_lo, width, d_lo, d_hi)
    d_mid = np.zeros(len(kept[0]))
    _kernels.sweep_exact(d_mid, selected[8], kept[4], kept[5], kept[1], pair_margin, selected[11])
    _kernels.sweep_children(*kept, d_mid)


def _report(
    hits: list[SegmentHit],
    found: np.ndarray,
    segment: np.ndarray,
    pair: np.ndarray,
    s: np.ndarray,
    value: np.ndarray,
    mask: np.ndarray,
    certified: bool,
    budget_exhausted: bool = False,
) -> None:
    """One hit per (segment, pair) among the masked intervals, at the smallest fraction s; marks them found."""
    rows = np.nonzero(mask & ~found[segment, pair])[0]
    rows = rows[np.lexsort((s[rows], pair[rows], segment[rows]))]
    for i in rows.tolist():
        key = (segment[i], pair[i])
        if found[key]:
            continue
        found[key] = True
        hit = SegmentHit(int(pair[i]), float(s[i]), float(value[i]), certified, budget_exhausted, int(segment[i]))
        hits.append(hit)
