"""Verifier checkpoints: ``verifier.safetensors`` (weights) + ``verifier.json`` (configuration), never a pickle.

JSON layout (``schema_version`` 1)::

    {
      "format": "safefilter-verifier",
      "schema_version": 1,
      "backbone": {"kind": ..., "hidden_dim": ...},   # summary for humans; the full config is in "model"
      "model": <VerifierConfig.to_dict()>,            # backbone config (type and dimensions), state keys, K, A, ...
      "weights": {"file": "verifier.safetensors", "sha256": ..., "tensors": <count>},
      "meta": {                                       # free-form, by convention:
        "thresholds": {"tau_p": ..., "tau_A": ..., ...},
        "calibration": {"kind": ..., ...} | absent,
        "action_space": {...},
        "tasks": [...],
        "robot_hash": <Robot.model_hash()> | null,
        ...
      }
    }

Both files are written atomically (temporary file in the same folder, fsync, ``os.replace``); the weights go first
and the JSON records their SHA-256, so a JSON never points at weights from another save.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import uuid
from pathlib import Path
from typing import Any

import safetensors
import safetensors.torch
import torch

from safefilter.core import InputError
from safefilter.learned.model import VerifierConfig, VerifierModel

SCHEMA_VERSION = 1
FORMAT = "safefilter-verifier"
WEIGHTS_FILE = "verifier.safetensors"
CONFIG_FILE = "verifier.json"


def atomic_write_bytes(path: Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` through a fsynced temporary file in the same folder and ``os.replace``."""
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(temporary, "wb") as stream:
            stream.write(payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


def _check_json_finite(value: Any, where: str) -> None:
    # NaN thresholds must never be saved: a NaN τ_p compares False everywhere and could not fail closed on reload.
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value}")
    if isinstance(value, dict):
        for key, item in value.items():
            _check_json_finite(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            _check_json_finite(item, f"{where}[{index}]")


def save_checkpoint(
    directory: str | Path, model: VerifierModel, config: VerifierConfig, meta: dict[str, Any] | None = None
) -> Path:
    """Write ``verifier.safetensors`` and ``verifier.json`` into ``directory`` (created when missing).

    Args:
        directory: Output folder.
        model: The trained model (its state dict, including the input normalization buffers).
        config: The configuration it was built from.
        meta: JSON-able run information: thresholds, calibration, action_space, tasks, robot_hash, ...

    Returns:
        The path of the JSON file.

    Raises:
        InputError: when ``meta`` is not JSON-able or holds NaN / inf.
    """
    meta = dict(meta or {})
    _check_json_finite(meta, "meta")
    directory = Path(directory)
    # clone(): safetensors refuses tensors that share storage (tied weights); each name gets its own copy.
    tensors = {name: value.detach().cpu().contiguous().clone() for name, value in model.state_dict().items()}
    payload = safetensors.torch.save(tensors, metadata={"format": FORMAT, "schema_version": str(SCHEMA_VERSION)})
    document = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "backbone": {"kind": config.backbone["kind"], "hidden_dim": model.backbone.hidden_dim},
        "model": config.to_dict(),
        "weights": {"file": WEIGHTS_FILE, "sha256": hashlib.sha256(payload).hexdigest(), "tensors": len(tensors)},
        "meta": meta,
    }
    try:
        text = json.dumps(document, indent=2, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise InputError(f"meta: expected JSON-able values: {error}") from None
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(directory / WEIGHTS_FILE, payload)
    atomic_write_bytes(directory / CONFIG_FILE, text.encode("utf-8"))
    return directory / CONFIG_FILE


def read_checkpoint_json(directory: str | Path) -> dict[str, Any]:
    """The checkpoint's JSON document, after checking its format and schema version.

    Raises:
        InputError: when the file is missing, not JSON, of another format, or of another schema version.
    """
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise InputError(f"checkpoint: {path} not found")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"checkpoint: {path} is not valid JSON: {error}") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise InputError(f"checkpoint: {path} is not a {FORMAT} file")
    version = document.get("schema_version")
    if version != SCHEMA_VERSION:
        raise InputError(
            f"checkpoint: {path} has schema_version {version!r}, this safefilter reads schema_version "
            f"{SCHEMA_VERSION}; retrain or convert the checkpoint"
        )
    return document


def load_checkpoint(
    directory: str | Path, robot_hash: str | None = None, **backbone_runtime: Any
) -> tuple[VerifierModel, dict[str, Any]]:
    """Rebuild the model from a checkpoint folder, in eval mode, on the CPU.

    Args:
        directory: Folder holding ``verifier.json`` and ``verifier.safetensors``.
        robot_hash: When given, the checkpoint must record this robot hash (``Robot.model_hash()``).
        **backbone_runtime: Objects the backbone config cannot carry (e.g. ``tokenizer=`` for the HF adapter).

    Returns:
        ``(model, meta)``.

    Raises:
        InputError: on a schema mismatch, a robot mismatch (or no recorded robot when one is required), weights
            that do not belong to the JSON, or missing / unexpected / mis-shaped tensors.
    """
    directory = Path(directory)
    document = read_checkpoint_json(directory)
    meta = document.get("meta") or {}
    if robot_hash is not None:
        recorded = meta.get("robot_hash")
        if recorded is None:
            raise InputError(
                f"checkpoint: {directory} records no robot hash, so it cannot be confirmed to match robot "
                f"{robot_hash[:12]}...; refusing to load"
            )
        if recorded != robot_hash:
            raise InputError(
                f"checkpoint: {directory} was trained for robot model {str(recorded)[:12]}..., the filter's robot is "
                f"{robot_hash[:12]}...; refusing to load a verifier trained on another robot"
            )
    weights_path = directory / str(document.get("weights", {}).get("file", WEIGHTS_FILE))
    if not weights_path.is_file():
        raise InputError(f"checkpoint: {weights_path} not found")
    payload = weights_path.read_bytes()
    expected_hash = document.get("weights", {}).get("sha256")
    if expected_hash is not None and hashlib.sha256(payload).hexdigest() != expected_hash:
        raise InputError(f"checkpoint: {weights_path} does not match the SHA-256 recorded in {CONFIG_FILE}")
    try:
        tensors = safetensors.torch.load(payload)
    except (safetensors.SafetensorError, ValueError) as error:
        raise InputError(f"checkpoint: {weights_path} is not a valid safetensors file: {error}") from None
    config = VerifierConfig.from_dict(document["model"])
    model = VerifierModel(config, **backbone_runtime)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise InputError(
            f"checkpoint: {weights_path} tensors do not fit the model: "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    for name, value in tensors.items():
        if tuple(value.shape) != tuple(expected[name].shape):
            raise InputError(
                f"checkpoint: tensor {name!r} has shape {tuple(value.shape)}, "
                f"the model expects {tuple(expected[name].shape)}"
            )
    with torch.no_grad():
        model.load_state_dict(tensors, strict=True)
    model.eval()
    return model, meta
