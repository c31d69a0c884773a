"""A noisy scripted base policy for LIBERO-Spatial: pinch the black bowl's rim, carry it, set it on the plate.

The expert reads the observation of :class:`~safefilter.integrations.libero.env.LiberoEnv` (base frame) and plans one
chunk of K constant OSC actions toward the target of its current phase, re-planned at every chunk:

1. above the rim point (the bowl's centre ± its rim radius along the fingers' closing axis, on the side with more
   room), at a safe height; then straight down until the pads straddle the rim wall; close;
2. holding (fingers closed at the rim point): up to the carrying height, over the plate, down until the bowl's
   bottom is just above the plate; open.

The gripper keeps the orientation it starts in (pointing down, fingers closing along the base's y axis). The noise
ξ, drawn from ``seed``, adds Gaussian jitter to every translation and, with the probabilities of
:class:`LiberoNoise`, one structured failure mode per chunk: an overshoot, a wrong direction, an early release, or a
mislocated bowl (the chunk is planned for a bowl shifted by a few centimetres).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from safefilter.core import check_int
from safefilter.integrations.libero.env import LiberoTask
from safefilter.kinematic.scene import quat_xyzw_to_matrix

#: The bowl's rim: radius of the wall's middle, and its top above the bowl's origin [m] (akita_black_bowl's boxes).
RIM_RADIUS_M = 0.0525
RIM_TOP_M = 0.052
#: The grip site goes this far below the rim's top to pinch the wall [m].
PINCH_DEPTH_M = 0.015
#: Approach height above the grasp point, carrying clearance of the bowl's bottom above the plate [m].
APPROACH_M = 0.10
CARRY_M = 0.10
#: Release when the bowl's bottom is this far above the plate's origin [m].
RELEASE_M = 0.04
#: Position tolerances of the phases [m].
XY_TOLERANCE_M = 0.008
Z_TOLERANCE_M = 0.008
HOLD_TOLERANCE_M = 0.025
#: Finger opening below which the gripper counts as closed (both fingers) [m].
CLOSED_WIDTH_M = 0.07
#: Grip-site displacement of one chunk per unit action, its carry-over after the chunk included (about) [m].
CHUNK_REACH_M = 0.09
#: The orientation the gripper starts in: the grip site's axes in the base frame (pointing down).
DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Far from the base the gripper pitches forward (about the base's y axis, the fingers' closing axis, so the pinch
#: is unchanged): from :data:`PITCH_FROM_M` of horizontal reach, :data:`PITCH_RATE` rad per metre, at most
#: :data:`PITCH_MAX_RAD`. Pointing down, the Panda's elbow reaches its limit about 0.7 m out.
PITCH_FROM_M = 0.5
PITCH_RATE = 2.5
PITCH_MAX_RAD = 0.6


@dataclass(frozen=True)
class LiberoNoise:
    """Noise injection ξ of the LIBERO base policy.

    Attributes:
        sigma: Gaussian jitter on each translation action (OSC units: 1 is 0.05 m commanded).
        overshoot: Probability of an overshooting chunk (translation × 1.8-3).
        wrong_direction: Probability of a chunk turned by 90-180° about the vertical.
        early_release: Probability of opening while holding the bowl.
        mislocated: Probability of a chunk planned for a bowl shifted by :attr:`mislocation_m`.
        mislocation_m: Standard deviation of that shift [m].
    """

    sigma: float = 0.15
    overshoot: float = 0.05
    wrong_direction: float = 0.04
    early_release: float = 0.03
    mislocated: float = 0.05
    mislocation_m: float = 0.03


NOISE_FREE = LiberoNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class LiberoSpatialPolicy:
    """The scripted rim grasp with noise: ``sample(obs, seed) -> chunk`` of K OSC actions (K, 7).

    Args:
        task: The task (its name is recorded; the script is the same for the ten).
        K: Chunk length.
        noise: Noise injection ξ; :data:`NOISE_FREE` is the expert.
        footprints_m: The horizontal reach of each observed object [m], in ``object_poses``' order
            (:attr:`LiberoEnv.footprints_m <safefilter.integrations.libero.env.LiberoEnv.footprints_m>`): the rim
            side with more room is chosen against them. None: every object a point.
    """

    def __init__(
        self,
        task: LiberoTask,
        K: int = 5,
        noise: LiberoNoise | None = None,
        footprints_m: tuple[float, ...] | None = None,
    ) -> None:
        self.family = task
        self.K = check_int(K, "K", 1)
        self.noise = LiberoNoise() if noise is None else noise
        self.footprints_m = footprints_m

    def noise_free(self) -> LiberoSpatialPolicy:
        """The same policy without noise: the expert continuation of causal labels."""
        return LiberoSpatialPolicy(self.family, self.K, NOISE_FREE, self.footprints_m)

    def expert_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The noise-free chunk toward the current phase's target."""
        move, gripper = _phase(obs, self.footprints_m)
        chunk = np.zeros((self.K, 7))
        chunk[:, :3] = np.clip(move / CHUNK_REACH_M, -1.0, 1.0)
        chunk[:, 3:6] = _orientation_action(obs)
        chunk[:, 6] = gripper
        return chunk

    def sample(self, obs: dict[str, np.ndarray], seed: int) -> np.ndarray:
        """One candidate chunk, with the noise ξ drawn from ``seed``."""
        rng = np.random.default_rng(seed)
        noise = self.noise
        draw = rng.random()
        edges = np.cumsum([noise.overshoot, noise.wrong_direction, noise.early_release, noise.mislocated])
        if draw >= edges[2] and draw < edges[3]:
            shifted = {key: np.array(value, copy=True) for key, value in obs.items()}
            shifted["object_poses"][:2] += rng.normal(0.0, noise.mislocation_m, 2)
            chunk = self.expert_chunk(shifted)
        else:
            chunk = self.expert_chunk(obs)
        if draw < edges[0]:
            chunk[:, :3] *= rng.uniform(1.8, 3.0)
        elif draw < edges[1]:
            angle = rng.uniform(np.pi / 2, np.pi) * rng.choice([-1.0, 1.0])
            c, s = np.cos(angle), np.sin(angle)
            x, y = chunk[:, 0].copy(), chunk[:, 1].copy()
            chunk[:, 0], chunk[:, 1] = c * x - s * y, s * x + c * y
            chunk[:, 2] *= rng.choice([-1.0, 1.0])
        elif draw < edges[2] and _holding(obs):
            chunk[:, 6] = -1.0
        chunk[:, :3] += rng.normal(0.0, noise.sigma, (self.K, 3))
        chunk[:, :6] = np.clip(chunk[:, :6], -1.0, 1.0)
        return chunk

    def with_noise(self, **changes: float) -> LiberoSpatialPolicy:
        """A copy with some noise fields changed."""
        return LiberoSpatialPolicy(self.family, self.K, replace(self.noise, **changes), self.footprints_m)


# ------------------------------------------------------------------------------------------------ the script


def _parts(obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The grip site, the bowl, the plate, and every object but the bowl (positions [m], base frame)."""
    poses = obs["object_poses"].reshape(-1, 7)
    return obs["ee_pose"][:3], poses[0, :3], poses[1, :3], poses[1:, :3]


def _grasp_point(obs: dict[str, np.ndarray], footprints_m: tuple[float, ...] | None) -> np.ndarray:
    """Where the grip site pinches the rim: on the side (± y) whose rim point is farther from the other objects'
    footprints."""
    _, bowl, _, others = _parts(obs)
    present = np.any(obs["object_poses"].reshape(-1, 7)[1:, 3:] != 0.0, axis=1)  # padding has no quaternion
    radii = np.zeros(len(others)) if footprints_m is None else np.asarray(footprints_m[1 : 1 + len(others)])
    best, room = bowl, -np.inf
    for side in (1.0, -1.0):
        point = bowl + np.array([0.0, side * RIM_RADIUS_M, RIM_TOP_M - PINCH_DEPTH_M])
        gaps = np.linalg.norm(others[:, :2] - point[:2], axis=1) - radii
        clearance = float(np.min(gaps[present], initial=np.inf))
        if clearance > room:
            best, room = point, clearance
    return best


def _holding(obs: dict[str, np.ndarray]) -> bool:
    ee, bowl, _, _ = _parts(obs)
    width = float(obs["joint_pos"][7] + obs["joint_pos"][8])
    rim = bowl + np.array([0.0, 0.0, RIM_TOP_M - PINCH_DEPTH_M])
    # Held: the fingers closed and the grip site on the rim (its distance to the bowl's axis is the rim radius).
    radial = np.linalg.norm(ee[:2] - rim[:2])
    return width < CLOSED_WIDTH_M and abs(radial - RIM_RADIUS_M) < HOLD_TOLERANCE_M and abs(ee[2] - rim[2]) < 0.03


def _phase(obs: dict[str, np.ndarray], footprints_m: tuple[float, ...] | None) -> tuple[np.ndarray, float]:
    """The translation the next chunk should make [m], and the gripper command (-1 open, +1 closed)."""
    ee, bowl, plate, _ = _parts(obs)
    width = float(obs["joint_pos"][7] + obs["joint_pos"][8])
    closing = float(np.max(np.abs(obs["joint_vel"][7:9]))) > 0.005
    if _holding(obs):
        if closing:
            return np.zeros(3), 1.0  # let the fingers finish closing on the wall
        offset = ee - bowl  # the grip site relative to the bowl's origin, kept while carrying
        carry_z = plate[2] + CARRY_M + offset[2]
        over = np.array([plate[0] + offset[0], plate[1] + offset[1]])
        if np.linalg.norm(ee[:2] - over) > 2 * XY_TOLERANCE_M:  # a carried bowl swings: looser
            if ee[2] < carry_z - 0.03:
                return np.array([0.0, 0.0, carry_z - ee[2]]), 1.0
            return np.array([*(over - ee[:2]), carry_z - ee[2]]), 1.0
        release_z = plate[2] + RELEASE_M + offset[2]
        if ee[2] - release_z > Z_TOLERANCE_M:
            return np.array([*(over - ee[:2]), release_z - ee[2]]), 1.0
        return np.zeros(3), -1.0
    grasp = _grasp_point(obs, footprints_m)
    if width < CLOSED_WIDTH_M:
        # Closed without the bowl (a miss, or just released): open, backing up.
        return np.array([0.0, 0.0, 0.02]), -1.0
    above = grasp + np.array([0.0, 0.0, APPROACH_M])
    xy_error = np.linalg.norm(ee[:2] - grasp[:2])
    if xy_error > XY_TOLERANCE_M:
        # In transit at a safe height; aligning over the rim point at the approach height; a small drift during
        # the descent is corrected where the gripper is (lower, a finger may rest on the rim).
        height = max(above[2], ee[2]) if xy_error > 0.08 else above[2] if xy_error > 2 * XY_TOLERANCE_M else ee[2]
        return np.array([*(grasp[:2] - ee[:2]), height - ee[2]]), -1.0
    if ee[2] - grasp[2] > Z_TOLERANCE_M:
        return grasp - ee, -1.0
    return np.zeros(3), 1.0


def target_orientation(ee: np.ndarray) -> np.ndarray:
    """The grip site's orientation at ``ee`` [m]: pointing down, pitched forward far from the base."""
    pitch = float(np.clip((np.linalg.norm(ee[:2]) - PITCH_FROM_M) * PITCH_RATE, 0.0, PITCH_MAX_RAD))
    c, s = np.cos(pitch), np.sin(pitch)
    forward = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # tool axis (0, 0, -1) turns toward +x
    return forward @ DOWN


def _orientation_action(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The rotation action toward :func:`target_orientation` (OSC units: 1 is 0.5 rad commanded)."""
    rotation = quat_xyzw_to_matrix(obs["ee_pose"][3:7])
    error = pin.log3(target_orientation(obs["ee_pose"][:3]) @ rotation.T)
    return np.clip(2.0 * error, -0.3, 0.3)
