"""The backbone protocol and the registry that rebuilds a backbone from its JSON config.

A backbone turns a :class:`ContextBatch` into final-layer hidden states H (B, T, D) and the modality masks
M_m (B, T) for m in (text, image, state, action) that :func:`modality_pool` reads.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Callable
from typing import Any

import torch

from safefilter.core import InputError
from safefilter.learned.batch import ContextBatch

BackboneBuilder = Callable[..., "Backbone"]

# Built-in kinds are imported on first use so that `import safefilter.learned` never imports transformers.
_BUILTIN_BACKBONES: dict[str, str] = {
    "embedded": "safefilter.learned.backbones.embedded:EmbeddedBackbone",
    "hidden_states": "safefilter.learned.backbones.hidden_states:HiddenStatesBackbone",
    "hf": "safefilter.learned.backbones.hf:HFBackbone",
}
_REGISTERED: dict[str, BackboneBuilder] = {}


class Backbone(torch.nn.Module, abc.ABC):
    """Context encoder: ``forward(batch) -> (H (B, T, D), masks {modality: (B, T)})``.

    Attributes:
        kind: Registry name, stored in checkpoints.
        hidden_dim: D, the width of H.
        uses_image: Whether ``forward`` reads ``batch.images`` (the verifier then requires a camera image).
        uses_hidden_states: Whether ``forward`` reads ``batch.hidden_states`` / ``batch.masks``.
    """

    kind: str = ""
    hidden_dim: int
    uses_image: bool = False
    uses_hidden_states: bool = False

    @abc.abstractmethod
    def forward(self, batch: ContextBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Encode the batch into hidden states H (B, T, D) and masks (B, T) per modality."""

    @abc.abstractmethod
    def config(self) -> dict[str, Any]:
        """A JSON-able dict with ``kind`` and every argument :func:`build_backbone` needs to rebuild this backbone."""

    @classmethod
    def from_config(cls, config: dict[str, Any], **runtime: Any) -> Backbone:
        """Rebuild from :meth:`config` (``kind`` is dropped; ``runtime`` holds objects JSON cannot carry)."""
        arguments = {key: value for key, value in config.items() if key not in ("kind", "hidden_dim")}
        return cls(**arguments, **runtime)

    def freeze(self) -> Backbone:
        """Stop gradients into every parameter (the paper freezes its pretrained backbone)."""
        for parameter in self.parameters():
            parameter.requires_grad_(False)
        return self

    def unfreeze(self) -> Backbone:
        """Make every parameter trainable again."""
        for parameter in self.parameters():
            parameter.requires_grad_(True)
        return self

    @property
    def trainable(self) -> bool:
        """True when any parameter takes gradients."""
        return any(parameter.requires_grad for parameter in self.parameters())


def register_backbone(kind: str, builder: BackboneBuilder) -> None:
    """Make ``build_backbone({"kind": kind, ...})`` call ``builder(config, **runtime)``.

    Raises:
        InputError: when ``kind`` is already taken.
    """
    if kind in _BUILTIN_BACKBONES or kind in _REGISTERED:
        raise InputError(f"backbone kind {kind!r} is already registered")
    _REGISTERED[kind] = builder


def backbone_kinds() -> tuple[str, ...]:
    """Every kind :func:`build_backbone` knows."""
    return tuple(_BUILTIN_BACKBONES) + tuple(_REGISTERED)


def build_backbone(config: dict[str, Any], **runtime: Any) -> Backbone:
    """Rebuild a backbone from its :meth:`Backbone.config` dict.

    Args:
        config: ``{"kind": ..., <constructor arguments>}``.
        runtime: Objects a JSON config cannot carry (e.g. ``tokenizer=`` or ``embed_hook=`` for the HF adapter).

    Raises:
        InputError: on a missing or unknown ``kind`` or arguments the backbone does not accept.
    """
    if not isinstance(config, dict) or not isinstance(config.get("kind"), str):
        raise InputError(f"backbone config: expected a dict with a str 'kind', got {config!r}")
    kind = config["kind"]
    if kind in _REGISTERED:
        return _REGISTERED[kind](config, **runtime)
    if kind not in _BUILTIN_BACKBONES:
        raise InputError(f"backbone config: unknown kind {kind!r}, known kinds are {backbone_kinds()}")
    module_name, class_name = _BUILTIN_BACKBONES[kind].split(":")
    backbone_class = getattr(importlib.import_module(module_name), class_name)
    try:
        return backbone_class.from_config(config, **runtime)
    except TypeError as error:
        raise InputError(f"backbone config for kind {kind!r}: {error}") from None
