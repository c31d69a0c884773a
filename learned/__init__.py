"""safefilter.learned: the learned dual-branch verifier (backbones, pooling, head, losses, training, calibration).

``HFBackbone`` is imported lazily so that this package never imports ``transformers`` unless it is used.
"""

from __future__ import annotations

from typing import Any

from safefilter.learned.backbones import (
    Backbone,
    EmbeddedBackbone,
    HiddenStatesBackbone,
    backbone_kinds,
    build_backbone,
    register_backbone,
)
from safefilter.learned.batch import MODALITIES, ContextBatch, StateSpec
from safefilter.learned.calibrate import (
    Calibration,
    calibration_from_dict,
    choose_tau_p,
    conformal_tau_p,
    fit_calibration,
)
from safefilter.learned.checkpoint import VERIFIER_FORMAT, load_checkpoint, read_checkpoint_json, save_checkpoint
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.head import DualBranchHead
from safefilter.learned.losses import (
    focal_loss,
    focal_loss_with_logits,
    ranking_loss,
    regression_loss,
    soft_target,
    soft_threshold_loss,
    soft_threshold_loss_with_logits,
    total_loss,
)
from safefilter.learned.metrics import verification_metrics
from safefilter.learned.model import VerifierConfig, VerifierModel, build_model
from safefilter.learned.pooling import modality_pool
from safefilter.learned.sampler import BalancedBatchSampler
from safefilter.learned.split import split_by_episode
from safefilter.learned.train import TrainConfig, train
from safefilter.learned.verifier import CalibrationLike, LearnedVerifier

__all__ = [
    "MODALITIES",
    "VERIFIER_FORMAT",
    "Backbone",
    "BalancedBatchSampler",
    "Calibration",
    "CalibrationLike",
    "ChunkTable",
    "ContextBatch",
    "DualBranchHead",
    "EmbeddedBackbone",
    "HFBackbone",
    "HiddenStatesBackbone",
    "LearnedVerifier",
    "StateSpec",
    "TrainConfig",
    "VerifierConfig",
    "VerifierModel",
    "backbone_kinds",
    "build_backbone",
    "build_model",
    "calibration_from_dict",
    "choose_tau_p",
    "conformal_tau_p",
    "fit_calibration",
    "focal_loss",
    "focal_loss_with_logits",
    "load_checkpoint",
    "modality_pool",
    "ranking_loss",
    "read_checkpoint_json",
    "register_backbone",
    "regression_loss",
    "save_checkpoint",
    "soft_target",
    "soft_threshold_loss",
    "soft_threshold_loss_with_logits",
    "split_by_episode",
    "total_loss",
    "train",
    "verification_metrics",
]


def __getattr__(name: str) -> Any:
    if name == "HFBackbone":
        from safefilter.learned.backbones.hf import HFBackbone

        return HFBackbone
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
