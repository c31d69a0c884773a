"""The Hugging Face adapter: any ``transformers`` ``AutoModel`` as the verifier backbone.

The context enters the model as ``inputs_embeds``::

    [ text embeddings (L) | image embeddings (P, optional) | state embeddings (G) | action embeddings (K) ]

Text goes through the model's own input embedding table (ids from the tokenizer when one is given, else hashed
word ids into the model's vocabulary). State and action tokens come from an *embedding hook*, by default
:class:`LinearTokenHook`: one learned linear map per state group and one for the actions, into the model's embedding
width (the role of the paper's dedicated state and action tokenizers). Image tokens come from an optional image hook.
H is the hidden state of layer ``layer`` (``output_hidden_states=True``); the masks mark the four segments (text
padding excluded). Nothing is downloaded: pass a model object or a config you built locally.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import torch
import transformers
from torch import nn
from transformers.models.auto.configuration_auto import CONFIG_MAPPING

from safefilter.core import InputError
from safefilter.learned.backbones.base import Backbone
from safefilter.learned.backbones.text import hashed_token_batch
from safefilter.learned.batch import MODALITIES, ContextBatch


class LinearTokenHook(nn.Module):
    """Default state / action embedding hook: linear tokens plus a learned offset per modality.

    Args:
        state_dim: S.
        action_dim: A.
        embed_dim: E, the model's input embedding width.
        state_groups: Sizes of consecutive state segments, one token each (sum S); None gives one token.
    """

    def __init__(self, state_dim: int, action_dim: int, embed_dim: int, state_groups: Sequence[int] | None = None):
        super().__init__()
        groups = (state_dim,) if state_groups is None else tuple(int(size) for size in state_groups)
        if any(size < 1 for size in groups) or sum(groups) != state_dim:
            raise InputError(f"state_groups: expected positive sizes summing to state_dim = {state_dim}, got {groups}")
        self.groups = groups
        self.state_embed = nn.ModuleList(nn.Linear(size, embed_dim) for size in groups)
        self.action_embed = nn.Linear(action_dim, embed_dim)
        # Distinguish state from action tokens even in models without token-type embeddings.
        self.offsets = nn.Parameter(torch.zeros(2, embed_dim))
        nn.init.normal_(self.offsets, std=0.02)

    def forward(self, states: torch.Tensor, chunks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S), (B, K, A) -> state embeddings (B, G, E), action embeddings (B, K, E)."""
        pieces = torch.split(states, list(self.groups), dim=1)
        state_tokens = torch.stack([embed(piece) for embed, piece in zip(self.state_embed, pieces)], dim=1)
        return state_tokens + self.offsets[0], self.action_embed(chunks) + self.offsets[1]


def _model_from(model: Any) -> transformers.PreTrainedModel:
    """A model object from a model, a config object or a config dict (``model_type`` names the class)."""
    if isinstance(model, transformers.PreTrainedModel):
        return model
    if isinstance(model, dict):
        model_type = model.get("model_type")
        if model_type not in CONFIG_MAPPING:
            raise InputError(f"HFBackbone.model: unknown transformers model_type {model_type!r}")
        model = CONFIG_MAPPING[model_type].from_dict(model)
    if isinstance(model, transformers.PretrainedConfig):
        return transformers.AutoModel.from_config(model)
    raise InputError(
        f"HFBackbone.model: expected a transformers PreTrainedModel, PretrainedConfig or config dict, "
        f"got {type(model).__name__}"
    )


class HFBackbone(Backbone):
    """Adapter over a ``transformers`` model run with ``output_hidden_states=True``.

    Args:
        model: A ``PreTrainedModel``, or a ``PretrainedConfig`` / config dict to build one with random weights
            (``AutoModel.from_config``; never ``from_pretrained``).
        state_dim: S.
        action_dim: A.
        chunk_len: K.
        embed_hook: Module ``(states (B, S), chunks (B, K, A)) -> (state (B, G, E), action (B, K, E))``; default
            :class:`LinearTokenHook`.
        tokenizer: A ``transformers`` tokenizer for the instruction; None uses hashed word ids.
        layer: Index into ``outputs.hidden_states`` (-1 = final layer, as in the paper).
        max_text_tokens: L, text positions.
        state_groups: State segments of the default hook.
        image_hook: Optional module ``images (B, H, W, 3) uint8 -> (B, P, E)``; None gives no image tokens.
    """

    kind = "hf"

    def __init__(
        self,
        model: Any,
        state_dim: int,
        action_dim: int = 7,
        chunk_len: int = 5,
        embed_hook: nn.Module | None = None,
        tokenizer: Any = None,
        layer: int = -1,
        max_text_tokens: int = 32,
        state_groups: Sequence[int] | None = None,
        image_hook: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.model = _model_from(model)
        model_config = self.model.config
        embed_dim = int(self.model.get_input_embeddings().embedding_dim)
        n_states = getattr(model_config, "num_hidden_layers", None)
        if n_states is not None and not -(n_states + 1) <= layer <= n_states:
            raise InputError(f"HFBackbone.layer: expected an index into {n_states + 1} hidden states, got {layer}")
        self.state_dim = int(state_dim)
        self.action_dim = int(action_dim)
        self.chunk_len = int(chunk_len)
        self.layer = int(layer)
        self.max_text_tokens = int(max_text_tokens)
        self.state_groups = None if state_groups is None else tuple(int(size) for size in state_groups)
        self.custom_hook = embed_hook is not None
        self.embed_hook = embed_hook or LinearTokenHook(self.state_dim, self.action_dim, embed_dim, self.state_groups)
        self.image_hook = image_hook
        self.uses_image = image_hook is not None
        self.tokenizer = tokenizer
        self.hidden_dim = int(model_config.hidden_size)
        self.vocab_size = int(model_config.vocab_size)
        pad = getattr(model_config, "pad_token_id", None)
        self.pad_id = 0 if pad is None else int(pad)

    def config(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "hidden_dim": self.hidden_dim,
            "model": json.loads(self.model.config.to_json_string(use_diff=False)),
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "chunk_len": self.chunk_len,
            "layer": self.layer,
            "max_text_tokens": self.max_text_tokens,
            "state_groups": None if self.state_groups is None else list(self.state_groups),
            # Objects JSON cannot carry: recorded so that rebuilding without them fails loudly.
            "tokenizer": None if self.tokenizer is None else str(getattr(self.tokenizer, "name_or_path", "custom")),
            "embed_hook": "custom" if self.custom_hook else "linear",
            "image_hook": None if self.image_hook is None else "custom",
        }

    @classmethod
    def from_config(cls, config: dict[str, Any], **runtime: Any) -> HFBackbone:
        """Rebuild with random weights (the checkpoint's tensors are loaded afterwards).

        Raises:
            InputError: when the config used a tokenizer or custom hooks and ``runtime`` does not pass them.
        """
        for name, default in (("tokenizer", None), ("embed_hook", "linear"), ("image_hook", None)):
            if config.get(name, default) != default and runtime.get(name) is None:
                raise InputError(
                    f"HFBackbone: the checkpoint was built with {name}={config[name]!r}; pass {name}=... to rebuild it"
                )
        arguments = {
            key: config[key]
            for key in ("state_dim", "action_dim", "chunk_len", "layer", "max_text_tokens", "state_groups")
            if key in config
        }
        return cls(model=config["model"], **arguments, **runtime)

    def freeze(self) -> HFBackbone:
        """Freeze the transformers model only: the hooks are new, randomly initialized layers and stay trainable."""
        for parameter in self.model.parameters():
            parameter.requires_grad_(False)
        return self

    def _text(self, instructions: list[str], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        if self.tokenizer is None:
            ids, valid = hashed_token_batch(instructions, self.vocab_size, self.max_text_tokens, self.pad_id)
        else:
            encoded = self.tokenizer(
                instructions,
                padding="max_length",
                truncation=True,
                max_length=self.max_text_tokens,
                return_tensors="pt",
            )
            ids, valid = encoded["input_ids"], encoded["attention_mask"].bool()
        return ids.to(device), valid.to(device)

    def forward(self, batch: ContextBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Run the model on the concatenated embeddings and return the chosen layer's hidden states and masks.

        Raises:
            InputError: on shapes that do not match the configuration, or a missing image with an image hook.
        """
        batch.validate(chunk_len=self.chunk_len, action_dim=self.action_dim, state_dim=self.state_dim)
        device = self.model.get_input_embeddings().weight.device
        dtype = self.model.get_input_embeddings().weight.dtype
        ids, text_valid = self._text(list(batch.instructions), device)
        segments = {"text": self.model.get_input_embeddings()(ids)}
        if self.image_hook is not None:
            if batch.images is None:
                raise InputError("batch.images: this backbone has an image hook and needs images (B, H, W, 3) uint8")
            segments["image"] = self.image_hook(batch.images.to(device)).to(dtype)
        state_tokens, action_tokens = self.embed_hook(
            batch.states.to(device=device, dtype=torch.float32), batch.chunks.to(device=device, dtype=torch.float32)
        )
        segments["state"], segments["action"] = state_tokens.to(dtype), action_tokens.to(dtype)
        batch_size = len(batch)
        valid = {"text": text_valid}
        for name in ("image", "state", "action"):
            if name in segments:
                valid[name] = torch.ones(batch_size, segments[name].shape[1], dtype=torch.bool, device=device)
        names = [name for name in MODALITIES if name in segments]
        embeds = torch.cat([segments[name] for name in names], dim=1)
        attention = torch.cat([valid[name] for name in names], dim=1)
        outputs = self.model(inputs_embeds=embeds, attention_mask=attention.long(), output_hidden_states=True)
        hidden = outputs.hidden_states[self.layer]
        length = hidden.shape[1]
        masks = {}
        start = 0
        for name in names:
            width = segments[name].shape[1]
            mask = torch.zeros(batch_size, length, dtype=hidden.dtype, device=device)
            mask[:, start : start + width] = valid[name].to(hidden.dtype)
            masks[name] = mask
            start += width
        return hidden, masks
