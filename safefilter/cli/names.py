"""Names the parsers offer as choices and defaults, kept here so that ``safefilter --help`` starts no PyBullet.

They mirror the task suite and the base policy; ``tests/test_cli.py`` checks that they agree.
"""

from __future__ import annotations

import argparse
from typing import Any

from safefilter.core import InputError, check_int

#: The suite's task families (``safefilter.data.sim.tasks``).
FAMILY_NAMES = ("pick_place", "push", "reach", "two_stage")
#: The base policy's profiles (``safefilter.data.policy.PROFILES``) and the default one.
PROFILE_NAMES = ("fast", "slow")
DEFAULT_PROFILE = "slow"


def check_counts(args: argparse.Namespace, minimum: int, *names: str) -> None:
    """Refuse a parsed int option ``names`` below ``minimum`` before any work starts.

    Raises:
        InputError: naming the option as typed (``--batch-size``).
    """
    for name in names:
        check_int(getattr(args, name), "--" + name.replace("_", "-"), minimum=minimum)


def int_list(text: str, option: str) -> list[int]:
    """Comma-separated positive ints, e.g. ``"1,3,5"`` (empty: none).

    Raises:
        InputError: naming ``option``.
    """
    try:
        values = [int(item) for item in text.split(",") if item.strip()]
    except ValueError:
        raise InputError(f"{option}: expected comma-separated positive ints, got {text!r}") from None
    if any(value < 1 for value in values):
        raise InputError(f"{option}: expected comma-separated positive ints, got {text!r}")
    return values


def options(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    """The parsed options ``names`` as keyword arguments (option ``--batch-size`` is ``batch_size``)."""
    return {name: getattr(args, name) for name in names}
