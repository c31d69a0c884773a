"""Verifier backbones: context -> final-layer hidden states H (B, T, D) and modality masks.

``HFBackbone`` is imported lazily (on first attribute access) so that importing the package never imports
``transformers``.
"""

from __future__ import annotations

from typing import Any

from safefilter.learned.backbones.base import Backbone, backbone_kinds, build_backbone, register_backbone
from safefilter.learned.backbones.embedded import EmbeddedBackbone
from safefilter.learned.backbones.hidden_states import HiddenStatesBackbone

__all__ = [
    "Backbone",
    "EmbeddedBackbone",
    "HFBackbone",
    "HiddenStatesBackbone",
    "backbone_kinds",
    "build_backbone",
    "register_backbone",
]


def __getattr__(name: str) -> Any:
    if name == "HFBackbone":
        from safefilter.learned.backbones.hf import HFBackbone

        return HFBackbone
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
