"""The verifier's inference-only forward: an eval-mode :class:`VerifierModel` over an :class:`EmbeddedBackbone`,
its weights folded once into fewer, larger tensor operations.

At the shipped size (D = 64, two layers, ~30 tokens, N <= 5 candidates) the eager forward makes 114 tensor
operations a call (96 without the camera), each paying Python and dispatcher overhead, and for N candidates of one
state it encodes the one camera image, the one instruction and the one state N times. This path computes the same
function with 68 operations (54), doing the shared work once:

- the context (instruction, image, state) is encoded once and broadcast over the N rows;
- the token embeddings of an instruction are cached per instruction string;
- the position and modality-type embeddings are folded into the biases of the token embeddings;
- the image's [0, 1] scaling and centring are folded into the first stem stage, and the stem's three patch
  merges become one gather of its pixels;
- the G state-token linears are one block matrix, the attention scale is folded into the query weights, the two
  head branches' output layers are one (2 h, 2) matrix, and the modality pooling is one cached (4, T) matrix;
- no per-layer validation, no dropout branches, no autograd bookkeeping.

The input standardization is *not* folded into the embedding weights: with a state std of 2e-3 (the shipped
checkpoints) the folded weights would amplify float32 rounding of the raw state ~500-fold, while ``(s − μ) / σ``
is what eager computes, bit for bit.

The weights are a snapshot: :meth:`FusedForward.is_current` tells whether the model's parameters and buffers have
been modified in place since (optimizer steps, ``load_state_dict``, ``copy_``: each bumps a tensor's version
counter); :class:`~safefilter.learned.verifier.LearnedVerifier` rebuilds the snapshot when it is not. Assigning a
new parameter object to the model, or moving it with ``model.to(...)``, is not seen: build a new verifier then.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from safefilter.core import InputError
from safefilter.learned.backbones.embedded import EmbeddedBackbone, EncoderLayer
from safefilter.learned.backbones.text import hashed_tokens
from safefilter.learned.batch import ContextBatch
from safefilter.learned.model import VerifierModel

#: Instructions whose token embeddings are kept (one (L, D) tensor each; a robot sees a handful of instructions).
TEXT_CACHE_SIZE = 256


def weights_version(tensors: list[torch.Tensor]) -> int:
    """The sum of the tensors' version counters: it grows on every in-place change of any of them."""
    return sum(tensor._version for tensor in tensors)


def _snapshot(tensor: torch.Tensor) -> torch.Tensor:
    """A contiguous float32 copy that shares nothing with the model and records no gradient."""
    return tensor.detach().to(torch.float32).clone().contiguous()


class _Layer:
    """One :class:`EncoderLayer`'s weights, transposed for ``addmm`` and with the attention scale in the queries."""

    def __init__(self, layer: EncoderLayer) -> None:
        width = layer.out.in_features
        # Rows [0, D) of the fused projection are the queries: q·k·scale = (scale·q)·k. The scale is a power of
        # two for the shipped D / heads = 16, so this rescaling is exact there.
        scale = torch.ones(3 * width)
        scale[:width] = layer.scale
        self.heads = layer.n_heads
        self.norm1 = (_snapshot(layer.norm1.weight), _snapshot(layer.norm1.bias), layer.norm1.eps)
        self.qkv_weight = _snapshot(layer.qkv.weight * scale[:, None]).t().contiguous()
        self.qkv_bias = _snapshot(layer.qkv.bias * scale)
        self.out_weight, self.out_bias = _snapshot(layer.out.weight).t().contiguous(), _snapshot(layer.out.bias)
        self.norm2 = (_snapshot(layer.norm2.weight), _snapshot(layer.norm2.bias), layer.norm2.eps)
        self.ff1_weight, self.ff1_bias = _snapshot(layer.ff1.weight).t().contiguous(), _snapshot(layer.ff1.bias)
        self.ff2_weight, self.ff2_bias = _snapshot(layer.ff2.weight).t().contiguous(), _snapshot(layer.ff2.bias)

    def __call__(self, x: torch.Tensor, batch: int, length: int) -> torch.Tensor:
        """x (B·T, D) -> (B·T, D): pre-norm attention and feed-forward with their residuals, eval mode."""
        width = x.shape[1]
        weight, bias, eps = self.norm1
        qkv = torch.addmm(self.qkv_bias, F.layer_norm(x, (width,), weight, bias, eps), self.qkv_weight)
        q, k, v = qkv.view(batch, length, 3, self.heads, width // self.heads).permute(2, 0, 3, 1, 4)
        # Scale 1: the true scale is already in q.
        attended = F.scaled_dot_product_attention(q, k, v, scale=1.0)
        attended = attended.transpose(1, 2).reshape(batch * length, width)
        x = torch.addmm(self.out_bias, attended, self.out_weight).add_(x)
        weight, bias, eps = self.norm2
        feed = torch.addmm(self.ff1_bias, F.layer_norm(x, (width,), weight, bias, eps), self.ff1_weight).relu_()
        return torch.addmm(self.ff2_bias, feed, self.ff2_weight).add_(x)


class FusedForward:
    """The eval-mode forward of a :class:`VerifierModel` with an :class:`EmbeddedBackbone`, on a weight snapshot.

    Computes what ``model.eval()(batch)`` computes, up to float32 rounding (|Δ| ~ 1e-6 on the shipped
    checkpoints), for batches whose rows share one instruction: the N candidates of one state, as
    :meth:`~safefilter.learned.verifier.LearnedVerifier.score` builds them. Rows whose image (or state vector)
    is one expanded tensor (stride 0) are encoded once.

    Args:
        model: The model; its weights are copied (see the module docstring on staleness).

    Raises:
        InputError: when the model's backbone is not an :class:`EmbeddedBackbone`.
    """

    def __init__(self, model: VerifierModel) -> None:
        backbone = model.backbone
        if not isinstance(backbone, EmbeddedBackbone):
            raise InputError(f"FusedForward: needs an embedded backbone, got {type(backbone).__name__}")
        self.model = model
        # The model's tensors, listed once: walking the module tree at every call costs ~80 µs, summing ~5 µs.
        self._watched = [*model.parameters(), *model.buffers()]
        self.version = weights_version(self._watched)
        self.backbone = backbone
        self.device = model.state_mean.device
        self.chunk_len, self.action_dim, self.state_dim = backbone.chunk_len, backbone.action_dim, backbone.state_dim
        self.pool_eps = model.config.pool_eps
        with torch.no_grad():
            self._fold_inputs(model)
            self.layers = [_Layer(layer) for layer in backbone.encoder]
            self.final_norm = (
                _snapshot(backbone.final_norm.weight),
                _snapshot(backbone.final_norm.bias),
                backbone.final_norm.eps,
            )
            head = model.head
            self.head_norm = (
                None if head.norm is None else (_snapshot(head.norm.weight), _snapshot(head.norm.bias), head.norm.eps)
            )
            self.head_weight = _snapshot(head.hidden.weight).t().contiguous()
            self.head_bias = _snapshot(head.hidden.bias)
            # Column 0 reads the classifier's half of the hidden layer, column 1 the regressor's: two dot products
            # of one matmul, each over its own branch (the other half's weights are exact zeros).
            hidden = head.hidden_dim
            output = torch.zeros(2 * hidden, 2)
            output[:hidden, 0] = head.output_weight[0]
            output[hidden:, 1] = head.output_weight[1]
            self.output_weight, self.output_bias = output.to(self.device), _snapshot(head.output_bias)
        self._texts: dict[str, torch.Tensor] = {}
        self._pools: dict[int, torch.Tensor] = {}
        self._action_biases: dict[int, torch.Tensor] = {}

    def _fold_inputs(self, model: VerifierModel) -> None:
        """The token embeddings, with the position and type embeddings folded into their biases."""
        backbone = self.backbone
        offsets = _snapshot(backbone.position + backbone.type_embed(backbone.type_index))
        start = backbone.max_text_tokens
        self.text_table, self.text_offsets = _snapshot(backbone.text_embed.weight), offsets[:start]
        self.state_mean, self.state_std = _snapshot(model.state_mean), _snapshot(model.state_std)
        self.action_mean, self.action_std = _snapshot(model.action_mean), _snapshot(model.action_std)
        self.n_patches = backbone.n_patches
        if backbone.use_image:
            self._fold_stem(offsets[start : start + self.n_patches])
            start += self.n_patches
        # The G state linears as one (S, G·D) block matrix: row i holds W_i in the columns of its group only.
        grouped = backbone.state_embed
        width = grouped.weight.shape[1]
        groups = len(grouped.groups)
        block = grouped.membership.t()[:, :, None] * grouped.weight[:, None, :]
        self.state_weight = _snapshot(block.reshape(grouped.weight.shape[0], groups * width))
        self.state_bias = _snapshot(grouped.bias + offsets[start : start + groups]).reshape(groups * width)
        self.n_state_tokens = groups
        start += groups
        self.action_weight = _snapshot(backbone.action_embed.weight).t().contiguous()
        self.action_bias = _snapshot(backbone.action_embed.bias + offsets[start : start + backbone.chunk_len])

    def _fold_stem(self, patch_offsets: torch.Tensor) -> None:
        """The patch stem on raw uint8 pixels: scaling in stage 1, patch positions in the stage-3 bias."""
        stem = self.backbone.image_stem
        first, second, third = stem.stages
        # W (u / 255 − 0.5) + b = (W / 255) u + (b − 0.5 Σ W): the stem reads the uint8 values directly.
        self.stem = [
            (_snapshot(first.weight / 255.0).t().contiguous(), _snapshot(first.bias - 0.5 * first.weight.sum(1))),
            (_snapshot(second.weight).t().contiguous(), _snapshot(second.bias)),
            (_snapshot(third.weight).t().contiguous(), _snapshot(third.bias + patch_offsets)),
        ]
        self.stem_input = self.stem[0][0].shape[0]
        # Rows h = ((p·f3 + c)·f2 + b)·f1 + a (p the patch, c / b / a the block of stage 3 / 2 / 1; likewise for
        # columns): ordering the pixels (p_h, p_w, c_h, c_w, b_h, b_w, a_h, a_w, rgb) makes every stage's input
        # block a run of consecutive values, so the three merges of the eager stem become one gather of the
        # image's values in this order (a 1-d float index_select: 8 µs, against 18 µs for the 10-d permuted copy
        # and 35 µs for an index_select along dim 1).
        side, grid = self.backbone.image_size, self.backbone.image_size // self.backbone.patch
        f1, f2, f3 = stem.factors
        order = torch.arange(side * side * 3).view(grid, f3, f2, f1, grid, f3, f2, f1, 3)
        self.pixel_order = order.permute(0, 4, 1, 5, 2, 6, 3, 7, 8).reshape(-1).to(self.device)
        self._pixel_orders = {1: self.pixel_order}

    def is_current(self) -> bool:
        """Whether the model's weights are still those of the snapshot (none changed in place since)."""
        return weights_version(self._watched) == self.version

    def supports(self, batch: ContextBatch) -> bool:
        """Whether the batch's rows share one instruction (other batches need the eager padding masks)."""
        instructions = batch.instructions
        return len(instructions) > 0 and instructions.count(instructions[0]) == len(instructions)

    def __call__(self, batch: ContextBatch) -> torch.Tensor:
        """batch (one shared instruction, validated) -> (B, 2) float32 on the model's device: column 0 the logit,
        column 1 a_hat.

        Raises:
            InputError: on a missing or malformed image when the backbone reads one.
        """
        size = len(batch)
        segments = [self._text_tokens(batch.instructions[0])]
        if self.backbone.use_image:
            segments.append(self._image_tokens(batch.images, size))
        states = _shared(batch.states).to(device=self.device, dtype=torch.float32)
        states = (states - self.state_mean) / self.state_std
        state_tokens = torch.addmm(self.state_bias, states, self.state_weight)
        segments.append(state_tokens.view(states.shape[0], self.n_state_tokens, -1))
        chunks = batch.chunks.to(device=self.device, dtype=torch.float32)
        chunks = ((chunks - self.action_mean) / self.action_std).view(size * self.chunk_len, self.action_dim)
        action_tokens = torch.addmm(self._action_bias(size), chunks, self.action_weight)
        segments.append(action_tokens.view(size, self.chunk_len, -1))
        width = action_tokens.shape[1]
        x = torch.cat([segment.expand(size, -1, -1) for segment in segments], dim=1)
        length = x.shape[1]
        x = x.view(size * length, width)
        for layer in self.layers:
            x = layer(x, size, length)
        weight, bias, eps = self.final_norm
        hidden = F.layer_norm(x, (width,), weight, bias, eps).view(size, length, width)
        z = torch.matmul(self._pool(segments[0].shape[1], length), hidden).view(size, -1)
        if self.head_norm is not None:
            weight, bias, eps = self.head_norm
            z = F.layer_norm(z, (z.shape[1],), weight, bias, eps)
        hidden = torch.addmm(self.head_bias, z, self.head_weight).relu_()
        return torch.addmm(self.output_bias, hidden, self.output_weight)

    def _text_tokens(self, instruction: str) -> torch.Tensor:
        """(1, L, D): the instruction's word embeddings plus their positions (L = its word count, no padding)."""
        tokens = self._texts.get(instruction)
        if tokens is None:
            backbone = self.backbone
            ids, count = hashed_tokens(instruction, backbone.text_vocab, backbone.max_text_tokens)
            rows = torch.tensor(ids[:count], dtype=torch.long, device=self.device)
            tokens = (self.text_table[rows] + self.text_offsets[:count])[None]
            if len(self._texts) >= TEXT_CACHE_SIZE:
                self._texts.pop(next(iter(self._texts)))
            self._texts[instruction] = tokens
        return tokens

    def _image_tokens(self, images: torch.Tensor | None, size: int) -> torch.Tensor:
        """(1 or B, P, D) patch tokens with their positions, from (B, H, W, 3) uint8 images."""
        images = _shared(self.backbone.check_images(images, size)).to(self.device)
        count = images.shape[0]
        order = self._pixel_orders.get(count)
        if order is None:  # B distinct images: image i's values follow image i − 1's
            order = torch.cat([self.pixel_order + index * self.pixel_order.numel() for index in range(count)])
            self._pixel_orders[count] = order
        pixels = images.reshape(-1).to(torch.float32)
        x = torch.index_select(pixels, 0, order).view(-1, self.stem_input)
        (w1, b1), (w2, b2), (w3, b3) = self.stem
        x = torch.addmm(b1, x, w1).relu_().view(-1, w2.shape[0])
        x = torch.addmm(b2, x, w2).relu_().view(count, self.n_patches, w3.shape[0])
        return torch.baddbmm(b3, x, w3.expand(count, -1, -1))

    def _pool(self, text_length: int, length: int) -> torch.Tensor:
        """(4, T): row m averages the tokens of modality m (mask / (count + ε)), the eager pooling as one matrix."""
        pool = self._pools.get(text_length)
        if pool is None:
            sizes = (text_length, self.n_patches, self.n_state_tokens, self.chunk_len)
            pool = torch.zeros(len(sizes), length)
            start = 0
            for index, count in enumerate(sizes):
                pool[index, start : start + count] = 1.0 / (count + self.pool_eps)
                start += count
            pool = pool.to(self.device)
            self._pools[text_length] = pool
        return pool

    def _action_bias(self, size: int) -> torch.Tensor:
        """(B·K, D): the action tokens' bias and positions, repeated for B rows (cached per B)."""
        bias = self._action_biases.get(size)
        if bias is None:
            bias = self.action_bias.repeat(size, 1)
            self._action_biases[size] = bias
        return bias


def _shared(tensor: torch.Tensor) -> torch.Tensor:
    """The first row only, when every row is that row expanded (stride 0 along B): it is then encoded once."""
    return tensor[:1] if tensor.shape[0] > 1 and tensor.stride(0) == 0 else tensor
