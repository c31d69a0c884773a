"""Closed-loop evaluation: intervals, summaries, and tiny real runs of the baselines and the kinematic filter."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from safefilter.cli import main
from safefilter.core import InputError
from safefilter.eval.closed_loop import (
    ClosedLoopConfig,
    markdown_table,
    run_closed_loop,
    summarize,
    wilson_interval,
    write_report,
)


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


def test_config_refuses_unknown_methods_and_a_missing_checkpoint() -> None:
    with pytest.raises(InputError, match="methods"):
        ClosedLoopConfig(methods=("oracle",))
    with pytest.raises(InputError, match="checkpoint"):
        ClosedLoopConfig(methods=("layered",))


def test_tiny_real_run_is_reproducible_and_the_kinematic_filter_executes_no_violation(tmp_path: Path) -> None:
    config = ClosedLoopConfig(families=("reach",), methods=("base", "kinematic"), episodes=2, workers=1)
    records = run_closed_loop(config, progress=False)
    again = run_closed_loop(config, progress=False)
    assert [(r["success"], r["steps"], r["failure"]) for r in records] == [
        (r["success"], r["steps"], r["failure"]) for r in again
    ]
    kinematic = [r for r in records if r["method"] == "kinematic"]
    assert kinematic and all(r["violations"] == 0 for r in kinematic)
    assert all(r["attempts"] and min(r["attempts"]) >= 1 for r in records)
    markdown = write_report(records, tmp_path, config)
    assert "## All families" in markdown
    for name in ("closed_loop.md", "closed_loop.json", "success.png", "failures.png", "decision_time.png"):
        assert (tmp_path / name).is_file()
    assert len(json.loads((tmp_path / "closed_loop.json").read_text())["episodes"]) == 4


def test_cli_closed_loop_without_verifier(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "evaluate-closed-loop",
            "--families",
            "reach",
            "--methods",
            "base,random",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--budgets",
            "",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    assert "| random |" in capsys.readouterr().out
    assert (tmp_path / "closed_loop.md").is_file()


def test_load_verifier_takes_the_deployed_tau_p_and_refuses_a_bad_one(tmp_path: Path) -> None:
    import shutil

    from safefilter.eval.closed_loop import load_verifier
    from safefilter.paths import DEFAULT_FILTER

    for name in ("verifier.json", "verifier.safetensors"):
        shutil.copyfile(DEFAULT_FILTER / name, tmp_path / name)
    (tmp_path / "filter.json").write_text(json.dumps({"tau_p": 0.42}))
    assert load_verifier(str(tmp_path)).tau_p == 0.42
    (tmp_path / "filter.json").write_text(json.dumps({"tau_p": float("nan")}))
    with pytest.raises(InputError, match="tau_p"):
        load_verifier(str(tmp_path))
    (tmp_path / "filter.json").write_text("{not json")
    with pytest.raises(InputError, match="filter.json"):
        load_verifier(str(tmp_path))


def test_the_policy_profile_follows_the_checkpoint(tmp_path: Path) -> None:
    import dataclasses

    from safefilter.eval.closed_loop import ClosedLoopConfig, checkpoint_profile, resolved_profile
    from safefilter.paths import DEFAULT_FILTER

    # The shipped verifier predates profiles: it was trained on the fast (v1) pace.
    assert checkpoint_profile(DEFAULT_FILTER) == "fast"
    config = ClosedLoopConfig(methods=("layered",), checkpoint=str(DEFAULT_FILTER))
    assert resolved_profile(config) == "fast"
    assert resolved_profile(dataclasses.replace(config, profile="slow")) == "slow"
    assert resolved_profile(ClosedLoopConfig(methods=("base",))) == "slow"
    document = json.loads((DEFAULT_FILTER / "verifier.json").read_text())
    document["meta"]["data"]["profile"] = "medium"
    (tmp_path / "verifier.json").write_text(json.dumps(document))
    with pytest.raises(InputError, match="profile"):
        checkpoint_profile(tmp_path)
