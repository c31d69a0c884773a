"""The run-time learned verifier: score shapes, one pass for N candidates, input errors, calibration, fail closed."""

from __future__ import annotations

import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from _checkpoint_edit import read, rewrite

from safefilter.core import CheckpointError, InputError, State
from safefilter.learned import LearnedVerifier, StateSpec, VerifierConfig, build_model, save_checkpoint
from safefilter.learned.backbones.hidden_states import HiddenStatesBackbone
from safefilter.learned.model import VerifierModel

torch.set_num_threads(1)

SPEC = StateSpec(("joint_pos", "ee_pose", "goal"))
STATE_GROUPS = (9, 7, 3)


def make_state(rng: np.random.Generator, **changes: Any) -> State:
    fields: dict[str, Any] = {
        "q": rng.normal(size=9),
        "image": rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8),
        "instruction": "put the cube in the bin",
        "obs": {"ee_pose": rng.normal(size=7), "goal": rng.normal(size=3), "object_poses": np.zeros(28)},
    }
    fields.update(changes)
    return State(**fields)


@pytest.fixture(scope="module")
def verifier() -> LearnedVerifier:
    config = VerifierConfig.embedded(
        state_dim=19, state_keys=SPEC.keys, state_groups=STATE_GROUPS, d_model=32, n_layers=1
    )
    return LearnedVerifier(build_model(config, seed=0), config.state_spec, tau_p=0.4)


class HalfTemperature:
    """A stub calibration: temperature scaling with T = 2, p = σ(logit / 2)."""

    def apply(self, logits: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-np.asarray(logits) / 2.0))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "half_temperature"}


def test_score_shapes_for_one_and_five_candidates(verifier: LearnedVerifier) -> None:
    rng = np.random.default_rng(0)
    state = make_state(rng)
    chunks = rng.normal(scale=0.01, size=(5, 5, 7))
    p, a_hat = verifier.score(chunks, state)
    assert p.shape == (5,) and a_hat.shape == (5,) and p.dtype == np.float64
    assert np.all((p >= 0) & (p <= 1)) and np.all(np.isfinite(a_hat))
    # One chunk (K, A) and (1, K, A) give the same (1,) scores as its row in the N = 5 pass.
    single_p, single_a = verifier.score(chunks[2], state)
    assert single_p.shape == (1,) and single_a.shape == (1,)
    np.testing.assert_allclose(single_p, p[2:3], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(verifier.score(chunks[2:3], state)[1], a_hat[2:3], rtol=1e-5, atol=1e-6)
    # Uncalibrated: p = σ(logit).
    logits, _ = verifier.score_logits(verifier.make_batch(chunks, state))
    np.testing.assert_allclose(p, 1 / (1 + np.exp(-logits)), rtol=1e-12)
    assert verifier.passes(np.array([0.39, 0.4, np.nan])).tolist() == [False, True, False]


def test_score_is_deterministic_and_leaves_the_model_in_eval(verifier: LearnedVerifier) -> None:
    rng = np.random.default_rng(1)
    state, chunks = make_state(rng), rng.normal(size=(3, 5, 7))
    first = verifier.score(chunks, state)
    assert not verifier.model.training
    np.testing.assert_array_equal(verifier.score(chunks, state)[0], first[0])


@pytest.mark.parametrize(
    ("chunks", "changes", "message"),
    [
        (np.zeros((2, 4, 7)), {}, "chunks"),
        (np.zeros((2, 5, 6)), {}, "chunks"),
        (np.full((1, 5, 7), np.nan), {}, "finite"),
        (np.zeros((0, 5, 7)), {}, "N = 0"),
        ("chunk", {}, "chunks"),
        (np.zeros((5, 7)), {"image": None}, "state.image"),
        (np.zeros((5, 7)), {"image": np.zeros((64, 64, 3), dtype=np.float32)}, "uint8"),
        (np.zeros((5, 7)), {"image": np.zeros((32, 32, 3), dtype=np.uint8)}, "batch.images"),
        (np.zeros((5, 7)), {"obs": {"ee_pose": np.zeros(7)}}, r"state.obs\['goal'\]"),
        (np.zeros((5, 7)), {"q": np.zeros(8)}, "state dimension S = 19"),
    ],
)
def test_bad_inputs_raise(verifier: LearnedVerifier, chunks: Any, changes: dict, message: str) -> None:
    state = make_state(np.random.default_rng(2), **changes)
    with pytest.raises(InputError, match=message):
        verifier.score(chunks, state)


def test_not_a_state_raises(verifier: LearnedVerifier) -> None:
    with pytest.raises(InputError, match="state"):
        verifier.score(np.zeros((5, 7)), {"q": np.zeros(9)})  # type: ignore[arg-type]


def test_missing_instruction_pools_text_to_zero(verifier: LearnedVerifier) -> None:
    rng = np.random.default_rng(3)
    p, _ = verifier.score(np.zeros((5, 7)), make_state(rng, instruction=None))
    assert p.shape == (1,) and np.isfinite(p).all()


def test_calibrated_path(verifier: LearnedVerifier) -> None:
    rng = np.random.default_rng(4)
    state, chunks = make_state(rng), rng.normal(size=(5, 5, 7))
    calibrated = LearnedVerifier(verifier.model, verifier.state_spec, calibration=HalfTemperature(), tau_p=0.3)
    logits, _ = calibrated.score_logits(calibrated.make_batch(chunks, state))
    p, _ = calibrated.score(chunks, state)
    np.testing.assert_allclose(p, 1 / (1 + np.exp(-logits / 2)), rtol=1e-12)
    with pytest.raises(InputError, match="calibration"):
        LearnedVerifier(verifier.model, verifier.state_spec, calibration=object())  # type: ignore[arg-type]
    with pytest.raises(InputError, match="tau_p"):
        LearnedVerifier(verifier.model, verifier.state_spec, tau_p=1.5)


def test_fail_closed_on_nan_scores(verifier: LearnedVerifier) -> None:
    class NanCalibration:
        def apply(self, logits: np.ndarray) -> np.ndarray:
            return np.full_like(logits, np.nan)

    rng = np.random.default_rng(5)
    state = make_state(rng)
    nan_calibrated = LearnedVerifier(verifier.model, verifier.state_spec, calibration=NanCalibration())
    assert nan_calibrated.score(np.zeros((2, 5, 7)), state)[0].tolist() == [0.0, 0.0]
    broken = build_model(verifier.model.config, seed=0)
    with torch.no_grad():
        broken.head.output_bias.fill_(float("nan"))
    p, a_hat = LearnedVerifier(broken, verifier.state_spec).score(np.zeros((2, 5, 7)), state)
    assert p.tolist() == [0.0, 0.0] and a_hat.tolist() == [-np.inf, -np.inf]


def test_from_checkpoint_with_and_without_calibration(
    verifier: LearnedVerifier, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(6)
    state, chunks = make_state(rng), rng.normal(size=(5, 5, 7))
    model, config = verifier.model, verifier.model.config
    meta = {"thresholds": {"tau_p": 0.275}, "robot_hash": "r" * 64}
    save_checkpoint(tmp_path / "plain", model, config, meta)
    plain = LearnedVerifier.from_checkpoint(tmp_path / "plain", robot_hash="r" * 64)
    assert plain.tau_p == 0.275 and plain.calibration is None and plain.state_spec == SPEC
    np.testing.assert_allclose(plain.score(chunks, state)[0], verifier.score(chunks, state)[0], rtol=1e-6)

    # The calibration is rebuilt by safefilter.learned.calibrate.calibration_from_dict(meta["calibration"]).
    seen: list[dict] = []

    def calibration_from_dict(data: dict) -> HalfTemperature:
        seen.append(data)
        return HalfTemperature()

    fake = types.ModuleType("safefilter.learned.calibrate")
    fake.calibration_from_dict = calibration_from_dict  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "safefilter.learned.calibrate", fake)
    save_checkpoint(tmp_path / "calibrated", model, config, {**meta, "calibration": HalfTemperature().to_dict()})
    calibrated = LearnedVerifier.from_checkpoint(tmp_path / "calibrated")
    assert seen == [{"kind": "half_temperature"}] and isinstance(calibrated.calibration, HalfTemperature)
    logits, _ = calibrated.score_logits(calibrated.make_batch(chunks, state))
    np.testing.assert_allclose(calibrated.score(chunks, state)[0], 1 / (1 + np.exp(-logits / 2)), rtol=1e-12)

    save_checkpoint(tmp_path / "bad", model, config, {**meta, "calibration": {"temperature": 2.0}})
    with pytest.raises(InputError, match="kind"):
        LearnedVerifier.from_checkpoint(tmp_path / "bad")
    with pytest.raises(InputError, match="robot"):
        LearnedVerifier.from_checkpoint(tmp_path / "plain", robot_hash="x" * 64)


def test_hidden_states_backbone_takes_the_callers_states() -> None:
    config = VerifierConfig(backbone=HiddenStatesBackbone(8).config(), state_dim=9, state_keys=("joint_pos",))
    verifier = LearnedVerifier(VerifierModel(config), config.state_spec)
    rng = np.random.default_rng(7)
    state = make_state(rng)
    hidden = rng.normal(size=(3, 6, 8))
    masks = {"text": np.tile([1.0, 1.0, 0, 0, 0, 0], (3, 1)), "action": np.tile([0, 0, 0, 0, 1.0, 1.0], (3, 1))}
    p, a_hat = verifier.score(np.zeros((3, 5, 7)), state, hidden_states=hidden, masks=masks)
    assert p.shape == (3,) and a_hat.shape == (3,)
    with pytest.raises(InputError, match="hidden_states"):
        verifier.score(np.zeros((3, 5, 7)), state)
    with pytest.raises(InputError, match="3 chunks"):
        verifier.score(np.zeros((3, 5, 7)), state, hidden_states=hidden[:2], masks=masks)


def _tampered(verifier: LearnedVerifier, folder: Path, change: Any) -> Path:
    """A checkpoint whose document ``change(document)`` edits, re-hashed as a forger would."""
    meta = {"thresholds": {"tau_p": 0.6}, "robot_hash": "r" * 64, "calibration": PLATT}
    save_checkpoint(folder, verifier.model, verifier.model.config, meta)
    document = read(folder / "verifier.json")
    change(document)
    rewrite(folder / "verifier.json", document)
    return folder


PLATT = {"kind": "platt", "temperature": 0.55, "bias": 1.7, "knots_x": [], "knots_y": [], "fit_info": {"n": 10.0}}


def _set(path: str, value: Any) -> Any:
    def change(document: dict) -> None:
        *parents, leaf = path.split(".")
        for key in parents:
            document = document[key]
        if value is _DELETE:
            del document[leaf]
        else:
            document[leaf] = value

    return change


_DELETE = object()


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        ("meta.thresholds", _DELETE, r"meta\.thresholds\.tau_p: missing"),
        ("meta.thresholds.tau_p", _DELETE, r"meta\.thresholds\.tau_p: missing"),
        ("meta.thresholds", 0.5, r"meta\.thresholds\.tau_p: missing"),
        ("meta.thresholds.tau_p", 0, r"meta\.thresholds\.tau_p: expected a finite number with 0\.0 < "),
        ("meta.thresholds.tau_p", 1.0, r"meta\.thresholds\.tau_p: expected"),
        ("meta.thresholds.tau_p", "0.9", r"meta\.thresholds\.tau_p: expected"),
        ("meta.thresholds.tau_p", True, r"meta\.thresholds\.tau_p: expected"),
        ("meta.calibration.bias", 1e6, r"meta\.calibration: bias: expected a finite number with -30"),
        ("meta.calibration.bias", -31.0, r"meta\.calibration: bias"),
        ("meta.calibration.bias", "1.7", r"meta\.calibration: calibration\.bias: expected a finite number"),
        ("meta.calibration.temperature", 1e-9, r"meta\.calibration: temperature: expected"),
        ("meta.calibration.temperature", 1e6, r"meta\.calibration: temperature: expected"),
        ("meta.calibration.kind", "identity", r"meta\.calibration: bias: non-zero only for method 'platt'"),
        ("meta.calibration.knots_x", [0.0, "x"], r"meta\.calibration: calibration\.knots_x\[1\]"),
        ("meta.calibration.fit_info", {"n": [1]}, r"meta\.calibration: calibration\.fit_info\['n'\]"),
        ("meta.calibration", "platt", r"meta\.calibration: expected a mapping with 'kind'"),
        ("meta.action_space", [1, 2], r"meta\.action_space: expected a mapping or null"),
        ("meta.robot_hash", 5, r"meta\.robot_hash: expected a non-empty str or null"),
        ("meta", 5, r"verifier\.json: meta: expected a mapping, got int"),
        ("meta", _DELETE, r"verifier\.json: meta: expected a mapping, missing"),
        ("model", _DELETE, r"verifier\.json: model: expected a mapping, missing"),
        ("model", [1], r"verifier\.json: model: expected a mapping, got list"),
    ],
)
def test_a_hash_consistent_but_unsafe_checkpoint_is_refused_naming_the_field(
    verifier: LearnedVerifier, tmp_path: Path, path: str, value: Any, message: str
) -> None:
    folder = _tampered(verifier, tmp_path / "ckpt", _set(path, value))
    with pytest.raises(CheckpointError, match=message) as caught:
        LearnedVerifier.from_checkpoint(folder)
    assert "verifier.json" in str(caught.value)


def test_an_unhashed_edit_of_the_threshold_is_refused(verifier: LearnedVerifier, tmp_path: Path) -> None:
    save_checkpoint(tmp_path, verifier.model, verifier.model.config, {"thresholds": {"tau_p": 0.6}})
    path = tmp_path / "verifier.json"
    path.write_text(path.read_text().replace('"tau_p": 0.6', '"tau_p": 0.0001'))
    with pytest.raises(CheckpointError, match=r"verifier\.json: document_sha256 does not match"):
        LearnedVerifier.from_checkpoint(tmp_path)


def test_the_recorded_training_context_is_exposed_read_only(verifier: LearnedVerifier, tmp_path: Path) -> None:
    space = {"type": "EEDelta", "dt": 0.05}
    meta = {"thresholds": {"tau_p": 0.6}, "robot_hash": "r" * 64, "action_space": space}
    save_checkpoint(tmp_path, verifier.model, verifier.model.config, meta)
    loaded = LearnedVerifier.from_checkpoint(tmp_path)  # no robot_hash asked: the caller compares it
    assert loaded.robot_hash == "r" * 64 and loaded.action_space == space
    assert (loaded.chunk_len, loaded.action_dim) == (5, 7)
    assert loaded.required_obs_keys == ("joint_pos", "ee_pose", "goal")
    loaded.action_space["dt"] = 1.0  # a copy: the recorded value does not change
    loaded.meta["robot_hash"] = "x" * 64
    assert loaded.action_space == space and loaded.robot_hash == "r" * 64
    for name in ("robot_hash", "action_space", "chunk_len", "action_dim", "required_obs_keys"):
        with pytest.raises(AttributeError):
            setattr(loaded, name, None)
    with pytest.raises(CheckpointError, match="another robot"):
        LearnedVerifier.from_checkpoint(tmp_path, robot_hash="s" * 64)
    assert (verifier.robot_hash, verifier.action_space) == (None, None)  # built in memory: nothing recorded
