"""Evaluation helpers of the learned verifier: batched prediction on a chunk table, the precheck mask, the
within-group ranking accuracy, JSON-safe values, and the τ_p to deploy.

:func:`deployed_tau_p` re-chooses a trained checkpoint's τ_p on its recorded validation split, for shipping. The
paper's ablation table built on these lives above the layers, in :mod:`safefilter.eval.ablation`.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from safefilter.core import DatasetError, InputError, check_int
from safefilter.data.rollouts.format import check_numeric_array
from safefilter.learned.calibrate import calibration_from_dict, choose_tau_p
from safefilter.learned.checkpoint import load_checkpoint
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.model import VerifierModel

__all__ = [
    "data_record",
    "deployed_tau_p",
    "group_ranking_accuracy",
    "json_safe",
    "precheck_mask",
    "predict",
    "training_files",
]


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
    """True where the chunk passes the kinematic precheck as far as the data records it
    (:attr:`ChunkTable.passes_precheck`: the recorded verdict, else ``collision == 0``).

    Raises:
        InputError: as :func:`predict`, for bad rows or a malformed table.
    """
    return table.passes_precheck[_rows(table, rows)]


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


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's content, read in 16 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 24), b""):
            digest.update(block)
    return digest.hexdigest()


def data_record(path: str | os.PathLike) -> dict[str, str]:
    """What a checkpoint records of a training file: a relative name and the SHA-256 of its content.

    The name is relative to the working directory when the file lies below it, else the bare file name: never a
    folder of the machine it was trained on (the same folder may later hold another dataset).
    """
    resolved = Path(path).resolve()
    try:
        name = str(resolved.relative_to(Path.cwd().resolve()))
    except ValueError:
        name = resolved.name
    return {"path": name, "sha256": file_sha256(resolved)}


def training_files(meta: dict[str, Any], paths: Sequence[str | os.PathLike] | None = None) -> list[Path]:
    """The rollout files a checkpoint was trained on, verified by content hash.

    Args:
        meta: The checkpoint's meta (its ``data.files`` records, :func:`data_record`).
        paths: Where the files are now (default: the recorded relative names, from the working directory).

    Raises:
        DatasetError: for a missing file, a different number of files, or a file whose content differs from the
            record (another dataset under the same name).
    """
    data = meta.get("data") or {}
    records = data.get("files")
    if records is None:  # checkpoints before content hashes: their paths, unchecked
        legacy = list(paths) if paths is not None else list(data.get("paths") or [])
        if not legacy:
            raise DatasetError("the checkpoint records no training files; pass their paths")
        return [Path(p) for p in legacy]
    files = [Path(p) for p in paths] if paths is not None else [Path(r["path"]) for r in records]
    if len(files) != len(records):
        raise DatasetError(f"paths: the checkpoint was trained on {len(records)} files, got {len(files)}")
    for file, record in zip(files, records):
        if not file.is_file():
            raise DatasetError(f"{file}: the checkpoint's training file is not there; pass its path")
        if file_sha256(file) != record["sha256"]:
            raise DatasetError(
                f"{file}: its content differs from the file the checkpoint was trained on "
                f"(sha256 {record['sha256'][:12]}...); pass that file"
            )
    return files


def deployed_tau_p(
    verifier_dir: str | os.PathLike, criterion: str, paths: Sequence[str | os.PathLike] | None = None
) -> float:
    """The τ_p to deploy: ``criterion`` applied on the validation split a pipeline checkpoint records.

    Args:
        verifier_dir: A ``safefilter train`` run's ``verifier/`` folder; its meta records the rollout files, the
            split and the calibration.
        criterion: A :data:`~safefilter.learned.calibrate.TAU_CRITERIA` name, or ``"checkpoint"`` for the
            checkpoint's own τ_p (the offline table's).
        paths: The training files (default: the recorded names; :func:`training_files` checks them by hash).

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
    table = ChunkTable.from_files(
        training_files(meta, paths), state_spec=model.config.state_spec, with_images=with_images
    )
    rows = np.flatnonzero(np.isin(table.context_episode[table.context], meta["split"]["val_episodes"]))
    if meta["split"].get("train_rows") == "precheck":  # calibrated on what the precheck passes: chosen there too
        rows = rows[table.passes_precheck[rows]]
    logits, _ = predict(model, table, rows, with_images=with_images)
    p = calibration_from_dict(meta["calibration"]).apply(logits)
    return float(choose_tau_p(p, table.binary[rows], criterion=criterion).tau_p)
