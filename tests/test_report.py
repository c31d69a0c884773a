"""The closed-loop report: Wilson intervals and summaries, checked by hand."""

from __future__ import annotations

import math

import pytest

from safefilter.eval.report import markdown_table, summarize, wilson_interval


def test_wilson_interval_matches_hand_computation() -> None:
    # 8 of 10 at z = 1.96: centre (0.8 + 0.19208) / 1.38416 = 0.71674, half 0.22658 -> [0.4902, 0.9433]
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.4902, abs=1e-4) and high == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(0, 20)
    assert low == 0.0 and 0.0 < high < 0.2


def test_summary_of_synthetic_records() -> None:
    def record(method: str, success: bool, failure: str) -> dict:
        return {
            "family": "reach",
            "method": method,
            "seed": 0,
            "success": success,
            "failure": failure,
            "steps": 20,
            "decisions": 4,
            "attempts": [1, 2, 1, 4],
            "decision_time_s": [0.001, 0.002, 0.003, 0.004],
            "sampling_time_s": [0.0, 0.0, 0.0, 0.0],
            "violations": 1,
            "fallbacks": 0,
            "repairs": 0,
            "holds": 1,
        }

    records = [record("base", True, ""), record("base", False, "collision")]
    summary = summarize(records)
    row = summary["base"]["all"]
    assert row["success"] == 0.5 and row["failure_events"] == 0.5
    assert row["attempts"] == pytest.approx(2.0) and row["decision_ms_p50"] == pytest.approx(2.5)
    assert row["violating_chunks"] == 2 and math.isclose(row["holds_per_episode"], 1.0)
    assert "| base | 50.0 %" in markdown_table(summary)
