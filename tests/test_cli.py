"""The command line: the demo runs and shows both verdicts; the bench runs in its quick mode."""

from __future__ import annotations

import pytest

from safefilter.cli import main


def test_demo_prints_verdicts(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "REJECT" in out
    assert "joint_limit at step 3: panda_joint4" in out
    assert "between waypoints" in out  # the tunnelling case is caught by the sweep
    assert "p50" in out


def test_unknown_command_exits_with_usage() -> None:
    with pytest.raises(SystemExit) as error:
        main(["nonsense"])
    assert error.value.code == 2


@pytest.mark.parametrize("target", ["kinematic", "repair"])
def test_bench_quick_reports_its_figures(target: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", target, "--quick"]) == 0
    out = capsys.readouterr().out
    assert "p50" in out and "p99" in out
    if target == "kinematic":
        assert "ratio (PyBullet p50 / safefilter p50)" in out
    else:
        assert "repaired (passed the full check" in out and "objective gap" in out
