"""The dual-branch head and the verifier model (config, seeding, normalization, freezing, a tiny fit)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from safefilter.core import InputError
from safefilter.learned import (
    ContextBatch,
    DualBranchHead,
    VerifierConfig,
    VerifierModel,
    build_model,
    focal_loss_with_logits,
    total_loss,
)

torch.set_num_threads(1)

STATE_GROUPS = (9, 7, 3)
STATE_DIM = sum(STATE_GROUPS)


def small_config(**overrides: object) -> VerifierConfig:
    arguments = {"d_model": 32, "n_layers": 1, "head_hidden": 32, "use_image": False, "state_groups": STATE_GROUPS}
    arguments.update(overrides)
    return VerifierConfig.embedded(state_dim=STATE_DIM, **arguments)


def random_batch(n: int, seed: int = 0, image: bool = False) -> ContextBatch:
    generator = torch.Generator().manual_seed(seed)
    return ContextBatch(
        instructions=["reach the goal"] * n,
        states=torch.randn(n, STATE_DIM, generator=generator),
        chunks=torch.randn(n, 5, 7, generator=generator),
        images=torch.randint(0, 256, (n, 64, 64, 3), generator=generator, dtype=torch.uint8) if image else None,
    )


def test_head_branches_are_two_separate_ffns() -> None:
    torch.manual_seed(0)
    head = DualBranchHead(in_dim=8, hidden_dim=4, dropout=0.1, input_norm=False).eval()
    z = torch.randn(3, 8)
    logit, a_hat = head(z)
    assert logit.shape == (3,) and a_hat.shape == (3,)
    for branch, out in (("cls", logit), ("reg", a_hat)):
        w = head.branch_parameters(branch)
        expected = torch.relu(z @ w["W1"].T + w["b1"]) @ w["w2"] + w["b2"]
        torch.testing.assert_close(out, expected)
    # The classifier output does not depend on the regressor's weights.
    with torch.no_grad():
        head.output_weight[1].add_(1.0)
        head.hidden.weight[4:].add_(1.0)
    torch.testing.assert_close(head(z)[0], logit)
    assert not torch.allclose(head(z)[1], a_hat)


def test_head_dropout_only_in_training_and_bad_input() -> None:
    torch.manual_seed(0)
    head = DualBranchHead(in_dim=8, hidden_dim=64, dropout=0.5)
    z = torch.randn(4, 8)
    head.eval()
    torch.testing.assert_close(head(z)[0], head(z)[0])
    head.train()
    assert not torch.allclose(head(z)[0], head(z)[0])
    with pytest.raises(InputError, match="z"):
        head(torch.randn(4, 7))
    with pytest.raises(InputError, match="dropout"):
        DualBranchHead(in_dim=8, dropout=1.0)


def test_config_roundtrip_and_validation() -> None:
    config = small_config()
    assert config.trainable_backbone and config.dropout == 0.1 and config.head_hidden == 32
    data = json.loads(json.dumps(config.to_dict()))
    assert VerifierConfig.from_dict(data) == config
    assert config.state_spec.keys == ("joint_pos", "ee_pose", "object_poses", "goal")
    with pytest.raises(InputError, match="state_dim"):
        VerifierConfig(backbone=config.backbone, state_dim=STATE_DIM + 1)
    with pytest.raises(InputError, match="unknown fields"):
        VerifierConfig.from_dict({**data, "colour": "red"})
    with pytest.raises(InputError, match="kind"):
        VerifierConfig(backbone={}, state_dim=3)


def test_build_model_is_seeded_and_leaves_the_global_rng_alone() -> None:
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    first = build_model(small_config(), seed=7)  # neither the config nor the model draws from the global RNG
    assert torch.equal(torch.rand(1), before)
    second = build_model(small_config(), seed=7)
    third = build_model(small_config(), seed=8)
    for (name, a), (_, b) in zip(first.state_dict().items(), second.state_dict().items()):
        assert torch.equal(a, b), name
    assert any(not torch.equal(a, c) for a, c in zip(first.state_dict().values(), third.state_dict().values()))


def test_forward_shapes_with_image_backbone() -> None:
    model = build_model(small_config(use_image=True), seed=0).eval()
    logit, a_hat = model(random_batch(3, image=True))
    assert logit.shape == (3,) and a_hat.shape == (3,)
    assert torch.isfinite(logit).all() and torch.isfinite(a_hat).all()
    with pytest.raises(InputError, match="batch.images"):
        model(random_batch(3, image=False))


def test_input_normalization_equals_normalized_inputs() -> None:
    model = build_model(small_config(), seed=0).eval()
    batch = random_batch(4)
    rng = np.random.default_rng(0)
    state_mean, state_std = rng.normal(size=STATE_DIM), rng.uniform(0.5, 2.0, size=STATE_DIM)
    action_mean, action_std = rng.normal(size=7), rng.uniform(0.5, 2.0, size=7)
    state_std[0] = 1e-9  # a constant input: its std must become 1, not blow the input up
    plain = model(
        ContextBatch(
            batch.instructions,
            (batch.states - torch.tensor(state_mean, dtype=torch.float32))
            / torch.tensor(np.where(state_std < 1e-6, 1.0, state_std), dtype=torch.float32),
            (batch.chunks - torch.tensor(action_mean, dtype=torch.float32))
            / torch.tensor(action_std, dtype=torch.float32),
        )
    )
    model.set_input_normalization(state_mean, state_std, action_mean, action_std)
    assert model.state_std[0].item() == 1.0
    normalized = model(batch)
    torch.testing.assert_close(normalized[0], plain[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(normalized[1], plain[1], rtol=1e-5, atol=1e-5)
    with pytest.raises(InputError, match="state_mean"):
        model.set_input_normalization(np.zeros(3), state_std, action_mean, action_std)
    with pytest.raises(InputError, match="action_std"):
        model.set_input_normalization(state_mean, state_std, action_mean, np.full(7, np.nan))


def test_frozen_backbone_trains_only_the_head() -> None:
    model = build_model(small_config(trainable_backbone=False), seed=0).train()
    assert not model.backbone.trainable
    logit, a_hat = model(random_batch(4))
    (logit.sum() + a_hat.sum()).backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    assert all(p.grad is not None for p in model.head.parameters())


def test_a_tiny_fit_separates_a_toy_problem() -> None:
    # Valid chunks move +x, invalid ones -x: 60 AdamW steps must separate them (the whole stack learns).
    model = build_model(small_config(), seed=0).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    generator = torch.Generator().manual_seed(1)
    n = 32
    labels = (torch.arange(n) % 2).double()
    batch = random_batch(n, seed=2)
    batch.chunks[:, :, 0] = (2 * labels[:, None] - 1).float() * (0.5 + torch.rand(n, 5, generator=generator))
    a_tilde = 2 * labels - 1
    first = None
    for _ in range(60):
        logit, a_hat = model(batch)
        loss, _ = total_loss(logit.double(), a_hat.double(), labels, a_tilde)
        first = loss.item() if first is None else first
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    model.eval()
    logit, a_hat = model(batch)
    assert focal_loss_with_logits(logit.double(), labels).item() < 0.2 * first
    assert ((logit > 0).double() == labels).all()
    assert ((a_hat > 0).double() == labels).all()


def test_model_rejects_mismatched_batches() -> None:
    model = VerifierModel(small_config()).eval()
    batch = random_batch(2)
    with pytest.raises(InputError, match="K = 5"):
        model(ContextBatch(batch.instructions, batch.states, batch.chunks[:, :4]))
