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
      "format_version": 2,                 # FolderFormat.version
      "weights": {"file": "verifier.safetensors", "sha256": "..."},   # only with weights
      ...,                                 # the model's own fields
      "document_sha256": "..."             # SHA-256 of the canonical JSON of every other field
    }

The weights are written first and the JSON records their SHA-256, so a JSON never points at the weights of another
save, and :func:`read_folder` refuses weights whose hash does not match (or is not recorded). The document itself is
covered by ``document_sha256`` (:func:`document_sha256`), which every read requires and verifies, so a flipped
byte or a hand edit of a threshold, a calibration or a robot hash is refused as well. This is integrity, not
authentication: it detects corruption and naive edits, not a deliberate forger, who can recompute both hashes.
Whatever a document says must therefore still be checked by its reader (ranges, required fields).

Format version 2 of every format is the first with ``document_sha256``; a version-1 folder is refused with a pointer
to :func:`upgrade_folder`, never read without the check. This module never imports torch: weights travel as bytes
(``safetensors.torch.save`` / ``safetensors.torch.load``).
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

#: The field of a checkpoint document that holds the SHA-256 of all its other fields (:func:`document_sha256`).
DOCUMENT_HASH_FIELD = "document_sha256"
#: Largest checkpoint document read [bytes]. A document holds configuration and training records (kilobytes); the
#: bound keeps a wrong or hostile file from exhausting memory before it can be refused.
MAX_DOCUMENT_BYTES = 64 * 1024 * 1024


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


def document_sha256(document: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of a checkpoint document's canonical JSON, over every field except ``document_sha256``.

    Canonical: sorted keys, compact separators, ASCII escapes, no NaN / inf, so the digest depends on the parsed
    values only, never on indentation or key order. Integrity, not authentication: anyone who edits a document can
    recompute this digest; it detects corruption and naive edits.

    Raises:
        InputError: for values JSON cannot hold.
    """
    body = {key: value for key, value in document.items() if key != DOCUMENT_HASH_FIELD}
    try:
        text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise InputError(f"document: expected finite JSON-able values: {error}") from None
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def write_folder(
    folder: PathLike, fmt: FolderFormat, document: Mapping[str, Any], weights: bytes | None = None
) -> Path:
    """Save a checkpoint folder: the weights first, then the JSON that records their SHA-256 and its own.

    Args:
        folder: The folder (created when missing).
        fmt: Its format.
        document: The model's own JSON fields (``format``, ``format_version``, ``weights`` and
            ``document_sha256`` are set here).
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
    # Hash what a reader will parse (tuples become lists, int keys strings), not the Python objects given here.
    parsed = json.loads(json_text(full, where=fmt.config_file))
    parsed[DOCUMENT_HASH_FIELD] = document_sha256(parsed)
    text = json_text(parsed, where=fmt.config_file)
    folder = Path(folder)
    if weights is not None:
        write_bytes(folder / str(fmt.weights_file), weights)
    return write_text(folder / fmt.config_file, text)


def _parse_document(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``, within the size bound and with finite numbers only."""
    if not path.is_file():
        raise CheckpointError(f"checkpoint: {path} not found")
    size = path.stat().st_size
    if size > MAX_DOCUMENT_BYTES:
        raise CheckpointError(
            f"checkpoint: {path} is {size} bytes, more than a checkpoint document's {MAX_DOCUMENT_BYTES}"
        )
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise CheckpointError(f"checkpoint: {path} is not valid JSON: {error}") from None
    if not isinstance(document, dict):
        raise CheckpointError(f"checkpoint: {path}: expected a JSON object, got {type(document).__name__}")
    try:
        check_json_finite(document, "document")
    except InputError as error:
        raise CheckpointError(f"checkpoint: {path}: {error}") from None
    return document


def read_json_document(path: Path, fmt: FolderFormat) -> dict[str, Any]:
    """The JSON document of a checkpoint folder, after checking its format, version and ``document_sha256``.

    Raises:
        CheckpointError: when the file is missing, too large, not JSON, holds NaN / inf, is of another format or
            version, or its ``document_sha256`` is missing or does not match its content.
    """
    document = _parse_document(path)
    if document.get("format") != fmt.name:
        raise CheckpointError(f"checkpoint: {path}: format: expected {fmt.name!r}, got {document.get('format')!r}")
    version = document.get("format_version")
    if version != fmt.version:
        hint = (
            "version 1 records no document hash: if you trust this folder, convert it with "
            "safefilter.io.upgrade_folder(folder, fmt), else retrain"
            if version == 1 and fmt.version == 2
            else "retrain or convert the checkpoint"
        )
        raise CheckpointError(
            f"checkpoint: {path}: format_version: this safefilter reads {fmt.version}, got {version!r}; {hint}"
        )
    recorded = document.get(DOCUMENT_HASH_FIELD)
    if not isinstance(recorded, str):
        raise CheckpointError(f"checkpoint: {path}: {DOCUMENT_HASH_FIELD}: missing, so the document cannot be verified")
    if recorded != document_sha256(document):
        raise CheckpointError(
            f"checkpoint: {path}: {DOCUMENT_HASH_FIELD} does not match the document's content (corrupt or edited)"
        )
    return document


def _read_weights(folder: Path, fmt: FolderFormat, document: Mapping[str, Any]) -> bytes:
    """The weights file's bytes, after checking them against the SHA-256 the document records."""
    record = document.get("weights")
    if not isinstance(record, dict) or record.get("file") != fmt.weights_file:
        raise CheckpointError(f"checkpoint: {folder / fmt.config_file}: weights.file: expected {fmt.weights_file!r}")
    expected = record.get("sha256")
    if not isinstance(expected, str):
        raise CheckpointError(
            f"checkpoint: {folder / fmt.config_file}: weights.sha256: missing, so the weights cannot be verified"
        )
    weights_path = folder / str(fmt.weights_file)
    if not weights_path.is_file():
        raise CheckpointError(f"checkpoint: {weights_path} not found")
    payload = weights_path.read_bytes()
    if hashlib.sha256(payload).hexdigest() != expected:
        raise CheckpointError(f"checkpoint: {weights_path} does not match the SHA-256 recorded in {fmt.config_file}")
    return payload


def read_folder(folder: PathLike, fmt: FolderFormat) -> tuple[dict[str, Any], bytes | None]:
    """Load a checkpoint folder written by :func:`write_folder`.

    Returns:
        ``(document, weights)``: the JSON document and the weights' bytes (None for a folder without weights).

    Raises:
        CheckpointError: for a missing or malformed JSON, another format or version, a ``document_sha256`` that is
            missing or does not match, missing weights, or weights whose SHA-256 is not recorded or does not match.
    """
    folder = Path(folder)
    document = read_json_document(folder / fmt.config_file, fmt)
    if fmt.weights_file is None:
        return document, None
    return document, _read_weights(folder, fmt, document)


def upgrade_folder(folder: PathLike, fmt: FolderFormat) -> Path:
    """Convert a version-1 folder (from before ``document_sha256``) to ``fmt``'s version 2, in place.

    Only the JSON document is rewritten (atomically): its ``format_version`` becomes 2 and ``document_sha256`` is
    added; the weights file is read, checked against its recorded SHA-256, and never written. Sealing a document
    vouches for its current content, so convert only folders you trust: the model's own fields are checked by its
    loader afterwards, as for any folder.

    Returns:
        The path of the JSON document.

    Raises:
        CheckpointError: for a document that is not a version-1 document of ``fmt`` (``fmt.version`` must be 2), or
            weights that do not match their recorded SHA-256.
    """
    folder = Path(folder)
    path = folder / fmt.config_file
    document = _parse_document(path)
    if fmt.version != 2 or document.get("format") != fmt.name or document.get("format_version") != 1:
        raise CheckpointError(
            f"checkpoint: {path}: format_version: upgrade_folder converts version-1 {fmt.name!r} documents to "
            f"version 2, got {document.get('format')!r} version {document.get('format_version')!r}"
        )
    if fmt.weights_file is not None:
        _read_weights(folder, fmt, document)
    document["format_version"] = fmt.version
    document[DOCUMENT_HASH_FIELD] = document_sha256(document)
    return write_text(path, json_text(document, where=fmt.config_file))
