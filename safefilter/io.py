"""Saving files safely: one atomic writer, and one versioned checkpoint-folder format for every saved model.

Atomic writes. Every file safefilter saves (JSON, HDF5, PNG, safetensors, Markdown) is written through
:func:`atomic_path`: the writer gets a unique temporary path ``.<name>.<random>.tmp`` in the target's folder; on
success the file is fsynced, ``os.replace``-d over the target and the folder is fsynced; on any failure the
temporary file is removed and the previous target is left untouched. A reader therefore sees the old file or the
new one, never half of one, even after a crash or a SIGKILL.

Checkpoint folders. A saved model (verifier, critic, dynamics model, filter configuration) is a folder holding one
JSON document and at most one weights file (safetensors)::

    {
      "format": "safefilter-verifier",     # FolderFormat.name
      "format_version": 1,                 # FolderFormat.version
      "weights": {"file": "verifier.safetensors", "sha256": "..."},   # only with weights
      ...                                  # the model's own fields
    }

The weights are written first and the JSON records their SHA-256, so a JSON never points at the weights of another
save, and :func:`read_folder` refuses weights whose hash does not match (or is not recorded). This module never
imports torch: weights travel as bytes (``safetensors.torch.save`` / ``safetensors.torch.load``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safefilter.core import CheckpointError, InputError

PathLike = str | os.PathLike[str]


def _fsync(path: Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:  # some file systems (and Windows) cannot open a folder: the file itself was synced
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    The caller writes the whole file to the yielded path (``h5py.File(tmp, "w")``, ``figure.savefig(tmp,
    format="png")``, ...). The parent folder is created when missing.

    Args:
        path: The file to (re)write.

    Yields:
        The temporary path, unique per call, in the same folder as ``path``; the caller creates the file. Nothing
        written there (no file) raises ``FileNotFoundError`` and leaves ``path`` as it was.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    # The writer creates the file (so it gets the usual permissions, where mkstemp would make it private); the
    # random part keeps concurrent writers of one target apart.
    temporary = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
    try:
        yield temporary
        _fsync(temporary)
        os.replace(temporary, target)
        _fsync(target.parent, directory=True)
    finally:
        temporary.unlink(missing_ok=True)


def write_bytes(path: PathLike, payload: bytes) -> Path:
    """Write ``payload`` to ``path`` atomically. Returns the path."""
    with atomic_path(path) as temporary:
        temporary.write_bytes(payload)
    return Path(path)


def write_text(path: PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically. Returns the path."""
    return write_bytes(path, text.encode("utf-8"))


def check_json_finite(value: Any, where: str) -> None:
    """Refuse NaN and inf anywhere in a JSON-able value.

    A NaN threshold compares False everywhere and could not fail closed once reloaded, so none is ever saved.

    Raises:
        InputError: naming the path to the offending value.
    """
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value}")
    if isinstance(value, Mapping):
        for key, item in value.items():
            check_json_finite(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            check_json_finite(item, f"{where}[{index}]")


def json_text(
    document: Any, where: str = "document", indent: int = 2, sort_keys: bool = False, finite: bool = True
) -> str:
    """``document`` as JSON text (newline-terminated), refusing values JSON cannot hold.

    Args:
        document: The JSON-able value.
        where: Its name, for error messages.
        indent: Indentation.
        sort_keys: Sort the keys of every mapping.
        finite: Refuse NaN and inf (saved models, thresholds). A measurement report may pass False: its NaN means
            "not measured" and is written as ``NaN``, as Python's json module reads it back.

    Raises:
        InputError: naming ``where``.
    """
    if finite:
        check_json_finite(document, where)
    try:
        return json.dumps(document, indent=indent, sort_keys=sort_keys, allow_nan=not finite) + "\n"
    except (TypeError, ValueError) as error:
        raise InputError(f"{where}: expected JSON-able values: {error}") from None


def write_json(path: PathLike, document: Any, indent: int = 2, sort_keys: bool = False, finite: bool = True) -> Path:
    """Write ``document`` as JSON to ``path`` atomically (see :func:`json_text`). Returns the path."""
    return write_text(
        path, json_text(document, where=Path(path).name, indent=indent, sort_keys=sort_keys, finite=finite)
    )


@dataclass(frozen=True)
class FolderFormat:
    """A versioned checkpoint folder: one JSON document and, optionally, one weights file.

    Attributes:
        name: The ``format`` field, e.g. ``"safefilter-verifier"``.
        version: The ``format_version`` this safefilter writes and reads.
        config_file: The JSON document's file name, e.g. ``"verifier.json"``.
        weights_file: The weights' file name, or None for a folder without weights.
    """

    name: str
    version: int
    config_file: str
    weights_file: str | None = None


def write_folder(
    folder: PathLike, fmt: FolderFormat, document: Mapping[str, Any], weights: bytes | None = None
) -> Path:
    """Save a checkpoint folder: the weights first, then the JSON that records their SHA-256.

    Args:
        folder: The folder (created when missing).
        fmt: Its format.
        document: The model's own JSON fields (``format``, ``format_version`` and ``weights`` are set here).
        weights: The weights file's bytes; required exactly when ``fmt.weights_file`` is set.

    Returns:
        The path of the JSON document.

    Raises:
        InputError: for NaN / inf or non-JSON-able values in ``document``.
    """
    if (weights is None) != (fmt.weights_file is None):
        raise InputError(f"{fmt.name}: weights: expected {'bytes' if fmt.weights_file else 'None'}")
    full = {"format": fmt.name, "format_version": fmt.version, **dict(document)}
    if weights is not None:
        full["weights"] = {"file": fmt.weights_file, "sha256": hashlib.sha256(weights).hexdigest()}
    text = json_text(full, where=fmt.config_file)
    folder = Path(folder)
    if weights is not None:
        write_bytes(folder / str(fmt.weights_file), weights)
    return write_text(folder / fmt.config_file, text)


def read_json_document(path: Path, fmt: FolderFormat) -> dict[str, Any]:
    """The JSON document of a checkpoint folder, after checking its format and version.

    Raises:
        CheckpointError: when the file is missing, not JSON, of another format or of another version.
    """
    if not path.is_file():
        raise CheckpointError(f"checkpoint: {path} not found")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"checkpoint: {path} is not valid JSON: {error}") from None
    if not isinstance(document, dict) or document.get("format") != fmt.name:
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        raise CheckpointError(f"checkpoint: {path}: format: expected {fmt.name!r}, got {found!r}")
    version = document.get("format_version")
    if version != fmt.version:
        raise CheckpointError(
            f"checkpoint: {path}: format_version: this safefilter reads {fmt.version}, got {version!r}; "
            "retrain or convert the checkpoint"
        )
    return document


def read_folder(folder: PathLike, fmt: FolderFormat) -> tuple[dict[str, Any], bytes | None]:
    """Load a checkpoint folder written by :func:`write_folder`.

    Returns:
        ``(document, weights)``: the JSON document and the weights' bytes (None for a folder without weights).

    Raises:
        CheckpointError: for a missing or malformed JSON, another format or version, missing weights, or weights
            whose SHA-256 is not recorded or does not match.
    """
    folder = Path(folder)
    path = folder / fmt.config_file
    document = read_json_document(path, fmt)
    if fmt.weights_file is None:
        return document, None
    record = document.get("weights")
    if not isinstance(record, dict) or record.get("file") != fmt.weights_file:
        raise CheckpointError(f"checkpoint: {path}: weights.file: expected {fmt.weights_file!r}")
    expected = record.get("sha256")
    if not isinstance(expected, str):
        raise CheckpointError(f"checkpoint: {path}: weights.sha256: missing, so the weights cannot be verified")
    weights_path = folder / fmt.weights_file
    if not weights_path.is_file():
        raise CheckpointError(f"checkpoint: {weights_path} not found")
    payload = weights_path.read_bytes()
    if hashlib.sha256(payload).hexdigest() != expected:
        raise CheckpointError(f"checkpoint: {weights_path} does not match the SHA-256 recorded in {fmt.config_file}")
    return document, payload
