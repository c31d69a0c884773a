"""Compiled inner loops of the collision broadphase and the segment motion bounds (numba).

The NumPy versions of these loops spent most of their time in per-call overhead on small arrays (a few hundred
pairs, K + 1 configurations); one compiled pass over the same data is several times faster. The maths is the one
documented on :meth:`safefilter.kinematic.collision.CollisionModel.broadphase` and
:meth:`~safefilter.kinematic.collision.CollisionModel.segment_motion_bounds`; ``tests/test_collision.py`` checks
both against their NumPy reference formulas.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["PRISMATIC", "REVOLUTE", "joint_placements", "segment_motion_bounds", "sphere_bounds"]


@numba.njit(cache=True, fastmath=False)
def sphere_bounds(
    placements: np.ndarray,
    parent_joint: np.ndarray,
    sphere_center_h: np.ndarray,
    pair_a: np.ndarray,
    pair_b: np.ndarray,
    sphere_radius: np.ndarray,
    pair_radius: np.ndarray,
    box_pairs: np.ndarray,
    box_rotation: np.ndarray,
    box_translation: np.ndarray,
    box_half: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pair lower bounds (S, P) [m], sphere centres (3, S, G) and joint origins (S, J, 3).

    Args:
        placements: Joint placements (S, J, 4, 4) in the world frame.
        parent_joint: Joint of each geometry (G,).
        sphere_center_h: Bounding-sphere centre of each geometry in its joint frame, homogeneous (G, 4).
        pair_a: First geometry of each pair (P,); its sphere enters the sphere-to-box bound.
        pair_b: Second geometry of each pair (P,).
        sphere_radius: Bounding-sphere radius of each geometry (G,) [m].
        pair_radius: Sum of the two sphere radii of each pair (P,) [m].
        box_pairs: Pairs whose second geometry is static (B,): they also get a sphere-to-box bound.
        box_rotation: World rotation of each such pair's box (B, 3, 3).
        box_translation: World centre of each such pair's box (B, 3) [m].
        box_half: Half extents of each such pair's box (B, 3) [m].
    """
    n_configs, n_joints = placements.shape[0], placements.shape[1]
    n_geometries, n_pairs = parent_joint.shape[0], pair_a.shape[0]
    centers = np.empty((3, n_configs, n_geometries))
    origins = np.empty((n_configs, n_joints, 3))
    bounds = np.empty((n_configs, n_pairs))
    for s in range(n_configs):
        for j in range(n_joints):
            for i in range(3):
                origins[s, j, i] = placements[s, j, i, 3]
        for g in range(n_geometries):
            m = placements[s, parent_joint[g]]
            c = sphere_center_h[g]
            for i in range(3):
                centers[i, s, g] = m[i, 0] * c[0] + m[i, 1] * c[1] + m[i, 2] * c[2] + m[i, 3] * c[3]
        for p in range(n_pairs):
            a, b = pair_a[p], pair_b[p]
            dx = centers[0, s, a] - centers[0, s, b]
            dy = centers[1, s, a] - centers[1, s, b]
            dz = centers[2, s, a] - centers[2, s, b]
            bounds[s, p] = math.sqrt(dx * dx + dy * dy + dz * dz) - pair_radius[p]
    tighten_with_boxes(bounds, centers, pair_a, sphere_radius, box_pairs, box_rotation, box_translation, box_half)
    return bounds, centers, origins


@numba.njit(cache=True, fastmath=False)
def tighten_with_boxes(
    bounds: np.ndarray,
    centers: np.ndarray,
    pair_a: np.ndarray,
    sphere_radius: np.ndarray,
    box_pairs: np.ndarray,
    box_rotation: np.ndarray,
    box_translation: np.ndarray,
    box_half: np.ndarray,
) -> None:
    """Raise each box pair's bound to its sphere-to-box bound where that is larger (in place)."""
    n_configs = bounds.shape[0]
    for s in range(n_configs):
        for i in range(box_pairs.shape[0]):
            p = box_pairs[i]
            a = pair_a[p]
            box_bound = _sphere_box_bound(
                centers[0, s, a],
                centers[1, s, a],
                centers[2, s, a],
                sphere_radius[a],
                i,
                box_rotation,
                box_translation,
                box_half,
            )
            if box_bound > bounds[s, p]:
                bounds[s, p] = box_bound


@numba.njit(cache=True, fastmath=False, inline="always")
def _sphere_box_bound(
    x: float,
    y: float,
    z: float,
    radius: float,
    i: int,
    box_rotation: np.ndarray,
    box_translation: np.ndarray,
    box_half: np.ndarray,
) -> float:
    """Distance from the sphere (centre (x, y, z), radius) to box i, a lower bound of any geometry inside both."""
    d0 = x - box_translation[i, 0]
    d1 = y - box_translation[i, 1]
    d2 = z - box_translation[i, 2]
    squared = 0.0
    for axis in range(3):
        # R^T delta: the sphere centre in the box's frame.
        offset = box_rotation[i, 0, axis] * d0 + box_rotation[i, 1, axis] * d1 + box_rotation[i, 2, axis] * d2
        outside = abs(offset) - box_half[i, axis]
        if outside > 0.0:
            squared += outside * outside
    return math.sqrt(squared) - radius


@numba.njit(cache=True, fastmath=False)
def listed_pair_bounds(placements: np.ndarray, config: np.ndarray, pair: np.ndarray, geometry: tuple) -> np.ndarray:
    """The bounds of :func:`sphere_bounds` at listed entries only: pair ``pair[i]`` at configuration ``config[i]``.

    The same arithmetic in the same order, so the values are bitwise those of :func:`sphere_bounds`; only the two
    spheres of each listed pair are placed.

    Args:
        placements: Joint placements (S, J, 4, 4) in the world frame.
        config: Configuration index of each entry (n,).
        pair: Pair index of each entry (n,).
        geometry: ``(parent_joint, sphere_center_h, pair_a, pair_b, sphere_radius, pair_radius, box_row,
            box_rotation, box_translation, box_half)``, as in :func:`sphere_bounds`; ``box_row[p]`` is pair p's row
            in the box arrays, or -1.
    """
    parent_joint, sphere_center_h, pair_a, pair_b, sphere_radius, pair_radius = geometry[:6]
    box_row, box_rotation, box_translation, box_half = geometry[6:]
    n = pair.shape[0]
    out = np.empty(n)
    for i in range(n):
        s, p = config[i], pair[i]
        a, b = pair_a[p], pair_b[p]
        ma, ca = placements[s, parent_joint[a]], sphere_center_h[a]
        mb, cb = placements[s, parent_joint[b]], sphere_center_h[b]
        ax = ma[0, 0] * ca[0] + ma[0, 1] * ca[1] + ma[0, 2] * ca[2] + ma[0, 3] * ca[3]
        ay = ma[1, 0] * ca[0] + ma[1, 1] * ca[1] + ma[1, 2] * ca[2] + ma[1, 3] * ca[3]
        az = ma[2, 0] * ca[0] + ma[2, 1] * ca[1] + ma[2, 2] * ca[2] + ma[2, 3] * ca[3]
        bx = mb[0, 0] * cb[0] + mb[0, 1] * cb[1] + mb[0, 2] * cb[2] + mb[0, 3] * cb[3]
        by = mb[1, 0] * cb[0] + mb[1, 1] * cb[1] + mb[1, 2] * cb[2] + mb[1, 3] * cb[3]
        bz = mb[2, 0] * cb[0] + mb[2, 1] * cb[1] + mb[2, 2] * cb[2] + mb[2, 3] * cb[3]
        dx, dy, dz = ax - bx, ay - by, az - bz
        bound = math.sqrt(dx * dx + dy * dy + dz * dz) - pair_radius[p]
        row = box_row[p]
        if row >= 0:
            box_bound = _sphere_box_bound(ax, ay, az, sphere_radius[a], row, box_rotation, box_translation, box_half)
            if box_bound > bound:
                bound = box_bound
        out[i] = bound
    return out


@numba.njit(cache=True, fastmath=False)
def interval_bounds(
    path: np.ndarray,
    segment: np.ndarray,
    fraction: np.ndarray,
    config: np.ndarray,
    pair: np.ndarray,
    chain: tuple,
    placements: np.ndarray,
    geometry: tuple,
) -> tuple[np.ndarray, np.ndarray]:
    """Configurations on path segments and listed pair bounds there, in one pass (the sweep's midpoints).

    :math:`q_m = q_{k_m} + s_m (q_{k_m + 1} - q_{k_m})` for ``k = segment``, ``s = fraction``; then
    :func:`joint_placements` at every :math:`q_m` (``chain`` is its joint description, written into
    ``placements``) and :func:`listed_pair_bounds` of pair ``pair[i]`` at :math:`q_{config[i]}`.

    Returns:
        ``(q (M, nq), bounds (n,))``.
    """
    n_configs, nq = segment.shape[0], path.shape[1]
    q = np.empty((n_configs, nq))
    for m in range(n_configs):
        k, s = segment[m], fraction[m]
        for j in range(nq):
            q[m, j] = path[k, j] + s * (path[k + 1, j] - path[k, j])
    parents, static_placements, kinds, axes, idx_q = chain
    joint_placements(q, parents, static_placements, kinds, axes, idx_q, placements)
    return q, listed_pair_bounds(placements, config, pair, geometry)


@numba.njit(cache=True, fastmath=False)
def segment_motion_bounds(
    dq_abs: np.ndarray,
    centers: np.ndarray,
    origins: np.ndarray,
    coefficients: np.ndarray,
    below: np.ndarray,
    revolute_q: np.ndarray,
    joint_of_q: np.ndarray,
    sphere_radius: np.ndarray,
    pair_a: np.ndarray,
    pair_b: np.ndarray,
    mask_a: np.ndarray,
    mask_b: np.ndarray,
    placements: np.ndarray,
    local_axes: np.ndarray,
    entries: np.ndarray,
) -> np.ndarray:
    """Per-pair motion bounds (K, P) [m] of each segment, tightened by the configuration at its start.

    A revolute joint's reach is measured from its axis, not from its origin, where the joint's axis is known
    (``local_axes`` non-zero): a point turns about the axis on a circle whose radius is its distance from the axis,
    and only the joints below can change that distance. Only the ``entries`` asked for are computed, and only the
    geometries of their pairs; the others read inf (no bound).

    Args:
        dq_abs: |q_k - q_{k-1}| of each segment (K, nq).
        centers: Sphere centres at q_0..q_K (3, K+1, G) (only q_0..q_{K-1} are read).
        origins: Joint origins at q_0..q_K (K+1, J, 3).
        coefficients: Chain coefficients r_{j,g} (G, nq).
        below: below[g, j, i] = 1 when joint i lies between joint j and geometry g (G, nq, nq).
        revolute_q: Whether each coordinate is revolute (nq,).
        joint_of_q: Pinocchio joint index of each coordinate (nq,).
        sphere_radius: Bounding-sphere radius of each geometry (G,) [m].
        pair_a: First geometry of each pair (P,).
        pair_b: Second geometry of each pair (P,).
        mask_a: Joints on a's chain and not on b's (P, nq).
        mask_b: Joints on b's chain and not on a's (P, nq).
        placements: Joint placements at q_0..q_{K-1} (>= K, J, 4, 4) in the world frame.
        local_axes: Unit axis of each joint in its own frame (J, 3); zero where it is not known.
        entries: The (segment, pair) entries wanted (K, P) bool.
    """
    n_steps, nq = dq_abs.shape
    n_geometries, n_pairs = coefficients.shape[0], pair_a.shape[0]
    motion = np.zeros((n_steps, n_geometries, nq))
    done = np.zeros((n_steps, n_geometries), np.bool_)
    out = np.full((n_steps, n_pairs), np.inf)
    chain_model = (coefficients, below, revolute_q, joint_of_q, sphere_radius, local_axes)
    for k in range(n_steps):
        for p in range(n_pairs):
            if not entries[k, p]:
                continue
            a, b = pair_a[p], pair_b[p]
            for g in (a, b):
                if not done[k, g]:
                    done[k, g] = True
                    _geometry_motion(k, g, dq_abs, centers, origins, placements, chain_model, motion)
            total = 0.0
            for j in range(nq):
                total += motion[k, a, j] * mask_a[p, j] + motion[k, b, j] * mask_b[p, j]
            out[k, p] = total
    return out


@numba.njit(cache=True, fastmath=False)
def _geometry_motion(
    k: int,
    g: int,
    dq_abs: np.ndarray,
    centers: np.ndarray,
    origins: np.ndarray,
    placements: np.ndarray,
    chain_model: tuple,
    motion: np.ndarray,
) -> None:
    """How far geometry g can move on segment k through each joint, ``motion[k, g, :]`` [m] (the tightened bound).

    ``chain_model`` is ``(coefficients, below, revolute_q, joint_of_q, sphere_radius, local_axes)`` of
    :func:`segment_motion_bounds`.
    """
    coefficients, below, revolute_q, joint_of_q, sphere_radius, local_axes = chain_model
    nq = dq_abs.shape[1]
    for j in range(nq):
        chain = coefficients[g, j]
        if chain <= 0.0:
            continue
        tight = chain
        if revolute_q[j]:
            o = joint_of_q[j]
            dx = centers[0, k, g] - origins[k, o, 0]
            dy = centers[1, k, g] - origins[k, o, 1]
            dz = centers[2, k, g] - origins[k, o, 2]
            r = placements[k, o]
            ax, ay, az = local_axes[o, 0], local_axes[o, 1], local_axes[o, 2]
            wx = r[0, 0] * ax + r[0, 1] * ay + r[0, 2] * az
            wy = r[1, 0] * ax + r[1, 1] * ay + r[1, 2] * az
            wz = r[2, 0] * ax + r[2, 1] * ay + r[2, 2] * az
            # |(c - o) x w|: the distance from the axis (|c - o| when the axis is unknown, w = 0).
            cx, cy, cz = dy * wz - dz * wy, dz * wx - dx * wz, dx * wy - dy * wx
            if wx * wx + wy * wy + wz * wz > 0.5:
                reach = math.sqrt(cx * cx + cy * cy + cz * cz) + sphere_radius[g]
            else:
                reach = math.sqrt(dx * dx + dy * dy + dz * dz) + sphere_radius[g]
            for i in range(nq):
                if below[g, j, i] != 0.0:
                    reach += coefficients[g, i] * dq_abs[k, i]
            if reach < tight:
                tight = reach
        motion[k, g, j] = tight * dq_abs[k, j]


#: Joint kinds the compiled forward kinematics handles (a robot with any other joint uses Pinocchio's loop).
REVOLUTE, PRISMATIC = 0, 1


@numba.njit(cache=True, fastmath=False)
def joint_placements(
    configurations: np.ndarray,
    parents: np.ndarray,
    static_placements: np.ndarray,
    kinds: np.ndarray,
    axes: np.ndarray,
    idx_q: np.ndarray,
    out: np.ndarray,
) -> None:
    """World placements (S, J, 4, 4) of every joint of a chain of 1-dof revolute / prismatic joints, in ``out``.

    .. math::

        {}^0M_j(q) = {}^0M_{\\lambda(j)}(q)\\, M_j^{static}\\, \\exp(\\hat a_j q_{i_j})

    with the joint's unit axis :math:`a_j` (Rodrigues' formula for a revolute joint, a translation along
    :math:`a_j` for a prismatic one). Joint 0 is the world (identity); parents precede children.

    Args:
        configurations: Joint positions (S, nq) [rad] / [m].
        parents: Parent joint of each joint (J,).
        static_placements: Each joint's placement in its parent, as 4x4 (J, 4, 4).
        kinds: :data:`REVOLUTE` or :data:`PRISMATIC` per joint (J,) (entry 0 unused).
        axes: Unit axis of each joint in its own frame (J, 3).
        idx_q: Index of each joint's coordinate in q (J,).
        out: Output (>= S, J, 4, 4); row 0 of every configuration must hold the identity.
    """
    n_configs, n_joints = configurations.shape[0], parents.shape[0]
    motion = np.zeros((4, 4))
    local = np.zeros((4, 4))
    for s in range(n_configs):
        for j in range(1, n_joints):
            value = configurations[s, idx_q[j]]
            x, y, z = axes[j, 0], axes[j, 1], axes[j, 2]
            motion[:, :] = 0.0
            motion[3, 3] = 1.0
            if kinds[j] == REVOLUTE:
                c, sn = math.cos(value), math.sin(value)
                t = 1.0 - c
                motion[0, 0] = c + x * x * t
                motion[0, 1] = x * y * t - z * sn
                motion[0, 2] = x * z * t + y * sn
                motion[1, 0] = y * x * t + z * sn
                motion[1, 1] = c + y * y * t
                motion[1, 2] = y * z * t - x * sn
                motion[2, 0] = z * x * t - y * sn
                motion[2, 1] = z * y * t + x * sn
                motion[2, 2] = c + z * z * t
            else:
                motion[0, 0] = motion[1, 1] = motion[2, 2] = 1.0
                motion[0, 3] = x * value
                motion[1, 3] = y * value
                motion[2, 3] = z * value
            static = static_placements[j]
            for r in range(4):
                for col in range(4):
                    local[r, col] = (
                        static[r, 0] * motion[0, col]
                        + static[r, 1] * motion[1, col]
                        + static[r, 2] * motion[2, col]
                        + static[r, 3] * motion[3, col]
                    )
            parent = out[s, parents[j]]
            target = out[s, j]
            for r in range(4):
                for col in range(4):
                    target[r, col] = (
                        parent[r, 0] * local[0, col]
                        + parent[r, 1] * local[1, col]
                        + parent[r, 2] * local[2, col]
                        + parent[r, 3] * local[3, col]
                    )


@numba.njit(cache=True, fastmath=False)
def sweep_select(
    segment: np.ndarray,
    pair: np.ndarray,
    s_lo: np.ndarray,
    width: np.ndarray,
    d_lo: np.ndarray,
    d_hi: np.ndarray,
    motion: np.ndarray,
    pair_margin: np.ndarray,
    found: np.ndarray,
    resolution_m: float,
) -> tuple[np.ndarray, ...]:
    """One level of the sweep's bisection: which intervals stay open, and their midpoints.

    An interval of width w on segment s, pair p, with end distances d_lo, d_hi is certified when
    d_lo + d_hi - M[s, p] w > 2 m_p (written so that NaN stays open); an open one below ``resolution_m`` is
    unresolved; the others are bisected. Intervals of a (segment, pair) already ``found`` drop out.

    Returns:
        ``(unresolved, bound_unresolved, segment, pair, s_lo, width, d_lo, d_hi, bound, midpoint_segment,
        midpoint_s, inverse)``: the indices of the unresolved intervals and their bounds M w; the open intervals
        to bisect, sorted by midpoint, with their bounds; the distinct midpoints (segment, fraction) and, per
        interval, the index of its midpoint.
    """
    n = segment.shape[0]
    keep = np.empty(n, np.int64)
    unresolved = np.empty(n, np.int64)
    bounds = np.empty(n)
    n_keep = n_unresolved = 0
    for i in range(n):
        s, p = segment[i], pair[i]
        if found[s, p]:
            continue
        b = motion[s, p] * width[i]
        if d_lo[i] + d_hi[i] - b > 2.0 * pair_margin[p]:
            continue
        bounds[i] = b
        if b < resolution_m:
            unresolved[n_unresolved] = i
            n_unresolved += 1
        else:
            keep[n_keep] = i
            n_keep += 1
    keep = keep[:n_keep]
    # Sorted by (segment, midpoint fraction); equal midpoints are then adjacent. Equality is tested on the values
    # themselves, never on the sort key, so that two midpoints can never be merged into one.
    mids = np.empty(n_keep)
    codes = np.empty(n_keep)
    for j in range(n_keep):
        i = keep[j]
        mids[j] = s_lo[i] + 0.5 * width[i]
        codes[j] = segment[i] + mids[j]
    order = np.argsort(codes, kind="mergesort")
    keep = keep[order]
    mids = mids[order]
    inverse = np.empty(n_keep, np.int64)
    midpoint_segment = np.empty(n_keep, np.int64)
    midpoint_s = np.empty(n_keep)
    n_mid = 0
    for j in range(n_keep):
        i = keep[j]
        if n_mid == 0 or segment[i] != midpoint_segment[n_mid - 1] or mids[j] != midpoint_s[n_mid - 1]:
            midpoint_segment[n_mid] = segment[i]
            midpoint_s[n_mid] = mids[j]
            n_mid += 1
        inverse[j] = n_mid - 1
    return (
        unresolved[:n_unresolved],
        bounds[unresolved[:n_unresolved]],
        segment[keep],
        pair[keep],
        s_lo[keep],
        width[keep],
        d_lo[keep],
        d_hi[keep],
        bounds[keep],
        midpoint_segment[:n_mid],
        midpoint_s[:n_mid],
        inverse,
    )


@numba.njit(cache=True, fastmath=False)
def sweep_exact(
    d_mid: np.ndarray,
    bound: np.ndarray,
    d_lo: np.ndarray,
    d_hi: np.ndarray,
    pair: np.ndarray,
    pair_margin: np.ndarray,
    inverse: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The bisected intervals whose midpoint bound settles neither half, grouped by midpoint.

    The bound :math:`\\underline{d}_{mid}` of interval i (width w, bound M w) settles both halves when
    :math:`\\underline{d}_{mid} > 2m + M w / 2 - \\min(d_{lo}, d_{hi})`; a NaN anywhere settles nothing.

    Returns:
        ``(exact, ends)``: the intervals that need coal at their midpoint, in order, and the end of each run of
        them that shares a midpoint (``inverse`` is sorted, so each midpoint's intervals are one run).
    """
    n = d_mid.shape[0]
    exact = np.empty(n, np.int64)
    ends = np.empty(n, np.int64)
    n_exact = n_ends = 0
    for i in range(n):
        lo, hi = d_lo[i], d_hi[i]
        settled = False
        if lo == lo and hi == hi:
            settled = d_mid[i] > 2.0 * pair_margin[pair[i]] + 0.5 * bound[i] - (lo if lo <= hi else hi)
        if settled:
            continue
        if n_exact > 0 and inverse[i] != inverse[exact[n_exact - 1]]:
            ends[n_ends] = n_exact
            n_ends += 1
        exact[n_exact] = i
        n_exact += 1
    if n_exact > 0:
        ends[n_ends] = n_exact
        n_ends += 1
    return exact[:n_exact], ends[:n_ends]


@numba.njit(cache=True, fastmath=False)
def sweep_children(
    segment: np.ndarray,
    pair: np.ndarray,
    s_lo: np.ndarray,
    width: np.ndarray,
    d_lo: np.ndarray,
    d_hi: np.ndarray,
    d_mid: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Both halves of every bisected interval: (segment, pair, s_lo, width, d_lo, d_hi) of the next level."""
    n = segment.shape[0]
    out_segment = np.empty(2 * n, np.int64)
    out_pair = np.empty(2 * n, np.int64)
    out_s = np.empty(2 * n)
    out_width = np.empty(2 * n)
    out_lo = np.empty(2 * n)
    out_hi = np.empty(2 * n)
    for i in range(n):
        half = 0.5 * width[i]
        for side in range(2):
            j = 2 * i + side
            out_segment[j] = segment[i]
            out_pair[j] = pair[i]
            out_width[j] = half
            out_s[j] = s_lo[i] + side * half
            out_lo[j] = d_lo[i] if side == 0 else d_mid[i]
            out_hi[j] = d_mid[i] if side == 0 else d_hi[i]
    return out_segment, out_pair, out_s, out_width, out_lo, out_hi


@numba.njit(cache=True, fastmath=False)
def limits_pass(
    path: np.ndarray,
    dq0: np.ndarray,
    has_dq0: bool,
    lower: np.ndarray,
    upper: np.ndarray,
    velocity_limit: np.ndarray,
    acceleration_limit: np.ndarray,
    dt: float,
    blend: float,
    tolerance: float,
) -> bool:
    """Whether the path meets every position, velocity, acceleration and braking limit.

    The same arithmetic as :mod:`safefilter.kinematic.limits` (its classes build the reasons when this says no),
    each comparison written as "within tolerance" so that a NaN (inf - inf of an overflowing path) fails.
    """
    n, nq = path.shape
    for k in range(n):
        for j in range(nq):
            if not (max(lower[j] - path[k, j], path[k, j] - upper[j]) <= tolerance):
                return False
    for j in range(nq):
        previous = dq0[j] if has_dq0 else 0.0
        for k in range(1, n):
            velocity = (path[k, j] - path[k - 1, j]) / dt
            if not (abs(velocity) - velocity_limit[j] <= tolerance):
                return False
            if has_dq0 or k >= 2:
                if not (abs((velocity - previous) / blend) - acceleration_limit[j] <= tolerance):
                    return False
            previous = velocity
        # Braking to rest from the last step (BrakingLimit.stop_positions).
        step = path[n - 1, j] - path[n - 2, j]
        if math.isnan(step):
            speed = math.inf
        else:
            speed = abs(step) / dt
            if not speed < velocity_limit[j]:
                speed = velocity_limit[j]
        ratio = abs(speed) / (acceleration_limit[j] * blend)
        periods = ratio if math.isnan(ratio) else max(np.ceil(ratio), 1.0)
        stop = path[n - 1, j] + (periods - 1.0) / 2.0 * step
        if not (max(lower[j] - stop, stop - upper[j]) <= tolerance):
            return False
    return True
