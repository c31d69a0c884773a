"""Where the shipped defaults live: ``defaults/`` of the ``safefilter.data`` package.

In the repository that is ``data/defaults`` (an editable install maps the folder ``data`` to ``safefilter.data``);
a wheel ships the same files as package data, in ``site-packages/safefilter/data/defaults``. The folder is found
through the import system's spec of ``safefilter.data``, without running that package's code, so that the face does
not pull the data layer in just to name a file.
"""

from __future__ import annotations

from importlib.util import find_spec
from pathlib import Path


def _data_package_dir() -> Path:
    spec = find_spec("safefilter.data")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("safefilter.data is not installed: the shipped defaults cannot be found")
    return Path(next(iter(spec.submodule_search_locations))).resolve()


DEFAULTS_DIR = _data_package_dir() / "defaults"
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
