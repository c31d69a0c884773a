"""Shared fixtures: real example-robot-data models, built once per session."""

from __future__ import annotations

import numpy as np
import pytest

import safefilter as sf


@pytest.fixture(scope="session")
def panda() -> sf.Robot:
    return sf.Robot.from_preset("panda")


@pytest.fixture(scope="session")
def ur5() -> sf.Robot:
    return sf.Robot.from_preset("ur5")


@pytest.fixture(scope="session")
def fast_panda() -> sf.Robot:
    """A Panda whose velocity and acceleration limits never bind: for collision-only tests."""
    return sf.Robot.from_preset("panda", velocity_limit=1e6, acceleration_limit=1e6)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
