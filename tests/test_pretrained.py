"""Pretrained filter folders: filter.json round trips, its refusals, the shipped folder and shipping a run."""

from __future__ import annotations

import json
import os
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from _checkpoint_edit import rewrite

import safefilter as sf
from safefilter.filter import SafetyFilter
from safefilter.kinematic.action_space import action_space_from_config
from safefilter.kinematic.hold import hold_chunk
from safefilter.pretrained import ship_filter, write_filter_config

torch.set_num_threads(1)
K = 5


def test_config_round_trip_and_from_pretrained(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    robot = sf.Robot.from_preset("panda")
    space = sf.EEDelta(dt=0.05, ik_iterations=2)
    assert action_space_from_config(space.to_config()) == space
    scene = sf.Scene.table_with_boxes(2, seed=1)
    write_filter_config(tmp_path, "panda", space, scene, margin=0.02, tau_p=0.3, repair={"max_iterations": 3})
    config = json.loads((tmp_path / "filter.json").read_text())
    assert config["format"] == "safefilter-filter" and config["format_version"] == 2
    assert config["scene"] == "scene.toml" and (tmp_path / "scene.toml").is_file()
    assert sorted(os.listdir(tmp_path)) == ["filter.json", "scene.toml"]  # no temporary file left
    assert config["robot_hash"] == robot.model_hash() and config["action_space"]["type"] == "EEDelta"

    seen: dict[str, object] = {}

    class FakeLearnedVerifier:
        tau_p = 0.9

        @classmethod
        def from_checkpoint(cls, path: Path, robot_hash: str) -> FakeLearnedVerifier:
            seen.update(path=Path(path), robot_hash=robot_hash)
            return cls()

        def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
            return np.full(len(chunks), 0.35), np.zeros(len(chunks))

    module = types.ModuleType("safefilter.learned.verifier")
    module.LearnedVerifier = FakeLearnedVerifier  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "safefilter.learned.verifier", module)
    flt = SafetyFilter.from_pretrained(tmp_path)
    assert seen == {"path": tmp_path, "robot_hash": robot.model_hash()}
    assert flt.tau_p == 0.3 and flt.checker.margin == 0.02 and len(flt.checker.scene) == 3
    assert isinstance(flt.action_space, sf.EEDelta) and flt.repair is not None and flt.repair.max_iterations == 3
    home = flt.robot.home
    assert flt.check(hold_chunk(flt.action_space, flt.robot, sf.State(home), K), sf.State(home)).passed  # p 0.35

    write_filter_config(tmp_path, "panda", sf.JointPosition(), None, repair=False, verifier=False)
    plain = SafetyFilter.from_pretrained(tmp_path)
    assert plain.verifier is None and plain.repair is None and len(plain.checker.scene) == 0

    config = json.loads((tmp_path / "filter.json").read_text())
    config["robot_hash"] = "0" * 64
    rewrite(tmp_path / "filter.json", config)
    with pytest.raises(sf.CheckpointError, match="robot_hash"):
        SafetyFilter.from_pretrained(tmp_path)
    with pytest.raises(sf.CheckpointError, match="filter.json"):
        SafetyFilter.from_pretrained(tmp_path / "missing")
    del config["margin"]
    rewrite(tmp_path / "filter.json", config)
    with pytest.raises(sf.CheckpointError, match="missing field 'margin'"):
        SafetyFilter.from_pretrained(tmp_path)
    rewrite(tmp_path / "filter.json", {**config, "format": "safefilter.filter/1"})
    with pytest.raises(sf.CheckpointError, match="format: expected 'safefilter-filter'"):
        SafetyFilter.from_pretrained(tmp_path)
    with pytest.raises(sf.InputError, match="tau_p"):
        write_filter_config(tmp_path / "bad", "panda", space, scene, tau_p=float("nan"))
    assert not (tmp_path / "bad").exists()


def test_the_shipped_filter_loads() -> None:
    from safefilter.learned.verifier import LearnedVerifier
    from safefilter.paths import DEFAULT_FILTER

    flt = SafetyFilter.from_pretrained()  # no path: the bundled default
    config = json.loads((DEFAULT_FILTER / "filter.json").read_text())
    assert isinstance(flt.verifier, LearnedVerifier) and flt.tau_p == config["tau_p"]
    assert isinstance(flt.action_space, sf.EEDelta) and flt.repair is not None


def test_ship_filter_copies_the_verifier_and_writes_filter_json(tmp_path: Path) -> None:
    from safefilter.learned.checkpoint import save_checkpoint
    from safefilter.learned.model import VerifierConfig, build_model
    from safefilter.learned.verifier import LearnedVerifier

    robot = sf.Robot.from_preset("panda")
    config = VerifierConfig.embedded(
        state_dim=47, state_groups=(9, 7, 28, 3), use_image=False, d_model=16, n_layers=1, n_heads=2, head_hidden=32
    )
    run = tmp_path / "run" / "verifier"
    save_checkpoint(
        run, build_model(config, seed=0), config, {"thresholds": {"tau_p": 0.3}, "robot_hash": robot.model_hash()}
    )
    assert ship_filter(run, tmp_path / "shipped", criterion="checkpoint") == 0.3
    shipped = tmp_path / "shipped"
    assert sorted(os.listdir(shipped)) == ["filter.json", "verifier.json", "verifier.safetensors"]
    for name in ("verifier.json", "verifier.safetensors"):
        assert (shipped / name).read_bytes() == (run / name).read_bytes()
    document = json.loads((shipped / "filter.json").read_text())
    assert document["tau_p"] == 0.3 and document["robot"] == "panda" and document["margin"] == 0.01
    assert document["action_space"]["type"] == "EEDelta" and document["action_space"]["ik_iterations"] == 2
    flt = SafetyFilter.from_pretrained(shipped)
    assert isinstance(flt.verifier, LearnedVerifier) and flt.tau_p == 0.3 and flt.repair is not None
    with pytest.raises(sf.CheckpointError, match="not found"):
        ship_filter(tmp_path / "nowhere", tmp_path / "never", criterion="checkpoint")
    assert not (tmp_path / "never").exists()
    # A τ_p chosen outside the run (a closed-loop sweep) is deployed as given, and still needs a real checkpoint.
    assert ship_filter(run, tmp_path / "given", tau_p=0.75) == 0.75
    assert SafetyFilter.from_pretrained(tmp_path / "given").tau_p == 0.75
    with pytest.raises(sf.InputError, match="tau_p"):
        ship_filter(run, tmp_path / "bad", tau_p=1.5)
    with pytest.raises(sf.CheckpointError, match="not found"):
        ship_filter(tmp_path / "nowhere", tmp_path / "never", tau_p=0.5)
    assert not (tmp_path / "bad").exists() and not (tmp_path / "never").exists()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("self_margin", None, r"self_margin \[m\]: expected a finite number"),
        ("self_margin", -0.01, r"self_margin \[m\]: expected a finite number with 0\.0 <="),
        ("margin", "0.01", r"margin \[m\]: expected a finite number"),
        ("repair", {"bogus": 1}, r"repair: unknown Repair arguments \['bogus'\]"),
        ("repair", "yes", "repair: expected true, false or a mapping"),
        ("action_space", {"type": "EEDelta", "dt": 0.05, "damping": -1.0}, "action_space.*damping"),
        ("action_space", {"type": "Teleport"}, "action_space: expected a mapping with type"),
        ("robot", "nope", r"robot: expected one of \["),
        ("robot_hash", 5, "robot_hash: expected a non-empty string or null"),
        ("scene", "../elsewhere.toml", "scene: expected null, a file name in the folder"),
        ("scene", 5, "scene: expected null"),
        ("sweep", "yes", "sweep: expected true or false"),
        ("verifier", 1, "verifier: expected true or false"),
        ("tau_p", 0.0, r"tau_p: expected a finite number with 0\.0 < tau_p < 1\.0"),
        ("tau_p", 1.0, "tau_p: expected"),
        ("verifier_budget_s", 0.0, r"verifier_budget_s \[s\]: expected a finite number with 0\.0 <"),
        ("extra", 1, r"unknown fields \['extra'\]"),
    ],
)
def test_every_filter_json_field_is_checked_naming_it(tmp_path: Path, field: str, value: object, message: str) -> None:
    write_filter_config(tmp_path, "panda", sf.JointPosition(), None, verifier=False)
    path = tmp_path / "filter.json"
    rewrite(path, {**json.loads(path.read_text()), field: value})  # hash-consistent: only the field check can refuse
    with pytest.raises(sf.CheckpointError, match=message) as caught:
        SafetyFilter.from_pretrained(tmp_path)
    assert "filter.json" in str(caught.value)


def test_a_nan_in_filter_json_is_refused_naming_the_field(tmp_path: Path) -> None:
    write_filter_config(tmp_path, "panda", sf.EEDelta(dt=0.05), None, verifier=False)
    path = tmp_path / "filter.json"
    path.write_text(path.read_text().replace('"damping": 0.01', '"damping": NaN'))
    with pytest.raises(sf.CheckpointError, match=r"filter\.json: document\['action_space'\]\['damping'\]: .*finite"):
        SafetyFilter.from_pretrained(tmp_path)


def test_a_repair_value_that_repair_refuses_names_the_repair_field(tmp_path: Path) -> None:
    write_filter_config(tmp_path, "panda", sf.JointPosition(), None, repair={"joint_radius": 0.05}, verifier=False)
    path = tmp_path / "filter.json"
    rewrite(path, {**json.loads(path.read_text()), "repair": {"joint_radius": -1.0}})
    with pytest.raises(sf.CheckpointError, match=r"filter\.json: repair: joint_radius"):
        SafetyFilter.from_pretrained(tmp_path)
    with pytest.raises(sf.InputError, match=r"repair: unknown Repair arguments \['bogus'\]"):
        write_filter_config(tmp_path / "bad", "panda", sf.JointPosition(), repair={"bogus": 1})
    with pytest.raises(sf.InputError, match="tau_p"):
        write_filter_config(tmp_path / "bad", "panda", sf.JointPosition(), tau_p=0.0)
    assert not (tmp_path / "bad").exists()


def test_shipped_json_names_no_machine_path_and_records_its_data_by_hash() -> None:
    from safefilter.paths import DEFAULT_FILTER

    root = DEFAULT_FILTER.parent
    for path in sorted(root.rglob("*.json")):
        text = path.read_text()
        for prefix in ("/tmp", "/home", "/work", "/root", "/Users", "C:\\\\"):
            assert f'"{prefix}' not in text, f"{path.relative_to(root)} names a machine path ({prefix})"
    data = json.loads((DEFAULT_FILTER / "verifier.json").read_text())["meta"]["data"]
    assert data["profile"] == "slow" and data["files"]
    for record in data["files"]:
        assert set(record) == {"path", "sha256"} and not Path(record["path"]).is_absolute()
        assert len(record["sha256"]) == 64 and int(record["sha256"], 16) >= 0
