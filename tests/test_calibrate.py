"""Calibration: temperature recovery, isotonic monotonicity, τ_p criteria and the split-conformal bound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safefilter.core import InputError
from safefilter.learned.calibrate import (
    Calibration,
    calibration_from_dict,
    choose_tau_p,
    conformal_tau_p,
    fit_calibration,
    isotonic_fit,
)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def test_temperature_fit_recovers_known_temperature() -> None:
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 4.0, size=40_000)
    true_t = 2.5
    valid = rng.random(logits.size) < _sigmoid(logits / true_t)
    calibration = fit_calibration(logits, valid, "temperature")
    assert calibration.temperature == pytest.approx(true_t, rel=0.05)
    assert calibration.fit_info["nll_calibrated"] < calibration.fit_info["nll_raw"]
    np.testing.assert_allclose(calibration.apply([0.0, 2.5]), [0.5, _sigmoid(1.0)], rtol=0.05)


def test_isotonic_hand_case_and_monotone() -> None:
    x, y = isotonic_fit([1, 2, 3, 4, 5], [1, 3, 2, 4, 3.5])
    np.testing.assert_allclose(y, [1, 2.5, 2.5, 3.75, 3.75])
    np.testing.assert_array_equal(x, [1, 2, 3, 4, 5])
    rng = np.random.default_rng(1)
    logits = rng.normal(size=3000)
    valid = rng.random(logits.size) < _sigmoid(2 * logits)
    calibration = fit_calibration(logits, valid, "isotonic")
    grid = np.linspace(-5, 5, 1001)
    p = calibration.apply(grid)
    assert np.all(np.diff(p) >= 0) and p.min() >= 0 and p.max() <= 1
    assert calibration.fit_info["nll_calibrated"] <= calibration.fit_info["nll_raw"] + 1e-9


def test_apply_fails_closed_and_round_trip() -> None:
    for method in ("identity", "temperature", "platt", "isotonic"):
        rng = np.random.default_rng(2)
        logits = rng.normal(size=200)
        calibration = fit_calibration(logits, rng.random(200) < 0.7, method)
        p = calibration.apply([np.nan, np.inf, -np.inf, 0.3])
        assert p[:3].tolist() == [0.0, 0.0, 0.0]
        again = calibration_from_dict(calibration.to_dict())
        np.testing.assert_array_equal(again.apply(logits), calibration.apply(logits))
    with pytest.raises(InputError, match="method"):
        Calibration.from_dict({"kind": "beta"})
    with pytest.raises(InputError, match="temperature"):
        Calibration(method="temperature", temperature=-1.0)


def test_choose_tau_p_criteria() -> None:
    # Scores: invalid at 0.1, 0.2, 0.6; valid at 0.3, 0.5, 0.7, 0.8, 0.9.
    p = np.array([0.1, 0.2, 0.6, 0.3, 0.5, 0.7, 0.8, 0.9])
    valid = np.array([0, 0, 0, 1, 1, 1, 1, 1])
    # FPR 0 needs tau in (0.6, 0.7]: rejects 2 valid -> F1 = 6/8. Midpoint threshold 0.65.
    choice = choose_tau_p(p, valid, "f1_at_false_pass", max_false_pass=0.0)
    assert choice.tau_p == pytest.approx(0.65)
    assert choice.validation["false_pass_rate"] == 0.0
    assert choice.validation["f1_invalid"] == pytest.approx(0.75)
    # Plain F1: tau in (0.2, 0.3] gives TP 2, FN 1, FP 0 -> F1 0.8, the best.
    assert choose_tau_p(p, valid, "f1").tau_p == pytest.approx(0.25)
    # Youden: 1 - FPR - FRR; tau 0.25 -> 1 - 1/3 = 0.667, tau 0.65 -> 1 - 0.4 = 0.6.
    assert choose_tau_p(p, valid, "youden").tau_p == pytest.approx(0.25)
    # Recall at a false-reject cap: FRR <= 0.2 allows rejecting one valid chunk (0.3), but tau in (0.3, 0.5] stops
    # no more invalid chunks than tau in (0.2, 0.3] (0.1 and 0.2: FPR 1/3), which rejects no valid one: the tie
    # goes to the lower FRR. FRR <= 0.4 allows tau in (0.6, 0.7], which rejects all three invalid ones.
    choice = choose_tau_p(p, valid, "recall_at_false_reject", max_false_reject=0.2)
    assert choice.tau_p == pytest.approx(0.25) and choice.validation["false_pass_rate"] == pytest.approx(1 / 3)
    assert choose_tau_p(p, valid, "recall_at_false_reject", max_false_reject=0.4).tau_p == pytest.approx(0.65)
    # At a zero cap nothing valid may be rejected: the threshold stays at or below the lowest valid score.
    assert choose_tau_p(p, valid, "recall_at_false_reject", max_false_reject=0.0).tau_p <= 0.3
    with pytest.raises(InputError, match="criterion"):
        choose_tau_p(p, valid, "accuracy")


def test_conformal_rank_and_small_n() -> None:
    s = np.arange(1, 20) / 20.0  # n = 19, alpha = 0.1 -> k = ceil(20 * 0.9) = 18 -> s_18 = 0.9
    choice = conformal_tau_p(s, 0.1)
    assert choice.tau_p == pytest.approx(0.9) and choice.tau_p > 0.9
    assert choice.validation["false_pass_rate"] == pytest.approx(1 / 19)
    tiny = conformal_tau_p([0.2, 0.4], 0.1)  # k = 3 > n: reject everything
    assert tiny.tau_p > 1.0


def test_conformal_bound_holds_over_many_splits() -> None:
    rng = np.random.default_rng(3)
    alpha, n, splits = 0.05, 200, 400
    rates = []
    for _ in range(splits):
        calibration = rng.beta(2.0, 5.0, size=n)
        test = rng.beta(2.0, 5.0, size=4000)
        tau = conformal_tau_p(calibration, alpha).tau_p
        rates.append(np.mean(test >= tau))
    mean_rate = float(np.mean(rates))
    # Marginal guarantee: E[false pass] <= alpha; nearly tight for continuous scores (>= alpha - 1/(n+1)).
    assert mean_rate <= alpha + 0.004
    assert mean_rate >= alpha - 1 / (n + 1) - 0.004


def test_platt_fit_recovers_temperature_and_bias() -> None:
    rng = np.random.default_rng(4)
    logits = rng.normal(0.0, 3.0, size=40_000)
    valid = rng.random(logits.size) < _sigmoid(logits / 1.5 + 0.8)  # a prior shift of +0.8 in logit space
    calibration = fit_calibration(logits, valid, "platt")
    assert calibration.temperature == pytest.approx(1.5, rel=0.05)
    assert calibration.bias == pytest.approx(0.8, abs=0.05)
    again = calibration_from_dict(calibration.to_dict())
    assert again.bias == calibration.bias and again.method == "platt"
    with pytest.raises(InputError, match="bias"):
        Calibration(method="temperature", bias=0.3)


def test_platt_fit_stays_within_the_bounds_a_loader_accepts() -> None:
    # Separable labels drive the unconstrained NLL to T -> 0, b -> -inf; the fit stops at the bounds it can reload.
    logits = np.linspace(-3.0, 3.0, 400)
    calibration = fit_calibration(logits, logits > 2.5, "platt")
    assert abs(calibration.bias) <= 30.0 and math.exp(-6) <= calibration.temperature <= math.exp(6)
    assert calibration_from_dict(calibration.to_dict()).bias == calibration.bias


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"bias": 1e6}, r"bias: expected a finite number with -30\.0 <= bias <= 30\.0"),
        ({"temperature": 0.0}, "temperature: expected"),
        ({"temperature": "2"}, r"calibration\.temperature: expected a finite number"),
        ({"bias": None}, r"calibration\.bias"),
        ({"kind": 3}, r"calibration\.kind"),
        ({"kind": "identity", "bias": 0.0, "temperature": 0.5}, "temperature: 1 for method 'identity'"),
        ({"knots_x": [0.0], "knots_y": [0.5]}, "only for method 'isotonic'"),
        ({"knots_x": "0"}, r"calibration\.knots_x: expected a list"),
        ({"fit_info": {"n": "ten"}}, r"calibration\.fit_info\['n'\]"),
    ],
)
def test_an_implausible_calibration_dict_is_refused_naming_the_field(changes: dict, message: str) -> None:
    recorded = {"kind": "platt", "temperature": 0.55, "bias": 1.7, "knots_x": [], "knots_y": [], "fit_info": {}}
    assert calibration_from_dict(recorded).bias == 1.7
    with pytest.raises(InputError, match=message):
        calibration_from_dict({**recorded, **changes})
