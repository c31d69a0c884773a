"""Offline training of the default critic: PPO's clipped value objective on GAE(λ) returns of recorded episodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from safefilter.core import InputError, check_int
from safefilter.data.critic.features import FEATURE_KEYS, feature_dim, state_features
from safefilter.data.critic.model import Critic
from safefilter.data.critic.network import CriticConfig, ValueNetwork, clipped_value_loss, gae_returns
from safefilter.data.episode import Episode

__all__ = ["train_critic"]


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
    check_int(ep.task_id, f"episodes[{i}].task_id", 0, n_tasks - 1)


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
    check_int(n_tasks, "n_tasks", minimum=1)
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
    bar = tqdm(total=cfg.rounds * cfg.epochs, desc="critic", disable=not progress, leave=False)
    try:
        for rnd in range(cfg.rounds):
            critic.history.append(_train_round(critic, optimizer, data, cfg, rng, rnd, bar))
    finally:
        bar.close()
    network.eval()
    return critic


def _train_round(
    critic: Critic,
    optimizer: torch.optim.Optimizer,
    data: _Data,
    cfg: CriticConfig,
    rng: np.random.Generator,
    rnd: int,
    bar: Any,
) -> dict[str, float]:
    """One outer round: V_old and the GAE(λ) returns of the current network, then ``cfg.epochs`` passes.

    Returns:
        The round's record: ``round``, ``mse`` (of V_old against the returns), ``loss_first_epoch`` and
        ``loss_last_epoch`` (mean minibatch loss).
    """
    network = critic.network
    values = critic.values_of_features(data.features)
    idx, ret, old = _targets(data, values, cfg)
    x = torch.from_numpy(data.features)[torch.from_numpy(idx)]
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
    return record
