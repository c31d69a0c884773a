"""Verifier losses against hand-computed values; the logit variants agree and stay finite."""

from __future__ import annotations

import math

import pytest
import torch

from safefilter.core import InputError
from safefilter.learned import (
    focal_loss,
    focal_loss_with_logits,
    ranking_loss,
    regression_loss,
    soft_threshold_loss,
    soft_threshold_loss_with_logits,
    total_loss,
)

torch.set_num_threads(1)


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def logit(p: torch.Tensor) -> torch.Tensor:
    return torch.log(p / (1 - p))


def test_focal_loss_hand_values() -> None:
    # y = 1 (valid), p = 0.9: -0.25 * 0.1^2 * ln 0.9 = 2.634013e-4
    # y = 0 (invalid), p = 0.2: -0.75 * 0.2^2 * ln 0.8 = 6.694307e-3
    # y = 1, p = 0.5: -0.25 * 0.5^2 * ln 0.5 = 4.332169e-2
    p, y = t(0.9, 0.2, 0.5), t(1, 0, 1)
    terms = [0.25 * 0.01 * -math.log(0.9), 0.75 * 0.04 * -math.log(0.8), 0.25 * 0.25 * math.log(2.0)]
    assert terms == pytest.approx([2.634013e-4, 6.694307e-3, 4.332169e-2], rel=1e-6)
    assert focal_loss(p, y).item() == pytest.approx(sum(terms) / 3, rel=1e-12)
    assert focal_loss_with_logits(logit(p), y).item() == pytest.approx(sum(terms) / 3, rel=1e-10)
    # gamma = 0, alpha = 0.5 is half the binary cross-entropy: 0.5 * (-ln 0.9 - ln 0.8 - ln 0.5) / 3.
    bce_half = 0.5 * (-math.log(0.9) - math.log(0.8) - math.log(0.5)) / 3
    assert focal_loss(p, y, alpha=0.5, gamma=0.0).item() == pytest.approx(bce_half, rel=1e-12)


def test_focal_loss_weights_the_invalid_class_more() -> None:
    # Equally wrong by 0.3: the invalid chunk (y = 0) costs 3 times the valid one (0.75 vs 0.25).
    valid = focal_loss(t(0.7), t(1)).item()
    invalid = focal_loss(t(0.3), t(0)).item()
    assert invalid / valid == pytest.approx(3.0, rel=1e-12)


def test_soft_threshold_loss_hand_values() -> None:
    # Ã = τ_A: s = σ(0) = 0.5, p = 0.5 -> ln 2 = 0.693147.
    # Ã = 0.29: s = σ((0.29 + 0.21) / 0.25) = σ(2) = 0.880797, p = 0.8 ->
    #   -(0.880797 ln 0.8 + 0.119203 ln 0.2) = 0.196544 + 0.191850 = 0.388394.
    p, a_tilde = t(0.5, 0.8), t(-0.21, 0.29)
    s2 = 1 / (1 + math.exp(-2.0))
    second = -(s2 * math.log(0.8) + (1 - s2) * math.log(0.2))
    assert second == pytest.approx(0.388394, abs=1e-6)
    expected = (math.log(2.0) + second) / 2
    assert expected == pytest.approx(0.540771, abs=1e-6)
    assert soft_threshold_loss(p, a_tilde).item() == pytest.approx(expected, rel=1e-12)
    assert soft_threshold_loss_with_logits(logit(p), a_tilde).item() == pytest.approx(expected, rel=1e-10)


def test_regression_loss_hand_values() -> None:
    # 1/2 (1 - 0)^2 = 0.5, 1/2 (-1 - 1)^2 = 2, 1/2 (0.5 - 0.5)^2 = 0 -> mean 0.833333.
    assert regression_loss(t(1.0, -1.0, 0.5), t(0.0, 1.0, 0.5)).item() == pytest.approx(2.5 / 3, rel=1e-12)


def test_ranking_loss_hand_values() -> None:
    # Group 0 holds samples 0 and 1 with Ã_0 > Ã_1: one pair, softplus(-(2 - 0)) = ln(1 + e^-2) = 0.126928.
    # Sample 2 is alone in group 1 and sample 3 has no group (-1).
    scores, a_tilde, groups = t(2.0, 0.0, 1.0, 3.0), t(1.0, 0.0, 5.0, -4.0), torch.tensor([0, 0, 1, -1])
    assert ranking_loss(scores, a_tilde, groups).item() == pytest.approx(math.log(1 + math.exp(-2.0)), rel=1e-12)
    # Two groups of two: mean of ln(1 + e^-2) and ln(1 + e^{+1}) (the second pair is ranked the wrong way).
    scores, a_tilde, groups = t(2.0, 0.0, 0.0, 1.0), t(1.0, 0.0, 3.0, 2.0), torch.tensor([0, 0, 1, 1])
    expected = (math.log(1 + math.exp(-2.0)) + math.log(1 + math.exp(1.0))) / 2
    assert ranking_loss(scores, a_tilde, groups).item() == pytest.approx(expected, rel=1e-12)
    # No pair at all: 0, still differentiable.
    lone = t(1.0, 2.0).requires_grad_(True)
    loss = ranking_loss(lone, t(0.0, 1.0), torch.tensor([0, 1]))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(lone.grad, torch.zeros(2, dtype=torch.float64))


def test_total_loss_combines_the_terms() -> None:
    p, y, a_tilde, a_hat = t(0.9, 0.2, 0.6), t(1, 0, 1), t(0.5, -1.0, 0.1), t(0.3, -0.5, 0.0)
    loss, parts = total_loss(logit(p), a_hat, y, a_tilde)
    expected = focal_loss(p, y) + 0.2 * soft_threshold_loss(p, a_tilde) + 0.05 * regression_loss(a_hat, a_tilde)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-10)
    assert set(parts) == {"focal", "soft", "reg"}
    groups = torch.tensor([0, 0, 0])
    ranked, parts = total_loss(logit(p), a_hat, y, a_tilde, group_ids=groups, lambda_rank=0.5)
    assert ranked.item() == pytest.approx(loss.item() + 0.5 * ranking_loss(a_hat, a_tilde, groups).item(), rel=1e-10)
    assert "rank" in parts
    with pytest.raises(InputError, match="group_ids"):
        total_loss(logit(p), a_hat, y, a_tilde, lambda_rank=1.0)


def test_logit_variants_are_finite_with_finite_gradients_at_extremes() -> None:
    x = t(-100.0, 100.0, 0.0, 40.0).requires_grad_(True)
    y, a_tilde, a_hat = t(1, 0, 1, 1), t(-3.0, 3.0, 0.0, 1.0), t(0.0, 0.0, 0.0, 0.0)
    loss, _ = total_loss(x, a_hat, y, a_tilde, group_ids=torch.tensor([0, 0, 1, 1]), lambda_rank=1.0, rank_on="logit")
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(x.grad).all()
    # The confidently wrong samples still push: d/dx of the focal term at x = -100 with y = 1 is about -alpha.
    assert x.grad[0].item() < -0.05 / 4
    # Probability variants clamp instead of returning inf.
    p = t(0.0, 1.0).requires_grad_(True)
    focal = focal_loss(p, t(1, 0))
    soft = soft_threshold_loss(p, t(3.0, -3.0))
    (focal + soft).backward()
    assert torch.isfinite(focal) and torch.isfinite(soft) and torch.isfinite(p.grad).all()


def test_shape_mismatch_raises() -> None:
    with pytest.raises(InputError, match="equal"):
        focal_loss(t(0.5, 0.5), t(1.0, 0.0)[:, None])
    with pytest.raises(InputError, match="tau_temp"):
        soft_threshold_loss(t(0.5), t(0.0), tau_temp=0.0)
