"""Out-of-fold critics: no episode is labelled by a critic that was trained on it.

A critic fitted in-sample memorises the outcome of the very episodes it then labels: 5 steps before the end it
gave V = 0.105 on failed episodes against 0.849 on successful ones, so the advantage V(x_{t+K}) − V(x_t) leaks the
episode's future into its labels. :func:`train_folded_critic` splits the episodes into k folds by episode
(stratified by task, seeded), trains one :class:`~safefilter.data.critic.model.Critic` on the other k − 1 folds
for each fold, and :class:`FoldedCritic` labels every episode with the critic of its own fold, which never saw it.

A saved folded critic is a folder ``folds.json`` (the fold of every episode) plus ``fold_<i>/`` critic folders.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.core import CheckpointError, DatasetError, InputError, check_int
from safefilter.data.critic.model import Critic
from safefilter.data.critic.network import CriticConfig
from safefilter.data.episode import Episode
from safefilter.io import write_json

__all__ = ["FoldedCritic", "episode_folds", "train_folded_critic"]

FOLDS_FILE = "folds.json"
FOLDS_FORMAT = "safefilter-folded-critic"


def episode_folds(task_ids: Sequence[int], folds: int, seed: int = 0) -> np.ndarray:
    """The fold of every episode: within each task a seeded permutation dealt round-robin into ``folds`` folds.

    Args:
        task_ids: Task id of each episode, shape (E,).
        folds: k >= 2.
        seed: Seed of the permutation.

    Returns:
        Fold index in [0, k) of each episode, shape (E,).
    """
    folds = check_int(folds, "folds", minimum=2)
    ids = np.asarray(task_ids, dtype=np.int64)
    if ids.size < folds:
        raise InputError(f"folds: needs at least {folds} episodes for {folds} folds, got {ids.size}")
    rng = np.random.default_rng(seed)
    out = np.empty(ids.size, dtype=np.int64)
    offset = 0
    for task in np.unique(ids):
        rows = np.flatnonzero(ids == task)
        out[rng.permutation(rows)] = (offset + np.arange(rows.size)) % folds
        offset += rows.size  # the next task continues the deal, so the folds stay within one episode in size
    return out


class FoldedCritic:
    """k critics and the fold of every episode; :meth:`for_episode` is the critic that did not see it.

    Args:
        critics: One critic per fold, critic i trained on every fold but i.
        fold_of_episode: Fold of each episode of the labelled file, in file order, shape (E,).
    """

    def __init__(self, critics: Sequence[Critic], fold_of_episode: np.ndarray):
        self.critics = list(critics)
        self.fold_of_episode = np.asarray(fold_of_episode, dtype=np.int64)
        if self.fold_of_episode.size and not 0 <= self.fold_of_episode.min() <= self.fold_of_episode.max() < len(
            self.critics
        ):
            raise InputError(f"fold_of_episode: expected folds in [0, {len(self.critics)})")

    def for_episode(self, index: int) -> Critic:
        """The critic of episode ``index``'s fold (trained without that fold)."""
        if not 0 <= index < self.fold_of_episode.size:
            raise DatasetError(
                f"episode {index}: the folded critic knows {self.fold_of_episode.size} episodes; "
                "it was trained on another file"
            )
        return self.critics[int(self.fold_of_episode[index])]

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write ``folds.json`` and one critic folder per fold."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for i, critic in enumerate(self.critics):
            critic.save(path / f"fold_{i}")
        document = {
            "format": FOLDS_FORMAT,
            "folds": len(self.critics),
            "fold_of_episode": self.fold_of_episode.tolist(),
        }
        write_json(path / FOLDS_FILE, document, indent=0)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FoldedCritic:
        """Read a folder written by :meth:`save`; refuses anything else."""
        path = Path(path)
        try:
            document: Any = json.loads((path / FOLDS_FILE).read_text())
        except (OSError, ValueError) as error:
            raise CheckpointError(f"{path / FOLDS_FILE}: not a folded critic ({error})") from None
        if not isinstance(document, dict) or document.get("format") != FOLDS_FORMAT:
            raise CheckpointError(f"{path / FOLDS_FILE}: format is not {FOLDS_FORMAT!r}")
        where = path / FOLDS_FILE
        try:
            folds = check_int(document.get("folds"), f"{where}: folds", minimum=2)
            fold_of = document.get("fold_of_episode")
            integers = isinstance(fold_of, list) and all(type(f) is int for f in fold_of)
            if not integers:
                raise InputError(f"{where}: fold_of_episode: expected a list of integers")
            return cls([Critic.load(path / f"fold_{i}") for i in range(folds)], np.asarray(fold_of, dtype=np.int64))
        except InputError as error:
            raise CheckpointError(str(error)) from None

    def check_episodes(self, count: int, where: str) -> None:
        """Refuse a file whose episode count differs from the one the folds were dealt for."""
        if count != self.fold_of_episode.size:
            raise DatasetError(
                f"{where}: {count} episodes, but the folded critic was trained for {self.fold_of_episode.size}"
            )


def train_folded_critic(
    episodes: Sequence[Episode],
    n_tasks: int,
    config: CriticConfig | None = None,
    folds: int = 5,
    progress: bool = True,
) -> FoldedCritic:
    """Train k critics, each on the episodes outside one fold (:func:`episode_folds`, seeded by ``config.seed``).

    Args:
        episodes: The file's episodes, in file order (the order :meth:`FoldedCritic.for_episode` indexes).
        n_tasks: Number of task families.
        config: Hyper-parameters of every fold's critic.
        folds: k >= 2.
        progress: Show the critics' tqdm bars.
    """
    from safefilter.data.critic.train import train_critic

    cfg = config if config is not None else CriticConfig()
    fold_of = episode_folds([int(ep.task_id) for ep in episodes], folds, cfg.seed)
    critics = []
    for i in range(folds):
        train = [ep for ep, fold in zip(episodes, fold_of) if fold != i]
        critics.append(train_critic(train, n_tasks=n_tasks, config=cfg, progress=progress))
    return FoldedCritic(critics, fold_of)
