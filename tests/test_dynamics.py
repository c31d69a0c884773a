"""The bundled world model: training, files, the WorldModel shape, open-loop errors and the gate's call count.

The rollout files here come from a synthetic, exactly known system (:func:`step`): the end effector moves by the
action's xyz, turns by its yaw, every arm joint moves by 0.1 · dx, and object slot 0 is pushed along y by 0.5 · dx;
slot 1 is static and slots 2, 3 are padding. With the constant action dx = 0.01 m, dyaw = 0.02 rad the errors of
the "nothing moves" reference after h chunks of K = 5 steps are, by hand: end effector 0.05 h [m], worst object
0.025 h [m], arm joints √7 · 0.005 h [rad].
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from safefilter.core import InputError, State
from safefilter.data.dataset import write_episodes
from safefilter.data.episode import CandidateGroup, Episode
from safefilter.learned.dynamics.model import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    LearnedDynamics,
    StaticWorldModel,
    gated_rollout_error,
    load_transitions,
    rollout_error,
    train_dynamics,
)
from safefilter.scheduler.world_model import WorldModel

torch.set_num_threads(1)
K = 5
CONSTANT_ACTION = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.02, 1.0])


def start_state() -> dict[str, np.ndarray]:
    """x_0: 9 joints, ee pose, 4 object slots (2 real, 2 padding), goal."""
    objects = np.zeros(28)
    objects[0:7] = [0.5, -0.1, 0.02, 0.0, 0.0, 0.0, 1.0]
    objects[7:14] = [0.4, 0.2, 0.02, *Rotation.from_euler("z", 0.3).as_quat()]
    return {
        "joint_pos": np.array([0.0, -0.7, 0.0, -2.3, 0.0, 1.5, 0.8, 0.04, 0.04]),
        "ee_pose": np.array([0.3, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]),  # pointing down: π about x
        "object_poses": objects,
        "goal": np.array([0.5, 0.1, 0.1]),
    }


def step(x: dict[str, np.ndarray], action: np.ndarray) -> dict[str, np.ndarray]:
    """The synthetic system: x_{j+1} from x_j and a_j."""
    out = {key: value.copy() for key, value in x.items()}
    out["ee_pose"][:3] += action[:3]
    turned = Rotation.from_euler("z", action[5]) * Rotation.from_quat(x["ee_pose"][3:])
    out["ee_pose"][3:] = turned.as_quat()
    out["joint_pos"][:7] += 0.1 * action[0]
    out["object_poses"][1] += 0.5 * action[0]
    return out


def episode(rng: np.random.Generator, T: int, constant: bool, groups: list[int] = ()) -> Episode:
    """One synthetic episode; random actions unless ``constant``; candidate groups of N = 4 at steps ``groups``."""
    if constant:
        actions = np.tile(CONSTANT_ACTION, (T, 1))
    else:
        actions = np.zeros((T, 7))
        actions[:, :3] = rng.uniform(-0.01, 0.01, (T, 3))
        actions[:, 5] = rng.uniform(-0.03, 0.03, T)
        actions[:, 6] = rng.choice([-1.0, 1.0], T)
    states = [start_state()]
    states[0]["ee_pose"][:3] += rng.normal(0.0, 0.02, 3)
    for action in actions:
        states.append(step(states[-1], action))
    keys = ("joint_pos", "joint_vel", "ee_pose", "object_poses", "goal")
    obs = {key: np.stack([s[key] if key != "joint_vel" else np.zeros(9) for s in states]) for key in keys}
    candidates = []
    for t in groups:
        chunks = np.stack(
            [actions[t : t + K]] + [rng.uniform(-0.01, 0.01, (K, 7)) * [1, 1, 1, 0, 0, 2, 0] for _ in range(3)]
        )
        ends = []
        for chunk in chunks:
            x = states[t]
            for action in chunk:
                x = step(x, action)
            ends.append(x)
        rewards = np.zeros((4, K))
        rewards[2, 1] = 1.0  # branch 2 succeeded at its second step: it stopped early
        candidates.append(
            CandidateGroup(
                t=t,
                chunks=chunks,
                rewards=rewards,
                collisions=np.zeros((4, K + 1)),
                end_obs={key: np.stack([e[key] if key != "joint_vel" else np.zeros(9) for e in ends]) for key in keys},
                failed=np.array([False, True, False, False]),  # branch 1 failed: it stopped early too
                executed=0,
            )
        )
    return Episode(
        task="toy",
        task_id=0,
        instruction="push the block",
        seed=int(rng.integers(1000)),
        obs=obs,
        actions=actions,
        rewards=np.zeros(T),
        dones=np.r_[np.zeros(T - 1), 1.0],
        collisions=np.zeros(T + 1),
        success=False,
        failed=False,
        candidates=candidates,
    )


@pytest.fixture(scope="module")
def random_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("dyn") / "random.h5"
    write_episodes(path, [episode(rng, 30, constant=False, groups=[5, 15]) for _ in range(8)])
    return path


@pytest.fixture(scope="module")
def constant_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("dyn") / "constant.h5"
    write_episodes(path, [episode(np.random.default_rng(1), 20, constant=True)])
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
    (folder / CONFIG_FILE).write_text(json.dumps({**document, "config": {**document["config"], "hidden": 65}}))
    with pytest.raises(InputError, match="weights do not fit"):
        LearnedDynamics.load(folder)
    (folder / CONFIG_FILE).write_text(json.dumps({**document, "format": "other"}))
    with pytest.raises(InputError, match="format"):
        LearnedDynamics.load(folder)
    (folder / WEIGHTS_FILE).unlink()
    with pytest.raises(InputError, match="expected"):
        LearnedDynamics.load(folder)


# ---------------------------------------------------------------------------------------------------------- errors


def test_rollout_error_of_the_static_model_by_hand(constant_file: Path) -> None:
    report = rollout_error(StaticWorldModel(K), constant_file, horizon_chunks=3)
    # T = 20: 4 chunks; 3-chunk rollouts start at chunks 0 and 1.
    assert report.windows == 2 and report.calls == 6
    h = np.arange(1, 4)
    for metric, per_chunk in (
        ("ee_position_m", 0.05),
        ("object_position_m", 0.025),
        ("joint_rad", math.sqrt(7) * 0.005),
    ):
        np.testing.assert_allclose(report.mean(metric), per_chunk * h, rtol=1e-9, err_msg=metric)
        np.testing.assert_allclose(report.p90(metric), per_chunk * h, rtol=1e-9, err_msg=metric)
        np.testing.assert_array_equal(report.count(metric), [2, 2, 2])
    summary = report.to_dict()
    assert summary["ee_position_m"]["mean"] == pytest.approx([0.05, 0.10, 0.15])
    assert "| 3 | 15 | 150.0 | 150.0 | 75.0 | 75.0 |" in report.table()
    with pytest.raises(InputError, match="horizon_chunks"):
        rollout_error(StaticWorldModel(K), constant_file, horizon_chunks=0)


def test_gate_counts_the_calls_saved(constant_file: Path) -> None:
    admitted = [np.array([True, False, True, True])]
    report = gated_rollout_error(StaticWorldModel(K), constant_file, admitted, horizon_chunks=3)
    # Rollout from chunk 0 imagines chunk 0 and stops at rejected chunk 1; the one from chunk 1 imagines nothing.
    assert report.ungated.calls == 6 and report.gated.calls == 1
    assert report.calls_saved == 5 and report.fraction_saved == pytest.approx(5 / 6)
    assert report.truncated_windows == 2
    np.testing.assert_array_equal(report.gated.count("ee_position_m"), [1, 0, 0])
    assert report.gated.mean("ee_position_m")[0] == pytest.approx(0.05)
    assert math.isnan(report.gated.mean("ee_position_m")[1])
    assert report.to_dict()["gated"]["ee_position_m"]["mean"][1] is None
    every = gated_rollout_error(StaticWorldModel(K), constant_file, {0: np.ones(4, dtype=bool)}, horizon_chunks=3)
    assert every.calls_saved == 0 and every.truncated_windows == 0
    for bad in ([np.ones(3, dtype=bool)], [np.ones(4, dtype=int)], {1: np.ones(4, dtype=bool)}, "yes"):
        with pytest.raises(InputError, match="admitted"):
            gated_rollout_error(StaticWorldModel(K), constant_file, bad, horizon_chunks=3)  # type: ignore[arg-type]
