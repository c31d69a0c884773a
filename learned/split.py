"""Train / validation / test splits of the labelled chunks, by episode (never by chunk, so no context leaks)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from safefilter.core import InputError, check_real
from safefilter.learned.chunk_table import ChunkTable


@dataclass(frozen=True)
class EpisodeSplit:
    """Chunk rows and episode ids of the train / validation / test splits (disjoint by episode)."""

    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    train_episodes: np.ndarray
    val_episodes: np.ndarray
    test_episodes: np.ndarray

    @classmethod
    def from_episode_ids(cls, episode: np.ndarray, ids: dict[str, np.ndarray]) -> EpisodeSplit:
        """The split whose ``train`` / ``val`` / ``test`` episodes are ``ids[...]``; ``episode`` is per chunk."""
        rows = {name: np.flatnonzero(np.isin(episode, ids[name])) for name in ("train", "val", "test")}
        return cls(
            train=rows["train"],
            val=rows["val"],
            test=rows["test"],
            train_episodes=ids["train"],
            val_episodes=ids["val"],
            test_episodes=ids["test"],
        )

    def restricted(self, keep: np.ndarray) -> EpisodeSplit:
        """The same episodes, with only the chunk rows where ``keep`` (M,) bool holds (e.g. the precheck passes)."""
        keep = np.asarray(keep, dtype=bool)
        return EpisodeSplit(
            train=self.train[keep[self.train]],
            val=self.val[keep[self.val]],
            test=self.test[keep[self.test]],
            train_episodes=self.train_episodes,
            val_episodes=self.val_episodes,
            test_episodes=self.test_episodes,
        )

    def to_dict(self) -> dict[str, Any]:
        """Episode ids per split (JSON-able), to record which episodes were held out."""
        return {
            "train_episodes": self.train_episodes.tolist(),
            "val_episodes": self.val_episodes.tolist(),
            "test_episodes": self.test_episodes.tolist(),
            "chunks": {"train": int(self.train.size), "val": int(self.val.size), "test": int(self.test.size)},
        }


def _take_episodes(
    rng: np.random.Generator, episodes: np.ndarray, counts: np.ndarray, target: float
) -> tuple[np.ndarray, np.ndarray]:
    """Shuffle ``episodes`` and take them in order until their chunk count reaches ``target`` (at least one)."""
    order = rng.permutation(episodes.size)
    cumulative = np.cumsum(counts[order])
    n = int(np.searchsorted(cumulative, target - 1e-9, side="left")) + 1 if target > 0 else 0
    n = min(n, episodes.size)
    return episodes[order[:n]], episodes[order[n:]]


#: Labelled episodes a task family needs to be its own stratum of :func:`split_by_episode` (one per split).
MIN_STRATUM_EPISODES = 3


def split_by_episode(table: ChunkTable, test_frac: float = 0.08, val_frac: float = 0.08, seed: int = 0) -> EpisodeSplit:
    r"""Split the chunks by episode, stratified by task.

    Per task family, the labelled episodes are shuffled (``numpy.random.default_rng(seed)``) and taken in that
    order into the test split until it holds at least ``test_frac`` of the family's chunks, then likewise into the
    validation split until it holds at least ``val_frac`` of them (fractions of *all* the family's chunks); the
    rest is training data. Hence each split's share is :math:`\ge` its fraction (overshooting by less than one
    episode per family), and no episode, and so no context, appears in two splits. Families with fewer than
    :data:`MIN_STRATUM_EPISODES` labelled episodes cannot feed all three splits (with two, one would go to test,
    one to validation and none to training): they are pooled into one stratum and split together.

    Args:
        table: The chunks.
        test_frac: Minimum share of test chunks, in [0, 1).
        val_frac: Minimum share of validation chunks, in [0, 1); ``test_frac + val_frac < 1``.
        seed: Seed of the shuffle.
    """
    check_real(test_frac, "test_frac", 0.0, 1.0, open_maximum=True)
    check_real(val_frac, "val_frac", 0.0, 1.0, open_maximum=True)
    if test_frac + val_frac >= 1.0:
        raise InputError(f"test_frac / val_frac: expected fractions with a sum < 1, got {test_frac}, {val_frac}")
    rng = np.random.default_rng(seed)
    episode = table.episode
    labelled, counts = np.unique(episode, return_counts=True)
    tasks = table.episode_task_id[labelled].copy()
    families, per_family = np.unique(tasks, return_counts=True)
    tasks[np.isin(tasks, families[per_family < MIN_STRATUM_EPISODES])] = -1  # the pooled stratum
    chosen: dict[str, list[np.ndarray]] = {"test": [], "val": [], "train": []}
    for task in np.unique(tasks):
        in_task = tasks == task
        episodes, task_counts = labelled[in_task], counts[in_task]
        total = float(task_counts.sum())
        lookup = dict(zip(episodes.tolist(), task_counts.tolist()))
        test, rest = _take_episodes(rng, episodes, task_counts, test_frac * total)
        rest_counts = np.array([lookup[e] for e in rest.tolist()], dtype=np.int64)
        val, train = _take_episodes(rng, rest, rest_counts, val_frac * total)
        chosen["test"].append(test)
        chosen["val"].append(val)
        chosen["train"].append(train)
    ids = {name: np.sort(np.concatenate(parts)).astype(np.int64) for name, parts in chosen.items()}
    return EpisodeSplit.from_episode_ids(episode, ids)
