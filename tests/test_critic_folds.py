"""Out-of-fold critics: folds by episode and task, every episode labelled by a critic that never trained on it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from _critic_data import N_TASKS, episodes, one_torch_thread  # noqa: E402
from _rollouts_data import CONFIG, toy_rollouts  # noqa: E402

import safefilter.data.critic.train as train_module  # noqa: E402
from safefilter.core import CheckpointError, DatasetError, InputError  # noqa: E402
from safefilter.data.critic.folds import FOLDS_FILE, FoldedCritic, episode_folds, train_folded_critic  # noqa: E402
from safefilter.data.critic.network import CriticConfig  # noqa: E402
from safefilter.data.label_file import label_file  # noqa: E402
from safefilter.data.rollouts.read import read_labels  # noqa: E402

_one_thread = pytest.fixture(autouse=True, scope="module")(one_torch_thread)


def test_folds_are_stratified_balanced_and_seeded() -> None:
    ids = np.repeat([0, 1, 2], [10, 7, 3])
    folds = episode_folds(ids, 5, seed=3)
    assert folds.shape == (20,) and set(folds) == set(range(5))
    assert np.bincount(folds).tolist() == [4, 4, 4, 4, 4]
    for task in (0, 1):  # every task spread over the folds: at most one more episode in any fold
        counts = np.bincount(folds[ids == task], minlength=5)
        assert counts.max() - counts.min() <= 1
    np.testing.assert_array_equal(folds, episode_folds(ids, 5, seed=3))
    assert not np.array_equal(folds, episode_folds(ids, 5, seed=4))
    with pytest.raises(InputError, match="folds"):
        episode_folds(ids[:3], 5)
    with pytest.raises(InputError, match="folds"):
        episode_folds(ids, 1)


def test_each_critic_trains_without_its_fold(monkeypatch: pytest.MonkeyPatch) -> None:
    eps = episodes(n=12)
    seen: list[set[int]] = []
    real = train_module.train_critic

    def recording(train, **kwargs):
        seen.append({ep.seed for ep in train})
        return real(train, **kwargs)

    monkeypatch.setattr(train_module, "train_critic", recording)
    folded = train_folded_critic(eps, N_TASKS, CriticConfig(rounds=1, epochs=1), folds=3, progress=False)
    assert len(folded.critics) == 3 and len(seen) == 3
    for index, ep in enumerate(eps):
        fold = folded.fold_of_episode[index]
        assert ep.seed not in seen[fold]  # the critic that labels it never saw it
        assert all(ep.seed in seen[other] for other in range(3) if other != fold)
        assert folded.for_episode(index) is folded.critics[fold]


def test_label_file_uses_each_episodes_own_fold(tmp_path: Path) -> None:
    path = toy_rollouts(tmp_path)
    expected = label_file(path, lambda obs: obs["joint_pos"].sum(axis=1), CONFIG)
    a_expected = [read_labels(path, i)[0]["advantage"] for i in range(2)]

    def zero(obs):
        return np.zeros(len(obs["joint_pos"]))

    # Episode 0 gets the file's critic, episode 1 a zero critic: only episode 1's labels change.
    folded = FoldedCritic([lambda obs: obs["joint_pos"].sum(axis=1), zero], np.array([0, 1]))
    summary = label_file(path, folded, CONFIG)
    assert summary["rows"] == expected["rows"]
    np.testing.assert_allclose(read_labels(path, 0)[0]["advantage"], a_expected[0])
    assert not np.allclose(read_labels(path, 1)[0]["advantage"], a_expected[1])
    # A fold table for another file:
    with pytest.raises(DatasetError, match="2 episodes, but the folded critic was trained for 3"):
        label_file(path, FoldedCritic([zero, zero], np.array([0, 1, 0])), CONFIG)


def test_save_load_round_trip_and_tampering(tmp_path: Path) -> None:
    eps = episodes(n=6)
    folded = train_folded_critic(eps, N_TASKS, CriticConfig(rounds=1, epochs=1), folds=2, progress=False)
    folded.save(tmp_path / "critic")
    loaded = FoldedCritic.load(tmp_path / "critic")
    np.testing.assert_array_equal(loaded.fold_of_episode, folded.fold_of_episode)
    batch = {key: value[:4] for key, value in eps[0].obs.items()}
    for a, b in zip(folded.critics, loaded.critics):
        np.testing.assert_allclose(a(batch, task_id=0), b(batch, task_id=0))
    table = tmp_path / "critic" / FOLDS_FILE
    document = json.loads(table.read_text())
    for bad in ({**document, "format": "other"}, {**document, "fold_of_episode": [0, "1"]}, {**document, "folds": 9}):
        table.write_text(json.dumps(bad))
        with pytest.raises(CheckpointError):
            FoldedCritic.load(tmp_path / "critic")
    table.write_text("{")
    with pytest.raises(CheckpointError, match="not a folded critic"):
        FoldedCritic.load(tmp_path / "critic")
