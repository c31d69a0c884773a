"""Names the parsers offer as choices and defaults, kept here so that ``safefilter --help`` starts no PyBullet.

They mirror the task suite and the base policy; ``tests/test_cli.py`` checks that they agree.
"""

from __future__ import annotations

import argparse
from typing import Any

#: The suite's task families (``safefilter.data.sim.tasks``).
FAMILY_NAMES = ("pick_place", "push", "reach", "two_stage")
#: The base policy's profiles (``safefilter.data.policy.PROFILES``) and the default one.
PROFILE_NAMES = ("fast", "slow")
DEFAULT_PROFILE = "slow"


def options(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    """The parsed options ``names`` as keyword arguments (option ``--batch-size`` is ``batch_size``)."""
    return {name: getattr(args, name) for name in names}
