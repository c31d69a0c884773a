r"""Offline verification metrics of the learned verifier: chunk-level confusion rates and trajectory pass rates.

Conventions. A chunk is *valid* when its label says pass (``binary == 1``) and *invalid* otherwise. The verifier
*passes* a chunk (admits it for execution) or *rejects* it. The paper scores the **invalid** class as the positive
class of detection, so with

* TP = invalid and rejected (a caught bad chunk),
* FP = valid and rejected (a false alarm),
* FN = invalid and passed (a false pass, the dangerous error),
* TN = valid and passed,

the reported rates are

.. math::

    \text{precision}_{inv} = \frac{TP}{TP + FP}, \quad
    \text{recall}_{inv} = \frac{TP}{TP + FN}, \quad
    F1_{inv} = \frac{2\,TP}{2\,TP + FP + FN}, \quad
    \text{accuracy} = \frac{TP + TN}{n},

.. math::

    \text{false pass rate} = \frac{FN}{TP + FN} = 1 - \text{recall}_{inv}, \qquad
    \text{false reject rate} = \frac{FP}{FP + TN}.

A ratio whose denominator is zero is undefined and reported as NaN (for example the invalid precision when
nothing was rejected); it is never silently replaced by a flattering value.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safefilter.core import InputError, check_int

__all__ = [
    "auc_interval",
    "detection_curves",
    "expected_calibration_error",
    "reliability_bins",
    "roc_auc",
    "trajectory_pass_rates",
    "verification_metrics",
]


def _binary_vector(value: Any, name: str, length: int | None = None) -> np.ndarray:
    """Validate a 1-D array of booleans or 0/1 numbers; NaN or any other value raises."""
    array = np.asarray(value)
    if array.ndim != 1:
        raise InputError(f"{name}: expected a 1-D array of booleans or 0/1, got shape {array.shape}")
    if length is not None and array.shape[0] != length:
        raise InputError(f"{name}: expected {length} entries (one per chunk), got {array.shape[0]}")
    if array.dtype == bool:
        return array
    if not np.issubdtype(array.dtype, np.number):
        raise InputError(f"{name}: expected booleans or 0/1 numbers, got dtype {array.dtype}")
    if not np.all(np.isin(array, (0, 1))):  # NaN is not in {0, 1}, so it is refused here too
        raise InputError(f"{name}: expected only 0/1 values, got {np.unique(array)[:5].tolist()}")
    return array.astype(bool)


def _ratio(numerator: float, denominator: float) -> float:
    return float(numerator) / float(denominator) if denominator > 0 else float("nan")


def trajectory_pass_rates(passed_pred: Any, episode_ids: Any, episode_success: Any) -> dict[str, float | int]:
    r"""Mean share of passed chunks per successful and per failed episode (the paper's trajectory table).

    For each episode e with chunks C_e, the pass rate is :math:`r_e = |\{c \in C_e : c \text{ passed}\}| / |C_e|`;
    the result averages :math:`r_e` over the successful episodes and over the failed (= not successful) ones, each
    episode weighing the same. Pass only the chunks that make up the trajectory (the executed chunks), not the
    counterfactual candidates, to match the paper.

    Args:
        passed_pred: (M,) booleans, True where the verifier passed the chunk.
        episode_ids: (M,) integer episode id of each chunk.
        episode_success: (M,) booleans, the success flag of the chunk's episode (constant within an episode).

    Returns:
        ``pass_rate_success_episodes``, ``pass_rate_failed_episodes`` (NaN when there is no such episode),
        their ``min_`` / ``max_`` variants, and the counts ``n_success_episodes``, ``n_failed_episodes``.

    Raises:
        InputError: On shapes that disagree, non-binary values or a success flag that changes within an episode.
    """
    passed = _binary_vector(passed_pred, "passed_pred")
    ids = np.asarray(episode_ids)
    if ids.shape != passed.shape or not np.issubdtype(ids.dtype, np.integer):
        raise InputError(f"episode_ids: expected {passed.shape[0]} integers, got shape {ids.shape} dtype {ids.dtype}")
    success = _binary_vector(episode_success, "episode_success", passed.shape[0])
    unique, inverse = np.unique(ids, return_inverse=True)
    counts = np.bincount(inverse, minlength=len(unique))
    rates = np.bincount(inverse, weights=passed.astype(float), minlength=len(unique)) / np.maximum(counts, 1)
    successes = np.bincount(inverse, weights=success.astype(float), minlength=len(unique))
    if np.any((successes != 0) & (successes != counts)):
        raise InputError("episode_success: the flag must be the same for every chunk of an episode")
    episode_success = successes > 0
    result: dict[str, float | int] = {}
    for name, mask in (("success", episode_success), ("failed", ~episode_success)):
        chosen = rates[mask]
        result[f"pass_rate_{name}_episodes"] = float(chosen.mean()) if chosen.size else float("nan")
        result[f"min_pass_rate_{name}_episodes"] = float(chosen.min()) if chosen.size else float("nan")
        result[f"max_pass_rate_{name}_episodes"] = float(chosen.max()) if chosen.size else float("nan")
        result[f"n_{name}_episodes"] = int(chosen.size)
    return result


def verification_metrics(
    valid_true: Any,
    passed_pred: Any,
    episode_ids: Any | None = None,
    episode_success: Any | None = None,
) -> dict[str, float | int]:
    """Confusion-based metrics of pass / reject decisions against validity labels (see the module docstring).

    Args:
        valid_true: (M,) booleans or 0/1, 1 where the chunk is valid (label ``binary == 1``).
        passed_pred: (M,) booleans or 0/1, 1 where the verifier passed the chunk.
        episode_ids: Optional (M,) episode id per chunk; with ``episode_success`` adds the trajectory pass rates
            of :func:`trajectory_pass_rates` computed over the same M chunks.
        episode_success: Optional (M,) success flag of each chunk's episode.

    Returns:
        ``f1_invalid``, ``accuracy``, ``invalid_precision``, ``invalid_recall``, ``false_pass_rate``,
        ``false_reject_rate`` (floats, NaN when undefined), the counts ``n``, ``n_invalid``, ``n_rejected``, ``tp``,
        ``fp``, ``fn``, ``tn``, and the trajectory pass rates when episode information is given.

    Raises:
        InputError: On empty or mismatched inputs, non-binary values, or only one of the two episode arguments.
    """
    valid = _binary_vector(valid_true, "valid_true")
    if valid.size == 0:
        raise InputError("valid_true: expected at least one chunk, got 0")
    passed = _binary_vector(passed_pred, "passed_pred", valid.shape[0])
    invalid, rejected = ~valid, ~passed
    tp = int(np.sum(invalid & rejected))
    fp = int(np.sum(valid & rejected))
    fn = int(np.sum(invalid & passed))
    tn = int(np.sum(valid & passed))
    metrics: dict[str, float | int] = {
        "f1_invalid": _ratio(2 * tp, 2 * tp + fp + fn),
        "accuracy": _ratio(tp + tn, valid.size),
        "invalid_precision": _ratio(tp, tp + fp),
        "invalid_recall": _ratio(tp, tp + fn),
        "false_pass_rate": _ratio(fn, tp + fn),
        "false_reject_rate": _ratio(fp, fp + tn),
        "n": int(valid.size),
        "n_invalid": tp + fn,
        "n_rejected": tp + fp,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
    }
    if (episode_ids is None) != (episode_success is None):
        raise InputError("episode_ids / episode_success: give both or neither")
    if episode_ids is not None:
        metrics.update(trajectory_pass_rates(passed, episode_ids, episode_success))
    return metrics


def reliability_bins(p: Any, valid_true: Any, bins: int = 10) -> dict[str, np.ndarray]:
    """Reliability-diagram statistics of pass probabilities on equal-width bins of [0, 1].

    Args:
        p: (M,) predicted pass probabilities in [0, 1].
        valid_true: (M,) booleans, 1 where the chunk is valid.
        bins: Number of equal-width bins.

    Returns:
        ``edges`` (bins+1,), ``mean_p`` (bins,) mean prediction per bin, ``frac_valid`` (bins,) empirical share of
        valid chunks per bin (NaN for empty bins), ``count`` (bins,) chunks per bin.
    """
    probs = np.asarray(p, dtype=float)
    if probs.ndim != 1 or not np.all(np.isfinite(probs)) or np.any((probs < 0) | (probs > 1)):
        raise InputError("p: expected a 1-D array of finite probabilities in [0, 1]")
    valid = _binary_vector(valid_true, "valid_true", probs.shape[0])
    bins = check_int(bins, "bins", minimum=1)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.searchsorted(edges, probs, side="right") - 1, 0, bins - 1)
    count = np.bincount(which, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = np.bincount(which, weights=probs, minlength=bins) / count
        frac_valid = np.bincount(which, weights=valid.astype(float), minlength=bins) / count
    return {"edges": edges, "mean_p": mean_p, "frac_valid": frac_valid, "count": count}


def expected_calibration_error(p: Any, valid_true: Any, bins: int = 10) -> float:
    r"""Expected calibration error of pass probabilities on equal-width bins.

    .. math::

        \mathrm{ECE} = \sum_b \frac{n_b}{n} \left| \bar{p}_b - \bar{y}_b \right|

    where :math:`\bar{p}_b` is the mean prediction and :math:`\bar{y}_b` the share of valid chunks in bin b.
    """
    stats = reliability_bins(p, valid_true, bins)
    used = stats["count"] > 0
    weights = stats["count"][used] / stats["count"].sum()
    return float(np.sum(weights * np.abs(stats["mean_p"][used] - stats["frac_valid"][used])))


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    r"""Area under the ROC curve, by the Mann-Whitney rank statistic (ties get average ranks).

    .. math::

        \mathrm{AUC} = \frac{\sum_{i \in +} R_i - n_+ (n_+ + 1)/2}{n_+ n_-}

    NaN when one class is empty.
    """
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(scores.size, dtype=np.float64)
    sorted_scores = scores[order]
    # Average ranks over runs of equal scores.
    boundaries = np.flatnonzero(np.diff(sorted_scores)) + 1
    starts = np.r_[0, boundaries]
    ends = np.r_[boundaries, scores.size]
    for s, e in zip(starts, ends):
        ranks[order[s:e]] = (s + e + 1) / 2.0
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def detection_curves(p_pass: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    r"""ROC and precision-recall curves of rejecting a chunk when its pass probability is below a threshold.

    The detected class is *invalid* (as in the module's conventions). Sweeping the threshold over every distinct
    score gives, per operating point, the false-reject rate FP / (FP + TN), the invalid recall TP / (TP + FN) (the
    ROC's true-positive rate) and the invalid precision TP / (TP + FP).

    Args:
        p_pass: (n,) pass probabilities (or any score, higher = more likely valid).
        valid: (n,) bool labels.

    Returns:
        ``false_reject_rate``, ``invalid_recall``, ``invalid_precision``: (m,) arrays from the strictest threshold
        that rejects nothing to the one that rejects everything; empty when a class is missing.
    """
    p_pass = np.asarray(p_pass, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    n_valid, n_invalid = int(valid.sum()), int((~valid).sum())
    if n_valid == 0 or n_invalid == 0:
        empty = np.zeros(0)
        return {"false_reject_rate": empty, "invalid_recall": empty, "invalid_precision": empty}
    order = np.argsort(p_pass, kind="mergesort")  # rejected first
    last_of_run = np.r_[np.flatnonzero(np.diff(p_pass[order])), p_pass.size - 1]
    caught = np.cumsum(~valid[order])[last_of_run]
    false_alarms = np.cumsum(valid[order])[last_of_run]
    return {
        "false_reject_rate": np.r_[0.0, false_alarms / n_valid],
        "invalid_recall": np.r_[0.0, caught / n_invalid],
        "invalid_precision": np.r_[1.0, caught / (caught + false_alarms)],
    }


def auc_interval(
    scores: np.ndarray, positive: np.ndarray, groups: np.ndarray, resamples: int = 1000, seed: int = 0
) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of :func:`roc_auc`, resampling whole groups (episodes) with replacement.

    Chunks of one episode are correlated, so the episode, not the chunk, is the unit of resampling. NaN bounds when
    a class is empty.
    """
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    if positive.all() or not positive.any():
        return float("nan"), float("nan")
    unique, inverse = np.unique(np.asarray(groups), return_inverse=True)
    members = [np.flatnonzero(inverse == g) for g in range(unique.size)]
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(check_int(resamples, "resamples", minimum=1)):
        rows = np.concatenate([members[g] for g in rng.integers(0, unique.size, unique.size)])
        value = roc_auc(scores[rows], positive[rows])
        if np.isfinite(value):
            values.append(value)
    if not values:
        return float("nan"), float("nan")
    low, high = np.percentile(values, [2.5, 97.5])
    return float(low), float(high)
