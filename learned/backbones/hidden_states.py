"""The hidden-states adapter: the caller's own VLA computes H and the modality masks (how the paper uses WorldVLA)."""

from __future__ import annotations

from typing import Any

import torch

from safefilter.core import InputError, check_int
from safefilter.learned.backbones.base import Backbone
from safefilter.learned.batch import MODALITIES, ContextBatch


class HiddenStatesBackbone(Backbone):
    """Pass ``batch.hidden_states`` (B, T, D) and ``batch.masks`` through after checking them.

    It has no parameters: only the head is trained on top (the paper's frozen-backbone setting).

    Args:
        hidden_dim: D, the width of the hidden states the caller's model produces.
    """

    kind = "hidden_states"
    uses_hidden_states = True

    def __init__(self, hidden_dim: int) -> None:
        super().__init__()
        self.hidden_dim = check_int(hidden_dim, "HiddenStatesBackbone.hidden_dim", minimum=1)

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "hidden_dim": self.hidden_dim}

    @classmethod
    def from_config(cls, config: dict[str, Any], **runtime: Any) -> HiddenStatesBackbone:
        return cls(hidden_dim=config["hidden_dim"], **runtime)

    def forward(self, batch: ContextBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Return the batch's own hidden states and masks.

        Raises:
            InputError: when they are missing, of the wrong shape or width, non-finite, or masks use unknown
                modality names or values outside [0, 1].
        """
        hidden = batch.hidden_states
        if not isinstance(hidden, torch.Tensor) or hidden.ndim != 3:
            shape = tuple(hidden.shape) if isinstance(hidden, torch.Tensor) else type(hidden).__name__
            raise InputError(f"batch.hidden_states: expected a (B, T, {self.hidden_dim}) tensor, got {shape}")
        batch_size, length, width = hidden.shape
        if width != self.hidden_dim:
            raise InputError(f"batch.hidden_states: expected width D = {self.hidden_dim}, got {width}")
        if batch.chunks is not None and isinstance(batch.chunks, torch.Tensor) and batch.chunks.shape[0] != batch_size:
            raise InputError(f"batch.hidden_states: {batch_size} rows but {batch.chunks.shape[0]} chunks")
        if not torch.isfinite(hidden).all():
            raise InputError("batch.hidden_states: expected finite values, got NaN or inf")
        if not isinstance(batch.masks, dict) or not batch.masks:
            raise InputError(f"batch.masks: expected a dict of modality masks with keys among {MODALITIES}")
        masks = {}
        for name, mask in batch.masks.items():
            if name not in MODALITIES:
                raise InputError(f"batch.masks: unknown modality {name!r}, expected keys among {MODALITIES}")
            if not isinstance(mask, torch.Tensor) or tuple(mask.shape) != (batch_size, length):
                shape = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
                raise InputError(f"batch.masks[{name!r}]: expected shape {(batch_size, length)}, got {shape}")
            mask = mask.to(hidden.dtype)
            if not (torch.isfinite(mask).all() and (mask >= 0).all() and (mask <= 1).all()):
                raise InputError(f"batch.masks[{name!r}]: expected values in [0, 1]")
            masks[name] = mask
        return hidden, masks
