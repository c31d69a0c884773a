"""Evaluation helpers of the learned verifier: batched prediction on a chunk table, the precheck mask, the
within-group ranking accuracy, JSON-safe values, and the τ_p to deploy.

:func:`deployed_tau_p` re-chooses a trained checkpoint's τ_p on its recorded validation split, for shipping. The
paper's ablation table built on these lives above the layers, in :mod:`safefilter.eval.ablation`.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from safefilter.core import InputError, check_int
from safefilter.data.rollouts.format import check_numeric_array
from safefilter.learned.calibrate import calibration_from_dict, choose_tau_p
from safefilter.learned.checkpoint import load_checkpoint
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.model import VerifierModel

__all__ = ["deployed_tau_p", "group_ranking_accuracy", "json_safe", "precheck_mask", "predict"]


def _rows(table: ChunkTable, rows: np.ndarray) -> np.ndarray:
    """``rows`` as int64 chunk rows of ``table``, after re-checking the table (its arrays can be edited in place).

    Raises:
        InputError: naming ``rows`` or the table's column (NaN ``advantage_tilde``, ...).
    """
    if not isinstance(table, ChunkTable):
        raise InputError(f"table: expected a ChunkTable, got {type(table).__name__}")
    table.check()
    array = check_numeric_array(rows, "rows", (None,))
    if array.dtype.kind not in "iu" or (array.size and (array.min() < 0 or array.max() >= len(table))):
        raise InputError(f"rows: expected integer chunk rows in [0, {len(table)}), got {array.dtype} {array[:5]}")
    return array.astype(np.int64)


def predict(
    model: VerifierModel,
    table: ChunkTable,
    rows: np.ndarray,
    batch_size: int = 1024,
    with_images: bool | None = None,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Logits and predicted advantages of chunk rows, in eval mode without gradients.

    Args:
        model: The verifier (a DDP wrapper's ``.module`` works too).
        table: The chunks.
        rows: Chunk rows to score.
        batch_size: Chunks per forward pass.
        with_images: Pass images to the model (default: when its backbone reads them).
        progress: Show a tqdm bar.

    Returns:
        ``(logits (n,), a_hat (n,))`` float64. Restores the model's train / eval mode afterwards.

    Raises:
        InputError: for rows that are not chunk rows of the table, a batch_size < 1, or a table whose columns are
            malformed (NaN or inf ``advantage_tilde``, chunks or states).
    """
    rows = _rows(table, rows)
    batch_size = check_int(batch_size, "batch_size", minimum=1)
    if with_images is None:
        with_images = bool(getattr(model.backbone, "uses_image", False))
    was_training = model.training
    model.eval()
    logits, a_hats = [], []
    try:
        with torch.inference_mode():
            starts = range(0, rows.size, batch_size)
            for start in tqdm(starts, desc="scoring", unit="batch", disable=not progress, leave=False):
                logit, a_hat = model(table.batch(rows[start : start + batch_size], with_images=with_images))
                logits.append(logit.double().cpu().numpy())
                a_hats.append(a_hat.double().cpu().numpy())
    finally:
        model.train(was_training)
    if not logits:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(logits), np.concatenate(a_hats)


def precheck_mask(table: ChunkTable, rows: np.ndarray) -> np.ndarray:
    """True where the chunk passes the kinematic precheck as far as the data records it: ``collision == 0``.

    Raises:
        InputError: as :func:`predict`, for bad rows or a malformed table.
    """
    return table.collision[_rows(table, rows)] == 0


def group_ranking_accuracy(scores: np.ndarray, valid: np.ndarray, groups: np.ndarray) -> tuple[float, int]:
    """Share of (valid, invalid) pairs within one context group where the valid chunk scores higher.

    Ties count one half. Returns ``(accuracy, number of pairs)``; NaN when there is no such pair.

    Raises:
        InputError: naming the argument, for NaN or inf scores (a NaN compares False with everything and would
            count as a loss of both sides), valid flags that are not 0/1, or arrays of different lengths.
    """
    scores = check_numeric_array(scores, "scores", (None,)).astype(np.float64)
    n = scores.shape[0]
    valid = check_numeric_array(valid, "valid", (n,))
    if not np.all((valid == 0) | (valid == 1)):
        raise InputError("valid: expected 0/1 (or bool) flags")
    valid = valid.astype(bool)
    groups = check_numeric_array(groups, "groups", (n,))
    order = np.argsort(groups, kind="stable")
    _, starts = np.unique(groups[order], return_index=True)
    wins = 0.0
    pairs = 0
    for members in np.split(order, starts[1:]):
        good, bad = scores[members][valid[members]], scores[members][~valid[members]]
        if good.size and bad.size:
            diff = good[:, None] - bad[None, :]
            wins += float(np.sum(diff > 0) + 0.5 * np.sum(diff == 0))
            pairs += diff.size
    return (wins / pairs if pairs else float("nan")), pairs


def json_safe(value: Any) -> Any:
    """JSON-able copy of nested dicts / lists / arrays: numpy scalars to Python, NaN and ±inf to None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    return value


def deployed_tau_p(verifier_dir: str | os.PathLike, criterion: str) -> float:
    """The τ_p to deploy: ``criterion`` applied on the validation split a pipeline checkpoint records.

    Args:
        verifier_dir: A ``safefilter train`` run's ``verifier/`` folder; its meta records the rollout files, the
            split and the calibration.
        criterion: A :data:`~safefilter.learned.calibrate.TAU_CRITERIA` name, or ``"checkpoint"`` for the
            checkpoint's own τ_p (the offline table's).

    Returns:
        The threshold on the calibrated p.

    Raises:
        CheckpointError: for a checkpoint :func:`load_checkpoint` refuses.
        InputError: for an unknown criterion.
    """
    model, meta = load_checkpoint(verifier_dir)
    if criterion == "checkpoint":
        return float(meta["thresholds"]["tau_p"])
    with_images = bool(model.config.backbone.get("use_image", False))
    table = ChunkTable.from_files(meta["data"]["paths"], state_spec=model.config.state_spec, with_images=with_images)
    rows = np.flatnonzero(np.isin(table.context_episode[table.context], meta["split"]["val_episodes"]))
    logits, _ = predict(model, table, rows, with_images=with_images)
    p = calibration_from_dict(meta["calibration"]).apply(logits)
    return float(choose_tau_p(p, table.binary[rows], criterion=criterion).tau_p)
