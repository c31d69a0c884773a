"""Modality-aware masked mean pooling against hand-computed values."""

from __future__ import annotations

import pytest
import torch

from safefilter.core import InputError
from safefilter.learned import modality_pool

torch.set_num_threads(1)

EPS = 1e-4
# One context, T = 4 tokens of width D = 2.
H = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]], dtype=torch.float64)


def test_hand_computed_values_and_missing_modalities() -> None:
    masks = {
        "text": torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64),
        "image": torch.zeros(4, dtype=torch.float64),  # present but empty -> zeros
        "state": torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=torch.float64),
        # "action" absent -> zeros
    }
    z = modality_pool(H, masks, eps=EPS)
    # z_text = (h1 + h2) / (2 + eps) = (4, 6) / 2.0001; z_state = h3 / (1 + eps) = (5, 6) / 1.0001.
    expected = torch.tensor(
        [4.0 / 2.0001, 6.0 / 2.0001, 0.0, 0.0, 5.0 / 1.0001, 6.0 / 1.0001, 0.0, 0.0], dtype=torch.float64
    )
    assert z.shape == (8,)
    torch.testing.assert_close(z, expected, rtol=0, atol=1e-12)


def test_batched_matches_rows_and_soft_masks() -> None:
    batch = torch.stack([H, 2.0 * H])
    masks = {
        "text": torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]], dtype=torch.float64),
        "image": torch.tensor([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
        "state": torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]], dtype=torch.float64),
        "action": torch.tensor([[True, True, True, True], [False, False, False, True]]),
    }
    z = modality_pool(batch, masks, eps=EPS)
    assert z.shape == (2, 8)
    # Row 0: text = h1 / 1.0001, image = (h2 + h3) / 2.0001, state = h4 / 1.0001, action = 16, 20 / 4.0001.
    row0 = torch.tensor(
        [1 / 1.0001, 2 / 1.0001, 8 / 2.0001, 10 / 2.0001, 7 / 1.0001, 8 / 1.0001, 16 / 4.0001, 20 / 4.0001],
        dtype=torch.float64,
    )
    # Row 1 (H doubled): text = (0.5 * (2, 4) + 0.5 * (6, 8)) / 1.0001 = (4, 6) / 1.0001; image empty -> 0;
    # state = (10, 12) / 1.0001; action = (14, 16) / 1.0001.
    row1 = torch.tensor(
        [4 / 1.0001, 6 / 1.0001, 0.0, 0.0, 10 / 1.0001, 12 / 1.0001, 14 / 1.0001, 16 / 1.0001], dtype=torch.float64
    )
    torch.testing.assert_close(z, torch.stack([row0, row1]), rtol=0, atol=1e-12)
    for row in range(2):
        single = modality_pool(batch[row], {name: mask[row] for name, mask in masks.items()}, eps=EPS)
        torch.testing.assert_close(single, z[row])


def test_gradient_reaches_only_masked_tokens() -> None:
    hidden = H.clone().requires_grad_(True)
    z = modality_pool(hidden, {"action": torch.tensor([0.0, 1.0, 0.0, 1.0], dtype=torch.float64)})
    z.sum().backward()
    expected = torch.zeros(4, 2, dtype=torch.float64)
    expected[[1, 3]] = 1.0 / 2.0001
    torch.testing.assert_close(hidden.grad, expected)


@pytest.mark.parametrize(
    ("masks", "message"),
    [
        ({"txt": torch.ones(4)}, "unknown modality"),
        ({"text": torch.ones(3)}, r"masks\['text'\]: expected shape \(4,\) to match H, got \(3,\)"),
        ({"text": [1, 1, 1, 1]}, "expected a tensor"),
    ],
)
def test_bad_masks_raise(masks: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        modality_pool(H, masks)


def test_bad_hidden_and_eps_raise() -> None:
    with pytest.raises(InputError, match="H"):
        modality_pool(torch.ones(4), {})
    with pytest.raises(InputError, match="eps"):
        modality_pool(H, {}, eps=0.0)
