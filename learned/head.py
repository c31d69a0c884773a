"""The dual-branch head: a safety classifier (logit of p) and a parallel advantage regressor (Â)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from safefilter.core import InputError, check_int, check_real


class DualBranchHead(nn.Module):
    """Two parallel two-layer FFNs on the pooled feature z (the paper's "Dual-Branch Safety Prediction Head").

    .. math::

        p = \\sigma(\\mathrm{FFN}_\\text{cls}(z)), \\qquad \\widehat{A} = h_\\phi(z), \\qquad
        \\mathrm{FFN}_b(z) = w_{2,b}^\\top\\, \\mathrm{Drop}(\\mathrm{ReLU}(W_{1,b} z + b_{1,b})) + b_{2,b}

    for the branches b ∈ {cls, reg}, each with its own weights (ReLU: several times cheaper than GELU on CPU).
    The two branches are computed together: their first layers are stacked in one ``Linear(in_dim, 2·hidden_dim)``
    (rows ``[:hidden_dim]`` classify, the rest regress) and their output layers are one (2, hidden_dim) weight
    applied row-wise, so no weight is shared and the result equals two separate FFNs, at half the operator calls
    (which dominate at this size on CPU).

    An optional LayerNorm on z, shared by both branches, puts the pooled summaries of any backbone on one scale
    (hidden states of large pretrained models have norms in the hundreds; zero vectors of missing modalities stay
    well defined).

    Args:
        in_dim: Width of z (4 D).
        hidden_dim: Width of the hidden layer of each branch.
        dropout: Dropout after the hidden activation.
        input_norm: Whether to LayerNorm z first.
    """

    def __init__(self, in_dim: int, hidden_dim: int = 256, dropout: float = 0.1, input_norm: bool = True) -> None:
        super().__init__()
        in_dim = check_int(in_dim, "DualBranchHead.in_dim", minimum=1)
        hidden_dim = check_int(hidden_dim, "DualBranchHead.hidden_dim", minimum=1)
        self.in_dim = in_dim
        self.hidden_dim = hidden_dim
        self.dropout = check_real(dropout, "DualBranchHead.dropout", 0.0, 1.0, open_maximum=True)
        self.norm = nn.LayerNorm(in_dim) if input_norm else None
        self.hidden = nn.Linear(in_dim, 2 * hidden_dim)
        self.output_weight = nn.Parameter(torch.empty(2, hidden_dim))
        self.output_bias = nn.Parameter(torch.empty(2))
        # The initialization of nn.Linear(hidden_dim, 1), per branch.
        bound = 1.0 / math.sqrt(hidden_dim)
        nn.init.uniform_(self.output_weight, -bound, bound)
        nn.init.uniform_(self.output_bias, -bound, bound)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z (B, in_dim) -> (logit (B,), a_hat (B,)); p = sigmoid(logit).

        Raises:
            InputError: when z is not (B, in_dim).
        """
        if z.ndim != 2 or z.shape[1] != self.in_dim:
            raise InputError(f"z: expected shape (B, {self.in_dim}), got {tuple(z.shape)}")
        if self.norm is not None:
            z = self.norm(z)
        hidden = torch.relu(self.hidden(z))
        if self.training and self.dropout > 0:
            hidden = F.dropout(hidden, self.dropout, training=True)
        # (B, 2, h) * (2, h) summed over h: row 0 is the classifier's output layer, row 1 the regressor's.
        out = (hidden.view(-1, 2, self.hidden_dim) * self.output_weight).sum(dim=2) + self.output_bias
        return out[:, 0], out[:, 1]

    def branch_parameters(self, branch: str) -> dict[str, torch.Tensor]:
        """Views of one branch's weights (``"cls"`` or ``"reg"``): W1 (h, in), b1 (h,), w2 (h,), b2 ()."""
        if branch not in ("cls", "reg"):
            raise InputError(f"branch: expected 'cls' or 'reg', got {branch!r}")
        row = 0 if branch == "cls" else 1
        rows = slice(row * self.hidden_dim, (row + 1) * self.hidden_dim)
        return {
            "W1": self.hidden.weight[rows],
            "b1": self.hidden.bias[rows],
            "w2": self.output_weight[row],
            "b2": self.output_bias[row],
        }
