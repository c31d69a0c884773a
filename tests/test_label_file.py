"""The labeller: labels of a whole file by hand, per-task standardization, robomimic files, atomic writing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _rollouts_data import CONFIG, assert_episode_equal, critic, episode_a, episode_b, toy_rollouts, write_robomimic

import safefilter.data.rollouts.write as write
from safefilter.core import DatasetError, InputError
from safefilter.data.label_file import label_file
from safefilter.data.rollouts.read import read_episode, read_labels
from safefilter.data.rollouts.write import write_episodes


@pytest.fixture
def rollouts(tmp_path: Path) -> Path:
    return toy_rollouts(tmp_path)


def test_label_write_is_atomic(rollouts: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def failing(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(write, "_put_labels", failing)
    before = rollouts.read_bytes()
    with pytest.raises(RuntimeError, match="interrupted"):
        label_file(rollouts, critic, CONFIG)
    assert rollouts.read_bytes() == before
    assert [p.name for p in rollouts.parent.iterdir()] == [rollouts.name]


def _hand_labels() -> tuple[np.ndarray, np.ndarray]:
    """Ā of episode_a (task 0) and episode_b (task 1, main rows then its 2 candidates), by hand."""
    # episode_a, V(x_j) = j, r = [1,0,1,0,1,0], d_3 = 1, t_fail = 6, chunk starts 0, 2, 4:
    #   A_0 = 1 + 0 + 0.25*2 - 0 = 1.5       F: lag 6-2 = 4 > W -> 0
    #   A_2 = 1 + 0 + 0 (H=0, d_3) - 2 = -1  F: lag 2 -> e^-2
    #   A_4 = 1 + 0 + 0.25*0 - 4 = -3        F: lag 0 -> 1   (x_6 is terminal: the episode failed, V = 0)
    a = np.array([1.5, -1.0 - math.exp(-2.0), -4.0])
    # episode_b, V(x_j) = j, r = 0, no failure, chunk starts 0, 2:
    #   A_0 = 0.25*2 - 0 = 0.5 ; A_2 = 0.25*0 - 2 = -2   (x_4 is terminal: the episode succeeded, V = 0)
    #   candidates at t=2 (V(x_2) = 2): n=0 (executed, ends in x_4): 1 + 0 - 2 = -1, F = 0 (episode did not fail)
    #                                   n=1: H = 0 -> 0 - 2 = -2, own branch failed -> F = 1 -> -3
    b = np.array([0.5, -2.0, -1.0, -3.0])
    return a, b


def test_label_file_matches_hand_computation(rollouts: Path) -> None:
    summary = label_file(rollouts, critic, CONFIG, task_count=3)
    a, b = _hand_labels()
    labels_a, config = read_labels(rollouts, 0)
    labels_b, _ = read_labels(rollouts, 1)
    assert config == CONFIG
    np.testing.assert_array_equal(labels_a["chunk_start"], [0, 2, 4])
    np.testing.assert_array_equal(labels_a["candidate_index"], [-1, -1, -1])
    np.testing.assert_array_equal(labels_a["collision"], [0, 1, 0])
    np.testing.assert_allclose(labels_a["advantage"], a)
    np.testing.assert_array_equal(labels_b["chunk_start"], [0, 2, 2, 2])
    np.testing.assert_array_equal(labels_b["candidate_index"], [-1, -1, 0, 1])
    np.testing.assert_array_equal(labels_b["collision"], [0, 0, 0, 1])
    np.testing.assert_allclose(labels_b["advantage"], b)
    for labels, raw in ((labels_a, a), (labels_b, b)):  # one task per episode here
        tilde = (raw - raw.mean()) / (raw.std() + 1e-4)
        np.testing.assert_allclose(labels["advantage_tilde"], tilde)
        np.testing.assert_array_equal(labels["binary"], (tilde >= -0.21).astype(int))
        np.testing.assert_allclose(labels["soft"], 1.0 / (1.0 + np.exp(-(tilde + 0.21) / 0.25)))
    # task 0: Ã = [1.2073, 0.0340, -1.2414] -> one negative; task 1: Ã = [1.4500, -0.4833, 0.2900, -1.2567] -> two
    assert summary["rows"] == 7 and summary["main_rows"] == 5 and summary["candidate_rows"] == 2
    assert summary["per_task"][0]["negatives"] == 1
    assert summary["per_task"][1]["negatives"] == 2
    assert summary["per_task"][2]["rows"] == 0
    assert summary["negative_share"] == pytest.approx(3 / 7)
    # the episodes themselves are untouched
    assert_episode_equal(read_episode(rollouts, 1), episode_b())


def test_robomimic_layout_is_labelled(tmp_path: Path) -> None:
    path = tmp_path / "libero.hdf5"
    states = write_robomimic(path)
    summary = label_file(path, lambda obs: obs["joint_states"].sum(axis=1), CONFIG)
    assert summary["rows"] == 3 + 3  # starts 0,2,4 for T=6 and T=7
    labels, _ = read_labels(path, 0)
    v = states[0].sum(axis=1)
    r = [0, 0, 0, 0, 0, 1.0]
    v_boot = np.append(v[:-1], 0.0)  # a demonstration ends in success: x_T is terminal, its value 0
    by_hand = [r[t] + 0.5 * r[t + 1] + 0.25 * v_boot[t + 2] - v[t] for t in (0, 2, 4)]
    np.testing.assert_allclose(labels["advantage"], by_hand)


def test_standardization_pools_all_rows_of_a_task(tmp_path: Path) -> None:
    path = tmp_path / "one_task.hdf5"
    b = episode_b()
    b.task_id = 0
    write_episodes(path, [episode_a(), b])
    summary = label_file(path, critic, CONFIG)
    a_raw, b_raw = _hand_labels()
    pooled = np.concatenate([a_raw, b_raw])
    tilde = (pooled - pooled.mean()) / (pooled.std() + 1e-4)
    got = np.concatenate([read_labels(path, i)[0]["advantage_tilde"] for i in (0, 1)])
    np.testing.assert_allclose(got, tilde)
    assert summary["per_task"][0]["rows"] == 7
    assert summary["per_task"][0]["mu"] == pytest.approx(pooled.mean())


def test_every_window_with_stride_one(rollouts: Path) -> None:
    summary = label_file(rollouts, critic, CONFIG, stride=1)
    assert summary["main_rows"] == 5 + 3  # t = 0..4 for T = 6, t = 0..2 for T = 4
    np.testing.assert_array_equal(read_labels(rollouts, 0)[0]["chunk_start"], [0, 1, 2, 3, 4])


def test_bad_arguments_and_files(rollouts: Path, tmp_path: Path) -> None:
    for kwargs, message in (
        ({"batch_size": 0}, "batch_size"),
        ({"task_count": 0}, "task_count"),
        ({"stride": 3}, r"stride: expected an int in \[1, 2\]"),
        ({"config": {"K": 2}}, "config"),
    ):
        with pytest.raises(InputError, match=message) as caught:
            label_file(rollouts, critic, **{"config": CONFIG, **kwargs})
        assert not isinstance(caught.value, DatasetError)
    with pytest.raises(InputError, match="critic: expected 7 values"):
        label_file(rollouts, lambda obs: np.zeros(3), CONFIG)
    with pytest.raises(DatasetError, match=r"episode 1 \(demo_1\): task_id 1 outside \[0, task_count = 1\)"):
        label_file(rollouts, critic, CONFIG, task_count=1)
    with pytest.raises(DatasetError, match="no such rollouts file"):
        label_file(tmp_path / "missing.h5", critic, CONFIG)
    assert read_labels(rollouts, 0) is None  # nothing was written


def test_causal_mode_labels_each_candidate_by_its_own_outcome(tmp_path: Path) -> None:
    from safefilter.data.episode import BranchOutcomes
    from safefilter.data.labels import LabelConfig

    b = episode_b()
    # Two continuations per candidate: candidate 0 succeeds in both (returns 0.5, 0.3), candidate 1 fails in one.
    b.candidates[0].outcomes = BranchOutcomes(
        failed=np.array([[False, False], [True, False]]),
        t_fail=np.array([[-1, -1], [2, -1]]),
        success=np.array([[True, True], [False, False]]),
        returns=np.array([[0.5, 0.3], [0.0, 0.0]]),
        precheck=np.array([True, False]),
    )
    path = tmp_path / "scored.hdf5"
    write_episodes(path, [episode_a(), b])
    config = LabelConfig(K=2, mode="causal")
    summary = label_file(path, None, config)  # no critic enters
    # G = [0.4, 0.0], A = G - mean(G) = [0.2, -0.2], F = [0, 0.5]; Ā = A - F = [0.2, -0.7]
    labels, stored = read_labels(path, 1)
    assert stored.mode == "causal"
    np.testing.assert_allclose(labels["advantage"], [0.2, -0.7])
    np.testing.assert_array_equal(labels["candidate_index"], [0, 1])
    np.testing.assert_array_equal(labels["chunk_start"], [2, 2])
    np.testing.assert_array_equal(labels["binary"], [1, 0])  # Ã = [1, -1]
    assert summary["main_rows"] == 0 and summary["rows"] == 2
    assert len(read_labels(path, 0)[0]["binary"]) == 0  # episode_a drew no groups: nothing to label causally
    # The failure pass label: y = 1[F < 0.5], soft = 1 - F; Ã (the regression target) is unchanged.
    label_file(path, None, LabelConfig(K=2, mode="causal", pass_label="failure"))
    failure_labels, stored = read_labels(path, 1)
    assert stored.pass_label == "failure"
    np.testing.assert_array_equal(failure_labels["binary"], [1, 0])
    np.testing.assert_allclose(failure_labels["soft"], [1.0, 0.5])
    np.testing.assert_allclose(failure_labels["advantage_tilde"], labels["advantage_tilde"])
    unscored = tmp_path / "unscored.hdf5"
    write_episodes(unscored, [episode_b()])
    with pytest.raises(DatasetError, match="--outcomes"):
        label_file(unscored, None, config)


def test_label_cli_checks_task_ids_against_the_files_suite(tmp_path: Path) -> None:
    import dataclasses

    from safefilter.cli.label import _task_count

    pybullet = [dataclasses.replace(episode_a(), task="push"), dataclasses.replace(episode_b(), task="reach")]
    write_episodes(tmp_path / "pybullet.h5", pybullet)
    assert _task_count(tmp_path / "pybullet.h5") == 4  # the PyBullet suite's 4 families
    libero = [
        dataclasses.replace(episode_a(), task="libero_spatial_9", task_id=9),
        dataclasses.replace(episode_b(), task="libero_spatial_0", task_id=0),
    ]
    write_episodes(tmp_path / "libero.h5", libero)
    assert _task_count(tmp_path / "libero.h5") == 10
    # Tasks of neither suite (episode_b's "open") or of both: no range to check the ids against.
    mixed = [dataclasses.replace(episode_a(), task="libero_spatial_9", task_id=9), episode_b()]
    write_episodes(tmp_path / "mixed.h5", mixed)
    assert _task_count(tmp_path / "mixed.h5") is None
