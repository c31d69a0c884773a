"""Training the critic: the loss falls, successes rank above failures, equal seeds give equal weights."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from _critic_data import N_JOINTS, N_TASKS, episodes, mc_returns, one_torch_thread  # noqa: E402

from safefilter.core import InputError  # noqa: E402
from safefilter.data.critic.features import feature_dim  # noqa: E402
from safefilter.data.critic.model import Critic  # noqa: E402
from safefilter.data.critic.network import CriticConfig  # noqa: E402
from safefilter.data.critic.train import train_critic  # noqa: E402

_one_thread = pytest.fixture(autouse=True, scope="module")(one_torch_thread)


def test_training_reduces_loss_ranks_success_and_is_reproducible() -> None:
    eps = episodes()
    cfg = CriticConfig()
    critic = train_critic(eps, N_TASKS, cfg, progress=False)
    assert critic.feature_dim == feature_dim(N_JOINTS, N_TASKS)
    assert len(critic.history) == cfg.rounds
    assert critic.history[-1]["loss_last_epoch"] < 0.25 * critic.history[0]["loss_first_epoch"]

    untrained = train_critic(eps, N_TASKS, CriticConfig(rounds=0), progress=False)

    def mse(c: Critic) -> float:
        errs = [c(ep.obs, ep.task_id)[:-1] - mc_returns(ep, cfg.gamma) for ep in eps]
        return float(np.mean(np.concatenate(errs) ** 2))

    assert mse(critic) < 0.2 * mse(untrained)

    v_success = np.mean([critic(ep.obs, ep.task_id).mean() for ep in eps if ep.success])
    v_failed = np.mean([critic(ep.obs, ep.task_id).mean() for ep in eps if not ep.success])
    assert v_success > v_failed + 0.5

    # Held-out episodes: generalises through the goal feature.
    held = episodes(10, seed=99)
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


def test_bad_training_data_is_refused() -> None:
    eps = episodes(2)
    with pytest.raises(InputError, match="episodes: expected at least one"):
        train_critic([], N_TASKS, progress=False)
    with pytest.raises(InputError, match="n_tasks"):
        train_critic(eps, 0, progress=False)
    with pytest.raises(InputError, match=r"episodes\[1\]\.task_id"):
        train_critic(eps, 1, progress=False)
    del eps[0].obs["goal"]
    with pytest.raises(InputError, match=r"episodes\[0\]\.obs\['goal'\]: missing"):
        train_critic(eps, N_TASKS, progress=False)
