"""Verifier checkpoints: ``verifier.safetensors`` (weights) + ``verifier.json`` (configuration), never a pickle.

A verifier checkpoint is a :mod:`safefilter.io` checkpoint folder of format :data:`VERIFIER_FORMAT`::

    {
      "format": "safefilter-verifier",
      "format_version": 2,
      "backbone": {"kind": ..., "hidden_dim": ...},   # summary for humans; the full config is in "model"
      "model": <VerifierConfig.to_dict()>,            # backbone config (type and dimensions), state keys, K, A, ...
      "weights": {"file": "verifier.safetensors", "sha256": ...},
      "meta": {                                       # a mapping; by convention:
        "thresholds": {"tau_p": ..., "tau_A": ..., ...},
        "calibration": {"kind": ..., ...} | absent,
        "action_space": {...},
        "tasks": [...],
        "robot_hash": <Robot.model_hash()> | null,
        ...
      },
      "document_sha256": ...                          # over every other field (safefilter.io.document_sha256)
    }

:func:`safefilter.io.write_folder` writes both files atomically, the weights first, and the JSON records their
SHA-256 and its own; :func:`safefilter.io.read_folder` refuses weights or a document whose hash is missing or does
not match, so a JSON never loads the weights of another save and an edited JSON is refused. The hashes detect
corruption and naive edits, not a forger who recomputes them, so :func:`load_checkpoint` also checks the structure
it relies on (``model`` and ``meta`` mappings, ``meta.robot_hash`` a str or null), and
:meth:`~safefilter.learned.verifier.LearnedVerifier.from_checkpoint` the values a deployed verifier uses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import safetensors
import safetensors.torch
import torch

from safefilter.core import CheckpointError, InputError
from safefilter.io import FolderFormat, check_json_finite, read_folder, read_json_document, write_folder
from safefilter.learned.model import VerifierConfig, VerifierModel

VERIFIER_FORMAT = FolderFormat("safefilter-verifier", 2, "verifier.json", "verifier.safetensors")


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
        InputError: when ``meta`` is not JSON-able or holds NaN / inf (nothing is written then).
    """
    meta = dict(meta or {})
    check_json_finite(meta, "meta")
    # clone(): safetensors refuses tensors that share storage (tied weights); each name gets its own copy.
    tensors = {name: value.detach().cpu().contiguous().clone() for name, value in model.state_dict().items()}
    payload = safetensors.torch.save(
        tensors, metadata={"format": VERIFIER_FORMAT.name, "format_version": str(VERIFIER_FORMAT.version)}
    )
    document = {
        "backbone": {"kind": config.backbone["kind"], "hidden_dim": model.backbone.hidden_dim},
        "model": config.to_dict(),
        "meta": meta,
    }
    return write_folder(directory, VERIFIER_FORMAT, document, payload)


def read_checkpoint_json(directory: str | Path) -> dict[str, Any]:
    """The checkpoint's JSON document, after checking its format and version (the weights are not read).

    Raises:
        CheckpointError: when the file is missing, not JSON, of another format, or of another format version.
    """
    return read_json_document(Path(directory) / VERIFIER_FORMAT.config_file, VERIFIER_FORMAT)


def _checked_parts(directory: Path, document: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(model, meta)`` of a document, each a mapping, and ``meta.robot_hash`` a str or null."""
    where = directory / VERIFIER_FORMAT.config_file
    parts = []
    for field in ("model", "meta"):
        value = document.get(field)
        if not isinstance(value, dict):
            found = "missing" if value is None else f"got {type(value).__name__}"
            raise CheckpointError(f"checkpoint: {where}: {field}: expected a mapping, {found}")
        parts.append(value)
    model, meta = parts
    recorded = meta.get("robot_hash")
    if recorded is not None and not (isinstance(recorded, str) and recorded):
        raise CheckpointError(
            f"checkpoint: {where}: meta.robot_hash: expected a non-empty str or null, got {recorded!r}"
        )
    return model, meta


def _check_robot(directory: Path, meta: dict[str, Any], robot_hash: str) -> None:
    recorded = meta.get("robot_hash")
    if recorded is None:
        raise CheckpointError(
            f"checkpoint: {directory} records no robot hash, so it cannot be confirmed to match robot "
            f"{robot_hash[:12]}...; refusing to load"
        )
    if recorded != robot_hash:
        raise CheckpointError(
            f"checkpoint: {directory} was trained for robot model {str(recorded)[:12]}..., the filter's robot is "
            f"{robot_hash[:12]}...; refusing to load a verifier trained on another robot"
        )


def _check_tensors(weights_path: Path, tensors: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> None:
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint: {weights_path} tensors do not fit the model: "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    for name, value in tensors.items():
        if tuple(value.shape) != tuple(expected[name].shape):
            raise CheckpointError(
                f"checkpoint: tensor {name!r} has shape {tuple(value.shape)}, "
                f"the model expects {tuple(expected[name].shape)}"
            )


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
        CheckpointError: on a format or version mismatch, a document or weights hash that is missing or does not
            match, a ``model`` or ``meta`` that is not a mapping, a robot mismatch (or no recorded robot when one
            is required), or missing / unexpected / mis-shaped tensors.
    """
    directory = Path(directory)
    document, payload = read_folder(directory, VERIFIER_FORMAT)
    assert payload is not None  # the format has a weights file
    model_config, meta = _checked_parts(directory, document)
    if robot_hash is not None:
        _check_robot(directory, meta, robot_hash)
    weights_path = directory / str(VERIFIER_FORMAT.weights_file)
    try:
        tensors = safetensors.torch.load(payload)
    except (safetensors.SafetensorError, ValueError) as error:
        raise CheckpointError(f"checkpoint: {weights_path} is not a valid safetensors file: {error}") from None
    try:
        model = VerifierModel(VerifierConfig.from_dict(model_config), **backbone_runtime)
    except InputError as error:  # the JSON's model configuration cannot be built
        raise CheckpointError(f"checkpoint: {directory / VERIFIER_FORMAT.config_file}: model: {error}") from None
    _check_tensors(weights_path, tensors, model.state_dict())
    with torch.no_grad():
        model.load_state_dict(tensors, strict=True)
    model.eval()
    return model, meta
