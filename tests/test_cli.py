"""The command line: the demo runs and shows both verdicts; the bench runs in its quick mode."""

from __future__ import annotations

from pathlib import Path

import pytest

from safefilter.cli import main
from safefilter.core import InputError


def test_demo_prints_verdicts_and_the_closed_loop_table(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["demo", "--episodes", "1", "--workers", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "REJECT" in out
    assert "joint_limit at step 3: panda_joint4" in out
    assert "between waypoints" in out  # the tunnelling case is caught by the sweep
    assert "p50" in out
    assert "| base |" in out and "| layered |" in out
    assert (tmp_path / "strip.png").is_file()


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


def test_rollout_then_label(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    import json

    from safefilter.data import dataset

    args = [
        "rollout",
        str(tmp_path),
        "--families",
        "reach",
        "--episodes-per-family",
        "2",
        "--shard-size",
        "2",
        "--candidates",
        "3",
        "--no-images",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[out.find("{") :])
    assert summary["families"]["reach"]["episodes"] == 2 and 0.0 <= summary["flag_agreement"]["rate"] <= 1.0
    rollouts = tmp_path / "rollouts.h5"
    assert dataset.episode_count(rollouts) == 2
    assert main(["label", str(rollouts)]) == 0
    labels, config = dataset.read_labels(rollouts, 0)
    assert config.tau_A == -0.21
    assert set(labels) >= {"advantage", "advantage_tilde", "binary", "soft", "collision", "candidate_index"}
    assert (tmp_path / "critic" / "critic.safetensors").exists()
    assert len(dataset.ChunkSampleReader([rollouts], with_images=False)) == sum(
        len(dataset.read_labels(rollouts, i)[0]["binary"]) for i in range(2)
    )


def test_bench_verifier_and_scheduler_quick(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "verifier", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "N=1 candidates" in out and "N=5 candidates" in out and "chunks/s" in out
    assert main(["bench", "scheduler", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "sequential" in out and "batched" in out and "same decisions in both modes: 100.0 %" in out


def test_critic_widths_option() -> None:
    from safefilter.cli import _widths

    assert _widths("256,256", "--critic-hidden") == (256, 256)
    for bad in ("", "a,b", "0,16"):
        with pytest.raises(InputError, match="--critic-hidden"):
            _widths(bad, "--critic-hidden")


def test_cli_profile_names_match_the_policy_module() -> None:
    from safefilter import cli
    from safefilter.data.policy import DEFAULT_PROFILE, PROFILES

    assert set(cli.PROFILE_NAMES) == set(PROFILES) and cli.DEFAULT_PROFILE == DEFAULT_PROFILE
