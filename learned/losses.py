"""Training objective of the verifier: Focal classification, soft-threshold calibration, advantage regression.

Label convention (the paper's and the rollout files'): y = 1 means the chunk is valid (passes), y = 0 invalid.
p is the predicted probability of *valid*. The rare class is y = 0, and the paper's α_focal = 0.25 weights the
y = 1 term, so invalid chunks get weight 1 − α = 0.75.

Each loss takes probabilities p; the ``*_with_logits`` variants take the logit x (p = σ(x)) and compute the
logarithms with ``logsigmoid``, which stays finite where σ(x) rounds to 0 or 1. Training should use those.
Every loss is a mean over the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from safefilter.core import InputError

# Probabilities are clamped to [P_MIN, 1 − P_MIN] before a log in the probability variants.
P_MIN = 1e-7


def _check_pair(a: torch.Tensor, b: torch.Tensor, names: tuple[str, str]) -> None:
    # A (B,) vs (B, 1) mismatch would silently broadcast to (B, B): refuse it.
    if not isinstance(a, torch.Tensor) or not isinstance(b, torch.Tensor):
        raise InputError(f"{names[0]}, {names[1]}: expected tensors")
    if a.shape != b.shape or a.ndim != 1:
        raise InputError(
            f"{names[0]}, {names[1]}: expected equal (B,) shapes, got {tuple(a.shape)} and {tuple(b.shape)}"
        )


def focal_loss(p: torch.Tensor, y: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Focal loss of the pass probability (the paper's L_cls), mean over the batch.

    .. math::

        \\mathcal{L}_\\text{cls} = -y\\,\\alpha (1 - p)^\\gamma \\log p - (1 - y)(1 - \\alpha)\\, p^\\gamma \\log(1 - p)

    Args:
        p: (B,) pass probabilities in [0, 1] (clamped to [1e-7, 1 − 1e-7] inside the logs).
        y: (B,) labels, 1 = valid, 0 = invalid (floats in [0, 1] are accepted).
        alpha: α_focal, the weight of the valid class (0.25: invalid chunks weigh 0.75).
        gamma: The focusing exponent γ (the paper's β_focal = 2).
    """
    _check_pair(p, y, ("p", "y"))
    y = y.to(p.dtype)
    clamped = p.clamp(P_MIN, 1.0 - P_MIN)
    valid_term = y * alpha * (1.0 - p) ** gamma * torch.log(clamped)
    invalid_term = (1.0 - y) * (1.0 - alpha) * p**gamma * torch.log1p(-clamped)
    return -(valid_term + invalid_term).mean()


def focal_loss_with_logits(
    logit: torch.Tensor, y: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    """:func:`focal_loss` of p = σ(logit), with log p = logsigmoid(x) and log(1 − p) = logsigmoid(−x)."""
    _check_pair(logit, y, ("logit", "y"))
    y = y.to(logit.dtype)
    valid_term = y * alpha * torch.sigmoid(-logit) ** gamma * F.logsigmoid(logit)
    invalid_term = (1.0 - y) * (1.0 - alpha) * torch.sigmoid(logit) ** gamma * F.logsigmoid(-logit)
    return -(valid_term + invalid_term).mean()


def soft_target(a_tilde: torch.Tensor, tau_A: float = -0.21, tau_temp: float = 0.25) -> torch.Tensor:
    """The soft safety target of the paper.

    .. math::

        s = \\sigma\\left(\\frac{\\tilde A - \\tau_A}{\\tau_\\text{temp}}\\right)
    """
    if not tau_temp > 0:
        raise InputError(f"tau_temp: expected > 0, got {tau_temp}")
    return torch.sigmoid((a_tilde - tau_A) / tau_temp)


def soft_threshold_loss(
    p: torch.Tensor, a_tilde: torch.Tensor, tau_A: float = -0.21, tau_temp: float = 0.25
) -> torch.Tensor:
    """Soft-threshold loss (the paper's L_soft): cross-entropy of p against the soft target s, mean over the batch.

    .. math::

        \\mathcal{L}_\\text{soft} = -s \\log p - (1 - s) \\log(1 - p), \\qquad
        s = \\sigma\\left(\\frac{\\tilde A - \\tau_A}{\\tau_\\text{temp}}\\right)

    Args:
        p: (B,) pass probabilities (clamped to [1e-7, 1 − 1e-7] inside the logs).
        a_tilde: (B,) standardized advantages Ã.
        tau_A: The label threshold τ_A (-0.21).
        tau_temp: The smoothing temperature τ_temp > 0 (0.25).
    """
    _check_pair(p, a_tilde, ("p", "a_tilde"))
    s = soft_target(a_tilde.to(p.dtype), tau_A, tau_temp)
    clamped = p.clamp(P_MIN, 1.0 - P_MIN)
    return -(s * torch.log(clamped) + (1.0 - s) * torch.log1p(-clamped)).mean()


def soft_threshold_loss_with_logits(
    logit: torch.Tensor, a_tilde: torch.Tensor, tau_A: float = -0.21, tau_temp: float = 0.25
) -> torch.Tensor:
    """:func:`soft_threshold_loss` of p = σ(logit), computed stably."""
    _check_pair(logit, a_tilde, ("logit", "a_tilde"))
    s = soft_target(a_tilde.to(logit.dtype), tau_A, tau_temp)
    return F.binary_cross_entropy_with_logits(logit, s)


def regression_loss(a_hat: torch.Tensor, a_tilde: torch.Tensor) -> torch.Tensor:
    """Advantage regression loss (the paper's L_reg), mean over the batch.

    .. math::

        \\mathcal{L}_\\text{reg} = \\tfrac{1}{2} \\lVert \\widehat A - \\tilde A \\rVert_2^2

    (per sample; averaged over the batch).
    """
    _check_pair(a_hat, a_tilde, ("a_hat", "a_tilde"))
    return 0.5 * ((a_hat - a_tilde.to(a_hat.dtype)) ** 2).mean()


def ranking_loss(
    scores: torch.Tensor, a_tilde: torch.Tensor, group_ids: torch.Tensor, min_gap: float = 0.0
) -> torch.Tensor:
    """Pairwise logistic ranking loss over samples that share a context (counterfactual candidate groups).

    Over the set P of ordered pairs (i, j) with ``group_ids[i] == group_ids[j]`` and Ã_i − Ã_j > ``min_gap``:

    .. math::

        \\mathcal{L}_\\text{rank} = \\frac{1}{|P|} \\sum_{(i, j) \\in P} \\log\\left(1 + e^{-(x_i - x_j)}\\right)

    so the candidate with the higher advantage should score higher. Samples without a partner (group id < 0,
    or alone in their group) contribute nothing; a batch without any pair gives 0 (still connected to the graph).

    Args:
        scores: (B,) scores x to rank (Â or the classifier logit).
        a_tilde: (B,) advantages Ã.
        group_ids: (B,) integer group of each sample, < 0 for "no group".
        min_gap: Minimum advantage difference for a pair to count (ignores near-ties).
    """
    _check_pair(scores, a_tilde, ("scores", "a_tilde"))
    _check_pair(scores, group_ids, ("scores", "group_ids"))
    same = (group_ids[:, None] == group_ids[None, :]) & (group_ids[:, None] >= 0)
    better = (a_tilde[:, None] - a_tilde[None, :]) > min_gap
    pairs = same & better
    count = pairs.sum()
    if count == 0:
        return scores.sum() * 0.0
    margins = scores[:, None] - scores[None, :]
    return F.softplus(-margins)[pairs].sum() / count


def total_loss(
    logit: torch.Tensor,
    a_hat: torch.Tensor,
    y: torch.Tensor,
    a_tilde: torch.Tensor,
    group_ids: torch.Tensor | None = None,
    lambda_soft: float = 0.2,
    lambda_reg: float = 0.05,
    lambda_rank: float = 0.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
    tau_A: float = -0.21,
    tau_temp: float = 0.25,
    rank_on: str = "a_hat",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The paper's multi-task objective, plus the optional candidate ranking term, from logits.

    .. math::

        \\mathcal{L} = \\mathcal{L}_\\text{cls} + \\lambda_\\text{soft} \\mathcal{L}_\\text{soft}
            + \\lambda_\\text{reg} \\mathcal{L}_\\text{reg} + \\lambda_\\text{rank} \\mathcal{L}_\\text{rank}

    Args:
        logit: (B,) classifier logits (p = σ(logit)).
        a_hat: (B,) predicted advantages Â.
        y: (B,) binary labels, 1 = valid.
        a_tilde: (B,) standardized advantages Ã.
        group_ids: (B,) candidate group ids for the ranking term (< 0: none); required when lambda_rank > 0.
        lambda_soft: λ_soft (0.2).
        lambda_reg: λ_reg (0.05).
        lambda_rank: λ_rank (0: off, the paper's objective).
        alpha: α_focal.
        gamma: γ_focal.
        tau_A: τ_A of the soft target.
        tau_temp: τ_temp of the soft target.
        rank_on: ``"a_hat"`` ranks Â (what the scheduler's fallback picks by), ``"logit"`` ranks the classifier.

    Returns:
        ``(loss, parts)`` with parts ``focal``, ``soft``, ``reg`` and (when λ_rank > 0) ``rank``, detached.

    Raises:
        InputError: on mismatched shapes, an unknown ``rank_on``, or a ranking term without group ids.
    """
    focal = focal_loss_with_logits(logit, y, alpha, gamma)
    soft = soft_threshold_loss_with_logits(logit, a_tilde, tau_A, tau_temp)
    reg = regression_loss(a_hat, a_tilde)
    loss = focal + lambda_soft * soft + lambda_reg * reg
    parts = {"focal": focal.detach(), "soft": soft.detach(), "reg": reg.detach()}
    if lambda_rank > 0:
        if group_ids is None:
            raise InputError("group_ids: required when lambda_rank > 0")
        if rank_on not in ("a_hat", "logit"):
            raise InputError(f"rank_on: expected 'a_hat' or 'logit', got {rank_on!r}")
        rank = ranking_loss(a_hat if rank_on == "a_hat" else logit, a_tilde, group_ids)
        loss = loss + lambda_rank * rank
        parts["rank"] = rank.detach()
    return loss, parts
