"""safefilter.io: the atomic writer and the versioned checkpoint folders."""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import pytest

from safefilter.core import CheckpointError, InputError
from safefilter.io import (
    MAX_DOCUMENT_BYTES,
    FolderFormat,
    atomic_path,
    document_sha256,
    read_folder,
    upgrade_folder,
    write_bytes,
    write_folder,
    write_json,
    write_text,
)

FMT = FolderFormat("safefilter-test", 2, "thing.json", "thing.bin")
NO_WEIGHTS = FolderFormat("safefilter-config", 1, "config.json")


def test_atomic_path_replaces_on_success_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "file.txt"
    write_text(target, "old")
    with atomic_path(target) as temporary:
        assert temporary.parent == target.parent and temporary.name.startswith(".file.txt.")
        assert not temporary.exists()  # the writer creates it, with the usual permissions
        temporary.write_text("new")
        assert target.read_text() == "old"  # nothing visible before the block ends
    assert target.read_text() == "new"
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.txt"]
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_atomic_path_keeps_the_old_file_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "file.json"
    write_json(target, {"a": 1})
    with pytest.raises(RuntimeError, match="crash"), atomic_path(target) as temporary:
        temporary.write_text("half a fi")
        raise RuntimeError("crash")
    assert json.loads(target.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["file.json"]


def test_atomic_path_with_nothing_written_fails(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError), atomic_path(tmp_path / "never.txt"):
        pass
    assert list(tmp_path.iterdir()) == []


def test_two_temporaries_of_one_target_differ(tmp_path: Path) -> None:
    with atomic_path(tmp_path / "x") as first, atomic_path(tmp_path / "x") as second:
        assert first != second
        first.write_text("1")
        second.write_text("2")
    assert (tmp_path / "x").read_text() == "1"  # the outer block ends last and wins


def test_write_json_refuses_nan_and_inf_naming_the_field(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"tau_p.*finite"):
        write_json(tmp_path / "x.json", {"thresholds": {"tau_p": math.nan}})
    with pytest.raises(InputError, match=r"\[1\].*finite"):
        write_json(tmp_path / "x.json", [1.0, math.inf])
    with pytest.raises(InputError, match="JSON-able"):
        write_json(tmp_path / "x.json", {"a": object()})
    assert not (tmp_path / "x.json").exists()


def test_folder_round_trip_records_format_version_and_hash(tmp_path: Path) -> None:
    payload = b"\x00weights\xff"
    path = write_folder(tmp_path / "model", FMT, {"config": {"width": 3}}, weights=payload)
    assert path == tmp_path / "model" / "thing.json"
    document = json.loads(path.read_text())
    assert document["format"] == "safefilter-test" and document["format_version"] == 2
    assert document["weights"] == {"file": "thing.bin", "sha256": hashlib.sha256(payload).hexdigest()}
    assert document["document_sha256"] == document_sha256(document)
    read, weights = read_folder(tmp_path / "model", FMT)
    assert weights == payload and read["config"] == {"width": 3}


def test_folder_without_weights(tmp_path: Path) -> None:
    write_folder(tmp_path, NO_WEIGHTS, {"tau_p": 0.5})
    document, weights = read_folder(tmp_path, NO_WEIGHTS)
    assert weights is None and document["tau_p"] == 0.5 and "weights" not in document
    with pytest.raises(InputError, match="weights"):
        write_folder(tmp_path, NO_WEIGHTS, {}, weights=b"x")
    with pytest.raises(InputError, match="weights"):
        write_folder(tmp_path, FMT, {})


def _tamper(folder: Path, **changes: object) -> None:
    """Edit the document as a forger would: change fields, then recompute ``document_sha256``."""
    path = folder / FMT.config_file
    document = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            document.pop(key, None)
        else:
            document[key] = value
    document["document_sha256"] = document_sha256(document)
    path.write_text(json.dumps(document))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format": "safefilter-other"}, "format: expected 'safefilter-test'"),
        ({"format_version": 1}, "format_version: this safefilter reads 2, got 1"),
        ({"format_version": None}, "format_version"),
        ({"weights": None}, "weights.file"),
        ({"weights": {"file": "thing.bin"}}, "weights.sha256: missing"),
        ({"weights": {"file": "thing.bin", "sha256": "0" * 64}}, "does not match the SHA-256"),
    ],
)
def test_a_tampered_document_is_refused(tmp_path: Path, changes: dict[str, object], message: str) -> None:
    write_folder(tmp_path, FMT, {"x": 1}, weights=b"abc")
    _tamper(tmp_path, **changes)
    with pytest.raises(CheckpointError, match=message):
        read_folder(tmp_path, FMT)


def test_flipped_weights_missing_files_and_bad_json_are_refused(tmp_path: Path) -> None:
    write_folder(tmp_path, FMT, {}, weights=b"abc")
    write_bytes(tmp_path / "thing.bin", b"abd")
    with pytest.raises(CheckpointError, match="SHA-256"):
        read_folder(tmp_path, FMT)
    (tmp_path / "thing.bin").unlink()
    with pytest.raises(CheckpointError, match="thing.bin not found"):
        read_folder(tmp_path, FMT)
    (tmp_path / "thing.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        read_folder(tmp_path, FMT)
    with pytest.raises(CheckpointError, match="not found"):
        read_folder(tmp_path / "missing", FMT)
    assert issubclass(CheckpointError, InputError) and issubclass(CheckpointError, ValueError)


def test_an_edit_of_the_metadata_is_refused_naming_the_file(tmp_path: Path) -> None:
    path = write_folder(tmp_path, FMT, {"thresholds": {"tau_p": 0.9}}, weights=b"abc")
    text = path.read_text()
    path.write_text(text.replace("0.9", "0.1"))  # a hand edit, hash not recomputed
    with pytest.raises(CheckpointError, match=r"thing.json: document_sha256 does not match"):
        read_folder(tmp_path, FMT)
    path.write_text(text.replace('"safefilter-test"', '"safefilter-test" '))  # layout only: same document
    assert read_folder(tmp_path, FMT)[0]["thresholds"] == {"tau_p": 0.9}
    document = json.loads(text)
    del document["document_sha256"]
    path.write_text(json.dumps(document))
    with pytest.raises(CheckpointError, match=r"thing.json: document_sha256: missing"):
        read_folder(tmp_path, FMT)


def test_the_document_hash_ignores_layout_and_key_order() -> None:
    document = {"b": [1, 2.5], "a": {"y": None, "x": "é"}, "document_sha256": "anything"}
    assert document_sha256(document) == document_sha256({"a": {"x": "é", "y": None}, "b": [1, 2.5]})
    assert document_sha256(document) != document_sha256({"a": {"x": "é", "y": None}, "b": [1, 2.50001]})
    with pytest.raises(InputError, match="finite"):
        document_sha256({"a": math.nan})


def test_a_version_1_folder_is_refused_and_upgrade_folder_converts_it(tmp_path: Path) -> None:
    path = write_folder(tmp_path, FMT, {"x": 1}, weights=b"abc")
    old = json.loads(path.read_text())
    old["format_version"] = 1
    del old["document_sha256"]
    path.write_text(json.dumps(old, indent=2))
    with pytest.raises(CheckpointError, match=r"format_version: this safefilter reads 2, got 1.*upgrade_folder"):
        read_folder(tmp_path, FMT)
    write_bytes(tmp_path / "thing.bin", b"abd")
    with pytest.raises(CheckpointError, match="thing.bin does not match"):
        upgrade_folder(tmp_path, FMT)  # a v1 folder whose weights were damaged stays refused
    write_bytes(tmp_path / "thing.bin", b"abc")
    assert upgrade_folder(tmp_path, FMT) == path
    document, weights = read_folder(tmp_path, FMT)
    assert weights == b"abc" and document["x"] == 1 and document["format_version"] == 2
    with pytest.raises(CheckpointError, match="converts version-1"):
        upgrade_folder(tmp_path, FMT)  # already version 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"format": "safefilter-test", "x": NaN}', r"thing.json: document\['x'\]: expected a finite number"),
        ('{"format": "safefilter-test", "x": [1, -Infinity]}', r"document\['x'\]\[1\]: expected a finite number"),
        ("[1, 2]", "thing.json: expected a JSON object, got list"),
        ("[" * 100_000, "thing.json is not valid JSON"),
        (b"\xff\xfe{}", "thing.json is not valid JSON"),
    ],
)
def test_non_finite_nested_or_binary_documents_are_refused(tmp_path: Path, text: str | bytes, message: str) -> None:
    path = tmp_path / FMT.config_file
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(CheckpointError, match=message):
        read_folder(tmp_path, FMT)


def test_a_huge_document_is_refused_before_it_is_read(tmp_path: Path) -> None:
    path = tmp_path / FMT.config_file
    with path.open("wb") as handle:
        handle.truncate(MAX_DOCUMENT_BYTES + 1)  # sparse: no disk or memory used
    with pytest.raises(CheckpointError, match=r"thing.json is \d+ bytes, more than"):
        read_folder(tmp_path, FMT)
