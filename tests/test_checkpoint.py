"""Checkpoints: safetensors + JSON round trip, refusals with clear messages, and no unpickling anywhere."""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
import transformers
from _checkpoint_edit import rewrite

from safefilter.core import CheckpointError, InputError
from safefilter.learned import (
    ContextBatch,
    VerifierConfig,
    VerifierModel,
    build_model,
    load_checkpoint,
    read_checkpoint_json,
    save_checkpoint,
)
from safefilter.learned.backbones.hf import HFBackbone
from safefilter.learned.checkpoint import VERIFIER_FORMAT
from safefilter.paths import DEFAULT_FILTER

torch.set_num_threads(1)

STATE_DIM = 19
META = {
    "thresholds": {"tau_p": 0.275, "tau_A": -0.21},
    "action_space": {"kind": "ee_delta", "dim": 7},
    "tasks": ["reach", "pick_place"],
    "robot_hash": "a" * 64,
}


def small_model(seed: int = 0) -> tuple[VerifierModel, VerifierConfig]:
    config = VerifierConfig.embedded(state_dim=STATE_DIM, state_groups=(9, 7, 3), d_model=32, n_layers=1)
    model = build_model(config, seed=seed)
    model.set_input_normalization(np.arange(STATE_DIM), np.full(STATE_DIM, 2.0), np.ones(7), np.full(7, 0.5))
    return model.eval(), config


def batch(n: int = 3) -> ContextBatch:
    generator = torch.Generator().manual_seed(0)
    return ContextBatch(
        ["push the box"] * n,
        torch.randn(n, STATE_DIM, generator=generator),
        torch.randn(n, 5, 7, generator=generator),
        torch.randint(0, 256, (n, 64, 64, 3), generator=generator, dtype=torch.uint8),
    )


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, VerifierModel]:
    model, config = small_model()
    save_checkpoint(tmp_path / "ckpt", model, config, META)
    return tmp_path / "ckpt", model


def test_roundtrip_gives_identical_outputs_and_meta(saved: tuple[Path, VerifierModel]) -> None:
    directory, model = saved
    assert sorted(p.name for p in directory.iterdir()) == ["verifier.json", "verifier.safetensors"]
    loaded, meta = load_checkpoint(directory, robot_hash="a" * 64)
    assert meta == META and not loaded.training
    assert loaded.config == model.config
    with torch.inference_mode():
        for mine, theirs in zip(model(batch()), loaded(batch())):
            assert torch.equal(mine, theirs)
    assert torch.equal(loaded.state_mean, model.state_mean)
    document = read_checkpoint_json(directory)
    assert document["format"] == "safefilter-verifier" and document["format_version"] == VERIFIER_FORMAT.version == 2
    weights = (directory / "verifier.safetensors").read_bytes()
    assert document["weights"] == {"file": "verifier.safetensors", "sha256": hashlib.sha256(weights).hexdigest()}
    assert document["backbone"] == {"kind": "embedded", "hidden_dim": 32}
    assert document["model"]["backbone"]["d_model"] == 32 and document["model"]["state_dim"] == STATE_DIM


def test_nothing_is_unpickled(saved: tuple[Path, VerifierModel], monkeypatch: pytest.MonkeyPatch) -> None:
    directory, _ = saved
    weights = (directory / "verifier.safetensors").read_bytes()
    header_length = int.from_bytes(weights[:8], "little")
    header = json.loads(weights[8 : 8 + header_length])
    assert header["__metadata__"]["format"] == "safefilter-verifier"

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("unpickling attempted")

    for target, name in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"), (torch, "load")):
        monkeypatch.setattr(target, name, refuse)
    load_checkpoint(directory)


def test_format_mismatch_raises(saved: tuple[Path, VerifierModel]) -> None:
    directory, _ = saved
    path = directory / "verifier.json"
    document = json.loads(path.read_text())
    document["format_version"] = 3
    rewrite(path, document)
    with pytest.raises(CheckpointError, match="format_version: this safefilter reads 2, got 3"):
        load_checkpoint(directory)
    document["format"] = "something-else"
    rewrite(path, document)
    with pytest.raises(CheckpointError, match="format: expected 'safefilter-verifier', got 'something-else'"):
        load_checkpoint(directory)


def test_robot_mismatch_raises(saved: tuple[Path, VerifierModel], tmp_path: Path) -> None:
    directory, _ = saved
    with pytest.raises(CheckpointError, match="trained for robot model aaaaaaaaaaaa.*another robot"):
        load_checkpoint(directory, robot_hash="b" * 64)
    model, config = small_model()
    save_checkpoint(tmp_path / "no_robot", model, config, {"thresholds": {"tau_p": 0.5}})
    with pytest.raises(CheckpointError, match="records no robot hash"):
        load_checkpoint(tmp_path / "no_robot", robot_hash="b" * 64)
    load_checkpoint(tmp_path / "no_robot")  # no hash asked: loads


def test_weights_that_do_not_match_are_refused(saved: tuple[Path, VerifierModel], tmp_path: Path) -> None:
    directory, _ = saved
    other, config = small_model(seed=1)
    save_checkpoint(tmp_path / "other", other, config, META)
    (directory / "verifier.safetensors").write_bytes((tmp_path / "other" / "verifier.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="does not match the SHA-256"):
        load_checkpoint(directory)
    (directory / "verifier.safetensors").unlink()
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(directory)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nowhere")


def test_weights_without_a_recorded_hash_are_refused(saved: tuple[Path, VerifierModel]) -> None:
    directory, _ = saved
    path = directory / "verifier.json"
    document = json.loads(path.read_text())
    del document["weights"]["sha256"]
    rewrite(path, document)
    with pytest.raises(CheckpointError, match="weights.sha256: missing"):
        load_checkpoint(directory)


def test_tensor_set_mismatch_is_refused(saved: tuple[Path, VerifierModel]) -> None:
    directory, _ = saved
    path = directory / "verifier.json"
    document = json.loads(path.read_text())
    document["model"]["backbone"]["n_layers"] = 2  # the config now wants tensors the file lacks
    rewrite(path, document)
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(directory)


def test_bad_meta_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    model, config = small_model()
    with pytest.raises(InputError, match="finite"):
        save_checkpoint(tmp_path / "nan", model, config, {"thresholds": {"tau_p": float("nan")}})
    with pytest.raises(InputError, match="JSON"):
        save_checkpoint(tmp_path / "obj", model, config, {"thing": object()})
    assert not (tmp_path / "nan").exists() and not (tmp_path / "obj").exists()


def test_hf_backbone_roundtrip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    bert = transformers.BertConfig(
        hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, vocab_size=500
    )
    backbone = HFBackbone(bert, state_dim=STATE_DIM)
    config = VerifierConfig(backbone=backbone.config(), state_dim=STATE_DIM, trainable_backbone=False)
    model = VerifierModel(config, backbone=backbone).eval()
    save_checkpoint(tmp_path, model, config, META)
    loaded, _ = load_checkpoint(tmp_path)
    assert not any(p.requires_grad for p in loaded.backbone.model.parameters())
    with torch.inference_mode():
        torch.testing.assert_close(loaded(batch())[0], model(batch())[0], rtol=0, atol=0)


def test_interrupted_save_never_leaves_a_loadable_mismatched_pair(
    saved: tuple[Path, VerifierModel], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    directory, _ = saved
    other, config = small_model(seed=1)
    import safefilter.io as io_module

    real_replace = io_module.os.replace

    def replace_weights_only(source: str, target: str) -> None:
        if str(target).endswith(".json"):
            raise OSError("disk full")
        real_replace(source, target)

    monkeypatch.setattr(io_module.os, "replace", replace_weights_only)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(directory, other, config, META)
    monkeypatch.undo()
    # New weights, old JSON: the recorded SHA-256 catches it, and no temporary file is left behind.
    assert sorted(p.name for p in directory.iterdir()) == ["verifier.json", "verifier.safetensors"]
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(directory)


def test_the_shipped_verifier_loads() -> None:
    document = read_checkpoint_json(DEFAULT_FILTER)
    assert document["format_version"] == 2 and set(document["weights"]) == {"file", "sha256"}
    model, meta = load_checkpoint(DEFAULT_FILTER, robot_hash=document["meta"]["robot_hash"])
    assert not model.training and meta == document["meta"]
