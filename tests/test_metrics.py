"""Verification metrics: hand-computed confusion cases and trajectory pass rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safefilter.core import InputError
from safefilter.learned.metrics import (
    auc_interval,
    detection_curves,
    expected_calibration_error,
    reliability_bins,
    roc_auc,
    trajectory_pass_rates,
    verification_metrics,
)


def test_hand_computed_confusion() -> None:
    # 10 chunks: 4 invalid (0) and 6 valid (1).
    valid = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    # Rejections: 3 of the invalid (TP = 3, FN = 1), 1 of the valid (FP = 1, TN = 5).
    passed = np.array([0, 0, 0, 1, 0, 1, 1, 1, 1, 1])
    m = verification_metrics(valid, passed)
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (3, 1, 1, 5)
    assert m["n"] == 10 and m["n_invalid"] == 4 and m["n_rejected"] == 4
    assert m["invalid_precision"] == pytest.approx(3 / 4)
    assert m["invalid_recall"] == pytest.approx(3 / 4)
    assert m["f1_invalid"] == pytest.approx(2 * 3 / (2 * 3 + 1 + 1))  # 0.75
    assert m["accuracy"] == pytest.approx(8 / 10)
    assert m["false_pass_rate"] == pytest.approx(1 / 4)
    assert m["false_reject_rate"] == pytest.approx(1 / 6)


def test_paper_like_case_and_booleans() -> None:
    # 50 invalid, 49 caught; 950 valid, 19 rejected: precision 49/68, recall 0.98, FRR 0.02.
    valid = np.r_[np.zeros(50, bool), np.ones(950, bool)]
    passed = np.r_[np.zeros(49, bool), [True], np.zeros(19, bool), np.ones(931, bool)]
    m = verification_metrics(valid, passed)
    assert m["invalid_precision"] == pytest.approx(49 / 68)
    assert m["invalid_recall"] == pytest.approx(0.98)
    assert m["false_pass_rate"] == pytest.approx(0.02)
    assert m["false_reject_rate"] == pytest.approx(19 / 950)
    assert m["f1_invalid"] == pytest.approx(98 / (98 + 19 + 1))
    assert m["accuracy"] == pytest.approx(980 / 1000)


def test_undefined_ratios_are_nan() -> None:
    m = verification_metrics([1, 1, 0], [1, 1, 1])  # nothing rejected
    assert math.isnan(m["invalid_precision"])
    assert m["invalid_recall"] == 0.0 and m["f1_invalid"] == 0.0 and m["false_pass_rate"] == 1.0
    m = verification_metrics([1, 1], [1, 0])  # no invalid chunk
    assert math.isnan(m["invalid_recall"]) and math.isnan(m["false_pass_rate"])
    assert m["false_reject_rate"] == 0.5 and m["f1_invalid"] == 0.0


def test_trajectory_pass_rates() -> None:
    episode = np.array([0, 0, 0, 0, 1, 1, 2, 2, 2])
    success = np.array([1, 1, 1, 1, 0, 0, 1, 1, 1])
    passed = np.array([1, 1, 1, 0, 1, 0, 1, 0, 0])
    r = trajectory_pass_rates(passed, episode, success)
    # success episodes: 3/4 and 1/3 -> mean 13/24; failed: 1/2.
    assert r["pass_rate_success_episodes"] == pytest.approx((0.75 + 1 / 3) / 2)
    assert r["min_pass_rate_success_episodes"] == pytest.approx(1 / 3)
    assert r["max_pass_rate_success_episodes"] == pytest.approx(0.75)
    assert r["pass_rate_failed_episodes"] == pytest.approx(0.5)
    assert (r["n_success_episodes"], r["n_failed_episodes"]) == (2, 1)
    m = verification_metrics(np.ones(9, bool), passed, episode, success)
    assert m["pass_rate_failed_episodes"] == pytest.approx(0.5)
    with pytest.raises(InputError, match="same for every chunk"):
        trajectory_pass_rates(passed, episode, np.r_[success[:-1], 0])


def test_input_errors() -> None:
    with pytest.raises(InputError, match="passed_pred"):
        verification_metrics([1, 0], [1])
    with pytest.raises(InputError, match="0/1"):
        verification_metrics([1, 0], [1, np.nan])
    with pytest.raises(InputError, match="at least one"):
        verification_metrics([], [])
    with pytest.raises(InputError, match="both or neither"):
        verification_metrics([1], [1], episode_ids=[0])


def test_reliability_and_ece() -> None:
    p = np.array([0.05, 0.15, 0.95, 0.85])
    y = np.array([0, 1, 1, 1])
    bins = reliability_bins(p, y, bins=2)
    np.testing.assert_allclose(bins["mean_p"], [0.1, 0.9])
    np.testing.assert_allclose(bins["frac_valid"], [0.5, 1.0])
    np.testing.assert_array_equal(bins["count"], [2, 2])
    assert expected_calibration_error(p, y, bins=2) == pytest.approx(0.5 * 0.4 + 0.5 * 0.1)


def test_detection_curves_match_thresholds_and_auc() -> None:
    rng = np.random.default_rng(0)
    valid = rng.random(300) < 0.7
    p = np.round(np.clip(0.6 * valid + 0.5 * rng.random(300), 0, 1), 2)  # ties on purpose
    curves = detection_curves(p, valid)
    frr, recall, precision = curves["false_reject_rate"], curves["invalid_recall"], curves["invalid_precision"]
    assert (frr[0], recall[0], frr[-1], recall[-1]) == (0.0, 0.0, 1.0, 1.0)
    assert np.all(np.diff(frr) >= 0) and np.all(np.diff(recall) >= 0)
    # Each point is the confusion of "reject when p <= threshold" at one distinct score.
    for threshold, i in ((np.unique(p)[3], 4), (np.unique(p)[-2], np.unique(p).size - 1)):
        rejected = p <= threshold
        m = verification_metrics(valid, ~rejected)
        assert frr[i] == pytest.approx(m["false_reject_rate"])
        assert recall[i] == pytest.approx(m["invalid_recall"])
        assert precision[i] == pytest.approx(m["invalid_precision"])
    # The trapezoid area under (FRR, recall) is the Mann-Whitney AUC (ties count one half).
    assert np.trapezoid(recall, frr) == pytest.approx(roc_auc(p, valid))
    assert detection_curves(p, np.ones(300, bool))["invalid_recall"].size == 0


def test_auc_interval_resamples_episodes() -> None:
    rng = np.random.default_rng(1)
    episodes = np.repeat(np.arange(40), 10)
    valid = rng.random(400) < 0.8
    scores = valid + rng.normal(0.0, 0.8, 400)
    low, high = auc_interval(scores, valid, episodes, resamples=300)
    assert low < roc_auc(scores, valid) < high and high - low < 0.2
    assert auc_interval(np.where(valid, 1.0, 0.0), valid, episodes, resamples=50) == (1.0, 1.0)
    assert all(np.isnan(auc_interval(scores, np.ones(400, bool), episodes)))
