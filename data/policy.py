"""The base policy standing in for a VLA: a scripted expert per task family plus noise injection ξ.

``policy.sample(obs, seed)`` returns a chunk of K EEDelta actions. The expert plans the chunk by running its own
waypoint logic forward on a predicted observation (perfect tracking assumed). The noise ξ, drawn from ``seed``,
adds Gaussian jitter and, with per-family probabilities, one structured failure mode per chunk:

- ``overshoot``: the translation steps are stretched 1.8-3x;
- ``wrong_direction``: the translation is turned by 90-180 degrees about the vertical;
- ``early_release``: the gripper opens while carrying the object.

Candidates drawn from one state with different seeds therefore differ in quality, which is what the verifier has
to tell apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from safefilter.core import InputError
from safefilter.data.sim.tasks import FAMILIES, TaskFamily

if TYPE_CHECKING:
    from safefilter.data.sim.env import TaskEnv

FINGER_STEP_M = 0.01  # finger travel per action [m]


@dataclass(frozen=True)
class NoiseConfig:
    """Noise injection ξ.

    Attributes:
        sigma_m: Gaussian jitter on each translation step [m].
        overshoot: Probability of an overshooting chunk.
        wrong_direction: Probability of a chunk heading the wrong way.
        early_release: Probability of an early gripper release (only while carrying).
    """

    sigma_m: float = 0.003
    overshoot: float = 0.06
    wrong_direction: float = 0.05
    early_release: float = 0.06


#: Per-family noise of the ``fast`` profile, tuned so that the base policy succeeds 30-60 % of the time.
FAMILY_NOISE = {
    "reach": NoiseConfig(sigma_m=0.012, overshoot=0.45, wrong_direction=0.45, early_release=0.0),
    "pick_place": NoiseConfig(sigma_m=0.003, overshoot=0.06, wrong_direction=0.05, early_release=0.08),
    "push": NoiseConfig(sigma_m=0.005, overshoot=0.15, wrong_direction=0.10, early_release=0.0),
    "two_stage": NoiseConfig(sigma_m=0.003, overshoot=0.04, wrong_direction=0.03, early_release=0.05),
}

#: Per-family noise of the ``slow`` profile (same failure modes, re-tuned for 30-60 % success at its pace). Reach's
#: jitter is 8 mm per step: at the 17 mm tuned under the ``ideal`` controller every reach episode ended in a limit
#: reflex within 5 steps under the default ``reflex`` controller (docs/data.md).
SLOW_FAMILY_NOISE = {
    "reach": NoiseConfig(sigma_m=0.008, overshoot=0.13, wrong_direction=0.13, early_release=0.0),
    "pick_place": NoiseConfig(sigma_m=0.003, overshoot=0.036, wrong_direction=0.03, early_release=0.048),
    "push": NoiseConfig(sigma_m=0.005, overshoot=0.15, wrong_direction=0.10, early_release=0.0),
    "two_stage": NoiseConfig(sigma_m=0.003, overshoot=0.024, wrong_direction=0.018, early_release=0.03),
}


@dataclass(frozen=True)
class PolicyProfile:
    """The base policy's pace: how far its expert moves per action, how long episodes may last, and its noise.

    Attributes:
        name: Profile name (recorded in rollout files and verifier checkpoints).
        max_step_m: Largest TCP translation per action [m] (at 20 Hz: 0.02 m is 0.4 m/s).
        time_scale: Multiplies every task family's ``max_steps`` (a slower expert needs proportionally longer).
        noise: Task family -> noise injection ξ.
    """

    name: str
    max_step_m: float
    time_scale: float
    noise: dict[str, NoiseConfig] = field(default_factory=dict)

    def max_steps(self, family: str | TaskFamily) -> int:
        """The episode step limit of ``family`` at this pace."""
        cls = FAMILIES[family] if isinstance(family, str) else type(family)
        return round(cls.max_steps * self.time_scale)


#: ``fast``: 0.4 m/s, the pace of the first dataset (v1), on which the shipped verifier was trained.
#: ``slow``: 0.133 m/s with three times the step limits: episodes three times as long (the default dataset: 104-176
#: steps on average per family, like LIBERO's), so that a failure's lead-up (the window W = 20 steps) is a small part
#: of each episode and the negative share drops (measured in docs/data.md).
PROFILES: dict[str, PolicyProfile] = {
    "fast": PolicyProfile("fast", 0.02, 1.0, FAMILY_NOISE),
    "slow": PolicyProfile("slow", 0.02 / 3.0, 3.0, SLOW_FAMILY_NOISE),
}
#: The profile of new rollouts.
DEFAULT_PROFILE = "slow"
#: The profile of files and checkpoints that record none (they predate profiles).
LEGACY_PROFILE = "fast"


def get_profile(profile: str | PolicyProfile | None) -> PolicyProfile:
    """A profile by name (None: :data:`DEFAULT_PROFILE`); raises :class:`InputError` on an unknown name."""
    if isinstance(profile, PolicyProfile):
        return profile
    name = DEFAULT_PROFILE if profile is None else profile
    if name not in PROFILES:
        raise InputError(f"profile: unknown policy profile {name!r}; expected one of {sorted(PROFILES)}")
    return PROFILES[name]


class ScriptedPolicy:
    """A scripted expert with noise: ``sample(obs, seed) -> chunk`` of shape (K, 7).

    Args:
        family: Task family name or instance.
        K: Chunk length.
        noise: Noise injection ξ; defaults to the profile's values for the family; ``NoiseConfig(0, 0, 0, 0)`` is
            the expert.
        profile: The pace (:data:`PROFILES` name or a :class:`PolicyProfile`); None: :data:`DEFAULT_PROFILE`.
    """

    def __init__(
        self,
        family: str | TaskFamily,
        K: int = 5,
        noise: NoiseConfig | None = None,
        profile: str | PolicyProfile | None = None,
    ) -> None:
        self.family = FAMILIES[family]() if isinstance(family, str) else family
        self.K = int(K)
        self.profile = get_profile(profile)
        self.noise = noise if noise is not None else self.profile.noise.get(self.family.name, NoiseConfig())

    def noise_free(self) -> ScriptedPolicy:
        """The same expert at the same pace, without noise: the expert continuation of causal labels."""
        return ScriptedPolicy(self.family, K=self.K, noise=NoiseConfig(0.0, 0.0, 0.0, 0.0), profile=self.profile)

    def expert_chunk(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The noise-free chunk: K steps toward the expert's successive targets."""
        predicted = {k: np.array(v, dtype=np.float64, copy=True) for k, v in obs.items() if k != "agentview_rgb"}
        chunk = np.zeros((self.K, 7))
        for k in range(self.K):
            target, gripper = self.family.phase_targets(predicted, predicted["goal"])
            delta = np.asarray(target, dtype=np.float64) - predicted["ee_pose"][:3]
            length = np.linalg.norm(delta)
            if length > self.profile.max_step_m:
                delta *= self.profile.max_step_m / length
            chunk[k, :3] = delta
            chunk[k, 6] = gripper
            holding = _carrying(predicted)
            predicted["ee_pose"][:3] += delta
            if holding:
                predicted["object_poses"][:3] += delta
            fingers = predicted["joint_pos"][7:9]
            target_width = 0.04 if gripper <= 0 else 0.0
            predicted["joint_pos"][7:9] = fingers + np.clip(target_width - fingers, -FINGER_STEP_M, FINGER_STEP_M)
            if gripper > 0 and _near(predicted):
                predicted["joint_pos"][7:9] = np.minimum(predicted["joint_pos"][7:9], 0.02)  # closed on the cube
        return chunk

    def sample(self, obs: dict[str, np.ndarray], seed: int) -> np.ndarray:
        """One candidate chunk, with the noise ξ drawn from ``seed``."""
        rng = np.random.default_rng(seed)
        chunk = self.expert_chunk(obs)
        noise = self.noise
        draw = rng.random()
        if draw < noise.overshoot:
            chunk[:, :3] *= rng.uniform(1.8, 3.0)
        elif draw < noise.overshoot + noise.wrong_direction:
            angle = rng.uniform(np.pi / 2, np.pi) * rng.choice([-1.0, 1.0])
            c, s = np.cos(angle), np.sin(angle)
            x, y = chunk[:, 0].copy(), chunk[:, 1].copy()
            chunk[:, 0], chunk[:, 1] = c * x - s * y, s * x + c * y
            chunk[:, 2] *= rng.choice([-1.0, 1.0])
        elif draw < noise.overshoot + noise.wrong_direction + noise.early_release and _carrying(obs):
            chunk[:, 6] = -1.0
        chunk[:, :3] += rng.normal(0.0, noise.sigma_m, (self.K, 3))
        return chunk


def _near(obs: dict[str, np.ndarray]) -> bool:
    return bool(np.linalg.norm(obs["object_poses"][:3] - obs["ee_pose"][:3]) < 0.03)


def _carrying(obs: dict[str, np.ndarray]) -> bool:
    return bool(obs["joint_pos"][7] < 0.03 and _near(obs))


def env_and_policy(
    family: str, profile: str | PolicyProfile | None = None, K: int = 5, **env_kwargs: Any
) -> tuple[TaskEnv, ScriptedPolicy]:
    """A task environment and the base policy at one profile's pace (its step limit and its noise).

    Args:
        family: Task family name.
        profile: :data:`PROFILES` name or a :class:`PolicyProfile`; None: :data:`DEFAULT_PROFILE`.
        K: Chunk length.
        **env_kwargs: Passed to :class:`~safefilter.data.sim.env.TaskEnv` (``render_images``, ``image_size``, ...).
    """
    from safefilter.data.sim.env import TaskEnv

    pace = get_profile(profile)
    env = TaskEnv(family, max_steps=pace.max_steps(family), **env_kwargs)
    return env, ScriptedPolicy(family, K=K, profile=pace)
