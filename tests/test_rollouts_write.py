"""Writing rollouts files: episodes and labels, validated first and replaced atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _rollouts_data import CONFIG, assert_episode_equal, critic, episode_a, episode_b, toy_rollouts

import safefilter.data.rollouts.write as write
from safefilter.core import DatasetError, InputError
from safefilter.data.label_file import label_file
from safefilter.data.rollouts.format import LABEL_KEYS
from safefilter.data.rollouts.read import read_episode, read_labels
from safefilter.data.rollouts.write import write_episodes, write_labels


@pytest.fixture
def rollouts(tmp_path: Path) -> Path:
    return toy_rollouts(tmp_path)


def test_invalid_episode_is_rejected_before_writing(tmp_path: Path) -> None:
    bad = episode_a()
    bad.rewards = np.zeros(5)
    with pytest.raises(InputError, match=r"episodes\[1\]\.rewards: expected shape \(6,\)"):
        write_episodes(tmp_path / "x.hdf5", [episode_a(), bad])
    assert list(tmp_path.iterdir()) == []


def test_write_is_atomic(rollouts: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = rollouts.read_bytes()
    calls = []
    real = write.write_demo

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(write, "write_demo", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        write_episodes(rollouts, [episode_b(), episode_a()])
    assert len(calls) == 2
    assert rollouts.read_bytes() == before
    assert [p.name for p in rollouts.parent.iterdir()] == [rollouts.name]
    assert_episode_equal(read_episode(rollouts, 0), episode_a())


def test_write_labels_validates(rollouts: Path) -> None:
    label_file(rollouts, critic, CONFIG)
    labels, config = read_labels(rollouts, 0)
    bad = {**labels, "chunk_start": np.array([0, 2, 5])}  # 5 > T - K = 4
    with pytest.raises(InputError, match="chunk_start"):
        write_labels(rollouts, 0, bad, config)
    with pytest.raises(InputError, match="missing"):
        write_labels(rollouts, 0, {k: v for k, v in labels.items() if k != "soft"}, config)
    write_labels(rollouts, 0, {**labels, "binary": np.ones(3, dtype=np.int8)}, config)
    np.testing.assert_array_equal(read_labels(rollouts, 0)[0]["binary"], [1, 1, 1])
    candidates, _ = read_labels(rollouts, 1)
    with pytest.raises(InputError, match="candidate_index < N = 2"):
        write_labels(rollouts, 1, {**candidates, "candidate_index": np.array([-1, -1, 0, 2])}, config)
    with pytest.raises(InputError, match="no candidate groups"):
        write_labels(rollouts, 0, {**labels, "candidate_index": np.array([-1, -1, 0])}, config)


def test_labels_need_an_existing_file(tmp_path: Path) -> None:
    labels = {key: np.zeros(0) for key in LABEL_KEYS}
    with pytest.raises(DatasetError, match="no such HDF5 rollouts file"):
        write_labels(tmp_path / "missing.h5", 0, labels, CONFIG)
    assert list(tmp_path.iterdir()) == []
