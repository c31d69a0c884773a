"""The bundled world model: transitions, training, files and the WorldModel shape (data: tests/_dynamics_data.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _checkpoint_edit import rewrite
from _dynamics_data import CONSTANT_ACTION, K, episode, step

from safefilter.core import CheckpointError, InputError, State
from safefilter.data.rollouts.write import write_episodes
from safefilter.eval.rollout_error import rollout_error
from safefilter.learned.dynamics.data import load_transitions
from safefilter.learned.dynamics.model import (
    FORMAT,
    LearnedDynamics,
)
from safefilter.learned.dynamics.train import train_dynamics
from safefilter.scheduler.world_model import StaticWorldModel, WorldModel

torch.set_num_threads(1)
CONFIG_FILE, WEIGHTS_FILE = FORMAT.config_file, FORMAT.weights_file


@pytest.fixture(scope="module")
def random_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("dyn") / "random.h5"
    write_episodes(path, [episode(rng, 30, constant=False, groups=[5, 15]) for _ in range(8)])
    return path


@pytest.fixture(scope="module")
def trained(random_file: Path) -> LearnedDynamics:
    return train_dynamics(
        random_file, None, epochs=60, seed=3, hidden=64, layers=2, batch_size=32, lr=3e-3, progress=False
    )


def state_at(path: Path, t: int = 0) -> State:
    import h5py

    with h5py.File(path, "r") as f:
        obs = {key: f[f"data/demo_0/obs/{key}"][t] for key in ("joint_pos", "ee_pose", "object_poses", "goal")}
    image = np.full((8, 8, 3), 7, dtype=np.uint8)
    return State(q=obs.pop("joint_pos"), image=image, instruction="push the block", t=t, obs=obs)


# ---------------------------------------------------------------------------------------------------------- data


def test_transitions_take_every_window_and_only_full_branches(random_file: Path) -> None:
    data = load_transitions(random_file, K=K, episodes=[0])
    # T = 30: 26 windows; per group 4 branches: 0 executed (a duplicate), 1 failed, 2 stopped early, 3 kept.
    assert len(data) == 26 + 2
    assert data.counterfactual.sum() == 2
    assert set(data.episode.tolist()) == {0}
    # The executed windows: x_{t+K} is x_t after a_t..a_{t+K-1}.
    x = {key: getattr(data, key)[3] for key in ("joint_pos", "ee_pose", "object_poses", "goal")}
    for action in data.chunks[3]:
        x = step(x, action)
    np.testing.assert_allclose(data.next_ee_pose[3], x["ee_pose"], atol=1e-12)
    np.testing.assert_allclose(data.next_object_poses[3], x["object_poses"], atol=1e-12)
    # A branch row starts at its group's state and ends at its end_obs.
    branch = np.flatnonzero(data.counterfactual)[0]
    np.testing.assert_array_equal(data.joint_pos[branch], data.joint_pos[5])
    assert not np.array_equal(data.chunks[branch], data.chunks[5])


# ---------------------------------------------------------------------------------------------------------- model


def test_training_reduces_the_error_and_splits_by_episode(random_file: Path, trained: LearnedDynamics) -> None:
    untrained = train_dynamics(random_file, None, epochs=0, seed=3, hidden=64, layers=2, progress=False)
    before = rollout_error(untrained, random_file, horizon_chunks=1)
    after = rollout_error(trained, random_file, horizon_chunks=1)
    for metric in ("ee_position_m", "joint_rad", "object_position_m"):
        assert after.mean(metric)[0] < 0.3 * before.mean(metric)[0], metric
    history = trained.meta["history"]
    assert len(history["val_loss"]) == 60 and history["val_loss"][-1] < 0.5 * history["val_loss"][0]
    val = set(trained.meta["val_episodes"])
    assert len(val) == 1 and trained.meta["train_episodes"] == 7  # 10 % of 8 episodes, at least one
    assert trained.meta["windows_val"] == 26 + 2 * 1


def test_training_is_seeded(random_file: Path) -> None:
    kwargs = {"epochs": 2, "hidden": 16, "layers": 1, "batch_size": 16, "progress": False}
    a = train_dynamics(random_file, None, seed=5, **kwargs)
    b = train_dynamics(random_file, None, seed=5, **kwargs)
    c = train_dynamics(random_file, None, seed=6, **kwargs)
    state, chunk = state_at(random_file), np.tile(CONSTANT_ACTION, (K, 1))
    np.testing.assert_array_equal(a.predict(state, chunk).q, b.predict(state, chunk).q)
    assert not np.array_equal(a.predict(state, chunk).q, c.predict(state, chunk).q)


def test_predict_returns_a_valid_state(random_file: Path, trained: LearnedDynamics) -> None:
    assert isinstance(trained, WorldModel) and isinstance(StaticWorldModel(K), WorldModel)
    state = state_at(random_file, t=5)
    chunk = np.tile(CONSTANT_ACTION, (K, 1))
    for _ in range(10):  # a chained rollout stays valid
        nxt = trained.predict(state, chunk)
        assert isinstance(nxt, State)
        assert nxt.q.shape == (9,) and nxt.dq is None
        assert nxt.t == state.t + K
        assert nxt.instruction == "push the block"
        np.testing.assert_array_equal(nxt.image, state.image)
        assert set(nxt.obs) == {"ee_pose", "object_poses", "goal"}
        np.testing.assert_array_equal(nxt.obs["goal"], state.obs["goal"])
        assert abs(np.linalg.norm(nxt.obs["ee_pose"][3:]) - 1.0) < 1e-12
        # Continuous sign: the quaternion stays on the input's side of the sphere.
        assert np.dot(nxt.obs["ee_pose"][3:], state.obs["ee_pose"][3:]) > 0
        slots = nxt.obs["object_poses"].reshape(4, 7)
        np.testing.assert_allclose(np.linalg.norm(slots[:2, 3:], axis=1), 1.0, atol=1e-12)
        np.testing.assert_array_equal(slots[2:], 0.0)  # padding stays padding
        assert np.all(np.isfinite(nxt.q))
        state = nxt
    # The learned model follows the synthetic system over a chunk like the training ones: within 20 % of the motion.
    chunk = np.zeros((K, 7))
    chunk[:, :3] = np.random.default_rng(9).uniform(-0.01, 0.01, (K, 3))
    start = state_at(random_file, t=5)
    x = {"joint_pos": start.q, **start.obs}
    for action in chunk:
        x = step(x, action)
    one = trained.predict(start, chunk)
    moved = np.linalg.norm(x["ee_pose"][:3] - start.obs["ee_pose"][:3])
    assert np.linalg.norm(one.obs["ee_pose"][:3] - x["ee_pose"][:3]) < 0.2 * moved


def test_predict_rejects_malformed_inputs(random_file: Path, trained: LearnedDynamics) -> None:
    state = state_at(random_file)
    good = np.tile(CONSTANT_ACTION, (K, 1))
    for bad in (good[:4], good[:, :6], good.ravel(), np.full((K, 7), np.nan), "chunk", None):
        with pytest.raises(InputError, match="chunk"):
            trained.predict(state, bad)
    with pytest.raises(InputError, match="object_poses"):
        trained.predict(State(q=state.q, obs={"ee_pose": state.obs["ee_pose"], "goal": state.obs["goal"]}), good)
    with pytest.raises(InputError, match=r"state\.q"):
        trained.predict(State(q=state.q[:7], obs=state.obs), good)
    with pytest.raises(InputError, match="ee_pose"):
        trained.predict(
            State(q=state.q, obs={**state.obs, "ee_pose": np.r_[state.obs["ee_pose"][:3], 0, 0, 0, 0]}), good
        )
    with pytest.raises(InputError, match="state"):
        trained.predict({"q": state.q}, good)  # type: ignore[arg-type]


def test_save_load_round_trip(tmp_path: Path, random_file: Path, trained: LearnedDynamics) -> None:
    folder = trained.save(tmp_path / "model")
    assert sorted(p.name for p in folder.iterdir()) == sorted([CONFIG_FILE, WEIGHTS_FILE])  # no temporary left
    document = json.loads((folder / CONFIG_FILE).read_text())
    assert document["format"] == "safefilter-dynamics" and document["config"]["hidden"] == 64
    loaded = LearnedDynamics.load(folder)
    state, chunk = state_at(random_file, t=10), np.tile(CONSTANT_ACTION, (K, 1))
    a, b = trained.predict(state, chunk), loaded.predict(state, chunk)
    np.testing.assert_array_equal(a.q, b.q)
    for key in a.obs:
        np.testing.assert_array_equal(a.obs[key], b.obs[key])
    assert loaded.meta["val_episodes"] == trained.meta["val_episodes"]
    # Foreign or mismatched files are refused.
    rewrite(folder / CONFIG_FILE, {**document, "config": {**document["config"], "hidden": 65}})
    with pytest.raises(InputError, match="weights do not fit"):
        LearnedDynamics.load(folder)
    rewrite(folder / CONFIG_FILE, {**document, "format": "other"})
    with pytest.raises(InputError, match="format"):
        LearnedDynamics.load(folder)
    rewrite(folder / CONFIG_FILE, document)
    (folder / WEIGHTS_FILE).write_bytes((folder / WEIGHTS_FILE).read_bytes()[:-1])  # one byte short
    with pytest.raises(CheckpointError, match="SHA-256"):
        LearnedDynamics.load(folder)
    (folder / WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointError, match="not found"):
        LearnedDynamics.load(folder)


def test_the_dynamics_command_trains_saves_and_measures(tmp_path: Path, random_file: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    from safefilter.cli import main

    out = tmp_path / "model"
    common = ["--data", str(random_file), "--horizon", "2"]
    assert main(["dynamics", "train", *common, "--out", str(out), "--epochs", "2", "--hidden", "32"]) == 0
    printed = capsys.readouterr().out
    assert "best epoch" in printed and "static reference (nothing moves):" in printed
    report = json.loads((out / "rollout_error.json").read_text())
    assert report["episodes"] == "val" and report["learned"]["horizon_chunks"] == 2
    assert LearnedDynamics.load(out).config.hidden == 32
    assert main(["dynamics", "evaluate", "--model", str(out), *common, "--all-episodes"]) == 0
    report = json.loads((out / "rollout_error.json").read_text())
    assert report["episodes"] == "all" and report["learned"]["windows"] == report["static"]["windows"] > 0
