"""LeRobotDataset v3.0: real PyBullet rollouts exported and read back, the layout LeRobot's loader needs, refusals
of damaged datasets, and labelling a dataset with the HDF5 pipeline."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from safefilter.cli import main  # noqa: E402
from safefilter.core import DatasetError, InputError  # noqa: E402
from safefilter.data.episode import Episode  # noqa: E402
from safefilter.data.policy import ScriptedPolicy  # noqa: E402
from safefilter.data.rollout import RolloutConfig, rollout_episode  # noqa: E402
from safefilter.data.rollouts.read import iter_episodes  # noqa: E402
from safefilter.data.sim import TaskEnv  # noqa: E402
from safefilter.integrations.lerobot.dataset import DATA_FILE, EPISODES_FILE, export_lerobot, read_lerobot  # noqa: E402


@pytest.fixture(scope="module")
def episodes() -> list[Episode]:
    """Two real episodes of the pick-and-place task, with a camera image of random pixels (PNG must keep them)."""
    env = TaskEnv("pick_place", render_images=False)
    policy = ScriptedPolicy("pick_place")
    config = RolloutConfig(render_images=False, counterfactual=False)
    out = [rollout_episode(env, policy, seed, config) for seed in (0, 1)]
    env.close()
    rng = np.random.default_rng(0)
    for episode in out:
        shape = episode.obs["agentview_rgb"].shape
        episode.obs["agentview_rgb"] = rng.integers(0, 256, size=shape, dtype=np.uint8)
    return out


def _assert_same(a: Episode, b: Episode) -> None:
    assert set(b.obs) == set(a.obs)
    for key in set(a.obs) - {"agentview_rgb"}:
        np.testing.assert_allclose(b.obs[key], a.obs[key], rtol=1e-6, atol=1e-6, err_msg=key)  # float32 storage
    # Lossless PNG; x_T has no frame, and its image repeats the last one's.
    np.testing.assert_array_equal(b.obs["agentview_rgb"][:-1], a.obs["agentview_rgb"][:-1])
    np.testing.assert_array_equal(b.obs["agentview_rgb"][-1], a.obs["agentview_rgb"][-2])
    np.testing.assert_allclose(b.actions, a.actions, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(b.rewards, a.rewards, rtol=1e-6)
    np.testing.assert_array_equal(b.dones, a.dones)
    np.testing.assert_array_equal(b.collisions, a.collisions)
    fields = ("task", "task_id", "instruction", "seed", "success", "failed", "t_fail", "failure")
    assert [getattr(b, f) for f in fields] == [getattr(a, f) for f in fields]


def test_export_and_read_back(episodes: list[Episode], tmp_path: Path) -> None:
    root = export_lerobot(episodes, tmp_path / "ds")
    back = read_lerobot(root)
    assert len(back) == 2
    for a, b in zip(episodes, back):
        _assert_same(a, b)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # nothing left beside it


def test_the_layout_is_what_lerobots_loader_reads(episodes: list[Episode], tmp_path: Path) -> None:
    root = export_lerobot(episodes, tmp_path / "ds", images=False)
    info = json.loads((root / "meta/info.json").read_text())
    T = sum(e.length for e in episodes)
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == T and info["total_episodes"] == 2
    assert info["fps"] == 20 and info["total_tasks"] == 1 and "observation.images.agentview" not in info["features"]
    frames = pq.read_table(root / DATA_FILE)
    assert frames.column_names == list(info["features"])  # exactly the features: LeRobot casts to them
    assert frames.schema.field("observation.state").type == pa.list_(pa.float32(), 9)
    assert frames.column("index").to_pylist() == list(range(T))
    env_names = info["features"]["observation.environment_state"]["names"]
    assert env_names[0] == "ee_pose.0" and env_names[-1] == "goal.2"
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas' index: the task text
    assert tasks.column("task").to_pylist() == [episodes[0].instruction]
    rows = pq.read_table(root / EPISODES_FILE).to_pylist()
    assert [(r["dataset_from_index"], r["dataset_to_index"]) for r in rows] == [
        (0, episodes[0].length),
        (episodes[0].length, T),
    ]
    stats = json.loads((root / "meta/stats.json").read_text())
    actions = np.concatenate([e.actions for e in episodes])
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-5, atol=1e-6)
    assert stats["action"]["count"] == [T] and len(stats["action"]["q99"]) == 7


def test_lerobots_own_loader_reads_the_export(
    episodes: list[Episode], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("lerobot", reason="lerobot (Python >= 3.12; docs/lerobot.md)")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    from lerobot.datasets import LeRobotDataset

    root = export_lerobot(episodes, tmp_path / "ds")
    dataset = LeRobotDataset("local/ds", root=root)
    assert len(dataset) == sum(e.length for e in episodes) and dataset.num_episodes == 2 and dataset.fps == 20
    first = dataset[0]
    np.testing.assert_allclose(first["observation.state"].numpy(), episodes[0].obs["joint_pos"][0], atol=1e-6)
    np.testing.assert_allclose(first["action"].numpy(), episodes[0].actions[0], atol=1e-7)
    assert first["observation.images.agentview"].shape == (3, 64, 64)  # channels first, as LeRobot serves images
    assert first["task"] == episodes[0].instruction


def test_an_existing_folder_is_kept_until_the_new_one_is_complete(episodes: list[Episode], tmp_path: Path) -> None:
    root = export_lerobot(episodes[:1], tmp_path / "ds", images=False)
    with pytest.raises(InputError, match="exists"):
        export_lerobot(episodes, root, images=False)
    broken = Episode(**{**episodes[1].__dict__, "obs": {k: v for k, v in episodes[1].obs.items() if k != "goal"}})
    with pytest.raises(InputError, match=r"episodes\[1\]\.obs: missing goal"):
        export_lerobot([episodes[0], broken], root, images=False, overwrite=True)
    assert len(read_lerobot(root)) == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    export_lerobot(episodes, root, images=False, overwrite=True)
    assert len(read_lerobot(root)) == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def _rewrite_frames(root: Path, name: str, values: list) -> None:
    table = pq.read_table(root / DATA_FILE)
    column = pa.array(values, type=table.schema.field(name).type)
    pq.write_table(table.set_column(table.column_names.index(name), name, column), root / DATA_FILE)


def test_damaged_datasets_are_refused(episodes: list[Episode], tmp_path: Path) -> None:
    root = export_lerobot(episodes, tmp_path / "ds", images=False)
    T = sum(e.length for e in episodes)
    frames = pq.read_table(root / DATA_FILE)

    actions = frames.column("action").to_pylist()
    actions[3][0] = float("nan")
    _rewrite_frames(root, "action", actions)
    with pytest.raises(DatasetError, match="'action' holds NaN"):
        read_lerobot(root)
    pq.write_table(frames, root / DATA_FILE)

    _rewrite_frames(root, "index", [*range(T - 2), T - 1, T - 2])
    with pytest.raises(DatasetError, match="index: expected"):
        read_lerobot(root)
    pq.write_table(frames, root / DATA_FILE)

    frame_index = frames.column("frame_index").to_pylist()
    frame_index[5] = 7
    _rewrite_frames(root, "frame_index", frame_index)
    with pytest.raises(DatasetError, match="frame_index of episode 0"):
        read_lerobot(root)
    pq.write_table(frames, root / DATA_FILE)

    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match="codebase_version: expected v3"):
        read_lerobot(root)
    (root / "meta/info.json").write_text(json.dumps({**info, "total_frames": T + 1}))
    with pytest.raises(DatasetError, match="total_frames"):
        read_lerobot(root)
    (root / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match="info.json"):
        read_lerobot(root)


def test_a_dataset_from_elsewhere_reads_with_neutral_outcomes(episodes: list[Episode], tmp_path: Path) -> None:
    root = export_lerobot(episodes, tmp_path / "ds", images=False)
    table = pq.read_table(root / EPISODES_FILE)  # LeRobot's own datasets have no safefilter/... episode columns
    lerobots = [name for name in table.column_names if not name.startswith("safefilter/")]
    pq.write_table(table.select(lerobots), root / EPISODES_FILE)
    (back,) = read_lerobot(root)[:1]
    assert back.task == episodes[0].instruction and back.task_id == 0 and not back.success and not back.failed
    np.testing.assert_allclose(back.obs["joint_pos"][-1], back.obs["joint_pos"][-2])  # x_T: the last frame's


def test_label_a_lerobot_dataset(episodes: list[Episode], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = export_lerobot(episodes, tmp_path / "ds", images=False)
    argv = ["label", str(root), "--critic-folds", "1", "--critic-rounds", "1", "--critic-epochs", "1"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["labels"]["mode"] == "paper"  # executed trajectories only: no branch outcomes
    labelled = list(iter_episodes(tmp_path / "ds.h5"))
    assert [e.length for e in labelled] == [e.length for e in episodes]
    K = 5
    assert summary["rows"] == summary["main_rows"] == sum(e.length - K + 1 for e in episodes)  # stride 1
    assert main(["label", str(tmp_path / "ds.h5"), "--out", str(tmp_path / "x.h5")]) == 2


def test_export_only_the_successful_episodes(
    episodes: list[Episode], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dataclasses import replace

    from safefilter.data.rollouts.write import write_episodes

    # one demonstration and one failed episode: only the first is a demonstration to train a policy on
    mixed = [
        replace(episodes[0], success=True, failed=False),
        replace(episodes[1], success=False, failed=True, t_fail=3, failure="drop"),
    ]
    write_episodes(tmp_path / "r.h5", mixed)
    assert main(["export-lerobot", str(tmp_path / "r.h5"), str(tmp_path / "demos"), "--successful-only"]) == 0
    assert json.loads(capsys.readouterr().out)["total_episodes"] == 1
    (back,) = read_lerobot(tmp_path / "demos")
    assert back.seed == episodes[0].seed and back.success
