"""Where the shipped defaults live (``data/defaults`` of the repository, installed in editable mode)."""

from __future__ import annotations

from pathlib import Path

DEFAULTS_DIR = Path(__file__).resolve().parents[1] / "data" / "defaults"
#: The pretrained filter: verifier checkpoint (``verifier.json`` + ``.safetensors``) and ``filter.json``. Its
#: verifier reads the camera image as well as the state (``SafetyFilter.uses_image``).
DEFAULT_FILTER = DEFAULTS_DIR / "filter"
#: The same filter with a verifier that reads the state only: for a robot without the camera, and for world-model
#: rollouts, whose learned dynamics predict no pixels.
DEFAULT_STATE_FILTER = DEFAULTS_DIR / "filter_state"
#: The critic the default labels were computed with.
DEFAULT_CRITIC = DEFAULTS_DIR / "critic"
#: The learned dynamics world model.
DEFAULT_DYNAMICS = DEFAULTS_DIR / "dynamics"
