"""The trained critic: V_ψ callable on observation batches, and its checkpoint folder.

A saved critic is a checkpoint folder of :mod:`safefilter.io` in the format :data:`CRITIC_FORMAT`: ``critic.json``
(n_tasks, n_joints, the feature width and keys, hidden sizes, activation, γ, λ, the full
:class:`~safefilter.data.critic.network.CriticConfig`, the default task id, the training history, and the SHA-256 of
the weights) and ``critic.safetensors`` (the network's weights and its ``feat_mean`` / ``feat_std`` normalisation
buffers). Pickle and ``torch.load`` are never used.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.torch
import torch

from safefilter.core import CheckpointError, InputError, check_int
from safefilter.data.critic.features import FEATURE_KEYS, feature_dim, state_features
from safefilter.data.critic.network import CriticConfig, ValueNetwork
from safefilter.io import FolderFormat, read_folder, write_folder

__all__ = ["CRITIC_FORMAT", "Critic"]

#: The checkpoint folder of a critic: :meth:`Critic.save` writes it, :meth:`Critic.load` refuses any other.
CRITIC_FORMAT = FolderFormat("safefilter-critic", 2, "critic.json", "critic.safetensors")


class Critic:
    """A trained V_ψ, callable on observation batches: ``values = critic(obs_batch)``.

    The task id of the batch is taken, in this order, from the ``task_id`` argument, from the key ``"task_id"`` of
    ``obs_batch`` (int or shape (B,)), or from ``default_task_id`` set at construction; if none is available the
    call raises :class:`InputError`. The label pipeline calls ``critic(obs_batch)`` with the obs dict only, so it
    should include ``"task_id"`` or use a critic with a default.

    Any callable with the signature ``(obs_batch: dict[str, np.ndarray]) -> np.ndarray (B,)`` can stand in for this
    class in the labeller.

    Args:
        network: The value network.
        n_tasks: Number of task families of the one-hot.
        n_joints: Width of ``joint_pos``.
        config: Training config (its ``max_objects`` fixes the features; the rest is kept for the record).
        default_task_id: Task id used when the batch carries none.
        history: Per-round training record (see :func:`~safefilter.data.critic.train.train_critic`).
    """

    def __init__(
        self,
        network: ValueNetwork,
        n_tasks: int,
        n_joints: int,
        config: CriticConfig | None = None,
        default_task_id: int | None = None,
        history: list[dict[str, float]] | None = None,
    ) -> None:
        self.network = network
        self.n_tasks = int(n_tasks)
        self.n_joints = int(n_joints)
        self.config = config if config is not None else CriticConfig()
        self.default_task_id = (
            None if default_task_id is None else check_int(default_task_id, "default_task_id", 0, self.n_tasks - 1)
        )
        self.history: list[dict[str, float]] = list(history or [])
        expected = feature_dim(self.n_joints, self.n_tasks, self.config.max_objects)
        if network.in_dim != expected:
            raise InputError(f"network.in_dim: expected D={expected}, got {network.in_dim}")

    @property
    def feature_dim(self) -> int:
        """D, the width of the features the network reads."""
        return self.network.in_dim

    def features(self, obs_batch: Mapping[str, np.ndarray], task_id: np.ndarray | int | None = None) -> np.ndarray:
        """:func:`state_features` of the batch, with the task id resolved as in the class docstring."""
        if task_id is None:
            task_id = obs_batch.get("task_id", self.default_task_id) if isinstance(obs_batch, Mapping) else None
        if task_id is None:
            raise InputError("task_id: not given, no 'task_id' key in the batch and no default_task_id")
        feats = state_features(
            obs_batch,
            task_id,
            self.n_tasks,
            max_objects=self.config.max_objects,
            joint_velocity=self.config.joint_velocity,
        )
        if feats.shape[1] != self.feature_dim:
            raise InputError(
                f"obs['joint_pos']: expected {self.n_joints} joints (D={self.feature_dim}), got features of width "
                f"{feats.shape[1]}"
            )
        return feats

    def values_of_features(self, features: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """Values of precomputed features (B, D), float64 (B,)."""
        feats = np.asarray(features, dtype=np.float32)
        out = np.empty(feats.shape[0], dtype=np.float64)
        was_training = self.network.training
        self.network.eval()
        with torch.no_grad():
            for s in range(0, feats.shape[0], chunk):
                out[s : s + chunk] = self.network(torch.from_numpy(feats[s : s + chunk])).double().numpy()
        self.network.train(was_training)
        return out

    def __call__(self, obs_batch: Mapping[str, np.ndarray], task_id: np.ndarray | int | None = None) -> np.ndarray:
        """Values V_ψ(x) of a batch, float64 of shape (B,).

        Args:
            obs_batch: key -> array (B, ...), see :func:`state_features`; optional ``"task_id"``.
            task_id: Overrides the batch's ``"task_id"`` and the default.

        Raises:
            InputError: Malformed batch or no task id.
        """
        return self.values_of_features(self.features(obs_batch, task_id))

    # -- persistence ---------------------------------------------------------------------------------------------

    def _document(self) -> dict[str, Any]:
        """The model's own fields of ``critic.json`` (the format, its version and the weights' hash are io's)."""
        cfg = asdict(self.config)
        cfg["hidden"] = list(cfg["hidden"])
        return {
            "n_tasks": self.n_tasks,
            "n_joints": self.n_joints,
            "max_objects": self.config.max_objects,
            "feature_dim": self.feature_dim,
            "feature_keys": list(FEATURE_KEYS),
            "hidden": list(self.network.hidden),
            "activation": self.network.activation,
            "gamma": self.config.gamma,
            "gae_lambda": self.config.gae_lambda,
            "default_task_id": self.default_task_id,
            "config": cfg,
            "history": self.history,
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the critic as the checkpoint folder ``path`` (created if needed; see the module docstring).

        Returns:
            The folder.

        Raises:
            InputError: when the training history holds NaN or inf (a checkpoint holds finite numbers only).
        """
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.network.state_dict().items()}
        metadata = {"format": CRITIC_FORMAT.name, "format_version": str(CRITIC_FORMAT.version)}
        write_folder(path, CRITIC_FORMAT, self._document(), safetensors.torch.save(tensors, metadata=metadata))
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Critic:
        """Read a critic written by :meth:`save`.

        Raises:
            CheckpointError: Missing files, another ``format`` or ``format_version``, weights that do not match
                their recorded SHA-256 or the network the JSON describes, or a malformed JSON field.
        """
        where = Path(path) / CRITIC_FORMAT.config_file
        document, payload = read_folder(path, CRITIC_FORMAT)
        try:
            raw = dict(document["config"])
            raw["hidden"] = tuple(int(h) for h in raw["hidden"])
            raw.setdefault("joint_velocity", True)  # critics saved before the option existed saw velocities
            config = CriticConfig(**raw)
            config.validate()
            n_tasks, n_joints = int(document["n_tasks"]), int(document["n_joints"])
            d = feature_dim(n_joints, n_tasks, config.max_objects)
            if int(document["feature_dim"]) != d or tuple(document["hidden"]) != config.hidden:
                raise CheckpointError(f"{where}: feature_dim/hidden disagree with n_tasks, n_joints and config")
            network = ValueNetwork(d, config.hidden, config.activation)
            _load_weights(network, payload, where)
            return cls(network, n_tasks, n_joints, config, document.get("default_task_id"), document.get("history"))
        except CheckpointError:
            raise
        except (KeyError, TypeError, ValueError) as exc:  # InputError is a ValueError: a field out of range
            raise CheckpointError(f"{where}: malformed critic config ({exc!r})") from exc


def _load_weights(network: ValueNetwork, payload: bytes | None, where: Path) -> None:
    """Load the safetensors ``payload`` into ``network``, refusing tensors that do not fit it."""
    try:
        tensors = safetensors.torch.load(payload or b"")
    except Exception as exc:  # safetensors raises its own SafetensorError on corrupt bytes
        raise CheckpointError(f"{where}: the weights are not a readable safetensors file ({exc})") from None
    expected = network.state_dict()
    if set(tensors) != set(expected) or any(tensors[k].shape != expected[k].shape for k in expected):
        raise CheckpointError(f"{where}: the weights do not match the network it describes")
    network.load_state_dict(tensors)
