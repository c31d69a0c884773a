"""The offline critic: GAE, the clipped value loss, training on synthetic episodes, save/load."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from safefilter.core import InputError  # noqa: E402
from safefilter.data.critic import (  # noqa: E402
    Critic,
    CriticConfig,
    clipped_value_loss,
    feature_dim,
    gae_returns,
    state_features,
    train_critic,
)
from safefilter.data.episode import Episode  # noqa: E402

N_TASKS = 3
N_JOINTS = 7
T = 20


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _obs(rng: np.random.Generator, n: int, n_objects: int, goal: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "agentview_rgb": np.zeros((n, 8, 8, 3), dtype=np.uint8),
        "joint_pos": rng.normal(size=(n, N_JOINTS)),
        "joint_vel": rng.normal(size=(n, N_JOINTS)),
        "ee_pose": rng.normal(size=(n, 7)),
        "object_poses": rng.normal(size=(n, n_objects, 7)),
        "goal": goal + 0.1 * rng.normal(size=(n, 3)),
    }


def _episodes(n: int = 30, seed: int = 0) -> list[Episode]:
    """Half succeed (reward 1 at the last step, goal near +x), half fail (no reward, goal near -x)."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        success = i % 2 == 0
        task_id = i % N_TASKS
        goal = np.array([1.0, 0.0, 0.0]) if success else np.array([-1.0, 0.0, 0.0])
        rewards = np.zeros(T)
        rewards[-1] = 1.0 if success else 0.0
        dones = np.zeros(T)
        dones[-1] = 1.0
        eps.append(
            Episode(
                task=f"task{task_id}",
                task_id=task_id,
                instruction="",
                seed=i,
                obs=_obs(rng, T + 1, 2 + task_id * 2, goal),  # 2, 4, 6 objects: padding and truncation
                actions=np.zeros((T, 7)),
                rewards=rewards,
                dones=dones,
                collisions=np.zeros(T + 1),
                success=success,
                failed=not success,
                t_fail=-1 if success else T - 1,
            )
        )
    return eps


def _mc_returns(ep: Episode, gamma: float) -> np.ndarray:
    g, out = 0.0, np.zeros(ep.length)
    for j in range(ep.length - 1, -1, -1):
        g = ep.rewards[j] + gamma * g
        out[j] = g
    return out


# -- GAE -------------------------------------------------------------------------------------------------------


def test_gae_terminated_by_hand() -> None:
    # gamma 0.9, lambda 0.8, so gamma*lambda = 0.72.
    # d2 = 1 - 0.7 = 0.3;            A2 = 0.3
    # d1 = 0.9*0.7 - 0.6 = 0.03;     A1 = 0.03 + 0.72*0.3 = 0.246
    # d0 = 0.9*0.6 - 0.5 = 0.04;     A0 = 0.04 + 0.72*0.246 = 0.21712
    adv, ret = gae_returns([0.0, 0.0, 1.0], [0.5, 0.6, 0.7, 0.8], [0, 0, 1], 0.9, 0.8, terminated=True)
    np.testing.assert_allclose(adv, [0.21712, 0.246, 0.3], atol=1e-12)
    np.testing.assert_allclose(ret, [0.71712, 0.846, 1.0], atol=1e-12)


def test_gae_truncated_by_hand() -> None:
    # The last step bootstraps V(x_3) = 0.8:
    # d2 = 1 + 0.9*0.8 - 0.7 = 1.02; A2 = 1.02
    # A1 = 0.03 + 0.72*1.02 = 0.7644; A0 = 0.04 + 0.72*0.7644 = 0.590368
    adv, ret = gae_returns([0.0, 0.0, 1.0], [0.5, 0.6, 0.7, 0.8], [0, 0, 1], 0.9, 0.8, terminated=False)
    np.testing.assert_allclose(adv, [0.590368, 0.7644, 1.02], atol=1e-12)
    np.testing.assert_allclose(ret, [1.090368, 1.3644, 1.72], atol=1e-12)


def test_gae_lambda_one_is_monte_carlo_and_shapes_checked() -> None:
    rng = np.random.default_rng(0)
    r, v = rng.normal(size=5), rng.normal(size=6)
    _, ret = gae_returns(r, v, np.r_[np.zeros(4), 1.0], 0.9, 1.0, terminated=True)
    expected = [sum(0.9**k * r[j + k] for k in range(5 - j)) for j in range(5)]
    np.testing.assert_allclose(ret, expected, atol=1e-12)
    with pytest.raises(InputError, match="values"):
        gae_returns(r, v[:5], np.zeros(5), 0.9, 0.9)
    with pytest.raises(InputError, match="dones"):
        gae_returns(r, v, np.zeros(4), 0.9, 0.9)


# -- loss ------------------------------------------------------------------------------------------------------


def test_clipped_value_loss_by_hand() -> None:
    v = torch.tensor([1.0, 0.0, 0.5, 2.0], dtype=torch.float64)
    v_old = torch.tensor([0.5, 0.5, 0.4, 0.0], dtype=torch.float64)
    ret = torch.tensor([1.2, -1.0, 0.0, 0.0], dtype=torch.float64)
    # i0: max(0.2^2, (0.7-1.2)^2) = 0.25     (clipped term larger)
    # i1: max(1^2, (0.3+1)^2) = 1.69          (clipped term larger)
    # i2: max(0.5^2, (0.5-0)^2) = 0.25        (inside the clip range: equal)
    # i3: max(2^2, 0.2^2) = 4                  (unclipped term larger)
    loss = clipped_value_loss(v, v_old, ret, 0.2)
    assert float(loss) == pytest.approx((0.25 + 1.69 + 0.25 + 4.0) / 4, abs=1e-12)
    v.requires_grad_(True)
    clipped_value_loss(v, v_old, ret, 0.2).backward()
    # Gradient flows only where the unclipped term is the max (i2 ties: torch.maximum splits, i3 full).
    assert v.grad is not None and v.grad[0] == 0.0 and v.grad[1] == 0.0 and v.grad[3] == pytest.approx(2 * 2.0 / 4)


# -- features --------------------------------------------------------------------------------------------------


def test_state_features_shape_padding_and_errors() -> None:
    rng = np.random.default_rng(1)
    d = feature_dim(N_JOINTS, N_TASKS)
    assert d == 2 * 7 + 7 + 28 + 3 + 3 == 55
    for n_obj in (0, 2, 4, 6):
        obs = _obs(rng, 5, n_obj, np.zeros(3))
        f = state_features(obs, 1, N_TASKS)
        assert f.shape == (5, d) and f.dtype == np.float32
        flat = obs["object_poses"].reshape(5, -1)[:, :28]
        np.testing.assert_allclose(f[:, 21 : 21 + flat.shape[1]], flat, rtol=1e-6)
        assert np.all(f[:, 21 + flat.shape[1] : 49] == 0.0)
        np.testing.assert_array_equal(f[:, -3:], np.tile([0.0, 1.0, 0.0], (5, 1)))
    obs = _obs(rng, 5, 2, np.zeros(3))
    del obs["agentview_rgb"]  # images are not needed
    state_features(obs, np.array([0, 1, 2, 0, 1]), N_TASKS)
    for key, bad in (("goal", np.zeros((5, 2))), ("ee_pose", np.zeros((4, 7))), ("object_poses", np.zeros((5, 9)))):
        with pytest.raises(InputError, match=key):
            state_features({**obs, key: bad}, 0, N_TASKS)
    with pytest.raises(InputError, match="joint_vel"):
        state_features({k: v for k, v in obs.items() if k != "joint_vel"}, 0, N_TASKS)
    with pytest.raises(InputError, match="task_id"):
        state_features(obs, 3, N_TASKS)


# -- training --------------------------------------------------------------------------------------------------


def test_training_reduces_loss_ranks_success_and_is_reproducible() -> None:
    eps = _episodes()
    cfg = CriticConfig()
    critic = train_critic(eps, N_TASKS, cfg, progress=False)
    assert critic.feature_dim == feature_dim(N_JOINTS, N_TASKS)
    assert len(critic.history) == cfg.rounds
    assert critic.history[-1]["loss_last_epoch"] < 0.25 * critic.history[0]["loss_first_epoch"]

    untrained = train_critic(eps, N_TASKS, CriticConfig(rounds=0), progress=False)

    def mse(c: Critic) -> float:
        errs = [c(ep.obs, ep.task_id)[:-1] - _mc_returns(ep, cfg.gamma) for ep in eps]
        return float(np.mean(np.concatenate(errs) ** 2))

    assert mse(critic) < 0.2 * mse(untrained)

    v_success = np.mean([critic(ep.obs, ep.task_id).mean() for ep in eps if ep.success])
    v_failed = np.mean([critic(ep.obs, ep.task_id).mean() for ep in eps if not ep.success])
    assert v_success > v_failed + 0.5

    # Held-out episodes: generalises through the goal feature.
    held = _episodes(10, seed=99)
    assert np.mean([critic(e.obs, e.task_id).mean() for e in held if e.success]) > np.mean(
        [critic(e.obs, e.task_id).mean() for e in held if not e.success]
    )

    short = CriticConfig(rounds=2, epochs=3)
    a = train_critic(eps, N_TASKS, short, progress=False)
    b = train_critic(eps, N_TASKS, short, progress=False)
    sa, sb = a.network.state_dict(), b.network.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    c = train_critic(eps, N_TASKS, CriticConfig(rounds=2, epochs=3, seed=1), progress=False)
    assert not torch.equal(c.network.state_dict()["mlp.0.weight"], sa["mlp.0.weight"])


def test_task_id_from_batch_or_default() -> None:
    eps = [e for e in _episodes(6) if e.task_id == 0]
    critic = train_critic(eps, N_TASKS, CriticConfig(rounds=1, epochs=1), progress=False)
    assert critic.default_task_id == 0
    obs = eps[0].obs
    np.testing.assert_array_equal(critic(obs), critic(obs, 0))
    np.testing.assert_array_equal(critic({**obs, "task_id": np.full(T + 1, 2)}), critic(obs, 2))
    mixed = train_critic(_episodes(6), N_TASKS, CriticConfig(rounds=1, epochs=1), progress=False)
    assert mixed.default_task_id is None
    with pytest.raises(InputError, match="task_id"):
        mixed(obs)


# -- persistence -----------------------------------------------------------------------------------------------


def test_save_load_round_trip_and_schema_refusal(tmp_path: Path) -> None:
    eps = _episodes(8)
    critic = train_critic(eps, N_TASKS, CriticConfig(rounds=2, epochs=2), progress=False)
    out = critic.save(tmp_path / "critic")
    assert sorted(p.name for p in out.iterdir()) == ["critic.json", "critic.safetensors"]
    loaded = Critic.load(out)
    batch = {**eps[3].obs, "task_id": np.full(T + 1, eps[3].task_id)}
    np.testing.assert_array_equal(loaded(batch), critic(batch))
    assert loaded(batch).dtype == np.float64 and loaded(batch).shape == (T + 1,)
    meta = json.loads((out / "critic.json").read_text())
    assert meta["feature_dim"] == feature_dim(N_JOINTS, N_TASKS) and meta["gamma"] == 0.99
    torch.testing.assert_close(loaded.network.feat_std, critic.network.feat_std, rtol=0, atol=0)

    meta["schema_version"] = 999
    (out / "critic.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="schema_version"):
        Critic.load(out)
    with pytest.raises(InputError):
        Critic.load(tmp_path / "missing")


def test_critic_without_joint_velocities_zeroes_only_that_block(tmp_path: Path) -> None:
    episodes = _episodes(6)
    obs = episodes[0].obs
    full = state_features(obs, 0, 4)
    quiet = state_features(obs, 0, 4, joint_velocity=False)
    joints = obs["joint_pos"].shape[1]
    assert full.shape == quiet.shape
    np.testing.assert_array_equal(quiet[:, joints : 2 * joints], 0.0)
    np.testing.assert_array_equal(
        np.delete(quiet, np.s_[joints : 2 * joints], axis=1), np.delete(full, np.s_[joints : 2 * joints], axis=1)
    )
    critic = train_critic(episodes, n_tasks=4, config=CriticConfig(rounds=1, epochs=1, joint_velocity=False))
    critic.save(tmp_path / "critic")
    loaded = Critic.load(tmp_path / "critic")
    assert loaded.config.joint_velocity is False
    moved = {key: np.array(value[:3], copy=True) for key, value in obs.items()}
    moved["joint_vel"] = moved["joint_vel"] + 1.0  # the critic must not see velocities
    np.testing.assert_allclose(loaded(moved, task_id=0), loaded({k: v[:3] for k, v in obs.items()}, task_id=0))


def test_critics_saved_before_the_velocity_option_load_with_velocities(tmp_path: Path) -> None:
    critic = train_critic(_episodes(4), n_tasks=4, config=CriticConfig(rounds=1, epochs=1, joint_velocity=True))
    critic.save(tmp_path / "old")
    document = json.loads((tmp_path / "old" / "critic.json").read_text())
    del document["config"]["joint_velocity"]  # the v1 critic's file has no such field
    (tmp_path / "old" / "critic.json").write_text(json.dumps(document))
    assert Critic.load(tmp_path / "old").config.joint_velocity is True


def test_the_shipped_critic_is_the_default_architecture() -> None:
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
