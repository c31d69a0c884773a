"""The paper's label equations on hand-computed cases (safefilter.data.labels)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safefilter.core import InputError
from safefilter.data.labels import (
    LabelConfig,
    binary_and_soft_labels,
    candidate_advantage,
    chunk_advantage,
    failure_penalty,
    safety_aware_advantage,
    standardize_by_task,
    task_statistics,
)

# T = 3, K = 2, gamma = 0.5: A_t = r_t + 0.5 r_{t+1} + 0.25 H V_{t+2} - V_t
REWARDS = [1.0, 2.0, 3.0]
VALUES = [10.0, 20.0, 30.0, 40.0]


def test_chunk_advantage_without_collision() -> None:
    a = chunk_advantage(REWARDS, VALUES, [0, 0, 0, 0], K=2, gamma=0.5)
    # t=0: 1 + 1 + 7.5 - 10 = -0.5 ; t=1: 2 + 1.5 + 10 - 20 = -6.5
    np.testing.assert_allclose(a, [-0.5, -6.5])
    assert a.shape == (2,)


def test_collision_inside_the_window_masks_the_bootstrap() -> None:
    # d_2 = 1 lies in both windows (d_1,d_2) and (d_2,d_3): H = 0 for both chunks.
    np.testing.assert_allclose(chunk_advantage(REWARDS, VALUES, [0, 0, 1, 0], K=2, gamma=0.5), [-8.0, -16.5])
    # d_3 = 1 only masks chunk t=1.
    np.testing.assert_allclose(chunk_advantage(REWARDS, VALUES, [0, 0, 0, 1], K=2, gamma=0.5), [-0.5, -16.5])
    # d_0 (the first chunk's own start state) is not part of any mask.
    np.testing.assert_allclose(chunk_advantage(REWARDS, VALUES, [1, 0, 0, 0], K=2, gamma=0.5), [-0.5, -6.5])
    # bool flags are accepted.
    np.testing.assert_allclose(
        chunk_advantage(REWARDS, VALUES, np.array([False, True, False, False]), K=2, gamma=0.5), [-8.0, -6.5]
    )


def test_chunk_advantage_k1_and_k_equal_t() -> None:
    # K=1: r_t + 0.5 V_{t+1} - V_t = [1+10-10, 2+15-20, 3+20-30]
    np.testing.assert_allclose(chunk_advantage(REWARDS, VALUES, [0, 0, 0, 0], K=1, gamma=0.5), [1.0, -3.0, -7.0])
    # K=T=3: 1 + 1 + 0.75 + 0.125*40 - 10 = -2.25
    np.testing.assert_allclose(chunk_advantage(REWARDS, VALUES, [0, 0, 0, 0], K=3, gamma=0.5), [-2.25])


def test_candidate_advantage() -> None:
    a = candidate_advantage(
        rewards=[[1.0, 1.0], [2.0, 0.0]],
        v_start=3.0,
        v_end=[4.0, 8.0],
        collisions=[[1, 0, 0], [0, 0, 1]],  # entry 0 (shared state) ignored; branch 1 collides at t+2
        gamma=0.5,
    )
    # branch 0: 1 + 0.5 + 0.25*4 - 3 = -0.5 ; branch 1: 2 + 0 + 0 - 3 = -1
    np.testing.assert_allclose(a, [-0.5, -1.0])


def test_failure_penalty_inside_and_outside_window() -> None:
    f = failure_penalty(10, K=2, failed=True, t_fail=8, W=3, kappa=1.0)
    # t+K = 2..10, lag = 6 - t; inside [0, 3] for t = 3..6
    expected = [0, 0, 0, math.exp(-3), math.exp(-2), math.exp(-1), 1.0, 0, 0]
    np.testing.assert_allclose(f, expected)
    np.testing.assert_array_equal(failure_penalty(10, K=2, failed=False, t_fail=8, W=3, kappa=1.0), np.zeros(9))
    # Paper defaults, failure at T = 30: t+5 = 30 - lag; lag <= 20 from t = 5 on, lag = 21 at t = 4.
    g = failure_penalty(30, K=5, failed=True, t_fail=30)
    assert g.shape == (26,)
    assert g[4] == 0.0
    assert g[5] == pytest.approx(math.exp(-20 / 3))
    assert g[25] == 1.0
    assert g[22] == pytest.approx(math.exp(-1.0))


def test_safety_aware_advantage() -> None:
    np.testing.assert_allclose(safety_aware_advantage([1.0, 2.0], [0.5, 0.0], lambda_fail=2.0), [0.0, 2.0])


def test_standardize_by_task_two_scales() -> None:
    advantages = [1.0, 100.0, 2.0, 300.0, 3.0]
    ids = np.array([0, 1, 0, 1, 0])
    out = standardize_by_task(advantages, ids, eps=1e-4)
    s0 = math.sqrt(2.0 / 3.0)  # population std of 1, 2, 3
    expected = [-1 / (s0 + 1e-4), -100 / (100 + 1e-4), 0.0, 100 / (100 + 1e-4), 1 / (s0 + 1e-4)]
    np.testing.assert_allclose(out, expected)
    for task in (0, 1):
        assert out[ids == task].mean() == pytest.approx(0.0, abs=1e-12)
        assert out[ids == task].std() == pytest.approx(1.0, abs=2e-4)
    stats = task_statistics(advantages, ids)
    assert stats[1] == pytest.approx((200.0, 100.0, 2))
    # a single-row task standardizes to 0 thanks to eps
    np.testing.assert_allclose(standardize_by_task([5.0], np.array([3])), [0.0])


def test_binary_and_soft_labels_around_threshold() -> None:
    a = [-0.21, -0.22, -0.20, 0.04, -0.46]
    binary, soft = binary_and_soft_labels(a, tau_A=-0.21, tau_temp=0.25)
    np.testing.assert_array_equal(binary, [1, 0, 1, 1, 0])
    assert binary.dtype == np.int8
    sig = lambda z: 1.0 / (1.0 + math.exp(-z))  # noqa: E731
    np.testing.assert_allclose(soft, [0.5, sig(-0.04), sig(0.04), 0.7310585786300049, 0.2689414213699951])
    # extreme values do not overflow
    _, soft = binary_and_soft_labels([-1e6, 1e6])
    np.testing.assert_array_equal(soft, [0.0, 1.0])


def test_label_config() -> None:
    config = LabelConfig()
    assert (config.K, config.gamma, config.W, config.kappa) == (5, 0.99, 20, 3.0)
    assert (config.lambda_fail, config.eps, config.tau_A, config.tau_temp) == (1.0, 1e-4, -0.21, 0.25)
    assert LabelConfig.from_dict({**config.to_dict(), "K": np.int64(3), "other": 1}) == LabelConfig(K=3)
    with pytest.raises(InputError, match="K"):
        LabelConfig(K=0)
    with pytest.raises(InputError, match="gamma"):
        LabelConfig(gamma=1.5)
    with pytest.raises(InputError, match="kappa"):
        LabelConfig(kappa=0.0)


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: chunk_advantage(REWARDS, VALUES[:3], [0, 0, 0, 0], K=2), r"values: expected shape \(T\+1,\) = \(4,\)"),
        (lambda: chunk_advantage(REWARDS, VALUES, [0, 0, 0], K=2), r"collisions: expected shape \(T\+1,\) = \(4,\)"),
        (lambda: chunk_advantage([REWARDS], VALUES, [0, 0, 0, 0], K=2), r"rewards: expected shape \(T,\)"),
        (lambda: chunk_advantage(REWARDS, VALUES, [0, 2, 0, 0], K=2), r"collisions: expected 0/1"),
        (lambda: chunk_advantage([1.0, np.nan, 1.0], VALUES, [0, 0, 0, 0], K=2), r"rewards: expected finite"),
        (lambda: chunk_advantage(REWARDS, VALUES, [0, 0, 0, 0], K=4), r"K: expected 1 <= K <= T = 3"),
        (lambda: chunk_advantage(REWARDS, VALUES, [0, 0, 0, 0], K=0), r"K: expected 1 <= K <= T = 3"),
        (lambda: chunk_advantage(REWARDS, VALUES, [0, 0, 0, 0], K=2, gamma=0.0), r"gamma"),
        (lambda: candidate_advantage(np.zeros((2, 3)), 0.0, [0.0], np.zeros((2, 4))), r"v_end: expected shape \(N,\)"),
        (
            lambda: candidate_advantage(np.zeros((2, 3)), 0.0, [0.0, 0.0], np.zeros((2, 3))),
            r"collisions: .*\(N, K\+1\)",
        ),
        (lambda: candidate_advantage(np.zeros((2, 3)), [0.0], [0.0, 0.0], np.zeros((2, 4))), r"v_start"),
        (lambda: failure_penalty(10, K=2, failed=True, t_fail=-1), r"t_fail"),
        (lambda: failure_penalty(10, K=11), r"K"),
        (lambda: failure_penalty(10, K=2, kappa=-1.0), r"kappa"),
        (lambda: safety_aware_advantage([1.0, 2.0], [0.0]), r"penalty: expected shape \(M,\) = \(2,\)"),
        (lambda: standardize_by_task([1.0, 2.0], np.array([0.0, 1.0])), r"task_ids"),
        (lambda: standardize_by_task([1.0, 2.0], np.array([0])), r"task_ids: expected shape \(M,\) = \(2,\)"),
        (lambda: binary_and_soft_labels(np.zeros((2, 2))), r"a_tilde: expected shape \(M,\)"),
        (lambda: binary_and_soft_labels([0.0], tau_temp=0.0), r"tau_temp"),
    ],
)
def test_bad_inputs_raise_input_error(call, pattern) -> None:
    with pytest.raises(InputError, match=pattern):
        call()


def test_causal_advantage_is_group_relative() -> None:
    from safefilter.data.labels import LabelConfig, causal_advantage

    a, f = causal_advantage([[1.0, 0.0], [0.0, 0.0], [0.5, 0.5]], [[0, 1], [1, 1], [0, 0]])
    np.testing.assert_allclose(a, [1 / 6, -1 / 3, 1 / 6])  # G = [0.5, 0, 0.5] minus the group mean 1/3
    np.testing.assert_allclose(f, [0.5, 1.0, 0.0])
    shifted, _ = causal_advantage([[11.0, 10.0], [10.0, 10.0], [10.5, 10.5]], [[0, 1], [1, 1], [0, 0]])
    np.testing.assert_allclose(shifted, a)  # a shared offset of the returns (a shared V(x_t)) cancels
    with pytest.raises(InputError, match="failed"):
        causal_advantage([[1.0]], [[2]])
    with pytest.raises(InputError, match="returns"):
        causal_advantage([1.0, 2.0], [[0], [1]])
    with pytest.raises(InputError, match="mode"):
        LabelConfig(mode="oracle")
