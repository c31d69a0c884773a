r"""The paper's three-row ablation table of the learned verifier, its JSON and two figures.

Rows (our reading of the paper's ablation section):

1. **Raw score thresholding** — "directly uses the model output scores for threshold-based decision making": a
   model trained with plain binary cross-entropy on the natural, unbalanced chunk stream
   (:meth:`~safefilter.learned.train.TrainConfig.raw_bce`); a chunk passes when :math:`\sigma(\ell) \ge 0.5`.
2. **Imbalance-aware loss, no calibration** — "introduces a loss to alleviate imbalance but still uses raw
   scores": the full objective (focal + soft-threshold + regression) on batches with 30% negatives; a chunk passes
   when its raw :math:`\sigma(\ell) \ge 0.5`.
3. **Full method** — "imbalance-aware loss + maps output to a pass probability with a probability threshold
   calibrated on the validation set": row 2's model, :math:`p = \text{Calibration}(\ell)` fitted on the validation
   split, pass when :math:`p \ge \tau_p` with τ_p from :func:`~safefilter.learned.calibrate.choose_tau_p` on the
   same split.

Each row is reported on (a) all test chunks and (b) the test chunks that pass the kinematic precheck. The rollout
files record, per labelled chunk, whether a collision flag d_{t+1}..d_{t+K} was set on its branch (the ``collision``
label column), and nothing else the precheck decides on (joint-limit checks were not logged). Here "passes the
precheck" therefore means ``collision == 0``: the chunk's executed (or simulated) branch had no collision. These are
the chunks whose failures kinematics cannot see (wrong direction, early release, drift off the task). Rollouts
with causal outcomes record the deployed precheck's own verdict on every scored candidate, and that is used instead
(:attr:`~safefilter.learned.chunk_table.ChunkTable.passes_precheck`).

Also reported: the trajectory pass rates (executed chunks only, per successful / failed test episode) of every row
and of the labels themselves (``labels_trajectory``: the separation a verifier that agreed with every label would
reach), the
expected calibration error of each row's probabilities, the ROC AUC of the scores (all chunks, precheck-passing
chunks, and per negative cause, :mod:`safefilter.eval.causes`), the within-group ranking accuracy (share of
same-context candidate pairs with different labels that the score orders correctly), and the ROC and
precision-recall curves (``roc_pr.png``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from safefilter.core import InputError
from safefilter.eval.causes import auc_by_cause
from safefilter.io import atomic_path, write_json, write_text
from safefilter.learned.calibrate import Calibration
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.evaluate import group_ranking_accuracy, json_safe, precheck_mask
from safefilter.learned.metrics import (
    auc_interval,
    detection_curves,
    expected_calibration_error,
    reliability_bins,
    roc_auc,
    trajectory_pass_rates,
    verification_metrics,
)

TABLE_METRICS = (
    ("f1_invalid", "F1"),
    ("accuracy", "Accuracy"),
    ("invalid_precision", "Invalid Precision"),
    ("invalid_recall", "Invalid Recall"),
    ("false_pass_rate", "False Pass Rate ↓"),
    ("false_reject_rate", "False Reject Rate ↓"),
)


@dataclass
class AblationEntry:
    """One row of the table: a model's test logits and a decision rule on them.

    Attributes:
        name: Short row name (e.g. "Raw Score Thresholding").
        description: What the row is, in words (training and decision rule).
        logits: (n,) logits of the test rows, in the order of the evaluated rows.
        calibration: The logit -> probability map (``Calibration()`` = raw sigmoid).
        tau_p: Pass when ``calibration.apply(logit) >= tau_p``.
    """

    name: str
    description: str
    logits: np.ndarray
    calibration: Calibration
    tau_p: float


def _fmt(value: Any) -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.4f}"


def markdown_table(rows: Sequence[dict[str, Any]], scope: str) -> str:
    """The ablation table of one scope (``"all"`` or ``"precheck_passed"``) as GitHub Markdown."""
    head = "| Method | " + " | ".join(label for _, label in TABLE_METRICS) + " |"
    rule = "|---|" + "---:|" * len(TABLE_METRICS)
    lines = [head, rule]
    for row in rows:
        metrics = row[scope]
        lines.append(f"| {row['name']} | " + " | ".join(_fmt(metrics.get(key)) for key, _ in TABLE_METRICS) + " |")
    return "\n".join(lines)


def auc_table(rows: Sequence[dict[str, Any]]) -> str:
    """ROC AUC of every row: all, precheck-passing, and per negative cause on precheck-passing chunks (Markdown)."""
    causes = next((list(r["auc_by_cause"]["precheck_passed"]) for r in rows if r.get("auc_by_cause")), [])
    names = ["Method", "AUC all", "AUC precheck-passing [95 % CI]", *(f"AUC {c} (share)" for c in causes)]
    lines = ["| " + " | ".join(names) + " |", "|---|" + "---:|" * (len(names) - 1)]
    for row in rows:
        low, high = row["auc_precheck_passed_ci95"]
        cells = [_fmt(row["auc"]), f"{_fmt(row['auc_precheck_passed'])} [{_fmt(low)}, {_fmt(high)}]"]
        for cause in causes:
            entry = row["auc_by_cause"]["precheck_passed"][cause]
            cells.append(f"{_fmt(entry['auc'])} ({entry['share_of_negatives']:.2f})")
        lines.append(f"| {row['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _plots(
    entries: Sequence[AblationEntry],
    probabilities: list[np.ndarray],
    valid: np.ndarray,
    prechecked: np.ndarray,
    out: Path,
) -> None:
    """Reliability diagram, score histogram and ROC / precision-recall PNGs, written atomically."""

    def save(figure: Any, name: str) -> None:
        with atomic_path(out / name) as temporary:
            figure.savefig(temporary, format="png", dpi=120, bbox_inches="tight")
        plt.close(figure)

    figure, axis = plt.subplots(figsize=(5, 5))
    axis.plot([0, 1], [0, 1], "k--", linewidth=1, label="perfect calibration")
    for entry, p in zip(entries, probabilities):
        stats = reliability_bins(p, valid, bins=10)
        used = stats["count"] > 0
        ece = expected_calibration_error(p, valid, bins=10)
        axis.plot(stats["mean_p"][used], stats["frac_valid"][used], "o-", label=f"{entry.name} (ECE {ece:.3f})")
    axis.set_xlabel("predicted pass probability")
    axis.set_ylabel("share of valid chunks")
    axis.set_title("Reliability diagram (test split)")
    axis.legend(fontsize=7, loc="upper left")
    save(figure, "reliability.png")

    figure, axes = plt.subplots(1, len(entries), figsize=(4.2 * len(entries), 3.4), squeeze=False)
    bins = np.linspace(0, 1, 41)
    for axis, entry, p in zip(axes[0], entries, probabilities):
        axis.hist(p[valid], bins=bins, alpha=0.6, label="valid", color="tab:green")
        axis.hist(p[~valid], bins=bins, alpha=0.6, label="invalid", color="tab:red")
        axis.axvline(min(entry.tau_p, 1.0), color="k", linestyle="--", linewidth=1, label=f"τ_p = {entry.tau_p:.3f}")
        axis.set_yscale("log")
        axis.set_title(entry.name, fontsize=9)
        axis.set_xlabel("pass probability")
        axis.legend(fontsize=7)
    axes[0][0].set_ylabel("test chunks")
    save(figure, "score_histogram.png")

    figure, (roc, pr) = plt.subplots(1, 2, figsize=(10, 4.4))
    roc.plot([0, 1], [0, 1], "k:", linewidth=1)
    for k, (entry, p) in enumerate(zip(entries, probabilities)):
        color = f"C{k}"
        for rows, style, scope in ((prechecked, "-", "precheck-passing"), (slice(None), "--", "all")):
            curves = detection_curves(p[rows], valid[rows])
            if not curves["invalid_recall"].size:
                continue
            auc = np.trapezoid(curves["invalid_recall"], curves["false_reject_rate"])
            label = f"{entry.name}, {scope} (AUC {auc:.3f})"
            roc.plot(curves["false_reject_rate"], curves["invalid_recall"], style, color=color, label=label)
            pr.plot(curves["invalid_recall"], curves["invalid_precision"], style, color=color, label=label)
        if entry.tau_p <= 1.0 and prechecked.any():
            m = verification_metrics(valid[prechecked], p[prechecked] >= entry.tau_p)
            roc.plot(m["false_reject_rate"], m["invalid_recall"], "o", color=color)
            pr.plot(m["invalid_recall"], m["invalid_precision"], "o", color=color)
    roc.set(xlabel="false-reject rate (valid chunks rejected)", ylabel="invalid recall", title="ROC (test split)")
    pr.set(xlabel="invalid recall", ylabel="invalid precision", title="Precision-recall of invalid chunks")
    pr.set_ylim(0, 1.02)
    roc.legend(fontsize=6, loc="lower right")
    note = "dots: each row's operating point (τ_p) on precheck-passing chunks"
    figure.text(0.5, -0.02, note, ha="center", fontsize=8)
    save(figure, "roc_pr.png")


def executed_mask(table: ChunkTable, rows: np.ndarray) -> np.ndarray:
    """(len(rows),) bool: the chunks among ``rows`` that the episode executed, those its trajectory pass rate counts.

    The main-trajectory rows where the labels have them (paper mode); causal labels have none, and there the
    executed chunk is candidate 0.
    """
    executed = table.candidate_index[rows] < 0
    return executed if executed.any() else table.candidate_index[rows] == 0


def ablation_table(
    table: ChunkTable,
    rows: np.ndarray,
    entries: Sequence[AblationEntry],
    out_dir: str | os.PathLike,
    extra: dict[str, Any] | None = None,
    plot_entries: int | None = None,
    causes: np.ndarray | None = None,
) -> dict[str, Any]:
    """Compute every entry's metrics on ``rows`` and on their precheck-passing part, write JSON, Markdown, PNGs.

    Args:
        table: The chunks.
        rows: The evaluated (test) chunk rows; each entry's ``logits`` follow this order.
        entries: The rows of the table (the three ablation rows, optionally extra variants after them).
        out_dir: Output folder: ``ablation.json``, ``ablation.md``, ``reliability.png``, ``score_histogram.png``.
        extra: More JSON entries (e.g. the split or the τ_p choice).
        plot_entries: Plot only the first this many entries (default: all).
        causes: (len(rows),) negative-cause codes of the rows (:func:`~safefilter.eval.causes.negative_causes`);
            with them each entry also reports its AUC per cause, on all and on precheck-passing chunks.

    Returns:
        The JSON document (``rows``: per entry ``name``, ``description``, ``tau_p``, ``calibration``, ``all``,
        ``precheck_passed``, ``trajectory``, ``ece``, ``auc``, ``auc_precheck_passed`` and its episode-bootstrap
        ``auc_precheck_passed_ci95``, ``auc_by_cause``,
        ``group_ranking``; ``markdown``; counts).
    """
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        raise InputError("rows: expected at least one test chunk")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    valid = table.binary[rows] == 1
    if causes is not None and np.shape(causes) != rows.shape:
        raise InputError(f"causes: expected shape {rows.shape}, got {np.shape(causes)}")
    prechecked = precheck_mask(table, rows)
    executed = executed_mask(table, rows)
    episodes = table.episode[rows]
    success = table.episode_success[episodes]
    groups = table.context[rows]
    documents = []
    probabilities = []
    for entry in entries:
        logits = np.asarray(entry.logits, dtype=np.float64)
        if logits.shape != rows.shape:
            raise InputError(f"entries[{entry.name!r}].logits: expected shape {rows.shape}, got {logits.shape}")
        p = entry.calibration.apply(logits)
        passed = p >= entry.tau_p  # NaN logits give p = 0: rejected
        probabilities.append(p)
        trajectory = (
            verification_metrics(valid[executed], passed[executed], episodes[executed], success[executed])
            if executed.any()
            else {}
        )
        accuracy, pairs = group_ranking_accuracy(logits, valid, groups)
        documents.append(
            {
                "name": entry.name,
                "description": entry.description,
                "tau_p": float(entry.tau_p),
                "calibration": entry.calibration.to_dict(),
                "all": verification_metrics(valid, passed),
                "precheck_passed": verification_metrics(valid[prechecked], passed[prechecked])
                if prechecked.any()
                else {},
                "trajectory": {k: v for k, v in trajectory.items() if "episodes" in k},
                "ece": expected_calibration_error(p, valid),
                "auc": roc_auc(logits, valid),
                "auc_precheck_passed": roc_auc(logits[prechecked], valid[prechecked]),
                "auc_precheck_passed_ci95": auc_interval(
                    logits[prechecked], valid[prechecked], episodes[prechecked], resamples=200
                ),
                "auc_by_cause": None
                if causes is None
                else {
                    "all": auc_by_cause(logits, valid, causes),
                    "precheck_passed": auc_by_cause(logits[prechecked], valid[prechecked], causes[prechecked]),
                },
                "group_ranking": {"accuracy": accuracy, "pairs": pairs},
            }
        )
    # The labels' own trajectory pass rates: what a verifier that agreed with every label would score, the ceiling
    # of the separation of successful from failed episodes that these labels allow.
    labels_trajectory = (
        {
            k: v
            for k, v in trajectory_pass_rates(valid[executed], episodes[executed], success[executed]).items()
            if k.startswith("pass_rate")
        }
        if executed.any()
        else {}
    )
    markdown = (
        f"All test chunks (n = {rows.size}, invalid share {np.mean(~valid):.3f}):\n\n"
        + markdown_table(documents, "all")
        + f"\n\nTest chunks that pass the kinematic precheck (n = {int(prechecked.sum())}, "
        f"invalid share {np.mean(~valid[prechecked]) if prechecked.any() else float('nan'):.3f}):\n\n"
        + markdown_table(documents, "precheck_passed")
        + "\n\n"
        + auc_table(documents)
    )
    document = json_safe(
        {
            "rows": documents,
            "test_chunks": int(rows.size),
            "test_invalid_share": float(np.mean(~valid)),
            "precheck_passed_chunks": int(prechecked.sum()),
            "labels_trajectory": labels_trajectory,
            "precheck_definition": "the recorded precheck verdict of the chunk where the rollout has one, else "
            "collision label == 0 (no collision flag d_{t+1}..d_{t+K} on the chunk's branch)",
            "markdown": markdown,
            **(extra or {}),
        }
    )
    write_json(out / "ablation.json", document)
    write_text(out / "ablation.md", markdown)
    count = len(entries) if plot_entries is None else plot_entries
    _plots(list(entries)[:count], probabilities[:count], valid, prechecked, out)
    return document
