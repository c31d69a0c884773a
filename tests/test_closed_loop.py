"""Closed-loop evaluation: tiny real runs of the baselines and the kinematic filter, verifier and profile loading."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
from _checkpoint_edit import rewrite

from safefilter.cli import main
from safefilter.core import CheckpointError, InputError
from safefilter.eval.closed_loop import (
    ClosedLoopConfig,
    base_policy_folder,
    checkpoint_profile,
    load_verifier,
    resolved_profile,
    run_closed_loop,
)
from safefilter.eval.report import _setting, write_report
from safefilter.paths import DEFAULT_FILTER


def test_config_refuses_unknown_methods_and_a_missing_checkpoint() -> None:
    with pytest.raises(InputError, match="methods"):
        ClosedLoopConfig(methods=("oracle",))
    with pytest.raises(InputError, match="checkpoint"):
        ClosedLoopConfig(methods=("layered",))


def test_a_lerobot_base_policy_folder_per_family_or_one_for_all(tmp_path: Path) -> None:
    (tmp_path / "push").mkdir()
    (tmp_path / "push" / "config.json").write_text("{}")
    assert base_policy_folder(tmp_path, "push") == tmp_path / "push"
    # reach has no policy of its own and the folder holds none for all families: refused, naming the field
    with pytest.raises(InputError, match=r"base_policy: .*\['reach'\]"):
        ClosedLoopConfig(families=("push", "reach"), methods=("base",), base_policy=str(tmp_path))
    (tmp_path / "config.json").write_text("{}")  # one policy for every family without its own
    assert base_policy_folder(tmp_path, "reach") == tmp_path
    config = ClosedLoopConfig(families=("push", "reach"), methods=("base",), base_policy=str(tmp_path))
    assert f"base policy: the LeRobot policy `{tmp_path}`" in _setting(config)  # the report says which policy ran
    with pytest.raises(InputError, match="perturbation_std"):
        ClosedLoopConfig(methods=("base",), perturbation_std=-0.1)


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
    folder = tmp_path / "filter"
    shutil.copytree(DEFAULT_FILTER, folder)
    document = json.loads((folder / "filter.json").read_text())
    assert load_verifier(folder).tau_p == document["tau_p"]
    rewrite(folder / "filter.json", {**document, "tau_p": 0.42})
    assert load_verifier(str(folder)).tau_p == 0.42
    for bad in (float("nan"), 1.5, "high"):
        if bad == bad:
            rewrite(folder / "filter.json", {**document, "tau_p": bad})
        else:  # NaN cannot be hashed; the reader refuses it by field name before any hash
            (folder / "filter.json").write_text(json.dumps({**document, "tau_p": bad}))
        with pytest.raises(CheckpointError, match="tau_p"):
            load_verifier(folder)
    rewrite(folder / "filter.json", {**document, "robot_hash": "0" * 64})
    with pytest.raises(CheckpointError, match="another robot"):
        load_verifier(folder)  # the verifier was trained for another robot than the filter names
    rewrite(folder / "filter.json", {**document, "verifier": False})
    with pytest.raises(CheckpointError, match="without a learned verifier"):
        load_verifier(folder)
    (folder / "filter.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="filter.json"):
        load_verifier(folder)
    (folder / "filter.json").unlink()  # a bare training run: the verifier's own τ_p
    assert (
        load_verifier(folder).tau_p == json.loads((folder / "verifier.json").read_text())["meta"]["thresholds"]["tau_p"]
    )


def test_the_policy_profile_follows_the_checkpoint(tmp_path: Path) -> None:
    # The shipped verifier was trained on the default (slow) pace; a checkpoint that records none predates profiles.
    assert checkpoint_profile(DEFAULT_FILTER) == "slow"
    config = ClosedLoopConfig(methods=("layered",), checkpoint=str(DEFAULT_FILTER))
    assert resolved_profile(config) == "slow"
    assert resolved_profile(dataclasses.replace(config, profile="fast")) == "fast"
    assert resolved_profile(ClosedLoopConfig(methods=("base",))) == "slow"
    document = json.loads((DEFAULT_FILTER / "verifier.json").read_text())
    del document["meta"]["data"]["profile"]
    rewrite(tmp_path / "verifier.json", document)
    assert checkpoint_profile(tmp_path) == "fast"
    document["meta"]["data"]["profile"] = "medium"
    rewrite(tmp_path / "verifier.json", document)
    with pytest.raises(InputError, match="profile"):
        checkpoint_profile(tmp_path)


def test_a_verifier_that_reads_the_camera_gets_the_image(tmp_path: Path) -> None:
    import safefilter as sf
    from safefilter.learned.checkpoint import save_checkpoint
    from safefilter.learned.model import VerifierConfig, build_model

    # joint_pos 9, ee_pose 7, object_poses 4 x 7, goal 3: the task suite's default state, plus the camera.
    config = VerifierConfig.embedded(
        state_dim=47, state_groups=(9, 7, 28, 3), use_image=True, d_model=16, n_layers=1, n_heads=2, head_hidden=32
    )
    robot_hash = sf.Robot.from_preset("panda").model_hash()
    save_checkpoint(
        tmp_path, build_model(config, seed=0), config, {"thresholds": {"tau_p": 0.5}, "robot_hash": robot_hash}
    )
    loop = ClosedLoopConfig(
        families=("reach",),
        methods=("verifier",),
        episodes=1,
        workers=1,
        checkpoint=str(tmp_path),
        profile="slow",
        tau_p=0.0,
    )
    (record,) = run_closed_loop(loop, progress=False)  # without the image the verifier would refuse the state
    assert record["decisions"] >= 1 and set(record["attempts"]) == {1}  # τ_p = 0: the first candidate passes
