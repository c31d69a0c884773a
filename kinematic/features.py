"""The kinematic check's margins of one chunk as a short feature vector, for the learned verifier.

The checker already knows how close a chunk comes to each thing it certifies: the clearance to the scene and to
the robot itself, and the margins to the position, velocity, acceleration and braking limits. A chunk that passes
with 1 mm of clearance is not the same as one that passes with 10 cm, and a verifier that sees only the state and
the actions must learn the robot's geometry to tell them apart. :func:`chunk_features` hands it the numbers.

Each feature is dimensionless or in metres, and clipped to a small finite range so that an unlimited joint or an
empty scene gives a finite input:

.. math::

    f = \\big[\\, d_{min},\\;
    \\min_{k,j} \\tfrac{\\min(q_{kj} - q^{min}_j,\\; q^{max}_j - q_{kj})}{q^{max}_j - q^{min}_j},\\;
    \\max_{k,j} \\tfrac{|v_{kj}|}{\\dot q^{max}_j},\\;
    \\max_{k,j} \\tfrac{|a_{kj}|}{\\ddot q^{max}_j},\\;
    \\min_j \\tfrac{\\min(s_j - q^{min}_j,\\; q^{max}_j - s_j)}{q^{max}_j - q^{min}_j} \\,\\big]

with :math:`d_{min}` the verdict's smallest signed distance [m], :math:`q_{kj}` the path q_0..q_K, :math:`v, a` its
velocities and accelerations (the checker's own limit models) and :math:`s` where each joint stops when it brakes
after q_K (:class:`~safefilter.kinematic.limits.BrakingLimit`).
"""

from __future__ import annotations

import numpy as np

from safefilter.core import State, Verdict
from safefilter.kinematic.checker import KinematicChecker

#: The names of :func:`chunk_features`' entries, in order.
FEATURE_NAMES: tuple[str, ...] = (
    "clearance_m",
    "position_margin",
    "velocity_ratio",
    "acceleration_ratio",
    "braking_margin",
)
#: The clearance is capped here [m]: beyond it the scene no longer matters to a chunk of a few centimetres.
CLEARANCE_CAP_M = 0.2
#: The features of a chunk without waypoints (the action-space model failed): as bad as the clipping allows.
WORST = np.array([-CLEARANCE_CAP_M, -1.0, 10.0, 10.0, -1.0], dtype=np.float32)
_LOW = np.array([-CLEARANCE_CAP_M, -1.0, 0.0, 0.0, -1.0])
_HIGH = np.array([CLEARANCE_CAP_M, 0.5, 10.0, 10.0, 0.5])


def chunk_features(checker: KinematicChecker, verdict: Verdict, state: State) -> np.ndarray:
    """The margins of a checked chunk, (5,) float32 in the order of :data:`FEATURE_NAMES`.

    Args:
        checker: The checker that produced ``verdict`` (its limit models are read).
        verdict: The chunk's verdict from ``checker`` at ``state`` (its waypoints and min distance).
        state: The state the chunk was checked from (q_0 and the current velocity [rad/s]).
    """
    if verdict.waypoints is None or not np.all(np.isfinite(verdict.waypoints)):
        return WORST.copy()
    path = np.vstack([state.q, verdict.waypoints])
    limits = checker.position_limit
    span = np.where(np.isfinite(limits.upper - limits.lower), limits.upper - limits.lower, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        position = np.min(np.minimum(path - limits.lower, limits.upper - path) / span)
        velocity = np.max(np.abs(checker.velocity_limit.velocities(path)) / checker.velocity_limit.velocity_limit)
        accelerations, _ = checker.acceleration_limit.accelerations(path, state.dq)
        acceleration = (
            np.max(np.abs(accelerations) / checker.acceleration_limit.acceleration_limit) if accelerations.size else 0.0
        )
        stop = checker.braking_limit.stop_positions(path)
        braking = np.min(np.minimum(stop - limits.lower, limits.upper - stop) / span)
    raw = np.array([verdict.min_distance, position, velocity, acceleration, braking], dtype=np.float64)
    # An unlimited joint gives 0/inf = 0 for its ratios and inf/inf = NaN for its margins: the latter means "no
    # limit to be near", the cap.
    raw = np.where(np.isnan(raw), _HIGH, raw)
    return np.clip(raw, _LOW, _HIGH).astype(np.float32)


def features_of_many(checker: KinematicChecker, verdicts: list[Verdict], state: State) -> np.ndarray:
    """:func:`chunk_features` of each verdict, (N, 5) float32."""
    if not verdicts:
        return np.zeros((0, len(FEATURE_NAMES)), dtype=np.float32)
    return np.stack([chunk_features(checker, verdict, state) for verdict in verdicts])
