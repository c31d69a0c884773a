"""Damaged, tampered and foreign rollouts files: every public reader raises a DatasetError naming the file (issue 12).

Each case is one damage applied to a labelled copy of the two toy episodes, read through every entry point it
concerns: the episode readers, the labels reader, the profile reader, the labeller and the verifier's chunk table.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from _rollouts_data import CONFIG, critic, episode_a, episode_b

from safefilter.core import DatasetError
from safefilter.data.label_file import label_file
from safefilter.data.rollouts.read import episode_count, iter_episodes, read_episode, read_labels, rollout_profile
from safefilter.data.rollouts.write import write_episodes
from safefilter.learned.batch import StateSpec
from safefilter.learned.chunk_table import ChunkTable

Damage = Callable[[Path], None]

READERS: dict[str, Callable[[Path], object]] = {
    "episode_count": episode_count,
    "read_episode": lambda path: [read_episode(path, i) for i in range(2)],
    "iter_episodes": lambda path: list(iter_episodes(path)),
    "read_labels": lambda path: [read_labels(path, i) for i in range(2)],
    "rollout_profile": rollout_profile,
    "chunk_table": lambda path: ChunkTable.from_files(
        path, StateSpec(("joint_pos", "goal")), with_images=False, progress=False
    ),
    "label_file": lambda path: label_file(path, critic, CONFIG),
}
EPISODES = ("read_episode", "iter_episodes", "label_file")
LABELS = ("read_labels", "chunk_table")


@pytest.fixture(scope="module")
def labelled(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("damaged") / "good.h5"
    write_episodes(path, [episode_a(), episode_b()])
    label_file(path, critic, CONFIG)
    return path


def _bytes(transform: Callable[[bytes], bytes]) -> Damage:
    def damage(path: Path) -> None:
        path.write_bytes(transform(path.read_bytes()))

    return damage


def _h5(edit: Callable[[h5py.File], None]) -> Damage:
    def damage(path: Path) -> None:
        with h5py.File(path, "r+") as handle:
            edit(handle)

    return damage


def _replace(name: str, value: np.ndarray) -> Callable[[h5py.File], None]:
    def edit(handle: h5py.File) -> None:
        del handle[name]
        handle[name] = value

    return edit


def _edit_column(name: str, index: int, value: float) -> Callable[[h5py.File], None]:
    def edit(handle: h5py.File) -> None:
        column = handle[name][()]
        column[index] = value
        _replace(name, column)(handle)

    return edit


def _delete(*names: str) -> Callable[[h5py.File], None]:
    def edit(handle: h5py.File) -> None:
        for name in names:
            del handle[name]

    return edit


BYTE_ACTIONS = np.array([[b"0.1"] * 7] * 6)
CASES: list[tuple[str, Damage, tuple[str, ...], str]] = [
    ("truncated", _bytes(lambda data: data[: len(data) // 2]), tuple(READERS), "not a readable HDF5 file"),
    ("empty", _bytes(lambda data: b""), tuple(READERS), "not a readable HDF5 file"),
    ("garbage", _bytes(lambda data: bytes(range(256)) * 40), tuple(READERS), "not a readable HDF5 file"),
    ("missing", lambda path: path.unlink(), tuple(READERS), "no such"),
    ("labels/binary", _h5(_delete("data/demo_0/labels/binary")), LABELS, r"demo_0/labels: missing \['binary'\]"),
    ("candidates/chunks", _h5(_delete("data/demo_1/candidates/chunks")), EPISODES, r"candidates: missing \['chunks'\]"),
    (
        "candidates/end_obs",
        _h5(_delete("data/demo_1/candidates/end_obs")),
        EPISODES,
        r"candidates: missing \['end_obs'\]",
    ),
    (
        "chunk_start out of range",
        _h5(_edit_column("data/demo_0/labels/chunk_start", -1, 50)),
        LABELS,
        r"chunk_start'\]: main-trajectory chunks need 0 <= chunk_start <= T-K = 4 \(T = 6, K = 2\), got 50",
    ),
    (
        "candidate_index out of range",
        _h5(_edit_column("data/demo_1/labels/candidate_index", -1, 9)),
        LABELS,
        r"candidate_index'\]: expected -1 or 0 <= candidate_index < N = 2",
    ),
    (
        "NaN advantage_tilde",
        _h5(_edit_column("data/demo_0/labels/advantage_tilde", 0, np.nan)),
        LABELS,
        r"advantage_tilde'\]: expected finite values",
    ),
    ("labels K not an int", _h5(lambda f: f["data/demo_0/labels"].attrs.__setitem__("K", "x")), LABELS, "K: expected"),
    ("actions as byte strings", _h5(_replace("data/demo_0/actions", BYTE_ACTIONS)), EPISODES, "actions: expected"),
    ("format_version 99", _h5(lambda f: f.attrs.__setitem__("format_version", 99)), tuple(READERS), "format_version"),
    ("another format", _h5(lambda f: f.attrs.__setitem__("format", "other")), tuple(READERS), "format: expected"),
    (
        "data is a dataset",
        _h5(lambda f: _replace("data", np.zeros(1))(f)),
        tuple(READERS)[:4],
        "data: expected an HDF5 group",
    ),
    ("labels is a dataset", _h5(_replace("data/demo_0/labels", np.zeros(1))), LABELS, "labels: expected an HDF5 group"),
    ("NaN in obs", _h5(_edit_column("data/demo_0/obs/joint_pos", 0, np.nan)), EPISODES, r"obs\['joint_pos'\]"),
]


@pytest.mark.parametrize(
    ("damage", "reader", "message"),
    [
        pytest.param(damage, reader, message, id=f"{name}-{reader}")
        for name, damage, readers, message in CASES
        for reader in readers
    ],
)
def test_a_damaged_file_raises_dataset_error_naming_it(
    labelled: Path, tmp_path: Path, damage: Damage, reader: str, message: str
) -> None:
    path = tmp_path / "damaged.h5"
    shutil.copy(labelled, path)
    damage(path)
    with pytest.raises(DatasetError, match=message) as caught:
        READERS[reader](path)
    assert str(path) in str(caught.value)


def test_random_overwrites_never_escape_as_raw_h5py_errors(labelled: Path, tmp_path: Path) -> None:
    """Bytes overwritten anywhere (headers, heaps, B-trees, compressed chunks): a clean read or a DatasetError."""
    original = labelled.read_bytes()
    rng = np.random.default_rng(12)
    refused = 0
    for trial in range(80):
        data = bytearray(original)
        start, length = int(rng.integers(0, len(data) - 64)), int(rng.integers(1, 64))
        data[start : start + length] = rng.integers(0, 256, size=length, dtype=np.uint8).tobytes()
        path = tmp_path / f"overwritten_{trial}.h5"
        path.write_bytes(bytes(data))
        for reader in ("iter_episodes", "read_labels", "chunk_table"):
            try:
                READERS[reader](path)
            except DatasetError as error:
                assert str(path) in str(error), (trial, reader, error)
                refused += 1
    assert refused > 0  # the overwrites did hit the structure (a clean read of every copy would prove nothing)
