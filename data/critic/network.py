"""The default critic's value network V_ψ, its training hyper-parameters, GAE(λ) returns and PPO's value loss."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from safefilter.core import InputError, check_int, check_real
from safefilter.data.critic.features import MAX_OBJECTS

__all__ = ["ACTIVATIONS", "CriticConfig", "ValueNetwork", "clipped_value_loss", "gae_returns"]

#: Hidden-layer activations of :class:`ValueNetwork`, by name.
ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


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
        check_int(in_dim, "in_dim", minimum=1)
        if activation not in ACTIVATIONS:
            raise InputError(f"activation: expected one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.in_dim = int(in_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation
        layers: list[nn.Module] = []
        width = self.in_dim
        for h in self.hidden:
            layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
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
        check_real(self.gamma, "CriticConfig.gamma", 0.0, 1.0)
        check_real(self.gae_lambda, "CriticConfig.gae_lambda", 0.0, 1.0)
        for name in ("clip_range", "lr", "max_grad_norm"):
            check_real(getattr(self, name), f"CriticConfig.{name}", 0.0, open_minimum=True)
        for name in ("epochs", "rounds", "max_objects"):
            check_int(getattr(self, name), f"CriticConfig.{name}", minimum=0)
        check_int(self.batch_size, "CriticConfig.batch_size", minimum=1)
        if len(self.hidden) == 0 or any(int(h) < 1 for h in self.hidden):
            raise InputError(f"CriticConfig.hidden: expected positive widths, got {self.hidden}")
        if self.activation not in ACTIVATIONS:
            raise InputError(f"CriticConfig.activation: expected one of {sorted(ACTIVATIONS)}, got {self.activation}")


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
