"""A trained LeRobot chunking policy (ACT) as the base policy of ``safefilter evaluate-closed-loop``.

The closed loop asks its base policy for candidates through ``policy.sample(obs, seed)``: a (K, 7) chunk of the
suite's EEDelta actions (:mod:`safefilter.data.policy`). :class:`LeRobotBasePolicy` answers that for a policy that
``lerobot-train`` fitted on a dataset from ``safefilter export-lerobot``:

- the observation becomes the dataset's features (``observation.state``: joint positions;
  ``observation.environment_state``: ``ee_pose``, ``object_poses`` and ``goal`` side by side, as exported);
- ``predict_action_chunk`` runs once per observation; the candidates of one planning step share that call;
- ``seed=None`` (candidate 0, :attr:`LeRobotBasePolicy.own_chunk_first`) gives the policy's own chunk; a seed adds
  Gaussian noise of ``perturbation_std`` in the normalised units (1 = one standard deviation of the training
  actions), as :class:`~safefilter.integrations.lerobot.policy.FilteredPolicy` does;
- the post-processor maps the chunk to physical units, and its first K steps are clipped to the action box ±1.

Importing this module needs only numpy; torch and lerobot are imported when a policy is loaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from safefilter.core import InputError, check_int, check_real
from safefilter.integrations.lerobot.dataset import ENVIRONMENT_KEYS, OWN_FEATURES
from safefilter.integrations.lerobot.policy import checked_chunk, chunk_steps, perturbed, physical_steps

#: The observation features a LeRobot policy's model reads (besides images, which a suite here does not give).
READ_FEATURES = ("observation.state", "observation.environment_state")


def observation_features(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One observation of a suite as the exported dataset's features (float32, unbatched).

    Raises:
        InputError: naming the observation key that is missing.
    """
    missing = [key for key in (*OWN_FEATURES, *ENVIRONMENT_KEYS) if key not in obs]
    if missing:
        raise InputError(f"obs: missing {', '.join(missing)}")
    features = {name: np.asarray(obs[key], dtype=np.float32).reshape(-1) for key, name in OWN_FEATURES.items()}
    features["observation.environment_state"] = np.concatenate(
        [np.asarray(obs[key], dtype=np.float32).reshape(-1) for key in ENVIRONMENT_KEYS]
    )
    return features


class LeRobotBasePolicy:
    """A LeRobot chunking policy behind the closed loop's ``sample(obs, seed)`` interface.

    Args:
        policy: The LeRobot policy (``PreTrainedPolicy`` with ``predict_action_chunk``; put in eval mode here).
        preprocessor: Its pre-processor (normalises a batch of features).
        postprocessor: Its post-processor (maps a normalised (1, S, A) chunk to physical units).
        K: Steps per chunk that the closed loop executes (at most the policy's chunk length).
        perturbation_std: Noise of seeded candidates, in normalised action units.

    Attributes:
        own_chunk_first: Candidate 0 is sampled with ``seed=None``: the policy's own chunk, unperturbed.
    """

    own_chunk_first = True

    def __init__(
        self, policy: Any, preprocessor: Any, postprocessor: Any, K: int = 5, perturbation_std: float = 0.1
    ) -> None:
        predicted, _ = chunk_steps(policy)
        self.K = check_int(K, "K", 1)
        if self.K > predicted:
            raise InputError(f"K: {self.K} steps asked of a policy that predicts {predicted}")
        features = getattr(getattr(policy, "config", None), "input_features", None) or {}
        images = [name for name in features if name.startswith("observation.images")]
        if images:
            raise InputError(f"policy: reads the camera ({images}); train it on an export-lerobot --no-images dataset")
        self.policy = policy.eval()
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.perturbation_std = check_real(perturbation_std, "perturbation_std", 0.0)
        # LeRobot's policies read the robot state, the environment state and the cameras; the dataset's other
        # observation columns (joint_vel, collision) become input features of the config that no model reads.
        self._inputs = tuple(name for name in READ_FEATURES if name in features) or READ_FEATURES
        self._cache: tuple[np.ndarray, Any] | None = None

    @classmethod
    def from_pretrained(cls, path: str | Path, K: int = 5, perturbation_std: float = 0.1) -> LeRobotBasePolicy:
        """Load a ``lerobot-train`` checkpoint folder (``.../checkpoints/last/pretrained_model``), offline, on CPU.

        Raises:
            InputError: naming ``base_policy`` when lerobot is missing or the folder holds no policy.
        """
        folder = Path(path)
        if not (folder / "config.json").is_file():
            raise InputError(f"base_policy: {folder} has no config.json (a lerobot pretrained_model folder)")
        try:
            import torch
            from lerobot.configs.policies import PreTrainedConfig
            from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        except ImportError as error:
            raise InputError("base_policy: lerobot is not installed (Python >= 3.12; docs/lerobot.md)") from error
        torch.set_num_threads(1)
        config = PreTrainedConfig.from_pretrained(folder)
        config.device = "cpu"
        policy = get_policy_class(config.type).from_pretrained(folder, config=config)
        pre, post = make_pre_post_processors(
            config,
            pretrained_path=str(folder),
            preprocessor_overrides={"device_processor": {"device": "cpu"}},
        )
        return cls(policy, pre, post, K=K, perturbation_std=perturbation_std)

    def reset(self) -> None:
        """Start an episode: forget the cached chunk and reset the policy's queues."""
        self._cache = None
        self.policy.reset()

    def sample(self, obs: dict[str, np.ndarray], seed: int | None) -> np.ndarray:
        """A (K, 7) EEDelta chunk for ``obs``: the policy's own (``seed=None``) or a seeded perturbation of it."""

        chunk = self._normalised(obs)
        if seed is not None:
            chunk = perturbed(chunk, self.perturbation_std, seed)
        return np.clip(physical_steps(self.postprocessor, chunk, self.K), -1.0, 1.0)

    def _normalised(self, obs: dict[str, np.ndarray]) -> Any:
        """The policy's (1, S, A) chunk in normalised units; one call per distinct observation."""
        import torch

        features = observation_features(obs)
        key = np.concatenate([features[name] for name in self._inputs])
        if self._cache is not None and np.array_equal(self._cache[0], key):
            return self._cache[1]
        batch = {name: torch.as_tensor(features[name])[None] for name in self._inputs}
        with torch.inference_mode():
            chunk = self.policy.predict_action_chunk(self.preprocessor(batch))
        self._cache = (key, checked_chunk(chunk, self.K))
        return self._cache[1]
