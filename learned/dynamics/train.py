"""Training of the learned dynamics model: seeded, split by episode, best validation epoch kept."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch
from tqdm import tqdm

from safefilter.core import InputError, check_int, check_real
from safefilter.learned.dynamics.data import PathLike, load_transitions, rollout_paths
from safefilter.learned.dynamics.features import DynamicsConfig, input_features, residual_targets
from safefilter.learned.dynamics.model import LearnedDynamics, build_network


def _std(values: np.ndarray, mask: np.ndarray | None, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-column mean and standard deviation (over the masked entries), the deviation floored at ``floor``."""
    weights = np.ones_like(values) if mask is None else mask
    count = np.maximum(weights.sum(axis=0), 1.0)
    mean = (values * weights).sum(axis=0) / count
    std = np.sqrt((((values - mean) ** 2) * weights).sum(axis=0) / count)
    return mean, np.maximum(std, floor)


def _split_episodes(episodes: np.ndarray, val_fraction: float, rng: np.random.Generator) -> tuple[set[int], set[int]]:
    unique = np.unique(episodes)
    order = rng.permutation(unique)
    # At least one validation episode when asked for any, and always at least one training episode.
    n_val = max(round(val_fraction * len(unique)), 1) if val_fraction > 0 else 0
    n_val = min(n_val, len(unique) - 1)
    return {int(e) for e in order[n_val:]}, {int(e) for e in order[:n_val]}


def _masked_mse(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return ((prediction - target) ** 2 * mask).sum() / mask.sum().clamp(min=1.0)


def train_dynamics(
    paths: PathLike | Sequence[PathLike],
    out_dir: PathLike | None,
    epochs: int = 40,
    seed: int = 0,
    hidden: int = 256,
    layers: int = 3,
    batch_size: int = 256,
    lr: float = 2e-3,
    weight_decay: float = 1e-5,
    rotation_weight: float = 0.1,
    val_fraction: float = 0.1,
    K: int = 5,
    max_episodes: int | None = None,
    progress: bool = True,
) -> LearnedDynamics:
    """Train a :class:`LearnedDynamics` on rollout files (seeded; split into training and validation by episode).

    The loss is the weighted mean squared error of the normalised residual over the learned entries:

    .. math::

        L = \\frac{\\sum_{i,j} m_{ij} w_j (\\hat\\Delta_{ij} - (\\Delta_{ij} - \\mu_j) / \\sigma_j)^2}
                 {\\sum_{i,j} m_{ij} w_j}

    with μ, σ the training set's per-entry mean and standard deviation (σ floored at 1e-4, in [m] or [rad]), m the
    mask (0 for padded object slots) and w = ``rotation_weight`` on the rotation entries, 1 elsewhere. Rotation
    residuals are mostly simulator jitter (the policies command no rotation; objects turn unpredictably on contact):
    at full weight they dominate the normalised loss and the network overfits them, at the expense of positions
    (a weight below 1 lowers the end-effector error on the default rollouts).
    AdamW with a cosine learning-rate decay to lr/20; the weights of the epoch with the lowest validation loss are
    kept (the last epoch's when there is no validation set).

    Args:
        paths: Rollout files.
        out_dir: Where the model is saved (not saved when None).
        epochs: Passes over the training set (0 keeps the initial network: Δ = the mean residual).
        seed: Seeds the split, the initial weights and the batch order.
        hidden: Hidden-layer width.
        layers: Hidden-layer count.
        batch_size: Windows per step.
        lr: Peak learning rate.
        weight_decay: AdamW weight decay.
        rotation_weight: Loss weight w of the rotation entries (end effector and objects).
        val_fraction: Fraction of the episodes held out for validation.
        K: Chunk length.
        max_episodes: Use only the first this many episodes (for quick runs).
        progress: Show a tqdm progress bar.

    Returns:
        The trained model; ``meta`` records the split (``val_episodes``), the losses per epoch and the timing.

    Raises:
        InputError: On bad arguments or files.
    """
    check_int(epochs, "epochs", minimum=0)
    check_int(hidden, "hidden", minimum=1)
    check_int(layers, "layers", minimum=1)
    check_int(batch_size, "batch_size", minimum=1)
    check_real(val_fraction, "val_fraction", 0.0, 1.0, open_maximum=True)
    check_real(rotation_weight, "rotation_weight", 0.0, open_minimum=True)
    check_real(lr, "lr", 0.0, open_minimum=True)
    started = time.perf_counter()
    paths = rollout_paths(paths)
    episodes = None if max_episodes is None else list(range(int(max_episodes)))
    data = load_transitions(paths, K=K, episodes=episodes)
    n_slots = data.object_poses.shape[1] // 7
    if data.object_poses.shape[1] != 7 * n_slots:
        raise InputError(f"object_poses: expected 7 values per slot, got width {data.object_poses.shape[1]}")
    config = DynamicsConfig(nq=data.joint_pos.shape[1], n_slots=n_slots, K=K, hidden=hidden, layers=layers)

    rng = np.random.default_rng(seed)
    train_episodes, val_episodes = _split_episodes(data.episode, val_fraction, rng)
    is_train = np.isin(data.episode, sorted(train_episodes))
    features = input_features(config, data.joint_pos, data.ee_pose, data.object_poses, data.goal, data.chunks)
    targets, mask = residual_targets(
        config,
        data.joint_pos,
        data.ee_pose,
        data.object_poses,
        data.next_joint_pos,
        data.next_ee_pose,
        data.next_object_poses,
    )
    feature_mean, feature_std = _std(features[is_train], None, 1e-8)
    # A feature that never varies (rotation actions of an xyz-only policy, padding) gets σ = 1: centred, not blown up.
    feature_std = np.where(feature_std <= 1e-8, 1.0, feature_std)
    target_mean, target_std = _std(targets[is_train], mask[is_train], 1e-4)
    stats = {
        "feature_mean": feature_mean,
        "feature_std": feature_std,
        "target_mean": target_mean,
        "target_std": target_std,
    }

    weights = np.ones(config.target_dim)
    cut = config.slices()
    weights[cut["ee_rot"]] = rotation_weight
    weights[cut["slot_rot"]] = rotation_weight

    def tensors(rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = torch.from_numpy(((features[rows] - feature_mean) / feature_std).astype(np.float32))
        y = torch.from_numpy(((targets[rows] - target_mean) / target_std).astype(np.float32))
        return x, y, torch.from_numpy((mask[rows] * weights).astype(np.float32))

    x_train, y_train, m_train = tensors(is_train)
    x_val, y_val, m_val = tensors(~is_train)
    torch.manual_seed(seed)
    network = build_network(config)
    generator = torch.Generator().manual_seed(seed)
    optimiser = torch.optim.AdamW(network.parameters(), lr=lr, weight_decay=weight_decay)
    steps_per_epoch = max(1, math.ceil(len(x_train) / batch_size))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimiser, T_max=max(1, epochs * steps_per_epoch), eta_min=lr / 20
    )

    def validation_loss() -> float:
        if len(x_val) == 0:
            return math.nan
        network.eval()
        with torch.no_grad():
            return float(_masked_mse(network(x_val), y_val, m_val))

    history: dict[str, list[float]] = {"train_loss": [], "val_loss": []}
    best = (validation_loss(), 0, {k: v.clone() for k, v in network.state_dict().items()})
    bar = tqdm(range(epochs), desc="dynamics", unit="epoch", disable=not progress)
    for epoch in bar:
        network.train()
        order = torch.randperm(len(x_train), generator=generator)
        total = 0.0
        for start in range(0, len(order), batch_size):
            rows = order[start : start + batch_size]
            loss = _masked_mse(network(x_train[rows]), y_train[rows], m_train[rows])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item() * len(rows)
        train_loss, val_loss = total / max(len(x_train), 1), validation_loss()
        history["train_loss"].append(train_loss)
        history["val_loss"].append(val_loss)
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
        # Without a validation set the last epoch is kept; with one, the epoch that generalised best.
        if math.isnan(val_loss) or not val_loss >= best[0]:
            best = (val_loss, epoch + 1, {k: v.clone() for k, v in network.state_dict().items()})
    network.load_state_dict(best[2])
    meta = {
        "paths": [str(p) for p in paths],
        "seed": seed,
        "epochs": epochs,
        "best_epoch": best[1],
        "batch_size": batch_size,
        "lr": lr,
        "weight_decay": weight_decay,
        "rotation_weight": rotation_weight,
        "windows_train": int(is_train.sum()),
        "windows_val": int((~is_train).sum()),
        "counterfactual_windows": int(data.counterfactual.sum()),
        "train_episodes": len(train_episodes),
        "val_episodes": sorted(val_episodes),
        "history": history,
        "seconds": time.perf_counter() - started,
    }
    model = LearnedDynamics(config, network, stats, meta)
    if out_dir is not None:
        model.save(out_dir)
    return model
