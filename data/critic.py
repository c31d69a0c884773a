"""The value network V_ψ of the offline label pipeline (the paper's PPO critic) and its training.

The label pipeline needs a state-value estimate V_ψ(x) of every state it labels. This module provides the default
one: an MLP over low-dimensional state features (:func:`state_features`), trained offline on recorded
:class:`~safefilter.data.episode.Episode` rollouts with PPO's clipped value objective on GAE(λ) returns
(:func:`train_critic`), wrapped in a callable, saveable :class:`Critic`.

Pluggable critic:
    The labeller only ever *calls* the critic: ``values = critic(obs_batch)`` with ``obs_batch`` a dict key ->
    array with a leading batch axis B (the keys of :data:`~safefilter.data.episode.OBS_KEYS`, optionally plus
    ``"task_id"`` of shape (B,)) returning a float array of shape (B,). Any callable with that signature — e.g. a
    user critic that also looks at the ``"agentview_rgb"`` images, or the critic of an online PPO run — can replace
    :class:`Critic` in the labeller.

Time indices follow :mod:`safefilter.data.episode`: an episode visits x_0..x_T and receives r_0..r_{T-1}.

Dependencies: ``torch`` and ``safetensors`` (imported here, not by the kinematic layers). Weights are stored as
safetensors plus a JSON config; pickle and ``torch.load`` are never used.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from safefilter.core import InputError
from safefilter.data.episode import Episode

__all__ = [
    "FEATURE_KEYS",
    "GOAL_DIM",
    "MAX_OBJECTS",
    "POSE_DIM",
    "SCHEMA_VERSION",
    "Critic",
    "CriticConfig",
    "ValueNetwork",
    "clipped_value_loss",
    "feature_dim",
    "gae_returns",
    "state_features",
    "train_critic",
]

#: Version of the on-disk format written by :meth:`Critic.save`; :meth:`Critic.load` refuses any other.
SCHEMA_VERSION = 1
#: ``"format"`` field of the JSON config, to refuse files that are not critics at all.
_FORMAT = "safefilter.data.critic"
_WEIGHTS_FILE = "critic.safetensors"
_CONFIG_FILE = "critic.json"

#: Observation keys the default critic reads, in feature order. ``"agentview_rgb"`` is deliberately absent.
FEATURE_KEYS = ("joint_pos", "joint_vel", "ee_pose", "object_poses", "goal")
#: Object poses are padded with zeros / truncated to this many objects, so that every task family has the same D.
MAX_OBJECTS = 4
#: Width of one pose: position (3) + quaternion (4).
POSE_DIM = 7
#: Width of the goal feature.
GOAL_DIM = 3


# ----------------------------------------------------------------------------------------------------------------
# Features
# ----------------------------------------------------------------------------------------------------------------


def feature_dim(n_joints: int, n_tasks: int, max_objects: int = MAX_OBJECTS) -> int:
    """Width D of :func:`state_features`.

    .. math::

        D = 2 n_{joints} + 7 + 7 \\, n_{max\\,objects} + 3 + n_{tasks}

    Args:
        n_joints: Width of ``joint_pos`` (and ``joint_vel``).
        n_tasks: Number of task families (width of the one-hot task id).
        max_objects: Number of object poses kept.

    Returns:
        D; 52 + n_tasks for a 7-joint arm and the default 4 objects.
    """
    return 2 * int(n_joints) + POSE_DIM + POSE_DIM * int(max_objects) + GOAL_DIM + int(n_tasks)


def _as_2d(obs: Mapping[str, Any], key: str, batch: int | None) -> np.ndarray:
    if key not in obs:
        raise InputError(f"obs[{key!r}]: missing (the critic needs keys {FEATURE_KEYS})")
    try:
        arr = np.asarray(obs[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"obs[{key!r}]: expected a numeric array, got {type(obs[key]).__name__}") from exc
    if arr.ndim < 2:
        raise InputError(f"obs[{key!r}]: expected a leading batch axis, shape (B, ...), got shape {arr.shape}")
    if batch is not None and arr.shape[0] != batch:
        raise InputError(f"obs[{key!r}]: batch size {arr.shape[0]} differs from obs['joint_pos'] ({batch})")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"obs[{key!r}]: contains NaN or inf")
    return arr


def _task_ids(task_id: np.ndarray | int, batch: int, n_tasks: int) -> np.ndarray:
    if isinstance(n_tasks, bool) or not isinstance(n_tasks, (int, np.integer)) or n_tasks < 1:
        raise InputError(f"n_tasks: expected a positive int, got {n_tasks!r}")
    ids = np.asarray(task_id)
    if ids.dtype == bool or not (np.issubdtype(ids.dtype, np.integer) or np.issubdtype(ids.dtype, np.floating)):
        raise InputError(f"task_id: expected an int or an integer array of shape ({batch},), got dtype {ids.dtype}")
    if ids.ndim == 0:
        ids = np.full(batch, ids)
    if ids.shape != (batch,):
        raise InputError(f"task_id: expected an int or shape ({batch},), got shape {ids.shape}")
    if not np.all(np.isfinite(ids)) or not np.all(ids == np.round(ids)):
        raise InputError("task_id: expected integer values")
    ids = ids.astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= n_tasks):
        raise InputError(f"task_id: values must lie in [0, {n_tasks}), got [{ids.min()}, {ids.max()}]")
    return ids


def state_features(
    obs: Mapping[str, np.ndarray],
    task_id: np.ndarray | int,
    n_tasks: int,
    *,
    max_objects: int = MAX_OBJECTS,
    joint_velocity: bool = True,
) -> np.ndarray:
    """Low-dimensional state features of a batch of observations, the input of the default critic.

    The features are, in order: ``joint_pos`` (J), ``joint_vel`` (J), ``ee_pose`` (7: position + quaternion),
    ``object_poses`` flattened and zero-padded or truncated to ``max_objects`` × 7 entries (so that every task
    family, whatever its object count, gives the same D), ``goal`` (3) and the one-hot task id (``n_tasks``):
    D = :func:`feature_dim` (J, n_tasks, max_objects).

    The ``"agentview_rgb"`` images are *not* used (and need not be present): a convolutional encoder would make
    offline training and labelling orders of magnitude slower on CPU, and the low-dimensional simulator state
    already determines the value. A user critic may use them (see the module docstring).

    Args:
        obs: key -> array with a leading batch axis B: ``joint_pos`` (B, J), ``joint_vel`` (B, J), ``ee_pose``
            (B, 7), ``object_poses`` (B, M, 7) or (B, 7 M) (M >= 0), ``goal`` (B, 3). An episode's ``obs`` (B = T+1)
            can be passed as it is.
        task_id: Task family index, an int for the whole batch or an integer array of shape (B,).
        n_tasks: Number of task families.
        max_objects: Number of object poses kept.
        joint_velocity: Keep the ``joint_vel`` block; False writes zeros there (same D). The executed chunk's last
            step sets the velocity at x_{t+K}, so velocities add noise to V(x_{t+K}) − V(x_t) (docs/data.md).

    Returns:
        Float32 array of shape (B, D).

    Raises:
        InputError: A key is missing, has the wrong shape or non-finite entries (the message names the key), or
            ``task_id`` is out of range.
    """
    if not isinstance(obs, Mapping):
        raise InputError(f"obs: expected a dict key -> array, got {type(obs).__name__}")
    if isinstance(max_objects, bool) or not isinstance(max_objects, (int, np.integer)) or max_objects < 0:
        raise InputError(f"max_objects: expected a non-negative int, got {max_objects!r}")
    q = _as_2d(obs, "joint_pos", None)
    batch = q.shape[0]
    if q.ndim != 2:
        raise InputError(f"obs['joint_pos']: expected shape (B, J), got {q.shape}")
    dq = _as_2d(obs, "joint_vel", batch)
    if dq.shape != q.shape:
        raise InputError(f"obs['joint_vel']: expected shape {q.shape} like obs['joint_pos'], got {dq.shape}")
    ee = _as_2d(obs, "ee_pose", batch)
    if ee.shape != (batch, POSE_DIM):
        raise InputError(f"obs['ee_pose']: expected shape ({batch}, {POSE_DIM}), got {ee.shape}")
    objs = _as_2d(obs, "object_poses", batch)
    if objs.ndim == 3 and objs.shape[2] == POSE_DIM:
        objs = objs.reshape(batch, -1)
    elif objs.ndim != 2 or objs.shape[1] % POSE_DIM != 0:
        raise InputError(
            f"obs['object_poses']: expected shape ({batch}, M, {POSE_DIM}) or ({batch}, {POSE_DIM}*M), got {objs.shape}"
        )
    goal = _as_2d(obs, "goal", batch)
    if goal.shape != (batch, GOAL_DIM):
        raise InputError(f"obs['goal']: expected shape ({batch}, {GOAL_DIM}), got {goal.shape}")
    ids = _task_ids(task_id, batch, n_tasks)

    width = POSE_DIM * int(max_objects)
    obj_feat = np.zeros((batch, width))
    keep = min(width, objs.shape[1])
    obj_feat[:, :keep] = objs[:, :keep]
    one_hot = np.zeros((batch, int(n_tasks)))
    one_hot[np.arange(batch), ids] = 1.0
    if not joint_velocity:
        dq = np.zeros_like(dq)
    return np.concatenate([q, dq, ee, obj_feat, goal, one_hot], axis=1).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------------
# Network, config, GAE, loss
# ----------------------------------------------------------------------------------------------------------------

_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


class ValueNetwork(nn.Module):
    """MLP V_ψ: features (B, D) -> values (B,), with input normalisation.

    The input is standardised with the buffers ``feat_mean`` and ``feat_std`` (set from the training data by
    :meth:`set_normalization`; identity until then) before the hidden layers.

    Args:
        in_dim: Feature width D.
        hidden: Hidden layer widths.
        activation: ``"tanh"`` or ``"relu"``.
    """

    feat_mean: torch.Tensor
    feat_std: torch.Tensor

    def __init__(self, in_dim: int, hidden: Sequence[int] = (256, 256), activation: str = "relu") -> None:
        super().__init__()
        if in_dim < 1:
            raise InputError(f"in_dim: expected a positive int, got {in_dim}")
        if activation not in _ACTIVATIONS:
            raise InputError(f"activation: expected one of {sorted(_ACTIVATIONS)}, got {activation!r}")
        self.in_dim = int(in_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        layers: list[nn.Module] = []
        width = self.in_dim
        for h in self.hidden:
            layers += [nn.Linear(width, h), _ACTIVATIONS[activation]()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("feat_mean", torch.zeros(self.in_dim))
        self.register_buffer("feat_std", torch.ones(self.in_dim))

    def set_normalization(self, features: np.ndarray, min_std: float = 1e-6) -> None:
        """Set ``feat_mean``/``feat_std`` from training features (B, D); constant features get std 1."""
        feats = np.asarray(features, dtype=np.float64)
        mean = feats.mean(axis=0)
        std = feats.std(axis=0)
        std = np.where(std < min_std, 1.0, std)
        with torch.no_grad():
            self.feat_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
            self.feat_std.copy_(torch.as_tensor(std, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Values of features ``x`` (B, D), shape (B,)."""
        return self.mlp((x - self.feat_mean) / self.feat_std).squeeze(-1)


@dataclass
class CriticConfig:
    """Hyper-parameters of :func:`train_critic`.

    Attributes:
        gamma: Discount factor γ of the paper.
        gae_lambda: GAE trace parameter λ.
        clip_range: PPO value-clipping range ε (see :func:`clipped_value_loss`).
        lr: Adam learning rate.
        epochs: Passes over the data per outer round (the returns and old values are fixed within a round).
        batch_size: Minibatch size.
        hidden: Hidden layer widths of :class:`ValueNetwork`.
        seed: Seed of the initialisation and of the minibatch shuffles.
        max_grad_norm: Gradient-norm clip.
        rounds: Outer rounds; each recomputes V_old and the GAE(λ) returns with the current network, then runs
            ``epochs`` passes. Since clipping lets a value move by about ε per round, ``rounds`` × ε should exceed
            the range of the returns. Total passes: ``rounds`` × ``epochs``.
        activation: ``"tanh"`` or ``"relu"``.
        max_objects: Object poses kept by :func:`state_features`.
        joint_velocity: Feed the joint velocities to the critic (False: zeros, see :func:`state_features`).
    """

    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    lr: float = 3e-4
    epochs: int = 20
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    seed: int = 0
    max_grad_norm: float = 0.5
    rounds: int = 10
    activation: str = "relu"
    max_objects: int = MAX_OBJECTS
    joint_velocity: bool = False

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first invalid field."""
        if not 0.0 <= self.gamma <= 1.0:
            raise InputError(f"CriticConfig.gamma: expected in [0, 1], got {self.gamma}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise InputError(f"CriticConfig.gae_lambda: expected in [0, 1], got {self.gae_lambda}")
        if not self.clip_range > 0.0:
            raise InputError(f"CriticConfig.clip_range: expected > 0, got {self.clip_range}")
        if not self.lr > 0.0:
            raise InputError(f"CriticConfig.lr: expected > 0, got {self.lr}")
        for name in ("epochs", "rounds"):
            if getattr(self, name) < 0:
                raise InputError(f"CriticConfig.{name}: expected >= 0, got {getattr(self, name)}")
        if self.batch_size < 1:
            raise InputError(f"CriticConfig.batch_size: expected >= 1, got {self.batch_size}")
        if not self.max_grad_norm > 0.0:
            raise InputError(f"CriticConfig.max_grad_norm: expected > 0, got {self.max_grad_norm}")
        if len(self.hidden) == 0 or any(int(h) < 1 for h in self.hidden):
            raise InputError(f"CriticConfig.hidden: expected positive widths, got {self.hidden}")
        if self.activation not in _ACTIVATIONS:
            raise InputError(f"CriticConfig.activation: expected one of {sorted(_ACTIVATIONS)}, got {self.activation}")
        if self.max_objects < 0:
            raise InputError(f"CriticConfig.max_objects: expected >= 0, got {self.max_objects}")


def gae_returns(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    gamma: float,
    lam: float,
    terminated: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE(λ) advantages and returns of one episode.

    .. math::

        \\delta_j = r_j + \\gamma\\, m_j\\, V(x_{j+1}) - V(x_j), \\qquad
        A_j = \\delta_j + \\gamma \\lambda\\, m_j\\, A_{j+1}, \\qquad
        R_j = A_j + V(x_j), \\qquad j = T-1, \\dots, 0,

    with :math:`A_T = 0` and the mask :math:`m_j = 1 - d_j` for :math:`j < T-1`, where :math:`d_j` is
    ``dones[j]`` (a done inside the episode ends the trace and is not bootstrapped). At the last step the mask is
    set by ``terminated``, not by ``dones[T-1]`` (which is always 1): :math:`m_{T-1} = 0` — bootstrap 0 — when the
    episode *terminated* (success or failure: x_T is absorbing), and :math:`m_{T-1} = 1` — bootstrap
    :math:`V(x_T)` — when it was *truncated* (time limit: the task could have gone on).

    Args:
        rewards: r_0..r_{T-1}, shape (T,).
        values: V(x_0)..V(x_T), shape (T+1,).
        dones: d_0..d_{T-1} done flags, shape (T,).
        gamma: Discount γ.
        lam: GAE λ.
        terminated: Whether the episode ended in a terminal state (see above).

    Returns:
        ``(advantages, returns)``, each float64 of shape (T,).

    Raises:
        InputError: Shapes disagree or entries are not finite.
    """
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    d = np.asarray(dones, dtype=np.float64)
    if r.ndim != 1:
        raise InputError(f"rewards: expected shape (T,), got {r.shape}")
    n = r.shape[0]
    if v.shape != (n + 1,):
        raise InputError(f"values: expected shape ({n + 1},) (T+1 states), got {v.shape}")
    if d.shape != (n,):
        raise InputError(f"dones: expected shape ({n},), got {d.shape}")
    for name, arr in (("rewards", r), ("values", v), ("dones", d)):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name}: contains NaN or inf")
    mask = 1.0 - (d != 0).astype(np.float64)
    if n:
        mask[-1] = 0.0 if terminated else 1.0
    adv = np.zeros(n)
    last = 0.0
    for j in range(n - 1, -1, -1):
        delta = r[j] + gamma * mask[j] * v[j + 1] - v[j]
        last = delta + gamma * lam * mask[j] * last
        adv[j] = last
    return adv, adv + v[:n]


def clipped_value_loss(
    v: torch.Tensor | np.ndarray,
    v_old: torch.Tensor | np.ndarray,
    returns: torch.Tensor | np.ndarray,
    clip_range: float,
) -> torch.Tensor:
    """PPO's clipped value loss, averaged over the batch.

    .. math::

        L(\\psi) = \\frac{1}{B} \\sum_i \\max\\Big( (V_i - R_i)^2,\\;
        \\big(V^{old}_i + \\operatorname{clip}(V_i - V^{old}_i, -\\epsilon, \\epsilon) - R_i\\big)^2 \\Big)

    with :math:`V = V_\\psi(x)`, :math:`V^{old}` the values at the start of the round, :math:`R` the GAE(λ)
    returns and ε = ``clip_range``.

    Args:
        v: Current values V, shape (B,).
        v_old: Old values, shape (B,).
        returns: Targets R, shape (B,).
        clip_range: ε > 0.

    Returns:
        Scalar tensor (differentiable in ``v``).
    """
    v_t = torch.as_tensor(v)
    v_old_t = torch.as_tensor(v_old, dtype=v_t.dtype)
    ret_t = torch.as_tensor(returns, dtype=v_t.dtype)
    if v_t.shape != v_old_t.shape or v_t.shape != ret_t.shape:
        raise InputError(
            f"clipped_value_loss: v, v_old, returns must share a shape, got "
            f"{tuple(v_t.shape)}, {tuple(v_old_t.shape)}, {tuple(ret_t.shape)}"
        )
    v_clip = v_old_t + torch.clamp(v_t - v_old_t, -clip_range, clip_range)
    return torch.maximum((v_t - ret_t) ** 2, (v_clip - ret_t) ** 2).mean()


# ----------------------------------------------------------------------------------------------------------------
# Critic
# ----------------------------------------------------------------------------------------------------------------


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
        history: Per-round training record (see :func:`train_critic`).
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
        if default_task_id is not None and not 0 <= int(default_task_id) < self.n_tasks:
            raise InputError(f"default_task_id: expected in [0, {self.n_tasks}), got {default_task_id}")
        self.default_task_id = None if default_task_id is None else int(default_task_id)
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

    def _config_dict(self) -> dict[str, Any]:
        cfg = asdict(self.config)
        cfg["hidden"] = list(cfg["hidden"])
        return {
            "format": _FORMAT,
            "schema_version": SCHEMA_VERSION,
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
            "weights": _WEIGHTS_FILE,
            "config": cfg,
            "history": self.history,
        }

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the critic to the directory ``path`` (created if needed).

        Files: ``critic.safetensors`` (network weights and the ``feat_mean``/``feat_std`` normalisation buffers)
        and ``critic.json`` (schema_version, n_tasks, n_joints, feature dimension, hidden sizes, activation, γ, λ,
        the full :class:`CriticConfig`, default task id and training history).

        Returns:
            The directory.
        """
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.network.state_dict().items()}
        save_file(
            tensors, str(out / _WEIGHTS_FILE), metadata={"format": _FORMAT, "schema_version": str(SCHEMA_VERSION)}
        )
        (out / _CONFIG_FILE).write_text(json.dumps(self._config_dict(), indent=2) + "\n")
        return out

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Critic:
        """Read a critic written by :meth:`save`.

        Raises:
            InputError: Missing files, a different ``format`` or ``schema_version``, or weights that do not match
                the config.
        """
        src = Path(path)
        cfg_path, w_path = src / _CONFIG_FILE, src / _WEIGHTS_FILE
        if not cfg_path.is_file() or not w_path.is_file():
            raise InputError(f"path: expected a directory with {_CONFIG_FILE} and {_WEIGHTS_FILE}, got {src}")
        try:
            meta = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{cfg_path}: not valid JSON ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
            raise InputError(f"{cfg_path}: format: expected {_FORMAT!r}")
        if meta.get("schema_version") != SCHEMA_VERSION:
            raise InputError(
                f"{cfg_path}: schema_version: expected {SCHEMA_VERSION}, got {meta.get('schema_version')!r}"
            )
        try:
            raw_cfg = dict(meta["config"])
            raw_cfg["hidden"] = tuple(int(h) for h in raw_cfg["hidden"])
            raw_cfg.setdefault("joint_velocity", True)  # critics saved before the option existed saw velocities
            config = CriticConfig(**raw_cfg)
            config.validate()
            n_tasks, n_joints = int(meta["n_tasks"]), int(meta["n_joints"])
            d = feature_dim(n_joints, n_tasks, config.max_objects)
            if int(meta["feature_dim"]) != d or tuple(meta["hidden"]) != config.hidden:
                raise InputError(f"{cfg_path}: feature_dim/hidden disagree with n_tasks, n_joints and config")
            network = ValueNetwork(d, config.hidden, config.activation)
            try:
                tensors = load_file(str(w_path))
            except Exception as exc:  # safetensors raises its own SafetensorError on corrupt files
                raise InputError(f"{w_path}: not a readable safetensors file ({exc})") from exc
            expected = network.state_dict()
            if set(tensors) != set(expected) or any(tensors[k].shape != expected[k].shape for k in expected):
                raise InputError(f"{w_path}: tensors do not match the network described by {cfg_path}")
            network.load_state_dict(tensors)
            return cls(network, n_tasks, n_joints, config, meta.get("default_task_id"), meta.get("history"))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"{cfg_path}: malformed critic config ({exc!r})") from exc


# ----------------------------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class _Data:
    features: np.ndarray  # (sum(T+1), D), all states of all episodes
    offsets: list[int]  # start of each episode's states in `features`
    episodes: list[Episode] = field(default_factory=list)


def _check_episode(i: int, ep: Episode, n_tasks: int) -> None:
    t = ep.length
    if np.shape(ep.rewards) != (t,):
        raise InputError(f"episodes[{i}].rewards: expected shape ({t},), got {np.shape(ep.rewards)}")
    if np.shape(ep.dones) != (t,):
        raise InputError(f"episodes[{i}].dones: expected shape ({t},), got {np.shape(ep.dones)}")
    if not isinstance(ep.obs, Mapping):
        raise InputError(f"episodes[{i}].obs: expected a dict")
    for key in FEATURE_KEYS:
        if key not in ep.obs:
            raise InputError(f"episodes[{i}].obs[{key!r}]: missing")
        if np.shape(ep.obs[key])[:1] != (t + 1,):
            raise InputError(f"episodes[{i}].obs[{key!r}]: expected a leading axis of T+1={t + 1}")
    if not 0 <= int(ep.task_id) < n_tasks:
        raise InputError(f"episodes[{i}].task_id: expected in [0, {n_tasks}), got {ep.task_id}")


def _prepare(episodes: Sequence[Episode], n_tasks: int, max_objects: int, joint_velocity: bool = True) -> _Data:
    if len(episodes) == 0:
        raise InputError("episodes: expected at least one episode")
    feats: list[np.ndarray] = []
    offsets: list[int] = []
    n = 0
    width: int | None = None
    for i, ep in enumerate(episodes):
        _check_episode(i, ep, n_tasks)
        try:
            f = state_features(ep.obs, int(ep.task_id), n_tasks, max_objects=max_objects, joint_velocity=joint_velocity)
        except InputError as exc:
            raise InputError(f"episodes[{i}]: {exc}") from exc
        if width is not None and f.shape[1] != width:
            raise InputError(f"episodes[{i}].obs['joint_pos']: joint count differs from episodes[0]")
        width = f.shape[1]
        offsets.append(n)
        feats.append(f)
        n += f.shape[0]
    if sum(ep.length for ep in episodes) == 0:
        raise InputError("episodes: all episodes are empty (T = 0)")
    return _Data(np.concatenate(feats, axis=0), offsets, list(episodes))


def _targets(data: _Data, values: np.ndarray, cfg: CriticConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices (into data.features) of x_0..x_{T-1} of every episode, their GAE returns and old values."""
    idx, ret, old = [], [], []
    for ep, s in zip(data.episodes, data.offsets):
        t = ep.length
        if t == 0:
            continue
        v = values[s : s + t + 1]
        terminated = bool(ep.success) or bool(ep.failed)
        _, r = gae_returns(ep.rewards, v, ep.dones, cfg.gamma, cfg.gae_lambda, terminated)
        idx.append(np.arange(s, s + t))
        ret.append(r)
        old.append(v[:t])
    return np.concatenate(idx), np.concatenate(ret), np.concatenate(old)


def train_critic(
    episodes: Sequence[Episode],
    n_tasks: int,
    config: CriticConfig | None = None,
    progress: bool = True,
) -> Critic:
    """Fit V_ψ to recorded episodes with PPO's value objective.

    The feature normalisation is set from all states of all episodes. Then, for each of ``config.rounds`` outer
    rounds: compute V_old(x_0..x_T) of every episode with the *current* network, its GAE(λ) returns
    (:func:`gae_returns`; an episode counts as *terminated* when ``success`` or ``failed`` is set, otherwise as
    truncated and bootstrapped with V(x_T)), and minimise :func:`clipped_value_loss` with Adam over shuffled
    minibatches of the states x_0..x_{T-1} for ``config.epochs`` passes. Because clipping limits each round's
    move to about ε, repeated rounds are what let the values travel the whole range of the returns, as over PPO's
    iterations.

    Reproducible: the initialisation uses ``torch.manual_seed(config.seed)`` inside :func:`torch.random.fork_rng`
    (the caller's global torch RNG state is left untouched) and the shuffles a ``numpy.random.Generator`` of the
    same seed; equal seeds give identical weights on the same machine and thread count.

    Args:
        episodes: Training rollouts (any task families with ids < ``n_tasks``, the same arm).
        n_tasks: Number of task families.
        config: Hyper-parameters; :class:`CriticConfig` defaults when None.
        progress: Show a tqdm bar.

    Returns:
        The :class:`Critic`; its ``history`` holds per round ``round``, ``loss_first_epoch`` and ``loss_last_epoch``
        (mean minibatch loss) and ``mse`` (mean (V_old − R)² at the start of the round). Its default task id is
        the episodes' common one when they share one, else None.

    Raises:
        InputError: No episodes, malformed episodes or config.
    """
    cfg = config if config is not None else CriticConfig()
    cfg.validate()
    if isinstance(n_tasks, bool) or not isinstance(n_tasks, (int, np.integer)) or n_tasks < 1:
        raise InputError(f"n_tasks: expected a positive int, got {n_tasks!r}")
    data = _prepare(episodes, int(n_tasks), cfg.max_objects, cfg.joint_velocity)
    d = data.features.shape[1]
    n_joints = (d - feature_dim(0, n_tasks, cfg.max_objects)) // 2

    from tqdm.auto import tqdm

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        network = ValueNetwork(d, cfg.hidden, cfg.activation)
    network.set_normalization(data.features)
    ids = {int(ep.task_id) for ep in data.episodes}
    critic = Critic(network, int(n_tasks), n_joints, cfg, ids.pop() if len(ids) == 1 else None)
    optimizer = torch.optim.Adam(network.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    all_feats = torch.from_numpy(data.features)

    bar = tqdm(total=cfg.rounds * cfg.epochs, desc="critic", disable=not progress, leave=False)
    try:
        for rnd in range(cfg.rounds):
            values = critic.values_of_features(data.features)
            idx, ret, old = _targets(data, values, cfg)
            x = all_feats[torch.from_numpy(idx)]
            ret_t = torch.from_numpy(ret.astype(np.float32))
            old_t = torch.from_numpy(old.astype(np.float32))
            record: dict[str, float] = {"round": float(rnd), "mse": float(np.mean((old - ret) ** 2))}
            network.train()
            for epoch in range(cfg.epochs):
                perm = torch.from_numpy(rng.permutation(len(idx)))
                total, count = 0.0, 0
                for s in range(0, len(idx), cfg.batch_size):
                    mb = perm[s : s + cfg.batch_size]
                    loss = clipped_value_loss(network(x[mb]), old_t[mb], ret_t[mb], cfg.clip_range)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    nn.utils.clip_grad_norm_(network.parameters(), cfg.max_grad_norm)
                    optimizer.step()
                    total += float(loss.detach()) * len(mb)
                    count += len(mb)
                mean_loss = total / max(count, 1)
                if epoch == 0:
                    record["loss_first_epoch"] = mean_loss
                record["loss_last_epoch"] = mean_loss
                bar.update(1)
                bar.set_postfix(round=rnd, loss=f"{mean_loss:.4g}")
            critic.history.append(record)
    finally:
        bar.close()
    network.eval()
    return critic
