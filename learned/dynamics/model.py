"""The bundled world model: a small residual MLP that imagines x_{t+K} from x_t and an action chunk.

The inputs and the residual are described in :mod:`safefilter.learned.dynamics.features`; training is
:func:`safefilter.learned.dynamics.train.train_dynamics`; the model implements the scheduler's ``WorldModel``
protocol (``predict(state, chunk) -> State``).

Files: ``dynamics.safetensors`` (weights and normalisation statistics) and ``dynamics.json`` (architecture, training
record), a :mod:`safefilter.io` checkpoint folder (format ``safefilter-dynamics``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import safetensors.torch
import torch

from safefilter.core import CheckpointError, InputError, State, as_float_array
from safefilter.io import FolderFormat, read_folder, write_folder
from safefilter.learned.dynamics.data import PathLike
from safefilter.learned.dynamics.features import (
    ACTION_DIM,
    DynamicsConfig,
    apply_residual,
    input_features,
    valid_quaternions,
)

FORMAT = FolderFormat("safefilter-dynamics", 2, "dynamics.json", "dynamics.safetensors")


def build_network(config: DynamicsConfig) -> torch.nn.Sequential:
    layers: list[torch.nn.Module] = []
    width = config.feature_dim
    for _ in range(config.layers):
        layers += [torch.nn.Linear(width, config.hidden), torch.nn.SiLU()]
        width = config.hidden
    head = torch.nn.Linear(width, config.target_dim)
    # A zero head starts at Δ = the mean residual: a sane model before the first step, which training refines.
    torch.nn.init.zeros_(head.weight)
    torch.nn.init.zeros_(head.bias)
    layers.append(head)
    return torch.nn.Sequential(*layers)


class LearnedDynamics:
    """A trained residual dynamics MLP; implements the ``WorldModel`` protocol.

    Args:
        config: Shapes and architecture.
        network: The MLP (feature_dim → target_dim), float32.
        stats: ``feature_mean``, ``feature_std`` (feature_dim,), ``target_mean``, ``target_std`` (target_dim,).
        meta: Training record (stored in the JSON file).
    """

    def __init__(
        self,
        config: DynamicsConfig,
        network: torch.nn.Module,
        stats: Mapping[str, np.ndarray],
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        self.config = config
        self.network = network.eval()
        expected = {
            "feature_mean": config.feature_dim,
            "feature_std": config.feature_dim,
            "target_mean": config.target_dim,
            "target_std": config.target_dim,
        }
        self.stats: dict[str, np.ndarray] = {}
        for name, size in expected.items():
            if name not in stats:
                raise InputError(f"stats: missing {name!r}")
            self.stats[name] = as_float_array(stats[name], f"stats[{name!r}]", (size,))
        if np.any(self.stats["feature_std"] <= 0) or np.any(self.stats["target_std"] <= 0):
            raise InputError("stats: expected standard deviations > 0")
        self.meta: dict[str, Any] = dict(meta or {})

    @property
    def chunk_len(self) -> int:
        """K, the number of actions per chunk the model predicts from."""
        return self.config.K

    @property
    def action_dim(self) -> int:
        """The width of one action (7-D EEDelta)."""
        return ACTION_DIM

    # -------------------------------------------------------------------------------------------- prediction
    def predict_arrays(
        self,
        joint_pos: np.ndarray,
        ee_pose: np.ndarray,
        object_poses: np.ndarray,
        goal: np.ndarray,
        chunks: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched prediction of x_{t+K}'s ``joint_pos``, ``ee_pose`` and ``object_poses`` (arrays, validated).

        Args:
            joint_pos: (n, nq). ee_pose: (n, 7). object_poses: (n, 7 S). goal: (n, 3). chunks: (n, K, 7).

        Returns:
            ``(joint_pos, ee_pose, object_poses)`` at t+K, unit quaternions.

        Raises:
            InputError: On a wrong shape or a non-finite value.
            FloatingPointError: When the network produces a non-finite value (never passed on as a state).
        """
        c = self.config
        joint_pos = as_float_array(joint_pos, "joint_pos", (None, c.nq))
        n = len(joint_pos)
        ee_pose = as_float_array(ee_pose, "ee_pose", (n, 7))
        object_poses = as_float_array(object_poses, "object_poses", (n, 7 * c.n_slots))
        goal = as_float_array(goal, "goal", (n, 3))
        chunks = as_float_array(chunks, "chunk", (n, c.K, ACTION_DIM))
        if not np.all(valid_quaternions(ee_pose[:, 3:])):
            raise InputError("ee_pose: expected a unit quaternion xyzw in entries 3..6, got a (near) zero one")
        features = input_features(c, joint_pos, ee_pose, object_poses, goal, chunks)
        normalised = (features - self.stats["feature_mean"]) / self.stats["feature_std"]
        with torch.no_grad():
            out = self.network(torch.from_numpy(normalised.astype(np.float32))).numpy().astype(np.float64)
        delta = out * self.stats["target_std"] + self.stats["target_mean"]
        if not np.all(np.isfinite(delta)):
            raise FloatingPointError("world model: the network produced a non-finite prediction")
        return apply_residual(c, joint_pos, ee_pose, object_poses, delta)

    def predict(self, state: State, chunk: np.ndarray) -> State:
        """Imagine the state K steps after executing ``chunk`` from ``state``.

        Args:
            state: ``q`` = joint_pos (nq,); ``obs`` with ``ee_pose`` (7,), ``object_poses`` (7 S,), ``goal`` (3,).
            chunk: Actions a_t..a_{t+K-1}, shape (K, 7).

        Returns:
            The predicted State at t+K: q, ``obs`` ``ee_pose``, ``object_poses`` and ``goal`` (unchanged); image and
            instruction copied; ``dq`` None and any other obs key dropped (the model does not predict them, and a
            stale value would pass for a prediction).

        Raises:
            InputError: On a malformed state or chunk.
        """
        c = self.config
        if not isinstance(state, State):
            raise InputError(f"state: expected a safefilter.State, got {type(state).__name__}")
        chunk = as_float_array(chunk, "chunk", (c.K, ACTION_DIM))
        q = as_float_array(state.q, "state.q", (c.nq,))
        sizes = {"ee_pose": 7, "object_poses": 7 * c.n_slots, "goal": 3}
        obs = {}
        for key, size in sizes.items():
            if key not in state.obs:
                raise InputError(f"state.obs: missing {key!r}; the world model needs {sorted(sizes)}")
            obs[key] = as_float_array(state.obs[key], f"state.obs[{key!r}]", (size,))
        joint_pos, ee_pose, object_poses = self.predict_arrays(
            q[None], obs["ee_pose"][None], obs["object_poses"][None], obs["goal"][None], chunk[None]
        )
        return State(
            q=joint_pos[0],
            image=None if state.image is None else state.image.copy(),
            instruction=state.instruction,
            t=state.t + c.K,
            obs={"ee_pose": ee_pose[0], "object_poses": object_poses[0], "goal": obs["goal"].copy()},
        )

    def save(self, directory: PathLike) -> Path:
        """Write ``dynamics.safetensors`` and ``dynamics.json`` into ``directory`` atomically; returns it."""
        tensors = {f"network.{name}": value.detach().contiguous() for name, value in self.network.state_dict().items()}
        tensors.update({f"stats.{name}": torch.from_numpy(value.copy()) for name, value in self.stats.items()})
        document = {"config": _config_dict(self.config), "meta": self.meta}
        write_folder(directory, FORMAT, document, weights=safetensors.torch.save(tensors))
        return Path(directory)

    @classmethod
    def load(cls, directory: PathLike) -> LearnedDynamics:
        """Read a model written by :meth:`save`.

        Raises:
            CheckpointError: On a missing file, a foreign format or version, weights that do not match the recorded
                SHA-256, or weights that do not fit the config.
        """
        document, payload = read_folder(directory, FORMAT)
        where = Path(directory) / FORMAT.config_file
        try:
            config = DynamicsConfig(**{key: int(value) for key, value in document["config"].items()})
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise CheckpointError(f"{where}: config: {error}") from None
        try:
            tensors = safetensors.torch.load(payload)
        except (safetensors.SafetensorError, ValueError) as error:
            raise CheckpointError(f"{where}: weights are not a valid safetensors file: {error}") from None
        network = build_network(config)
        weights = {name[len("network.") :]: value for name, value in tensors.items() if name.startswith("network.")}
        try:
            network.load_state_dict(weights, strict=True)
        except RuntimeError as error:
            raise CheckpointError(f"{where}: weights do not fit the config: {error}") from None
        stats = {name[len("stats.") :]: value.numpy() for name, value in tensors.items() if name.startswith("stats.")}
        try:
            return cls(config, network, stats, document.get("meta", {}))
        except InputError as error:
            raise CheckpointError(f"{where}: {error}") from None


def _config_dict(config: DynamicsConfig) -> dict[str, int]:
    return {name: getattr(config, name) for name in config.__dataclass_fields__}
