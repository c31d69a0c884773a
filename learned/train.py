r"""Training of the learned verifier: seeded, single process by default, DDP (gloo, CPU) under torchrun.

Objective (``loss="full"``, the paper's):

.. math::

    \mathcal{L} = \mathcal{L}_\text{focal} + \lambda_\text{soft} \mathcal{L}_\text{soft}
        + \lambda_\text{reg} \mathcal{L}_\text{reg} \; \left(+ \lambda_\text{rank} \mathcal{L}_\text{rank}\right)

on batches that each hold exactly 30% negatives (:class:`~safefilter.learned.sampler.BalancedBatchSampler`).
The optional ranking term (λ_rank > 0) is computed on extra rows appended to each batch: ``rank_groups_per_batch``
whole candidate groups (the executed chunk and the counterfactual candidates of one context x_t), drawn by
:class:`~safefilter.learned.sampler.GroupBatchSampler`. The classification terms use only the balanced rows, so
the 30% share stays exact; one forward pass covers both parts (DDP needs one forward per backward).

``loss="bce"`` with ``sampling="natural"`` is the "raw score" ablation: plain binary cross-entropy of the logit on
the natural (unbalanced) stream, nothing else (:meth:`TrainConfig.raw_bce`).

Reproducibility: the model weights come from ``build_model(config, seed)``, the batches from
``numpy.random.default_rng([seed, epoch])`` and dropout from ``torch.manual_seed(seed + rank)``; the same seed,
data, thread count and world size give bit-identical weights on the CPU.

DDP: when ``WORLD_SIZE > 1`` (torchrun sets RANK / WORLD_SIZE / MASTER_ADDR / MASTER_PORT), :func:`train` joins a
gloo process group, wraps the model in ``DistributedDataParallel`` and gives each rank every world_size-th batch
(see :mod:`safefilter.learned.sampler`); the effective batch is world_size × ``batch_size`` (the paper: 8 GPUs ×
512). Rank 0 alone evaluates, logs and writes files.

Outputs in ``out_dir`` (rank 0): ``metrics.jsonl`` (one JSON object per epoch, rewritten atomically after each
epoch) and an uncalibrated checkpoint (:func:`~safefilter.learned.checkpoint.save_checkpoint`, meta
``{"calibrated": false, "train_config": ..., "history": ...}``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from tqdm import tqdm

from safefilter.core import InputError, check_int, check_probability, check_real
from safefilter.io import write_text
from safefilter.learned.checkpoint import save_checkpoint
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.evaluate import predict
from safefilter.learned.losses import ranking_loss, total_loss
from safefilter.learned.metrics import roc_auc, verification_metrics
from safefilter.learned.model import VerifierConfig, VerifierModel, build_model
from safefilter.learned.sampler import BalancedBatchSampler, GroupBatchSampler, UniformBatchSampler

__all__ = ["TrainConfig", "TrainResult", "train", "weights_digest"]

LOSSES = ("full", "bce")
#: The fields an ablation run shares with the run it ablates.
_OPTIMISATION_FIELDS = (
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "seed",
    "num_threads",
    "max_batches_per_epoch",
    "grad_clip",
)
SAMPLINGS = ("balanced", "natural")


@dataclass
class TrainConfig:
    """Training hyper-parameters (defaults: the paper's table; batch 512 is its per-GPU batch).

    Attributes:
        epochs: Passes over the training positives (10).
        batch_size: Chunks per batch and per process (512).
        lr: AdamW learning rate (3e-4).
        weight_decay: AdamW weight decay (0.01).
        loss: ``"full"`` (focal + soft + reg [+ rank]) or ``"bce"`` (plain BCE, the raw-score ablation).
        sampling: ``"balanced"`` (exactly ``negative_share`` negatives per batch) or ``"natural"`` (uniform).
        negative_share: Negatives per balanced batch (0.3).
        lambda_soft: λ_soft (0.2).
        lambda_reg: λ_reg (0.05).
        lambda_rank: λ_rank of the optional candidate ranking term (0: off, as in the paper).
        rank_on: What the ranking term orders: ``"logit"`` (the pass score) or ``"a_hat"``.
        rank_groups_per_batch: Candidate groups appended to each batch when λ_rank > 0.
        focal_alpha: α_focal (0.25, the weight of the valid class).
        focal_gamma: γ_focal (2).
        tau_A: τ_A of the soft target (-0.21).
        tau_temp: τ_temp of the soft target (0.25).
        grad_clip: Max global gradient norm (None: no clipping). Not in the paper; it keeps the from-scratch
            transformer stable at lr 3e-4.
        seed: Seed of weights, batches and dropout.
        num_threads: ``torch.set_num_threads`` per process (None: leave torch's default).
        max_batches_per_epoch: Cap on global batches per epoch (quick runs, timing); None = full epochs.
        eval_batch_size: Batch size of the per-epoch validation pass.
        max_val_chunks: Validate on at most this many validation chunks per epoch (a fixed seeded subset).
    """

    epochs: int = 10
    batch_size: int = 512
    lr: float = 3e-4
    weight_decay: float = 0.01
    loss: str = "full"
    sampling: str = "balanced"
    negative_share: float = 0.3
    lambda_soft: float = 0.2
    lambda_reg: float = 0.05
    lambda_rank: float = 0.0
    rank_on: str = "logit"
    rank_groups_per_batch: int = 16
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    tau_A: float = -0.21
    tau_temp: float = 0.25
    grad_clip: float | None = 1.0
    seed: int = 0
    num_threads: int | None = None
    max_batches_per_epoch: int | None = None
    eval_batch_size: int = 1024
    max_val_chunks: int | None = 20000

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise InputError(f"TrainConfig.loss: expected one of {list(LOSSES)}, got {self.loss!r}")
        if self.sampling not in SAMPLINGS:
            raise InputError(f"TrainConfig.sampling: expected one of {list(SAMPLINGS)}, got {self.sampling!r}")
        if self.rank_on not in ("logit", "a_hat"):
            raise InputError(f"TrainConfig.rank_on: expected 'logit' or 'a_hat', got {self.rank_on!r}")
        for name in ("epochs", "batch_size", "rank_groups_per_batch", "eval_batch_size"):
            check_int(getattr(self, name), f"TrainConfig.{name}", minimum=1)
        for name in ("lr", "weight_decay", "lambda_soft", "lambda_reg", "lambda_rank", "focal_gamma"):
            check_real(getattr(self, name), f"TrainConfig.{name}", minimum=0.0)
        check_probability(self.negative_share, "TrainConfig.negative_share")
        if self.loss == "bce" and self.lambda_rank > 0:
            raise InputError("TrainConfig.lambda_rank: the ranking term belongs to loss='full'")

    @classmethod
    def raw_bce(cls, **overrides: Any) -> TrainConfig:
        """The raw-score ablation: plain BCE on the natural class mix (no focal, soft, reg or balancing)."""
        return cls(**{"loss": "bce", "sampling": "natural", **overrides})

    def raw_bce_ablation(self) -> TrainConfig:
        """:meth:`raw_bce` with this run's optimisation settings (epochs, batches, optimiser, seed, threads)."""
        return TrainConfig.raw_bce(**{name: getattr(self, name) for name in _OPTIMISATION_FIELDS})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise InputError(f"TrainConfig: unknown fields {sorted(unknown)}")
        return cls(**data)


@dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        model: The trained model (unwrapped from DDP), in eval mode.
        history: One dict per epoch (the lines of ``metrics.jsonl``).
        out_dir: Where the log and the uncalibrated checkpoint were written.
        rank: This process's DDP rank (0 in a single process).
        world_size: Number of processes.
        weights_sha256: Digest of the final weights (equal on every rank).
    """

    model: VerifierModel
    history: list[dict[str, Any]] = field(default_factory=list)
    out_dir: Path | None = None
    rank: int = 0
    world_size: int = 1
    weights_sha256: str = ""


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 over the state dict (names, shapes and bytes), to compare runs and ranks."""
    digest = hashlib.sha256()
    for name, value in sorted(model.state_dict().items()):
        digest.update(name.encode())
        tensor = value.detach().cpu().contiguous()
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


def _distributed() -> tuple[int, int]:
    """(rank, world_size); joins a gloo group when torchrun launched several processes."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group(backend="gloo")
    return dist.get_rank(), dist.get_world_size()


def _normalization(model: VerifierModel, table: ChunkTable, rows: np.ndarray) -> None:
    """Standardize states and actions with the training split's statistics (saved in the model's buffers)."""
    contexts = np.unique(table.context[rows])
    states = table.context_states[contexts].astype(np.float64)
    mean, std = states.mean(0), states.std(0)
    if table.precheck_features is not None:  # a piece per chunk, so its statistics are over the chunk rows
        features = table.precheck_features[rows].astype(np.float64)
        mean, std = np.concatenate([mean, features.mean(0)]), np.concatenate([std, features.std(0)])
    actions = table.chunks[rows].reshape(-1, table.action_dim).astype(np.float64)
    model.set_input_normalization(mean, std, actions.mean(0), actions.std(0))


def _losses(
    config: TrainConfig,
    logit: torch.Tensor,
    a_hat: torch.Tensor,
    y: torch.Tensor,
    a_tilde: torch.Tensor,
    n_main: int,
    groups: torch.Tensor | None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of one step: classification terms on the first ``n_main`` rows, ranking on the rest."""
    main = slice(0, n_main)
    if config.loss == "bce":
        bce = F.binary_cross_entropy_with_logits(logit[main], y[main])
        # 0 * Â keeps the regression branch in the graph: DDP expects a gradient for every trainable parameter.
        return bce + 0.0 * a_hat.sum(), {"bce": float(bce.detach())}
    loss, parts = total_loss(
        logit[main],
        a_hat[main],
        y[main],
        a_tilde[main],
        lambda_soft=config.lambda_soft,
        lambda_reg=config.lambda_reg,
        alpha=config.focal_alpha,
        gamma=config.focal_gamma,
        tau_A=config.tau_A,
        tau_temp=config.tau_temp,
    )
    logged = {name: float(value) for name, value in parts.items()}
    if groups is not None:
        rest = slice(n_main, None)
        scores = logit if config.rank_on == "logit" else a_hat
        rank = ranking_loss(scores[rest], a_tilde[rest], groups)
        loss = loss + config.lambda_rank * rank
        logged["rank"] = float(rank.detach())
    logged["loss"] = float(loss.detach())
    return loss, logged


def _validate(
    model: VerifierModel, table: ChunkTable, rows: np.ndarray, config: TrainConfig, uses_image: bool
) -> dict[str, float]:
    logits, a_hat = predict(model, table, rows, batch_size=config.eval_batch_size, with_images=uses_image)
    valid = table.binary[rows] == 1
    z = np.clip(logits, -50, 50)
    nll = float(np.mean(np.logaddexp(0.0, np.where(valid, -z, z))))
    at_half = verification_metrics(valid, logits >= 0.0)  # σ(ℓ) >= 0.5
    return {
        "val_chunks": int(rows.size),
        "val_nll": nll,
        "val_auc": roc_auc(logits, valid),  # 1 = every valid chunk scores above every invalid one
        "val_f1_at_0.5": at_half["f1_invalid"],
        "val_false_pass_at_0.5": at_half["false_pass_rate"],
        "val_false_reject_at_0.5": at_half["false_reject_rate"],
        "val_adv_mse": float(np.mean((a_hat - table.advantage_tilde[rows]) ** 2)),
    }


def _json_line(record: dict[str, Any]) -> str:
    # NaN is not JSON: undefined metrics become null.
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()}
    return json.dumps(clean, sort_keys=False)


def train(
    table_or_paths: ChunkTable | str | os.PathLike | list[str | os.PathLike],
    model_config: VerifierConfig,
    train_config: TrainConfig,
    out_dir: str | os.PathLike,
    progress: bool = True,
    rows: np.ndarray | None = None,
    val_rows: np.ndarray | None = None,
    meta: dict[str, Any] | None = None,
) -> TrainResult:
    """Train a verifier from scratch.

    Args:
        table_or_paths: A loaded :class:`ChunkTable`, or rollout file path(s) to load (images only when the
            backbone reads them).
        model_config: The model to build (``build_model(model_config, train_config.seed)``).
        train_config: Hyper-parameters.
        out_dir: Folder for ``metrics.jsonl`` and the uncalibrated checkpoint.
        progress: tqdm bars (rank 0 only, on stderr).
        rows: Training chunk rows of the table (default: all).
        val_rows: Validation rows for the per-epoch log (default: none).
        meta: Extra entries for the checkpoint's meta (e.g. the split).

    Returns:
        The :class:`TrainResult`. Prints nothing besides the progress bars.

    Raises:
        InputError: On a bad configuration or a table that does not fit the model.
        FloatingPointError: On a non-finite loss (training stops: a diverged model is never saved).
    """
    if not isinstance(train_config, TrainConfig):
        raise InputError(f"train_config: expected a TrainConfig, got {type(train_config).__name__}")
    rank, world = _distributed()
    if train_config.num_threads is not None:
        torch.set_num_threads(train_config.num_threads)
    model = build_model(model_config, seed=train_config.seed)
    uses_image = bool(model.backbone.uses_image)
    if isinstance(table_or_paths, ChunkTable):
        table = table_or_paths
    else:
        table = ChunkTable.from_files(
            table_or_paths,
            state_spec=model_config.state_spec,
            with_images=uses_image,
            progress=progress and rank == 0,
        )
    if (table.chunk_len, table.action_dim, table.state_dim) != (
        model_config.chunk_len,
        model_config.action_dim,
        model_config.state_dim,
    ):
        raise InputError(
            f"table: chunks ({table.chunk_len}, {table.action_dim}) and state dim {table.state_dim} do not fit the "
            f"model's ({model_config.chunk_len}, {model_config.action_dim}) and {model_config.state_dim}"
        )
    if tuple(table.state_keys) != tuple(model_config.state_keys):
        raise InputError(f"table: state keys {table.state_keys} differ from the model's {model_config.state_keys}")
    rows = np.arange(len(table)) if rows is None else np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        raise InputError("rows: expected at least one training chunk")
    out = Path(out_dir)

    _normalization(model, table, rows)
    torch.manual_seed(train_config.seed + rank)  # dropout
    wrapped: torch.nn.Module = model
    if world > 1:
        wrapped = torch.nn.parallel.DistributedDataParallel(model)
    parameters = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(parameters, lr=train_config.lr, weight_decay=train_config.weight_decay)

    labels = table.binary[rows]
    shard = {"seed": train_config.seed, "rank": rank, "world_size": world}
    if train_config.sampling == "balanced":
        sampler: Any = BalancedBatchSampler(
            labels,
            train_config.batch_size,
            train_config.negative_share,
            batches_per_epoch=train_config.max_batches_per_epoch,
            **shard,
        )
    else:
        sampler = UniformBatchSampler(
            rows.size, train_config.batch_size, batches_per_epoch=train_config.max_batches_per_epoch, **shard
        )
    group_sampler = None
    if train_config.lambda_rank > 0:
        group_sampler = GroupBatchSampler(
            table.context[rows],
            train_config.rank_groups_per_batch,
            num_batches=sampler.global_batches(),
            **shard,
        )

    val_subset = None
    if val_rows is not None and len(val_rows):
        val_subset = np.asarray(val_rows, dtype=np.int64)
        cap = train_config.max_val_chunks
        if cap is not None and val_subset.size > cap:
            pick = np.random.default_rng(train_config.seed).choice(val_subset.size, size=cap, replace=False)
            val_subset = np.sort(val_subset[pick])

    history: list[dict[str, Any]] = []
    log_path = out / "metrics.jsonl"
    for epoch in range(train_config.epochs):
        sampler.set_epoch(epoch)
        groups_iter = None
        if group_sampler is not None:
            group_sampler.set_epoch(epoch)
            groups_iter = iter(group_sampler)
        wrapped.train()
        started = time.perf_counter()
        sums: dict[str, float] = {}
        steps = 0
        bar = tqdm(
            sampler,
            desc=f"epoch {epoch + 1}/{train_config.epochs}",
            unit="batch",
            disable=not (progress and rank == 0),
            leave=False,
        )
        for positions in bar:
            batch_rows = rows[positions]
            n_main = batch_rows.size
            groups = None
            if groups_iter is not None:
                group_rows = rows[next(groups_iter)]
                groups = torch.from_numpy(table.context[group_rows])
                batch_rows = np.concatenate([batch_rows, group_rows])
            batch = table.batch(batch_rows, with_images=uses_image)
            y = torch.from_numpy(table.binary[batch_rows].astype(np.float32))
            a_tilde = torch.from_numpy(table.advantage_tilde[batch_rows].astype(np.float32))
            logit, a_hat = wrapped(batch)
            loss, parts = _losses(train_config, logit, a_hat, y, a_tilde, n_main, groups)
            if not math.isfinite(parts.get("loss", parts.get("bce", float("nan")))):
                raise FloatingPointError(f"training diverged: non-finite loss at epoch {epoch + 1}, step {steps + 1}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if train_config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(parameters, train_config.grad_clip)
            optimizer.step()
            steps += 1
            for name, value in parts.items():
                sums[name] = sums.get(name, 0.0) + value
            bar.set_postfix(loss=f"{parts.get('loss', parts.get('bce')):.4f}")
        bar.close()
        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "steps": steps,
            "seconds": time.perf_counter() - started,
            "lr": train_config.lr,
            **{f"train_{name}": value / max(steps, 1) for name, value in sums.items()},
        }
        if rank == 0:
            if val_subset is not None:
                record.update(_validate(model, table, val_subset, train_config, uses_image))
            history.append(record)
            write_text(log_path, "".join(_json_line(r) + "\n" for r in history))
        if world > 1:
            dist.barrier()
    model.eval()
    digest = weights_digest(model)
    if rank == 0:
        save_checkpoint(
            out,
            model,
            model_config,
            {
                "calibrated": False,
                "train_config": train_config.to_dict(),
                "world_size": world,
                "history": json.loads("[" + ",".join(_json_line(r) for r in history) + "]"),
                **(meta or {}),
            },
        )
    return TrainResult(model=model, history=history, out_dir=out, rank=rank, world_size=world, weights_sha256=digest)
