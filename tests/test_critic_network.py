"""The critic's network pieces: GAE(λ) returns, PPO's clipped value loss, the training config's checks."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from safefilter.core import InputError  # noqa: E402
from safefilter.data.critic.network import CriticConfig, ValueNetwork, clipped_value_loss, gae_returns  # noqa: E402


def test_gae_terminated_by_hand() -> None:
    # gamma 0.9, lambda 0.8, so gamma*lambda = 0.72.
    # d2 = 1 - 0.7 = 0.3;            A2 = 0.3
    # d1 = 0.9*0.7 - 0.6 = 0.03;     A1 = 0.03 + 0.72*0.3 = 0.246
    # d0 = 0.9*0.6 - 0.5 = 0.04;     A0 = 0.04 + 0.72*0.246 = 0.21712
    adv, ret = gae_returns([0.0, 0.0, 1.0], [0.5, 0.6, 0.7, 0.8], [0, 0, 1], 0.9, 0.8, terminated=True)
    np.testing.assert_allclose(adv, [0.21712, 0.246, 0.3], atol=1e-12)
    np.testing.assert_allclose(ret, [0.71712, 0.846, 1.0], atol=1e-12)


def test_gae_truncated_by_hand() -> None:
    # The last step bootstraps V(x_3) = 0.8:
    # d2 = 1 + 0.9*0.8 - 0.7 = 1.02; A2 = 1.02
    # A1 = 0.03 + 0.72*1.02 = 0.7644; A0 = 0.04 + 0.72*0.7644 = 0.590368
    adv, ret = gae_returns([0.0, 0.0, 1.0], [0.5, 0.6, 0.7, 0.8], [0, 0, 1], 0.9, 0.8, terminated=False)
    np.testing.assert_allclose(adv, [0.590368, 0.7644, 1.02], atol=1e-12)
    np.testing.assert_allclose(ret, [1.090368, 1.3644, 1.72], atol=1e-12)


def test_gae_lambda_one_is_monte_carlo_and_shapes_checked() -> None:
    rng = np.random.default_rng(0)
    r, v = rng.normal(size=5), rng.normal(size=6)
    _, ret = gae_returns(r, v, np.r_[np.zeros(4), 1.0], 0.9, 1.0, terminated=True)
    expected = [sum(0.9**k * r[j + k] for k in range(5 - j)) for j in range(5)]
    np.testing.assert_allclose(ret, expected, atol=1e-12)
    with pytest.raises(InputError, match="values"):
        gae_returns(r, v[:5], np.zeros(5), 0.9, 0.9)
    with pytest.raises(InputError, match="dones"):
        gae_returns(r, v, np.zeros(4), 0.9, 0.9)


def test_clipped_value_loss_by_hand() -> None:
    v = torch.tensor([1.0, 0.0, 0.5, 2.0], dtype=torch.float64)
    v_old = torch.tensor([0.5, 0.5, 0.4, 0.0], dtype=torch.float64)
    ret = torch.tensor([1.2, -1.0, 0.0, 0.0], dtype=torch.float64)
    # i0: max(0.2^2, (0.7-1.2)^2) = 0.25     (clipped term larger)
    # i1: max(1^2, (0.3+1)^2) = 1.69          (clipped term larger)
    # i2: max(0.5^2, (0.5-0)^2) = 0.25        (inside the clip range: equal)
    # i3: max(2^2, 0.2^2) = 4                  (unclipped term larger)
    loss = clipped_value_loss(v, v_old, ret, 0.2)
    assert float(loss) == pytest.approx((0.25 + 1.69 + 0.25 + 4.0) / 4, abs=1e-12)
    v.requires_grad_(True)
    clipped_value_loss(v, v_old, ret, 0.2).backward()
    # Gradient flows only where the unclipped term is the max (i2 ties: torch.maximum splits, i3 full).
    assert v.grad is not None and v.grad[0] == 0.0 and v.grad[1] == 0.0 and v.grad[3] == pytest.approx(2 * 2.0 / 4)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("gamma", 1.5),
        ("gae_lambda", -0.1),
        ("clip_range", 0.0),
        ("lr", -1e-3),
        ("epochs", -1),
        ("rounds", 2.5),
        ("batch_size", 0),
        ("max_grad_norm", float("nan")),
        ("hidden", ()),
        ("activation", "gelu"),
        ("max_objects", -1),
    ],
)
def test_config_validation_names_the_field(field: str, value: object) -> None:
    CriticConfig().validate()
    with pytest.raises(InputError, match=rf"CriticConfig\.{field}"):
        CriticConfig(**{field: value}).validate()


def test_value_network_normalises_its_input() -> None:
    network = ValueNetwork(3, (4,), "tanh")
    features = np.array([[1.0, 2.0, 5.0], [3.0, 2.0, 7.0]])
    network.set_normalization(features)
    np.testing.assert_allclose(network.feat_mean.numpy(), [2.0, 2.0, 6.0])
    np.testing.assert_allclose(network.feat_std.numpy(), [1.0, 1.0, 1.0])  # the constant feature gets std 1
    assert network(torch.zeros(5, 3)).shape == (5,)
    with pytest.raises(InputError, match="in_dim"):
        ValueNetwork(0)
    with pytest.raises(InputError, match="activation"):
        ValueNetwork(3, activation="gelu")
