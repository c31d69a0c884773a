"""The verifier network: backbone -> modality-aware pooling -> dual-branch head, and its JSON-able configuration."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from safefilter.core import InputError
from safefilter.learned.backbones.base import Backbone, build_backbone
from safefilter.learned.batch import MODALITIES, ContextBatch, StateSpec
from safefilter.learned.head import DualBranchHead
from safefilter.learned.pooling import modality_pool


@dataclass
class VerifierConfig:
    """Everything needed to rebuild a :class:`VerifierModel` (stored in checkpoints as JSON).

    Attributes:
        backbone: The backbone's :meth:`Backbone.config` dict (``kind`` plus its constructor arguments).
        state_dim: S, the length of the state vector built by ``state_keys``.
        state_keys: The :class:`StateSpec` keys, in order.
        chunk_len: K, actions per chunk.
        action_dim: A, the action dimension.
        head_hidden: Hidden width of each head branch.
        dropout: Head dropout (the paper's 0.1).
        head_input_norm: LayerNorm on z before the head.
        trainable_backbone: Whether the backbone takes gradients. True for the embedded default, which is trained
            from scratch; the paper freezes its pretrained WorldVLA backbone, so set False over a pretrained model.
        pool_eps: ε of the modality pooling (the paper's 1e-4).
    """

    backbone: dict[str, Any]
    state_dim: int
    state_keys: tuple[str, ...] = StateSpec().keys
    chunk_len: int = 5
    action_dim: int = 7
    head_hidden: int = 256
    dropout: float = 0.1
    head_input_norm: bool = True
    trainable_backbone: bool = True
    pool_eps: float = 1e-4

    def __post_init__(self) -> None:
        if not isinstance(self.backbone, dict) or not isinstance(self.backbone.get("kind"), str):
            raise InputError(
                f"VerifierConfig.backbone: expected a backbone config dict with 'kind', got {self.backbone!r}"
            )
        self.state_keys = tuple(self.state_keys)
        for name in ("state_dim", "chunk_len", "action_dim"):
            value = getattr(self, name)
            if name in self.backbone and self.backbone[name] != value:
                raise InputError(
                    f"VerifierConfig.{name} = {value} disagrees with the backbone's {name} = {self.backbone[name]}"
                )

    @classmethod
    def embedded(
        cls,
        state_dim: int,
        state_keys: tuple[str, ...] = StateSpec().keys,
        state_groups: tuple[int, ...] | None = None,
        chunk_len: int = 5,
        action_dim: int = 7,
        dropout: float = 0.1,
        head_hidden: int = 256,
        trainable_backbone: bool = True,
        **backbone_arguments: Any,
    ) -> VerifierConfig:
        """The default verifier: an :class:`EmbeddedBackbone` (its defaults unless overridden) and the head.

        ``state_groups`` (one state token per group) is naturally :meth:`StateSpec.sizes_from_obs` of the data.
        """
        from safefilter.learned.backbones.embedded import EmbeddedBackbone

        # A throw-away instance validates the arguments and fills in the defaults; fork_rng keeps its random
        # initialization from consuming the caller's global RNG.
        with torch.random.fork_rng(devices=[]):
            backbone = EmbeddedBackbone(
                state_dim=state_dim,
                action_dim=action_dim,
                chunk_len=chunk_len,
                state_groups=state_groups,
                dropout=dropout,
                **backbone_arguments,
            )
        return cls(
            backbone=backbone.config(),
            state_dim=state_dim,
            state_keys=tuple(state_keys),
            chunk_len=chunk_len,
            action_dim=action_dim,
            head_hidden=head_hidden,
            dropout=dropout,
            trainable_backbone=trainable_backbone,
        )

    @property
    def state_spec(self) -> StateSpec:
        return StateSpec(self.state_keys)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists)."""
        data = dataclasses.asdict(self)
        data["state_keys"] = list(self.state_keys)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VerifierConfig:
        """Inverse of :meth:`to_dict`.

        Raises:
            InputError: on unknown or missing fields.
        """
        if not isinstance(data, dict):
            raise InputError(f"VerifierConfig: expected a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise InputError(f"VerifierConfig: unknown fields {sorted(unknown)}")
        try:
            return cls(**data)
        except TypeError as error:
            raise InputError(f"VerifierConfig: {error}") from None


class VerifierModel(nn.Module):
    """Backbone + :func:`modality_pool` + :class:`DualBranchHead`.

    The model also holds the input normalization of the raw state vector and the actions (buffers saved with the
    weights): the backbone sees ``(s − mean_s) / std_s`` and ``(a − mean_a) / std_a``. They are the identity until
    :meth:`set_input_normalization` is called with training-split statistics.

    Args:
        config: The configuration.
        backbone: A ready backbone; default :func:`build_backbone` of ``config.backbone``.
        **backbone_runtime: Objects the backbone config cannot carry (passed to :func:`build_backbone`).
    """

    def __init__(self, config: VerifierConfig, backbone: Backbone | None = None, **backbone_runtime: Any) -> None:
        super().__init__()
        self.config = config
        self.backbone = backbone if backbone is not None else build_backbone(config.backbone, **backbone_runtime)
        self.head = DualBranchHead(
            len(MODALITIES) * self.backbone.hidden_dim,
            hidden_dim=config.head_hidden,
            dropout=config.dropout,
            input_norm=config.head_input_norm,
        )
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))
        self.register_buffer("action_mean", torch.zeros(config.action_dim))
        self.register_buffer("action_std", torch.ones(config.action_dim))
        if not config.trainable_backbone:
            self.backbone.freeze()

    def set_input_normalization(
        self,
        state_mean: np.ndarray,
        state_std: np.ndarray,
        action_mean: np.ndarray,
        action_std: np.ndarray,
        min_std: float = 1e-6,
    ) -> None:
        """Set the input standardization (e.g. from the training split); stds below ``min_std`` become 1.

        Constant inputs (std ~ 0, e.g. an unused goal) would otherwise be blown up by the division.

        Raises:
            InputError: on wrong shapes or non-finite values.
        """
        for name, value, size in (
            ("state_mean", state_mean, self.config.state_dim),
            ("state_std", state_std, self.config.state_dim),
            ("action_mean", action_mean, self.config.action_dim),
            ("action_std", action_std, self.config.action_dim),
        ):
            array = np.asarray(value, dtype=np.float64)
            if array.shape != (size,) or not np.all(np.isfinite(array)):
                raise InputError(f"{name}: expected ({size},) finite values, got shape {array.shape}")
            if name.endswith("std"):
                array = np.where(array < min_std, 1.0, array)
            getattr(self, name).copy_(torch.from_numpy(array).to(torch.float32))

    def forward(self, batch: ContextBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """batch -> (logit (B,), a_hat (B,)); the safety confidence is p = sigmoid(logit).

        Raises:
            InputError: on inputs that do not match the configuration.
        """
        batch.validate(
            chunk_len=self.config.chunk_len, action_dim=self.config.action_dim, state_dim=self.config.state_dim
        )
        device = self.state_mean.device
        normalized = dataclasses.replace(
            batch,
            states=(batch.states.to(device=device, dtype=torch.float32) - self.state_mean) / self.state_std,
            chunks=(batch.chunks.to(device=device, dtype=torch.float32) - self.action_mean) / self.action_std,
        )
        hidden, masks = self.backbone(normalized)
        z = modality_pool(hidden, masks, eps=self.config.pool_eps)
        return self.head(z)


def build_model(config: VerifierConfig, seed: int = 0, **backbone_runtime: Any) -> VerifierModel:
    """A freshly initialized model; the same seed gives the same weights, and the global RNG is left untouched."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return VerifierModel(config, **backbone_runtime)
