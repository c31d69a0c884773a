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
#: The simulated controller's limit modes (``safefilter.data.sim.world.LIMIT_MODES``) and blend time [s]
#: (``safefilter.data.sim.world.BLEND_S``).
LIMIT_MODES = ("reflex", "clamp", "ideal")
BLEND_S = 0.3
#: The suites (``safefilter.eval.closed_loop.SUITES``) and LIBERO-Spatial's task names
#: (``safefilter.integrations.libero.pipeline.TASKS``).
SUITE_NAMES = ("pybullet", "libero_spatial")
LIBERO_TASKS = tuple(f"libero_spatial_{i}" for i in range(10))


def add_suite_option(parser: argparse.ArgumentParser) -> None:
    """``--suite``: the PyBullet task suite, or LIBERO-Spatial (the libero extra)."""
    parser.add_argument(
        "--suite",
        choices=SUITE_NAMES,
        default=SUITE_NAMES[0],
        help="pybullet: this project's task suite; libero_spatial: LIBERO's 10 spatial tasks in MuJoCo "
        "(libero extra; families are libero_spatial_0..9, a seed is an init state 0-49)",
    )


def suite_families(args: argparse.Namespace) -> tuple[str, ...]:
    """``--families`` as a tuple, the suite's own when none were given."""
    if args.families:
        return tuple(f for f in args.families.split(",") if f)
    return LIBERO_TASKS if args.suite == "libero_spatial" else FAMILY_NAMES


def add_limits_option(parser: argparse.ArgumentParser, note: str = "") -> None:
    """``--limits``: what the simulated controller does at its velocity and acceleration limits."""
    parser.add_argument(
        "--limits",
        choices=LIMIT_MODES,
        default=LIMIT_MODES[0],
        help="the simulated controller at its velocity/acceleration limits (docs/architecture.md)" + note,
    )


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


def max_repairs_option(text: str | int | None, option: str = "--max-repairs") -> int | None:
    """``--max-repairs``: a positive int, or ``all`` (None: every reject is repaired).

    Raises:
        InputError: naming ``option``.
    """
    if text is None or (isinstance(text, str) and text.strip().lower() == "all"):
        return None
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"{option}: expected a positive int or 'all', got {text!r}") from None
    if value < 1:
        raise InputError(f"{option}: expected a positive int or 'all', got {text!r}")
    return value


def options(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    """The parsed options ``names`` as keyword arguments (option ``--batch-size`` is ``batch_size``)."""
    return {name: getattr(args, name) for name in names}
