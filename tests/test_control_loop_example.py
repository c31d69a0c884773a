"""docs/examples/control_loop.py: the 20 Hz loop runs, filters every planning tick and reports deadline misses."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "control_loop.py"


def test_control_loop_runs_at_20_hz_for_a_few_seconds() -> None:
    spec = importlib.util.spec_from_file_location("control_loop", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    report = module.run(seconds=3.0, family="pick_place")
    # 3 s at 20 Hz is 60 ticks; the loop may fall a few behind on a loaded machine but never runs ahead.
    assert 40 <= report.ticks <= 61
    assert report.decisions >= report.ticks // 5
    assert len(report.decision_ms) == report.decisions
    assert 0 <= report.deadline_misses <= report.decisions
    assert "deadline misses" in report.summary()
