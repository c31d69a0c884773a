"""Why is a labelled chunk negative? One cause per chunk, and a score's ROC AUC against each cause's negatives.

A verifier can only learn what its inputs, the state and the chunk, determine. The causes separate what they do
(a failure inside the chunk's own K steps) from what they only partly do (a failure later in the horizon) and from
labels that no failure explains at all (the paper's critic advantage alone):

- ``chunk failure``: a failure event (collision, drop, limit reflex, joint limit) on the chunk's own K steps;
- ``later failure``: a failure after them: causal labels, within the continuation's horizon; paper labels, the
  delayed penalty F > 0 of the episode's failure within W = 20 steps;
- ``no failure``: the label comes from the advantage alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safefilter.data.episode import Episode
from safefilter.data.rollouts.read import episode_count, iter_episodes
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.metrics import roc_auc

__all__ = ["CAUSES", "auc_by_cause", "negative_causes"]

#: Cause names, indexed by the codes :func:`negative_causes` returns.
CAUSES = ("chunk failure", "later failure", "no failure")
#: The paper's delayed-penalty window W [steps].
_DELAY_WINDOW = 20


def _episode_causes(table: ChunkTable, episode: Episode, rows: np.ndarray, cause: np.ndarray) -> None:
    groups = {int(g.t): g for g in episode.candidates}
    K = table.chunk_len
    for row in rows:
        t, n = int(table.chunk_start[row]), int(table.candidate_index[row])
        group = groups.get(t)
        executed = n < 0 or (group is not None and n == group.executed)
        if n >= 0 and group is not None and group.failed[n]:
            cause[row] = 0
        elif n >= 0 and group is not None and group.outcomes is not None:
            cause[row] = 1 if group.outcomes.failed[n].any() else 2
        elif executed and episode.failed and 0 < episode.t_fail - t <= K:
            cause[row] = 0  # the episode failed inside this chunk
        elif executed and episode.failed and 0 <= episode.t_fail - (t + K) <= _DELAY_WINDOW:
            cause[row] = 1  # the paper's delayed penalty


def negative_causes(table: ChunkTable) -> np.ndarray:
    """(M,) int64 cause code of every chunk of ``table`` (an index into :data:`CAUSES`; meaningful for negatives).

    Reads the episodes of ``table.sources`` again (their candidate branches and outcomes).
    """
    cause = np.full(len(table), 2, dtype=np.int64)
    offset = 0
    for path in table.sources:
        labelled = np.unique(table.episode)
        count = episode_count(path)
        wanted = set(labelled[(labelled >= offset) & (labelled < offset + count)].tolist())
        for local, episode in enumerate(iter_episodes(path)):
            if offset + local in wanted:
                _episode_causes(table, episode, np.flatnonzero(table.episode == offset + local), cause)
        offset += count
    return cause


def auc_by_cause(scores: np.ndarray, valid: np.ndarray, cause: np.ndarray) -> dict[str, dict[str, Any]]:
    """Per cause: its share of the negatives, and the ROC AUC of ``scores`` ranking its negatives below all positives.

    Args:
        scores: (n,) scores, higher = more likely valid.
        valid: (n,) bool labels.
        cause: (n,) cause codes (:func:`negative_causes`).
    """
    valid = np.asarray(valid, dtype=bool)
    n_negative = max(int((~valid).sum()), 1)
    report = {}
    for code, name in enumerate(CAUSES):
        negatives = ~valid & (cause == code)
        keep = negatives | valid
        report[name] = {
            "share_of_negatives": float(negatives.sum() / n_negative),
            "negatives": int(negatives.sum()),
            "auc": roc_auc(scores[keep], valid[keep]) if negatives.any() else None,
        }
    return report
