"""The CLI on bad input: one stderr line naming the problem and status 2; a traceback only with --debug (issue 12)."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from _rollouts_data import episode_a, episode_b

from safefilter.cli import main
from safefilter.core import DatasetError, InputError
from safefilter.data.rollouts.write import write_episodes


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A folder with no checkpoint, a file that is not HDF5, and rollouts with byte-string actions / version 99."""
    folder = tmp_path_factory.mktemp("cli_errors")
    (folder / "empty").mkdir()
    (folder / "text.h5").write_text("not HDF5")
    good = folder / "good.h5"
    write_episodes(good, [episode_a(), episode_b()])
    byte_actions, version_99 = folder / "byte_actions.h5", folder / "version_99.h5"
    shutil.copy(good, byte_actions)
    with h5py.File(byte_actions, "r+") as handle:
        del handle["data/demo_0/actions"]
        handle["data/demo_0/actions"] = np.array([[b"0.1"] * 7] * 6)
    shutil.copy(good, version_99)
    with h5py.File(version_99, "r+") as handle:
        handle.attrs["format_version"] = 99
    return {"empty": folder / "empty", "text": folder / "text.h5", "bytes": byte_actions, "v99": version_99}


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], message: str) -> None:
    """``main(argv)`` returns 2 and prints exactly one stderr line ``safefilter <command>: error: ...message...``."""
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"safefilter {argv[0]}: error: ") and message in lines[0], lines[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["demo", "--episodes", "0"], "--episodes: expected an int >= 1, got 0"),
        (["bench", "kinematic", "--chunks", "0"], "--chunks: expected an int >= 1, got 0"),
        (["rollout", "{tmp}/run", "--families", "nope"], "families: unknown ['nope']"),
        (["rollout", "{tmp}/run", "--workers", "0"], "--workers: expected an int >= 1, got 0"),
        (["label", "{text}"], "text.h5: not a readable HDF5 file"),
        (["label", "{bytes}"], "byte_actions.h5:/data/demo_0.actions: expected a real numeric or bool dtype"),
        (["label", "{v99}"], "version_99.h5: format_version: this version reads 1, got 99"),
        (["train", "{text}", "--out", "{tmp}/train"], "text.h5: not a readable HDF5 file"),
        (["train", "{text}", "--out", "{tmp}/train", "--threads", "0"], "--threads: expected an int >= 1"),
        (["ship", "{empty}", "--out", "{tmp}/shipped"], "verifier.json not found"),
        (["evaluate", "{empty}"], "verifier.json not found"),
        (["evaluate-closed-loop", "--budgets", "1,x"], "--budgets: expected comma-separated positive ints"),
        (["evaluate-closed-loop", "--merge", "{tmp}/none.json"], "--merge: "),
        (["evaluate-closed-loop", "--max-repairs", "0"], "--max-repairs: expected a positive int or 'all', got '0'"),
        (["bench", "scheduler", "--states", "0"], "--states: expected an int >= 1, got 0"),
        (["bench", "scheduler", "--max-repairs", "x"], "--max-repairs: expected a positive int or 'all', got 'x'"),
        (["evaluate-world-model", "--horizon", "0"], "--horizon: expected an int >= 1, got 0"),
        (["evaluate-world-model", "--checkpoint", "{empty}"], "verifier.json not found"),
        (["dynamics", "evaluate", "--model", "{empty}", "--data", "{text}"], "dynamics.json not found"),
        (["dynamics", "train", "--data", "{text}", "--out", "{tmp}/dynamics"], "text.h5: not a readable HDF5 file"),
    ],
)
def test_every_subcommand_refuses_bad_input_in_one_line(
    argv: list[str], message: str, files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    names = {key: str(value) for key, value in files.items()}
    _refused(capsys, [arg.format(tmp=tmp_path, **names) for arg in argv], message)


def test_label_leaves_a_refused_file_unlabelled(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    for key in ("bytes", "v99"):
        assert main(["label", str(files[key])]) == 2
        with h5py.File(files[key], "r") as handle:
            assert all("labels" not in handle[f"data/demo_{i}"] for i in (0, 1))
    capsys.readouterr()


def test_debug_lets_the_input_error_through_with_its_traceback(files: dict[str, Path]) -> None:
    with pytest.raises(DatasetError, match="format_version"):
        main(["--debug", "label", str(files["v99"])])


def test_a_bug_is_no_input_error_and_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken() -> None:
        raise ZeroDivisionError("a bug, not bad input")

    monkeypatch.setattr("safefilter.eval.demo.run_demo", broken)
    with pytest.raises(ZeroDivisionError, match="a bug"):
        main(["demo", "--episodes", "1"])
    assert issubclass(DatasetError, InputError)
