"""Modality-aware masked mean pooling of backbone hidden states (the paper's "Modality-Aware Feature Pooling")."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from safefilter.core import InputError
from safefilter.learned.batch import MODALITIES


def modality_pool(H: torch.Tensor, masks: Mapping[str, torch.Tensor], eps: float = 1e-4) -> torch.Tensor:
    """Pool the tokens of each modality separately and concatenate the four summaries.

    For each modality m in (text, image, state, action):

    .. math::

        z_m = \\frac{\\sum_j M_m^j H^j}{\\sum_j M_m^j + \\epsilon}, \\qquad
        z = [z_\\text{text}; z_\\text{image}; z_\\text{state}; z_\\text{action}]

    A missing modality (key absent, or a mask that is zero everywhere) gives the zero vector, as in the paper.

    Args:
        H: Hidden states (B, T, D), or (T, D) for one context.
        masks: Modality name -> mask (B, T) (or (T,) with an unbatched H), values in [0, 1] (bool accepted).
            Keys must be among ``MODALITIES``.
        eps: The stabilizer ε of the denominator (the paper's 1e-4).

    Returns:
        z of shape (B, 4 D), or (4 D,) for an unbatched H.

    Raises:
        InputError: on an unknown modality name, a mask whose shape does not match H, or eps <= 0.
    """
    if not isinstance(H, torch.Tensor) or H.ndim not in (2, 3):
        raise InputError(f"H: expected a (B, T, D) or (T, D) tensor, got {getattr(H, 'shape', type(H).__name__)}")
    if not eps > 0:
        raise InputError(f"eps: expected > 0, got {eps}")
    if not isinstance(masks, Mapping):
        raise InputError(f"masks: expected a mapping modality -> (B, T) mask, got {type(masks).__name__}")
    unknown = set(masks) - set(MODALITIES)
    if unknown:
        raise InputError(f"masks: unknown modality {sorted(unknown)}, expected keys among {MODALITIES}")
    unbatched = H.ndim == 2
    hidden = H[None] if unbatched else H
    batch_size, length, width = hidden.shape
    present = [name for name in MODALITIES if masks.get(name) is not None]
    weights = []
    for name in present:
        mask = masks[name]
        if not isinstance(mask, torch.Tensor):
            raise InputError(f"masks[{name!r}]: expected a tensor, got {type(mask).__name__}")
        expected = (length,) if unbatched else (batch_size, length)
        if tuple(mask.shape) != expected:
            raise InputError(f"masks[{name!r}]: expected shape {expected} to match H, got {tuple(mask.shape)}")
        mask = mask[None] if unbatched else mask
        weights.append(mask.to(hidden.dtype))
    pooled = hidden.new_zeros(batch_size, len(MODALITIES), width)
    if weights:
        stacked = torch.stack(weights, dim=1)  # (B, M, T)
        # (B, M, T) @ (B, T, D) -> (B, M, D); an all-zero mask gives 0 / eps = 0, the paper's zero vector.
        sums = torch.bmm(stacked, hidden) / (stacked.sum(dim=2, keepdim=True) + eps)
        if len(present) == len(MODALITIES):
            pooled = sums
        else:
            pooled[:, [MODALITIES.index(name) for name in present]] = sums
    z = pooled.reshape(batch_size, len(MODALITIES) * width)
    return z[0] if unbatched else z
