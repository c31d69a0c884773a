"""The trained critic: task ids, its checkpoint folder (round trip, refusals, old files), the shipped critic."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from _checkpoint_edit import rewrite  # noqa: E402
from _critic_data import N_JOINTS, N_TASKS, T, episodes, one_torch_thread  # noqa: E402

from safefilter.core import CheckpointError, InputError  # noqa: E402
from safefilter.data.critic.features import feature_dim  # noqa: E402
from safefilter.data.critic.model import CRITIC_FORMAT, Critic  # noqa: E402
from safefilter.data.critic.network import CriticConfig  # noqa: E402
from safefilter.data.critic.train import train_critic  # noqa: E402
from safefilter.io import document_sha256  # noqa: E402

_one_thread = pytest.fixture(autouse=True, scope="module")(one_torch_thread)


@pytest.fixture(scope="module")
def trained() -> Critic:
    return train_critic(episodes(8), N_TASKS, CriticConfig(rounds=2, epochs=2), progress=False)


def test_task_id_from_batch_or_default() -> None:
    eps = [e for e in episodes(6) if e.task_id == 0]
    critic = train_critic(eps, N_TASKS, CriticConfig(rounds=1, epochs=1), progress=False)
    assert critic.default_task_id == 0
    obs = eps[0].obs
    np.testing.assert_array_equal(critic(obs), critic(obs, 0))
    np.testing.assert_array_equal(critic({**obs, "task_id": np.full(T + 1, 2)}), critic(obs, 2))
    mixed = train_critic(episodes(6), N_TASKS, CriticConfig(rounds=1, epochs=1), progress=False)
    assert mixed.default_task_id is None
    with pytest.raises(InputError, match="task_id"):
        mixed(obs)
    with pytest.raises(InputError, match="default_task_id"):
        Critic(mixed.network, N_TASKS, N_JOINTS, mixed.config, default_task_id=N_TASKS)


def test_save_load_round_trip_and_format_refusal(tmp_path: Path, trained: Critic) -> None:
    eps = episodes(8)
    critic = trained
    out = critic.save(tmp_path / "critic")
    assert sorted(p.name for p in out.iterdir()) == ["critic.json", "critic.safetensors"]
    loaded = Critic.load(out)
    batch = {**eps[3].obs, "task_id": np.full(T + 1, eps[3].task_id)}
    np.testing.assert_array_equal(loaded(batch), critic(batch))
    assert loaded(batch).dtype == np.float64 and loaded(batch).shape == (T + 1,)
    meta = json.loads((out / "critic.json").read_text())
    assert meta["feature_dim"] == feature_dim(N_JOINTS, N_TASKS) and meta["gamma"] == 0.99
    assert (meta["format"], meta["format_version"]) == ("safefilter-critic", 2)
    assert meta["weights"]["file"] == "critic.safetensors" and len(meta["weights"]["sha256"]) == 64
    torch.testing.assert_close(loaded.network.feat_std, critic.network.feat_std, rtol=0, atol=0)

    meta["format_version"] = 999
    rewrite(out / "critic.json", meta)
    with pytest.raises(CheckpointError, match="format_version"):
        Critic.load(out)
    with pytest.raises(InputError):
        Critic.load(tmp_path / "missing")


def _saved(tmp_path: Path, critic: Critic) -> tuple[Path, dict]:
    out = critic.save(tmp_path / "critic")
    return out, json.loads((out / CRITIC_FORMAT.config_file).read_text())


def test_tampered_or_inconsistent_checkpoints_are_refused(tmp_path: Path, trained: Critic) -> None:
    out, document = _saved(tmp_path, trained)
    weights = out / "critic.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\0")
    with pytest.raises(CheckpointError, match="SHA-256"):
        Critic.load(out)
    out, document = _saved(tmp_path, trained)
    for field, value, message in (
        ("n_joints", N_JOINTS + 1, "feature_dim/hidden disagree"),
        ("config", {**document["config"], "batch_size": 0}, "CriticConfig.batch_size"),
        ("n_tasks", "many", "malformed critic config"),
    ):
        rewrite(out / "critic.json", {**document, field: value})
        with pytest.raises(CheckpointError, match=message) as caught:
            Critic.load(out)
        assert "critic.json" in str(caught.value)
    old = {k: v for k, v in document.items() if k not in ("format_version", "weights")}
    rewrite(out / "critic.json", {**old, "format": "safefilter.data.critic", "schema_version": 1})
    with pytest.raises(CheckpointError, match="format: expected 'safefilter-critic'"):
        Critic.load(out)


def test_critic_without_joint_velocities_ignores_them(tmp_path: Path) -> None:
    obs = episodes(6)[0].obs
    critic = train_critic(episodes(6), n_tasks=4, config=CriticConfig(rounds=1, epochs=1, joint_velocity=False))
    critic.save(tmp_path / "critic")
    loaded = Critic.load(tmp_path / "critic")
    assert loaded.config.joint_velocity is False
    moved = {key: np.array(value[:3], copy=True) for key, value in obs.items()}
    moved["joint_vel"] = moved["joint_vel"] + 1.0  # the critic must not see velocities
    np.testing.assert_allclose(loaded(moved, task_id=0), loaded({k: v[:3] for k, v in obs.items()}, task_id=0))


def test_critics_saved_before_the_velocity_option_load_with_velocities(tmp_path: Path) -> None:
    critic = train_critic(episodes(4), n_tasks=4, config=CriticConfig(rounds=1, epochs=1, joint_velocity=True))
    critic.save(tmp_path / "old")
    document = json.loads((tmp_path / "old" / "critic.json").read_text())
    del document["config"]["joint_velocity"]  # the v1 critic's file has no such field
    rewrite(tmp_path / "old" / "critic.json", document)
    assert Critic.load(tmp_path / "old").config.joint_velocity is True


def test_the_shipped_critic_is_the_default_architecture(tmp_path: Path) -> None:
    from safefilter.paths import DEFAULT_CRITIC

    shipped = Critic.load(DEFAULT_CRITIC)
    defaults = CriticConfig()
    assert (shipped.config.hidden, shipped.config.activation) == (defaults.hidden, defaults.activation)
    assert shipped.config.joint_velocity is False
    from safefilter.data.sim import TaskEnv

    env = TaskEnv("reach", render_images=False)
    obs, _ = env.reset(seed=0)
    env.close()
    values = shipped({key: value[None] for key, value in obs.items()}, task_id=env.task_id)
    assert values.shape == (1,) and np.all(np.isfinite(values))
    # Saving it again writes the shipped document (only the weights' bytes, and so the weights' hash and the
    # document's hash over it, may differ).
    shipped.save(tmp_path / "again")
    again = json.loads((tmp_path / "again" / "critic.json").read_text())
    document = json.loads((DEFAULT_CRITIC / "critic.json").read_text())
    for sealed in (again, document):
        assert sealed["document_sha256"] == document_sha256(sealed)
    unhashed = {"weights": None, "document_sha256": None}
    assert {**again, **unhashed} == {**document, **unhashed}
