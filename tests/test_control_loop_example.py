"""docs/examples/control_loop.py: the 20 Hz loop runs, filters every planning tick and reports deadline misses."""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType

import pytest

import safefilter as sf

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "control_loop.py"


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("control_loop", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


def test_control_loop_runs_at_20_hz_for_a_few_seconds() -> None:
    report = _example().run(seconds=3.0, family="pick_place")
    # 3 s at 20 Hz is 60 ticks; the loop may fall a few behind on a loaded machine but never runs ahead.
    assert 40 <= report.ticks <= 61
    assert report.decisions >= report.ticks // 5
    assert len(report.decision_ms) == report.decisions
    # A decision longer than the control period cannot meet its tick's deadline: each one is counted.
    assert report.deadline_misses >= sum(ms > 50.0 for ms in report.decision_ms)
    assert f"deadline misses {report.deadline_misses}" in report.summary()


def test_every_decision_slower_than_the_period_is_a_deadline_miss(monkeypatch: pytest.MonkeyPatch) -> None:
    module = _example()

    class SlowScheduler(sf.Scheduler):
        def step(self, *args: object, **kwargs: object) -> object:
            time.sleep(0.06)  # longer than the 50 ms period
            return super().step(*args, **kwargs)

    monkeypatch.setattr(module.sf, "Scheduler", SlowScheduler)
    report = module.run(seconds=1.5, family="pick_place")
    assert report.decisions >= 2 and report.deadline_misses == report.decisions
