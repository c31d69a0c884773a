"""The embedded default backbone: a small multimodal token encoder trained from scratch, fast on CPU.

Token sequence (T = L_text + P + G + K tokens, each of width D = ``d_model``)::

    [ text_1 .. text_L | patch_1 .. patch_P | state_1 .. state_G | action_1 .. action_K ]

- text: hashed word tokens of the instruction (:mod:`.text`), padding is masked out of attention and pooling;
- image: P = (image_size / patch)^2 patch tokens from a 3-layer patchifying CNN stem on the uint8 image scaled to
  [0, 1] (centred);
- state: one linear token per group of consecutive state entries (``state_groups``, naturally one group per
  :class:`StateSpec` key: joint_pos, ee_pose, object_poses, goal); a single token when ``state_groups`` is None;
- action: one linear token per action of the chunk.

Every token adds a learned position embedding and a learned modality-type embedding, then pre-norm transformer
encoder layers (:class:`EncoderLayer`) mix all tokens. The last layer's output (after a final LayerNorm) is H.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from safefilter.core import InputError, check_int
from safefilter.learned.backbones.base import Backbone
from safefilter.learned.backbones.text import hashed_token_batch
from safefilter.learned.batch import MODALITIES, ContextBatch


def merge_patches(x: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, H, W, C) -> (B, H / f, W / f, f·f·C): each output pixel holds its f x f input block, row-major."""
    batch, height, width, channels = x.shape
    x = x.reshape(batch, height // factor, factor, width // factor, factor, channels)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(batch, height // factor, width // factor, factor * factor * channels)


class PatchStem(nn.Module):
    """A 3-stage CNN stem of non-overlapping convolutions (kernel = stride: 4, 2, then patch / 8), channels-last.

    A convolution whose kernel equals its stride is a linear map of each input block, so every stage is
    :func:`merge_patches` followed by ``nn.Linear``: the same function as ``Conv2d(kernel_size=f, stride=f)``,
    without the convolution call overhead that dominates on tiny CPU inputs. ReLU between stages.

    Args:
        d_model: Output channels (token width).
        patch: Patch side [px]; a multiple of 8.
    """

    def __init__(self, d_model: int, patch: int) -> None:
        super().__init__()
        self.factors = (4, 2, patch // 8)
        channels = (3, 24, 48, d_model)
        self.stages = nn.ModuleList(
            nn.Linear(factor * factor * c_in, c_out)
            for factor, c_in, c_out in zip(self.factors, channels, channels[1:])
        )

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) float -> (B, H·W / patch², d_model) patch tokens, row-major."""
        x = pixels
        for index, (factor, stage) in enumerate(zip(self.factors, self.stages)):
            x = stage(merge_patches(x, factor) if factor > 1 else x)
            if index < len(self.stages) - 1:
                x = torch.relu(x)
        return x.flatten(1, 2)


class GroupedTokens(nn.Module):
    """One linear token per group of consecutive input entries: token_g = W_g x_g + b_g.

    Computed as ``M (x ⊙ W)`` with a fixed 0/1 group matrix M (G, S) and one weight row per input entry, so all
    G tokens cost three tensor operations instead of G separate ``nn.Linear`` calls; each W_g is initialized as
    ``nn.Linear(|g|, d)`` would be.

    Args:
        groups: Sizes of the consecutive groups.
        d_model: Token width.
    """

    def __init__(self, groups: Sequence[int], d_model: int) -> None:
        super().__init__()
        self.groups = tuple(groups)
        size = sum(self.groups)
        self.weight = nn.Parameter(torch.empty(size, d_model))
        self.bias = nn.Parameter(torch.empty(len(self.groups), d_model))
        membership = torch.zeros(len(self.groups), size)
        start = 0
        for index, width in enumerate(self.groups):
            bound = 1.0 / width**0.5
            nn.init.uniform_(self.weight[start : start + width], -bound, bound)
            nn.init.uniform_(self.bias[index], -bound, bound)
            membership[index, start : start + width] = 1.0
            start += width
        self.register_buffer("membership", membership, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, S) -> (B, G, d_model)."""
        return torch.matmul(self.membership, x[:, :, None] * self.weight) + self.bias


class EncoderLayer(nn.Module):
    r"""Pre-norm transformer encoder layer (self-attention + ReLU feed-forward, dropout on both residuals).

    .. math::

        x \leftarrow x + \mathrm{Drop}(\mathrm{MHA}(\mathrm{LN}(x))), \qquad
        x \leftarrow x + \mathrm{Drop}(W_2\, \mathrm{Drop}(\mathrm{ReLU}(W_1 \mathrm{LN}(x))))

    The same computation as ``nn.TransformerEncoderLayer(norm_first=True, activation="relu")``, written out
    because the stock layer's fast-path checks and fused kernels cost more than its arithmetic at this size
    (T ~ 40 tokens) on CPU, and its eval fast path rounds differently from its training path. ReLU rather than
    GELU: the exact GELU costs about six times as much per element on CPU.

    Args:
        d_model: Token width.
        n_heads: Attention heads.
        ffn_dim: Feed-forward width.
        dropout: Dropout probability.
    """

    def __init__(self, d_model: int, n_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.scale = (d_model // n_heads) ** -0.5
        self.norm1 = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.ff1 = nn.Linear(d_model, ffn_dim)
        self.ff2 = nn.Linear(ffn_dim, d_model)

    def forward(self, x: torch.Tensor, padding: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, T, D); padding (B, T) bool, True = key ignored by attention (or None)."""
        batch, length, width = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(batch, length, 3, self.n_heads, -1).permute(2, 0, 3, 1, 4)
        # Plain attention arithmetic: at T ~ 40 tokens the fused SDPA kernels cost several times more in setup.
        scores = torch.matmul(q, k.transpose(-2, -1)) * self.scale
        if padding is not None:
            scores = scores.masked_fill(padding[:, None, None, :], float("-inf"))
        weights = torch.softmax(scores, dim=-1)
        if self.training and self.dropout > 0:
            weights = F.dropout(weights, self.dropout, training=True)
        attended = torch.matmul(weights, v)
        attended = self.out(attended.transpose(1, 2).reshape(batch, length, width))
        if not (self.training and self.dropout > 0):
            # Inference: no dropout calls at all (each costs as much as the arithmetic at this size).
            x = x + attended
            return x + self.ff2(torch.relu(self.ff1(self.norm2(x))))
        x = x + F.dropout(attended, self.dropout, training=True)
        feed = F.dropout(torch.relu(self.ff1(self.norm2(x))), self.dropout, training=True)
        return x + F.dropout(self.ff2(feed), self.dropout, training=True)


class EmbeddedBackbone(Backbone):
    """Small multimodal transformer encoder over text, image patches, state and action tokens.

    Args:
        state_dim: S, the length of the state vector.
        action_dim: A, the action dimension (7 for EEDelta actions).
        chunk_len: K, actions per chunk.
        d_model: D, token width.
        n_layers: Transformer encoder layers.
        n_heads: Attention heads (must divide ``d_model``).
        image_size: Side of the square camera image [px]; other sizes are refused.
        patch: Side of an image patch [px]; a multiple of 8 that divides ``image_size``.
        text_vocab: Size of the hashed word vocabulary (id 0 is padding).
        max_text_tokens: L_text, words kept from the instruction.
        use_image: Whether to read the camera image at all.
        state_groups: Sizes of consecutive state-vector segments, one token each (must sum to ``state_dim``);
            None gives a single state token.
        dropout: Dropout inside the encoder layers.
        ffn_mult: Width of the encoder feed-forward layer in multiples of ``d_model``.
    """

    kind = "embedded"

    def __init__(
        self,
        state_dim: int,
        action_dim: int = 7,
        chunk_len: int = 5,
        d_model: int = 64,
        n_layers: int = 2,
        n_heads: int = 4,
        image_size: int = 64,
        patch: int = 16,
        text_vocab: int = 4096,
        max_text_tokens: int = 16,
        use_image: bool = True,
        state_groups: Sequence[int] | None = None,
        dropout: float = 0.1,
        ffn_mult: int = 2,
    ) -> None:
        super().__init__()
        state_dim, action_dim, chunk_len, d_model, n_layers, n_heads, max_text_tokens, ffn_mult = (
            check_int(value, f"EmbeddedBackbone.{name}", minimum=1)
            for name, value in (
                ("state_dim", state_dim),
                ("action_dim", action_dim),
                ("chunk_len", chunk_len),
                ("d_model", d_model),
                ("n_layers", n_layers),
                ("n_heads", n_heads),
                ("max_text_tokens", max_text_tokens),
                ("ffn_mult", ffn_mult),
            )
        )
        text_vocab = check_int(text_vocab, "EmbeddedBackbone.text_vocab", minimum=2)  # id 0 is padding
        if d_model % n_heads:
            raise InputError(f"EmbeddedBackbone.n_heads: {n_heads} does not divide d_model = {d_model}")
        if use_image and (patch < 8 or patch % 8 or image_size % patch):
            raise InputError(
                f"EmbeddedBackbone.patch: expected a multiple of 8 that divides image_size = {image_size}, got {patch}"
            )
        groups = (state_dim,) if state_groups is None else tuple(int(size) for size in state_groups)
        if any(size < 1 for size in groups) or sum(groups) != state_dim:
            raise InputError(
                f"EmbeddedBackbone.state_groups: expected positive sizes summing to state_dim = {state_dim}, "
                f"got {state_groups}"
            )
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.chunk_len = chunk_len
        self.d_model = d_model
        self.n_layers = n_layers
        self.n_heads = n_heads
        self.image_size = image_size
        self.patch = patch
        self.text_vocab = text_vocab
        self.max_text_tokens = max_text_tokens
        self.use_image = bool(use_image)
        self.uses_image = self.use_image
        self.state_groups = None if state_groups is None else groups
        self.dropout = float(dropout)
        self.ffn_mult = ffn_mult
        self.hidden_dim = d_model

        self.text_embed = nn.Embedding(text_vocab, d_model, padding_idx=0)
        self.n_patches = (image_size // patch) ** 2 if self.use_image else 0
        if self.use_image:
            self.image_stem = PatchStem(d_model, patch)
        self.state_embed = GroupedTokens(groups, d_model)
        self.action_embed = nn.Linear(action_dim, d_model)
        # Learned positions of the full layout text (max_text_tokens) | image | state | action, and one learned
        # type embedding per modality added to every token of that modality.
        lengths = (max_text_tokens, self.n_patches, len(groups), chunk_len)
        self.position = nn.Parameter(torch.zeros(sum(lengths), d_model))
        nn.init.normal_(self.position, std=0.02)
        self.type_embed = nn.Embedding(len(MODALITIES), d_model)
        type_index = torch.cat([torch.full((n,), index, dtype=torch.long) for index, n in enumerate(lengths)])
        self.register_buffer("type_index", type_index, persistent=False)
        self.encoder = nn.ModuleList(
            EncoderLayer(d_model, n_heads, ffn_mult * d_model, dropout) for _ in range(n_layers)
        )
        self.final_norm = nn.LayerNorm(d_model)

        self._layouts: dict[tuple[int, torch.device], tuple[torch.Tensor, torch.Tensor]] = {}

    def config(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "hidden_dim": self.hidden_dim,
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "chunk_len": self.chunk_len,
            "d_model": self.d_model,
            "n_layers": self.n_layers,
            "n_heads": self.n_heads,
            "image_size": self.image_size,
            "patch": self.patch,
            "text_vocab": self.text_vocab,
            "max_text_tokens": self.max_text_tokens,
            "use_image": self.use_image,
            "state_groups": None if self.state_groups is None else list(self.state_groups),
            "dropout": self.dropout,
            "ffn_mult": self.ffn_mult,
        }

    def forward(self, batch: ContextBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Encode the batch.

        The text segment is cut to the longest instruction of the batch (at most ``max_text_tokens``): cut
        positions would be padding in every row, which attention and pooling ignore anyway, so the result is the
        same and the single-context case runs without any padding mask. T therefore varies from batch to batch.

        Returns:
            H (B, T, D) and masks (B, T) float for text, image, state, action (image is all zeros when the
            backbone uses no image; text is zero on padding). Masks may be expanded views: do not modify them.

        Raises:
            InputError: on shapes that do not match the configuration, or a missing / wrong image.
        """
        batch.validate(chunk_len=self.chunk_len, action_dim=self.action_dim, state_dim=self.state_dim)
        device = self.position.device
        batch_size = len(batch)

        ids, text_valid = hashed_token_batch(batch.instructions, self.text_vocab, self.max_text_tokens, trim=True)
        text_length = ids.shape[1]
        ids, text_valid = ids.to(device), text_valid.to(device)
        segments = [self.text_embed(ids)]
        if self.use_image:
            segments.append(self._image_tokens(batch.images, batch_size))
        segments.append(self.state_embed(batch.states.to(device=device, dtype=torch.float32)))
        segments.append(self.action_embed(batch.chunks.to(device=device, dtype=torch.float32)))
        rows, layout = self._layout(text_length, device)
        offsets = (self.position + self.type_embed(self.type_index))[rows]
        tokens = torch.cat(segments, dim=1) + offsets
        length = layout.shape[1]
        padded = not bool(text_valid.all())
        padding = None
        if padded:
            # True = ignored by attention: only text padding. Every row keeps its state and action tokens, so no
            # row is ever fully masked (which would give NaN attention).
            padding = torch.zeros(batch_size, length, dtype=torch.bool, device=device)
            padding[:, :text_length] = ~text_valid
        hidden = tokens
        for layer in self.encoder:
            hidden = layer(hidden, padding)
        hidden = self.final_norm(hidden)

        layout = layout.to(hidden.dtype)
        masks = {name: layout[index].expand(batch_size, length) for index, name in enumerate(MODALITIES)}
        if padded:
            text_mask = torch.zeros(batch_size, length, dtype=hidden.dtype, device=device)
            text_mask[:, :text_length] = text_valid.to(hidden.dtype)
            masks["text"] = text_mask
        return hidden, masks

    def _layout(self, text_length: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows of the full position table kept for this text length (T,), and the (4, T) 0/1 modality layout.

        Cached per text length: the layout never changes for a given configuration.
        """
        key = (text_length, device)
        cached = self._layouts.get(key)
        if cached is None:
            lengths = (text_length, self.n_patches, len(self.state_embed.groups), self.chunk_len)
            full_text = self.max_text_tokens
            rows = torch.cat([torch.arange(text_length), torch.arange(full_text, self.position.shape[0])])
            layout = torch.zeros(len(MODALITIES), sum(lengths))
            start = 0
            for index, size in enumerate(lengths):
                layout[index, start : start + size] = 1.0
                start += size
            cached = (rows.to(device), layout.to(device))
            self._layouts[key] = cached
        return cached

    def _image_tokens(self, images: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """Patch tokens (B, P, D) of uint8 images (B, H, W, 3)."""
        images = self.check_images(images, batch_size)
        device = self.position.device
        # uint8 -> [0, 1], then centred: keeps the stem's input near zero mean at initialization.
        pixels = images.to(device=device, dtype=torch.float32) * (1.0 / 255.0) - 0.5
        return self.image_stem(pixels)

    def check_images(self, images: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """The batch's images, when they are the (B, image_size, image_size, 3) uint8 tensor this backbone reads.

        Raises:
            InputError: naming ``batch.images`` when they are missing or of another shape or dtype.
        """
        expected = (batch_size, self.image_size, self.image_size, 3)
        if images is None:
            raise InputError(f"batch.images: this backbone reads the camera image, expected {expected} uint8, got None")
        if tuple(images.shape) != expected or images.dtype != torch.uint8:
            raise InputError(f"batch.images: expected {expected} uint8, got {tuple(images.shape)} {images.dtype}")
        return images
