"""End-to-end training and evaluation runs of the learned verifier (what ``safefilter train`` / ``evaluate`` call).

:func:`run_training_pipeline` does, in order:

1. load the labelled chunks (:class:`~safefilter.learned.chunk_table.ChunkTable`);
2. split by episode (:func:`~safefilter.learned.split.split_by_episode`: test >= 8%, validation from the rest);
3. train the full model (focal + soft + reg, 30% negative batches) and, for the ablation, a plain-BCE model on the
   natural stream; optionally a third model with the candidate ranking term;
4. calibrate the full model's logits on the validation split and choose τ_p there (stated criterion), plus the
   split-conformal τ_p at level α;
5. save the deployable checkpoint (``<out>/verifier``: weights, calibration, thresholds, tasks, action space,
   robot hash) through :func:`~safefilter.learned.checkpoint.save_checkpoint`;
6. evaluate on the test split: the ablation table on all chunks and on precheck-passing chunks, as Markdown,
   JSON and three PNGs, and the AUC per negative cause (:func:`~safefilter.eval.ablation.ablation_table`).

Run folder layout::

    <out>/split.json            episode ids of each split
    <out>/train_full/           metrics.jsonl + uncalibrated checkpoint of the full model
    <out>/train_raw_bce/        the same for the raw-score (BCE) ablation model
    <out>/train_ranking/        the same for the ranking-term variant (only with lambda_rank_compare)
    <out>/verifier/             the calibrated checkpoint to deploy (LearnedVerifier.from_checkpoint)
    <out>/eval/                 ablation.json, ablation.md, reliability.png, score_histogram.png, roc_pr.png
    <out>/summary.json          what the run printed, as JSON

:func:`evaluate_run` recomputes ``<out>/eval`` (or another folder) from a finished run.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.core import InputError, check_probability
from safefilter.data.rollouts.read import rollout_profile
from safefilter.eval.ablation import AblationEntry, ablation_table
from safefilter.eval.causes import negative_causes
from safefilter.io import write_json
from safefilter.learned.calibrate import Calibration, choose_tau_p, conformal_tau_p, fit_calibration
from safefilter.learned.checkpoint import load_checkpoint, save_checkpoint
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.evaluate import data_record, json_safe, predict, training_files
from safefilter.learned.model import VerifierConfig, VerifierModel
from safefilter.learned.split import EpisodeSplit, split_by_episode
from safefilter.learned.train import TrainConfig, train

__all__ = ["ROW_NAMES", "default_model_config", "evaluate_run", "run_training_pipeline"]

PathLike = str | os.PathLike

#: The three rows of the paper's ablation table, in order.
ROW_NAMES = ("Raw Score Thresholding", "Imbalance-aware Loss Scoring", "Ours (full method)")
#: Per-epoch log entries echoed after each training run.
_LOGGED = ("train_loss", "train_bce", "val_nll", "val_auc", "val_f1")
_ROW_DESCRIPTIONS = (
    "model trained with plain BCE on the natural (unbalanced) chunk stream; pass iff sigmoid(logit) >= 0.5",
    "model trained with focal + soft-threshold + regression loss on 30%-negative batches; pass iff the raw "
    "sigmoid(logit) >= 0.5",
    "row 2's model; logit mapped to a pass probability calibrated on the validation split; pass iff p >= tau_p "
    "chosen on the validation split",
)


def default_model_config(table: ChunkTable, use_image: bool = True, **backbone_arguments: Any) -> VerifierConfig:
    """The embedded default verifier for the table's state / chunk shapes (one state token per state key)."""
    return VerifierConfig.embedded(
        state_dim=table.state_dim,
        state_keys=tuple(table.state_keys),
        state_groups=tuple(table.state_sizes) or None,
        chunk_len=table.chunk_len,
        action_dim=table.action_dim,
        use_image=use_image,
        **backbone_arguments,
    )


def _rank() -> int:
    import torch.distributed as dist

    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _split_from_meta(table: ChunkTable, split: dict[str, Any]) -> EpisodeSplit:
    episode = table.episode
    ids = {name: np.asarray(split[f"{name}_episodes"], dtype=np.int64) for name in ("train", "val", "test")}
    return EpisodeSplit.from_episode_ids(episode, ids)


def _ablation(
    table: ChunkTable,
    split: EpisodeSplit,
    raw_model: VerifierModel | None,
    full_model: VerifierModel,
    calibration: Calibration,
    tau_p: float,
    conformal: dict[str, Any] | None,
    ranking: tuple[VerifierModel, Calibration, float, float] | None,
    batch_size: int,
    progress: bool,
    out: Path,
    tau_choice: dict[str, Any] | None,
) -> dict[str, Any]:
    """The ablation table of the test split (rows of :data:`ROW_NAMES`, then the variants), written under ``out``."""
    rows = split.test
    full_logits, _ = predict(full_model, table, rows, batch_size=batch_size, progress=progress)
    entries = []
    if raw_model is not None:
        raw_logits, _ = predict(raw_model, table, rows, batch_size=batch_size, progress=progress)
        entries.append(AblationEntry(ROW_NAMES[0], _ROW_DESCRIPTIONS[0], raw_logits, Calibration(), 0.5))
    entries.append(AblationEntry(ROW_NAMES[1], _ROW_DESCRIPTIONS[1], full_logits, Calibration(), 0.5))
    entries.append(AblationEntry(ROW_NAMES[2], _ROW_DESCRIPTIONS[2], full_logits, calibration, tau_p))
    if conformal is not None:
        entries.append(
            AblationEntry(
                f"Ours + conformal tau_p (alpha={conformal['alpha']:g})",
                "row 3's calibrated model with the split-conformal tau_p bounding the false-pass rate at alpha",
                full_logits,
                calibration,
                float(conformal["tau_p"]),
            )
        )
    if ranking is not None:
        model, rank_calibration, rank_tau, lam = ranking
        logits, _ = predict(model, table, rows, batch_size=batch_size, progress=progress)
        entries.append(
            AblationEntry(
                f"Ours + ranking term (lambda_rank={lam:g})",
                "full objective plus the pairwise ranking term over candidate groups; calibrated, tau_p on validation",
                logits,
                rank_calibration,
                rank_tau,
            )
        )
    extra = {"tau_choice": tau_choice, "split": split.to_dict()}
    return ablation_table(
        table,
        rows,
        entries,
        out,
        extra=extra,
        plot_entries=3 if raw_model is not None else 2,
        causes=negative_causes(table)[rows],
    )


def _calibrate(
    model: VerifierModel,
    table: ChunkTable,
    val_rows: np.ndarray,
    method: str,
    criterion: str,
    max_false_pass: float,
    batch_size: int,
    progress: bool,
) -> tuple[Calibration, Any, np.ndarray]:
    logits, _ = predict(model, table, val_rows, batch_size=batch_size, progress=progress)
    valid = table.binary[val_rows] == 1
    calibration = fit_calibration(logits, valid, method)
    p = calibration.apply(logits)
    choice = choose_tau_p(p, valid, criterion=criterion, max_false_pass=max_false_pass)
    return calibration, choice, p


def run_training_pipeline(
    paths: PathLike | Sequence[PathLike],
    out_dir: PathLike,
    *,
    model_config: VerifierConfig | None = None,
    train_config: TrainConfig | None = None,
    robot_hash: str | None = None,
    robot_kinematic_hash: str | None = None,
    action_space: dict[str, Any] | None = None,
    tasks: list[str] | None = None,
    use_image: bool = True,
    calibration_method: str = "platt",
    tau_criterion: str = "f1_at_false_pass",
    max_false_pass: float = 0.02,
    conformal_alpha: float | None = 0.02,
    test_frac: float = 0.08,
    val_frac: float = 0.08,
    split_seed: int = 0,
    train_ablation: bool = True,
    lambda_rank_compare: float | None = None,
    max_episodes: int | None = None,
    train_rows: str = "all",
    state_keys: Sequence[str] | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train, calibrate, save and evaluate the verifier on rollout files (see the module docstring).

    Args:
        paths: Labelled rollout file(s).
        out_dir: Run folder (created).
        model_config: The model (default :func:`default_model_config` of the data).
        train_config: Hyper-parameters of the full model (default :class:`TrainConfig`, the paper's). The ablation
            model uses :meth:`TrainConfig.raw_bce` with the same epochs, batch size, seed and caps.
        robot_hash: ``Robot.model_hash()`` of the robot the data was recorded with (stored; checked on load).
        robot_kinematic_hash: Its ``Robot.kinematic_hash()`` (stored; what ``SafetyFilter`` compares with its
            checker's robot).
        action_space: JSON-able description of the action space (stored in the checkpoint).
        tasks: Task names (default: the data's, ordered by task id).
        use_image: Whether the default model reads the camera image (ignored with ``model_config``).
        calibration_method: ``"platt"`` (default: removes the 30%-batch prior shift), ``"temperature"``,
            ``"isotonic"`` or ``"identity"``.
        tau_criterion: The :func:`~safefilter.learned.calibrate.choose_tau_p` criterion.
        max_false_pass: Its validation false-pass cap.
        conformal_alpha: Level of the extra split-conformal row (None: skip it).
        test_frac: Minimum test share of the chunks (by episode).
        val_frac: Minimum validation share (by episode, from the rest).
        split_seed: Seed of the split.
        train_ablation: Also train the raw-score BCE model (row 1); without it row 1 is left out.
        lambda_rank_compare: When set, also train the full objective plus the ranking term with this λ_rank and
            report it as an extra row ("does the ranking term help").
        max_episodes: Use only the first this many episodes (quick runs).
        train_rows: ``"all"`` chunks, or ``"precheck"``: train and calibrate only on the chunks that pass the
            kinematic precheck (:attr:`~safefilter.learned.chunk_table.ChunkTable.passes_precheck`), the verifier's
            input when deployed. The test split is reported both ways.
        state_keys: Observations of the default model's state tokens (ignored with ``model_config``; default
            :class:`~safefilter.learned.batch.StateSpec`'s).
        progress: tqdm bars on stderr.
        log: Where the run's report lines go (default ``print``, i.e. stdout): the data summary, the split, each
            model's training time and final validation metrics, the calibration, τ_p, the checkpoint path and the
            two Markdown tables.

    Returns:
        The summary (also written to ``<out>/summary.json``); on DDP ranks other than 0, ``{"rank": r}`` right
        after training.
    """
    out = Path(out_dir)
    train_config = train_config or TrainConfig()
    started = time.perf_counter()
    state_keys = model_config.state_keys if model_config is not None else state_keys
    if model_config is not None:
        with_images = bool(model_config.backbone.get("use_image", False))
    else:
        with_images = use_image
    from safefilter.learned.batch import StateSpec

    table = ChunkTable.from_files(
        paths,
        state_spec=StateSpec(state_keys) if state_keys else None,
        with_images=with_images,
        progress=progress and _rank() == 0,
        max_episodes=max_episodes,
    )
    summary_data = table.summary()
    model_config = model_config or default_model_config(table, use_image=use_image)
    if train_rows not in ("all", "precheck"):
        raise InputError(f"train_rows: expected 'all' or 'precheck', got {train_rows!r}")
    split = split_by_episode(table, test_frac=test_frac, val_frac=val_frac, seed=split_seed)
    split_doc = {
        **split.to_dict(),
        "test_frac": test_frac,
        "val_frac": val_frac,
        "seed": split_seed,
        "train_rows": train_rows,
    }
    fit_split = split.restricted(table.passes_precheck) if train_rows == "precheck" else split
    rank = _rank()
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "split.json", split_doc, indent=None)
        log(
            f"data: {summary_data['chunks']} chunks, {summary_data['episodes']} episodes, negative share "
            f"{summary_data['negative_share']:.3f}, tasks {summary_data['tasks']}"
        )
        log(f"split by episode: train {split.train.size}, val {split.val.size}, test {split.test.size} chunks")
        if train_rows == "precheck":
            log(f"fitted on precheck-passing chunks: train {fit_split.train.size}, val {fit_split.val.size}")
    profiles = {rollout_profile(p) for p in table.sources}
    data_meta = {
        "files": [data_record(p) for p in table.sources],
        "max_episodes": max_episodes,
        # The base-policy pace of the data: the closed-loop evaluation runs the policy the verifier was trained on.
        "profile": profiles.pop() if len(profiles) == 1 else None,
    }
    common = {"split": split_doc, "data": data_meta}

    def fit(name: str, config: TrainConfig) -> Any:
        t0 = time.perf_counter()
        result = train(table, model_config, config, out / name, progress, fit_split.train, fit_split.val, meta=common)
        if result.rank == 0:
            last = result.history[-1] if result.history else {}
            log(
                f"{name}: {config.epochs} epochs in {time.perf_counter() - t0:.0f} s; last epoch "
                + ", ".join(
                    f"{k} {v:.4f}" for k, v in last.items() if k.startswith(("train_loss", "train_bce", "val_"))
                )
            )
        return result

    full = fit("train_full", train_config)
    raw = None
    if train_ablation:
        raw = fit("train_raw_bce", train_config.raw_bce_ablation())
    ranking_result = None
    if lambda_rank_compare is not None:
        rank_config = TrainConfig.from_dict({**train_config.to_dict(), "lambda_rank": float(lambda_rank_compare)})
        ranking_result = fit("train_ranking", rank_config)
    if rank != 0:
        return {"rank": rank}

    batch_size = train_config.eval_batch_size
    calibration, choice, p_val = _calibrate(
        full.model, table, fit_split.val, calibration_method, tau_criterion, max_false_pass, batch_size, progress
    )
    log(f"calibration ({calibration_method}): {json.dumps(json_safe(calibration.fit_info))}")
    log(f"tau_p = {choice.tau_p:.4f} ({choice.description})")
    conformal = None
    if conformal_alpha is not None:
        invalid_p = p_val[table.binary[fit_split.val] == 0]
        if invalid_p.size:
            conformal_choice = conformal_tau_p(invalid_p, conformal_alpha)
            conformal = {"alpha": conformal_alpha, **conformal_choice.to_dict()}
            log(
                f"conformal tau_p (alpha={conformal_alpha:g}, n_invalid={invalid_p.size}): {conformal_choice.tau_p:.4f}"
            )
    ranking = None
    if ranking_result is not None:
        rank_cal, rank_choice, _ = _calibrate(
            ranking_result.model,
            table,
            fit_split.val,
            calibration_method,
            tau_criterion,
            max_false_pass,
            batch_size,
            False,
        )
        ranking = (ranking_result.model, rank_cal, rank_choice.tau_p, float(lambda_rank_compare or 0.0))

    meta = json_safe(
        {
            "calibrated": True,
            "thresholds": {
                "tau_p": choice.tau_p,
                "tau_p_criterion": choice.criterion,
                "tau_A": train_config.tau_A,
                "tau_temp": train_config.tau_temp,
                "conformal_tau_p": None if conformal is None else conformal["tau_p"],
                "conformal_alpha": conformal_alpha,
            },
            "calibration": calibration.to_dict(),
            "tau_choice": choice.to_dict(),
            "conformal": conformal,
            "tasks": tasks if tasks is not None else [table.tasks[k] for k in sorted(table.tasks)],
            "action_space": action_space,
            "robot_hash": robot_hash,
            "robot_kinematic_hash": robot_kinematic_hash,
            "train_config": train_config.to_dict(),
            "history": full.history,
            "ablation_checkpoint": "../train_raw_bce" if raw is not None else None,
            **common,
        }
    )
    checkpoint = save_checkpoint(out / "verifier", full.model, model_config, meta)
    log(f"checkpoint: {checkpoint.parent}")

    document = _ablation(
        table,
        split,
        raw.model if raw is not None else None,
        full.model,
        calibration,
        choice.tau_p,
        conformal,
        ranking,
        batch_size,
        progress,
        out=out / "eval",
        tau_choice=choice.to_dict(),
    )
    log(document["markdown"])
    summary = json_safe(
        {
            "out_dir": str(out),
            "checkpoint": str(checkpoint.parent),
            "data": summary_data,
            "split": split.to_dict() | {"train_episodes": None, "val_episodes": None, "test_episodes": None},
            "tau_p": choice.tau_p,
            "calibration": calibration.to_dict(),
            "conformal": conformal,
            "rows": [
                {
                    "name": r["name"],
                    "all": r["all"],
                    "precheck_passed": r["precheck_passed"],
                    "trajectory": r["trajectory"],
                }
                for r in document["rows"]
            ],
            "seconds": time.perf_counter() - started,
        }
    )
    write_json(out / "summary.json", summary)
    return summary


def evaluate_run(
    run_dir: PathLike,
    paths: PathLike | Sequence[PathLike] | None = None,
    out_dir: PathLike | None = None,
    robot_hash: str | None = None,
    batch_size: int = 1024,
    progress: bool = True,
    log: Callable[[str], None] = print,
    tau_p: float | None = None,
) -> dict[str, Any]:
    """Recompute the ablation table of a finished :func:`run_training_pipeline` run on its test split.

    Args:
        run_dir: The run folder (holds ``verifier/`` and, for row 1, ``train_raw_bce/``).
        paths: The rollout file(s) (default: the ones recorded in the checkpoint).
        out_dir: Output folder (default ``<run_dir>/eval``).
        robot_hash: When given, the checkpoint must have been trained for this robot.
        batch_size: Chunks per forward pass.
        progress: tqdm bars.
        log: Receives the two Markdown tables (default ``print``).
        tau_p: The full method's threshold (default: the run's own), e.g. the deployed τ_p of a filter folder.

    Returns:
        The ablation JSON document (:func:`~safefilter.eval.ablation.ablation_table`).
    """
    run = Path(run_dir)
    full_model, meta = load_checkpoint(run / "verifier", robot_hash=robot_hash)
    if not meta.get("calibrated") or "split" not in meta:
        raise InputError(
            f"run_dir: {run / 'verifier'} is not a calibrated pipeline checkpoint (no split / calibration)"
        )
    data = meta.get("data", {})
    sources = training_files(meta, paths)
    table = ChunkTable.from_files(
        sources,
        state_spec=full_model.config.state_spec,
        with_images=bool(full_model.backbone.uses_image),
        progress=progress,
        max_episodes=data.get("max_episodes"),
    )
    split = _split_from_meta(table, meta["split"])
    raw_model = None
    if (run / "train_raw_bce" / "verifier.json").is_file():
        raw_model, _ = load_checkpoint(run / "train_raw_bce", robot_hash=None)
    calibration = Calibration.from_dict(meta["calibration"])
    conformal = meta.get("conformal")
    document = _ablation(
        table,
        split,
        raw_model,
        full_model,
        calibration,
        float(meta["thresholds"]["tau_p"]) if tau_p is None else check_probability(tau_p, "tau_p"),
        conformal if conformal and conformal.get("tau_p") is not None else None,
        None,
        batch_size,
        progress,
        out=Path(out_dir) if out_dir is not None else run / "eval",
        tau_choice=meta.get("tau_choice") if tau_p is None else {"criterion": "given (--tau-p)", "tau_p": tau_p},
    )
    log(document["markdown"])
    return document
