"""The command line: the demo runs and shows both verdicts; the bench runs in its quick mode."""

from __future__ import annotations

import json
import re
import subprocess
import sys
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


@pytest.mark.parametrize("target", ["kinematic", "wide", "repair"])
def test_bench_quick_reports_its_figures(target: str, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["bench", target, "--quick", "--out", str(tmp_path / "report.md")]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "report.md").read_text() == out  # the printed report, written too
    assert "p50" in out and "p99" in out
    if target == "kinematic":
        assert "ratio (PyBullet p50 / safefilter p50)" in out
    elif target == "wide":
        assert "| panda |" in out and "| ur10 |" in out and "PyBullet getClosestPoints at 16 samples" in out
    else:
        assert "repaired (passed the full check" in out and "objective gap" in out and "cold vs warm" in out


def test_rollout_then_label(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    import json

    from safefilter.data.rollouts.read import episode_count, read_episode, read_labels
    from safefilter.learned.chunk_table import ChunkTable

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
    assert summary["families"]["reach"]["episodes"] == 2
    rollouts = tmp_path / "rollouts.h5"
    assert episode_count(rollouts) == 2
    # One flag pair per executed step, and the precheck agrees with PyBullet's contacts on almost all of them
    # (99.7 % on the default dataset, docs/data.md).
    agreement = summary["flag_agreement"]
    steps = sum(len(read_episode(rollouts, i).actions) for i in range(2))
    counts = [agreement[key] for key in ("both", "neither", "checker_only", "pybullet_only")]
    assert sum(counts) == steps
    assert agreement["rate"] == (agreement["both"] + agreement["neither"]) / steps and agreement["rate"] >= 0.9
    # The rollout scored every candidate by its own outcome (the default), so the labels are causal by default.
    assert main(["label", str(rollouts)]) == 0
    labels, config = read_labels(rollouts, 0)
    assert (config.mode, config.pass_label) == ("causal", "failure")
    assert not (tmp_path / "critic").exists()
    assert main(["label", str(rollouts), "--mode", "paper", "--critic-folds", "2"]) == 0
    labels, config = read_labels(rollouts, 0)
    assert (config.mode, config.pass_label, config.tau_A) == ("paper", "advantage", -0.21)
    assert set(labels) >= {"advantage", "advantage_tilde", "binary", "soft", "collision", "candidate_index"}
    assert (tmp_path / "critic" / "folds.json").exists()  # two out-of-fold critics, one per episode here
    assert (tmp_path / "critic" / "fold_1" / "critic.safetensors").exists()
    assert len(ChunkTable.from_files([rollouts], with_images=False, progress=False)) == sum(
        len(read_labels(rollouts, i)[0]["binary"]) for i in range(2)
    )


def test_bench_verifier_and_scheduler_quick(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "verifier", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "N=1 candidates" in out and "N=5 candidates" in out and "chunks/s" in out
    # The fast path beside eager, and how far apart their outputs are.
    assert out.count("- fast:") == out.count("- eager:") == 2 and out.count("max |Δ logit|") == 2
    assert main(["bench", "scheduler", "--quick"]) == 0
    out = capsys.readouterr().out
    assert "sequential" in out and "batched" in out and "same decisions in both modes: 100.0 %" in out
    assert "- sequential, first pass (untimed above" in out
    assert main(["bench", "scheduler", "--quick", "--max-repairs", "1"]) == 0
    out = capsys.readouterr().out
    assert "every reject repaired (reference; the rows above stop after 1 successful repair)" in out
    assert re.search(r"the cap changes \d+ of 20 decisions", out)


def test_critic_widths_option() -> None:
    from safefilter.cli.label import _widths

    assert _widths("256,256", "--critic-hidden") == (256, 256)
    for bad in ("", "a,b", "0,16"):
        with pytest.raises(InputError, match="--critic-hidden"):
            _widths(bad, "--critic-hidden")


def test_cli_profile_names_match_the_policy_module() -> None:
    from safefilter.cli import names
    from safefilter.data.policy import DEFAULT_PROFILE, PROFILES

    assert set(names.PROFILE_NAMES) == set(PROFILES) and names.DEFAULT_PROFILE == DEFAULT_PROFILE


def test_cli_limit_names_and_defaults_match_the_simulator() -> None:
    from safefilter.cli import names
    from safefilter.cli.closed_loop import SEED_OFFSET
    from safefilter.data.sim import world
    from safefilter.eval.closed_loop import EVAL_SEED_OFFSET

    assert names.LIMIT_MODES == world.LIMIT_MODES and names.BLEND_S == world.BLEND_S
    assert SEED_OFFSET == EVAL_SEED_OFFSET


def test_seed_offset_and_limits_reach_the_closed_loop_config(tmp_path: Path) -> None:
    out = tmp_path / "cl"
    argv = ["evaluate-closed-loop", "--methods", "base", "--families", "reach", "--episodes", "2", "--workers", "1"]
    argv += ["--budgets", "", "--seed-offset", "77", "--limits", "clamp", "--blend-s", "0.2", "--out", str(out)]
    assert main(argv) == 0
    records = json.loads((out / "closed_loop.json").read_text())["episodes"]
    assert sorted(r["seed"] for r in records) == [77, 78]
    assert "`clamp`, blend time T_b = 0.2 s; first layout seed: 77" in (out / "closed_loop.md").read_text()
    assert all(r["reflexes"] == 0 for r in records)  # clamp never refuses a target


def test_cli_family_names_match_the_task_suite() -> None:
    from safefilter.cli import names
    from safefilter.data.sim.tasks import FAMILIES

    assert set(names.FAMILY_NAMES) == set(FAMILIES)


def test_every_subcommand_module_registers_and_runs() -> None:
    import argparse

    from safefilter.cli import COMMANDS

    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command")
    for command in COMMANDS:
        command.register(commands)
    names = list(commands.choices)
    assert names == [
        "demo",
        "bench",
        "rollout",
        "label",
        "export-lerobot",
        "train",
        "ship",
        "evaluate",
        "evaluate-closed-loop",
        "evaluate-world-model",
        "dynamics",
        "libero-calibrate",
    ]
    for name, command in zip(names, COMMANDS):
        assert commands.choices[name].get_default("run") is command.run


@pytest.mark.parametrize("command", [[], ["bench"], ["train"], ["evaluate-world-model"]])
def test_help_loads_no_heavy_engine(command: list[str]) -> None:
    script = (
        "import sys\n"
        "from safefilter.cli import main\n"
        "try:\n"
        f"    main({[*command, '--help']!r})\n"
        "except SystemExit as error:\n"
        "    assert error.code == 0\n"
        "print(sorted(m for m in ('torch', 'pinocchio', 'pybullet', 'matplotlib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_python_dash_m_safefilter_runs_the_cli() -> None:
    done = subprocess.run([sys.executable, "-m", "safefilter", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "evaluate-world-model" in done.stdout


def test_ship_writes_the_filter_folder_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    import safefilter as sf
    from safefilter.learned.checkpoint import save_checkpoint
    from safefilter.learned.model import VerifierConfig, build_model

    config = VerifierConfig.embedded(
        state_dim=47, state_groups=(9, 7, 28, 3), use_image=False, d_model=16, n_layers=1, n_heads=2, head_hidden=32
    )
    meta = {"thresholds": {"tau_p": 0.3}, "robot_hash": sf.Robot.from_preset("panda").model_hash()}
    save_checkpoint(tmp_path / "run" / "verifier", build_model(config, seed=0), config, meta)
    out = tmp_path / "shipped"
    assert main(["ship", str(tmp_path / "run"), "--out", str(out), "--criterion", "checkpoint"]) == 0
    assert capsys.readouterr().out == f"pretrained filter: {out} (deployed tau_p 0.3000, criterion checkpoint)\n"
    assert json.loads((out / "filter.json").read_text())["tau_p"] == 0.3
    assert sf.SafetyFilter.from_pretrained(out).tau_p == 0.3


def test_options_forwards_the_named_arguments() -> None:
    import argparse

    from safefilter.cli.names import options

    args = argparse.Namespace(batch_size=8, lr=0.1, out="x")
    assert options(args, "batch_size", "lr") == {"batch_size": 8, "lr": 0.1}
    with pytest.raises(AttributeError):
        options(args, "epochs")


def test_tau_p_overrides_the_checkpoint_threshold_in_closed_loop(tmp_path: Path) -> None:
    from safefilter.eval.closed_loop import ClosedLoopConfig

    with pytest.raises(InputError, match="tau_p"):
        ClosedLoopConfig(methods=("verifier",), checkpoint="x", tau_p=1.5)
    out = tmp_path / "cl"
    argv = ["evaluate-closed-loop", "--methods", "verifier", "--families", "reach", "--episodes", "1", "--workers", "1"]
    argv += ["--budgets", "", "--tau-p", "0", "--out", str(out)]
    assert main(argv) == 0
    (record,) = json.loads((out / "closed_loop.json").read_text())["episodes"]
    assert record["attempts"] and set(record["attempts"]) == {1}  # τ_p = 0: the first candidate always passes
    assert "τ_p = 0 (not the checkpoint's)" in (out / "closed_loop.md").read_text()
