r"""Batch samplers of the verifier's training, sharded over DDP ranks.

:class:`BalancedBatchSampler` gives every batch exactly :math:`n_- = \lfloor 0.3 B + 0.5 \rfloor` negatives, the
paper's fixed 30% share; :class:`UniformBatchSampler` streams the natural class mix (the plain-BCE ablation);
:class:`GroupBatchSampler` draws whole candidate groups for the ranking term. All three shard their batches over
DDP ranks: batch i of the epoch goes to rank i mod world_size, and every rank gets the same number of batches.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from safefilter.core import InputError, check_int, check_probability


class _ShardedSampler:
    """Common part: seeds, epochs, the batch count and the round-robin sharding of batches over DDP ranks.

    Args:
        seed: Seed; the batches of epoch e come from ``numpy.random.default_rng([seed, e])``.
        rank, world_size: DDP sharding (batch i goes to rank i mod world_size).
        batches_per_epoch: Global batches per epoch; None: the sampler's natural count (one pass over its pool).
    """

    def __init__(self, seed: int, rank: int, world_size: int, batches_per_epoch: int | None = None) -> None:
        self.seed = int(seed)
        self.world_size = check_int(world_size, "world_size", minimum=1)
        self.rank = check_int(rank, "rank", minimum=0)
        if self.rank >= self.world_size:
            raise InputError(f"rank: expected < world_size = {self.world_size}, got {self.rank}")
        if batches_per_epoch is not None:
            batches_per_epoch = check_int(batches_per_epoch, "batches_per_epoch", minimum=1)
        self.batches_per_epoch = batches_per_epoch
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch: batches are a function of (seed, epoch) only, identical on every rank."""
        self.epoch = int(epoch)

    def _rng(self) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch])

    def global_batches(self) -> int:
        """Batches per epoch over all ranks."""
        return self._natural_batches() if self.batches_per_epoch is None else self.batches_per_epoch

    def _natural_batches(self) -> int:
        raise NotImplementedError

    def __len__(self) -> int:
        """Batches per epoch on this rank (equal on every rank)."""
        return max(1, math.ceil(self.global_batches() / self.world_size))

    def _all_batches(self) -> list[np.ndarray]:
        raise NotImplementedError

    def __iter__(self) -> Iterator[np.ndarray]:
        batches = self._all_batches()
        per_rank = len(self)
        # Wrap around so that every rank runs the same number of steps (DDP would hang otherwise).
        for i in range(per_rank):
            yield batches[(i * self.world_size + self.rank) % len(batches)]


def _cycled(rng: np.random.Generator, pool: np.ndarray, count: int) -> np.ndarray:
    """``count`` entries of ``pool``: whole random permutations, then part of one more (with replacement overall)."""
    reps = math.ceil(count / pool.size)
    return np.concatenate([rng.permutation(pool) for _ in range(reps)])[:count]


class BalancedBatchSampler(_ShardedSampler):
    r"""Batches that each hold exactly :math:`n_- = \lfloor s B + 1/2 \rfloor` negatives (s = ``negative_share``).

    An epoch runs :math:`\lceil n_{pos} / (B - n_-) \rceil` batches (every positive seen about once). Positives are
    a random permutation (topped up from a second one for the last batch); negatives come from as many random
    permutations of the negatives as needed, i.e. they are oversampled (with replacement across permutations).
    Each batch is shuffled. Yields arrays of positions into ``labels``.

    Args:
        labels: (n,) 0/1 labels, 1 = valid (positive), 0 = invalid (negative).
        batch_size: B.
        negative_share: s in [0, 1]; the paper uses 0.3.
        seed: Seed; the batches of epoch e come from ``numpy.random.default_rng([seed, e])``.
        rank, world_size: DDP sharding (batch i goes to rank i mod world_size).
        batches_per_epoch: Override the number of (global) batches per epoch.
    """

    def __init__(
        self,
        labels: Any,
        batch_size: int,
        negative_share: float = 0.30,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        batches_per_epoch: int | None = None,
    ) -> None:
        super().__init__(seed, rank, world_size, batches_per_epoch)
        y = np.asarray(labels)
        if y.ndim != 1 or not np.all(np.isin(y, (0, 1))):
            raise InputError("labels: expected a 1-D array of 0/1 labels")
        self.batch_size = check_int(batch_size, "batch_size", minimum=1)
        self.negative_share = check_probability(negative_share, "negative_share")
        self.n_negative = math.floor(self.negative_share * self.batch_size + 0.5)
        self.n_positive = self.batch_size - self.n_negative
        self.positives = np.flatnonzero(y == 1)
        self.negatives = np.flatnonzero(y == 0)
        if self.n_negative and self.negatives.size == 0:
            raise InputError("labels: a negative share > 0 needs at least one negative (label 0)")
        if self.n_positive and self.positives.size == 0:
            raise InputError("labels: a negative share < 1 needs at least one positive (label 1)")

    def _natural_batches(self) -> int:
        pool = self.positives.size if self.n_positive else self.negatives.size
        per_batch = self.n_positive if self.n_positive else self.n_negative
        return max(1, math.ceil(pool / per_batch))

    def _all_batches(self) -> list[np.ndarray]:
        rng = self._rng()
        n = max(self.global_batches(), self.world_size)
        pos = _cycled(rng, self.positives, n * self.n_positive) if self.n_positive else np.zeros(0, np.int64)
        neg = _cycled(rng, self.negatives, n * self.n_negative) if self.n_negative else np.zeros(0, np.int64)
        batches = []
        for i in range(n):
            take_pos = pos[i * self.n_positive : (i + 1) * self.n_positive]
            take_neg = neg[i * self.n_negative : (i + 1) * self.n_negative]
            batches.append(rng.permutation(np.concatenate([take_pos, take_neg])))
        return batches


class UniformBatchSampler(_ShardedSampler):
    """Batches of a random permutation of all n items (the natural class mix), the last one topped up.

    Args:
        n: Number of items.
        batch_size: B.
        seed, rank, world_size, batches_per_epoch: As :class:`BalancedBatchSampler`.
    """

    def __init__(
        self,
        n: int,
        batch_size: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        batches_per_epoch: int | None = None,
    ) -> None:
        super().__init__(seed, rank, world_size, batches_per_epoch)
        self.n = check_int(n, "n", minimum=1)
        self.batch_size = check_int(batch_size, "batch_size", minimum=1)

    def _natural_batches(self) -> int:
        return math.ceil(self.n / self.batch_size)

    def _all_batches(self) -> list[np.ndarray]:
        rng = self._rng()
        n = max(self.global_batches(), self.world_size)
        order = _cycled(rng, np.arange(self.n), n * self.batch_size)
        return [order[i * self.batch_size : (i + 1) * self.batch_size] for i in range(n)]


class GroupBatchSampler(_ShardedSampler):
    """Whole candidate groups (items sharing a group id) for the ranking term, ``groups_per_batch`` per batch.

    Only groups of at least two items are drawn (a single item has nothing to be ranked against); the groups of a
    batch are distinct and drawn uniformly. Yields positions into ``group_ids``.

    Args:
        group_ids: (n,) group id per item.
        groups_per_batch: Groups per batch.
        num_batches: Global batches per epoch (set it to the main sampler's global count to pair them).
        seed, rank, world_size: As :class:`BalancedBatchSampler`.
    """

    def __init__(
        self,
        group_ids: Any,
        groups_per_batch: int,
        num_batches: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        super().__init__(seed, rank, world_size, check_int(num_batches, "num_batches", minimum=1))
        ids = np.asarray(group_ids)
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
            raise InputError("group_ids: expected a 1-D integer array")
        self.groups_per_batch = check_int(groups_per_batch, "groups_per_batch", minimum=1)
        order = np.argsort(ids, kind="stable")
        unique, starts, counts = np.unique(ids[order], return_index=True, return_counts=True)
        keep = counts >= 2
        self.members = [order[s : s + c] for s, c in zip(starts[keep], counts[keep])]
        if not self.members:
            raise InputError("group_ids: no group holds two or more items (the data has no candidate groups)")
        del unique

    def _all_batches(self) -> list[np.ndarray]:
        rng = self._rng()
        n = max(self.global_batches(), self.world_size)
        # Distinct groups within a batch (repeats only when there are fewer groups than groups_per_batch).
        distinct = len(self.members) >= self.groups_per_batch
        batches = []
        for _ in range(n):
            picks = rng.choice(len(self.members), size=self.groups_per_batch, replace=not distinct)
            batches.append(np.concatenate([self.members[g] for g in picks.tolist()]))
        return batches
