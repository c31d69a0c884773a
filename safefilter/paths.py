"""Where the shipped defaults live (``data/defaults`` of the repository, installed in editable mode)."""

from __future__ import annotations

from pathlib import Path

DEFAULTS_DIR = Path(__file__).resolve().parents[1] / "data" / "defaults"
#: The pretrained filter: verifier checkpoint (``verifier.json`` + ``.safetensors``) and ``filter.json``.
DEFAULT_FILTER = DEFAULTS_DIR / "filter"
#: The critic the default labels were computed with.
DEFAULT_CRITIC = DEFAULTS_DIR / "critic"
#: The learned dynamics world model.
DEFAULT_DYNAMICS = DEFAULTS_DIR / "dynamics"
