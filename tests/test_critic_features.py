"""The critic's state features: width, object padding and truncation, the velocity switch, errors."""

from __future__ import annotations

import numpy as np
import pytest
from _critic_data import N_JOINTS, N_TASKS, episodes, obs

from safefilter.core import InputError
from safefilter.data.critic.features import feature_dim, state_features


def test_state_features_shape_padding_and_errors() -> None:
    rng = np.random.default_rng(1)
    d = feature_dim(N_JOINTS, N_TASKS)
    assert d == 2 * 7 + 7 + 28 + 3 + 3 == 55
    for n_obj in (0, 2, 4, 6):
        batch = obs(rng, 5, n_obj, np.zeros(3))
        f = state_features(batch, 1, N_TASKS)
        assert f.shape == (5, d) and f.dtype == np.float32
        flat = batch["object_poses"].reshape(5, -1)[:, :28]
        np.testing.assert_allclose(f[:, 21 : 21 + flat.shape[1]], flat, rtol=1e-6)
        assert np.all(f[:, 21 + flat.shape[1] : 49] == 0.0)
        np.testing.assert_array_equal(f[:, -3:], np.tile([0.0, 1.0, 0.0], (5, 1)))
    batch = obs(rng, 5, 2, np.zeros(3))
    del batch["agentview_rgb"]  # images are not needed
    state_features(batch, np.array([0, 1, 2, 0, 1]), N_TASKS)
    for key, bad in (("goal", np.zeros((5, 2))), ("ee_pose", np.zeros((4, 7))), ("object_poses", np.zeros((5, 9)))):
        with pytest.raises(InputError, match=key):
            state_features({**batch, key: bad}, 0, N_TASKS)
    with pytest.raises(InputError, match="joint_vel"):
        state_features({k: v for k, v in batch.items() if k != "joint_vel"}, 0, N_TASKS)
    with pytest.raises(InputError, match="task_id"):
        state_features(batch, 3, N_TASKS)
    with pytest.raises(InputError, match="n_tasks"):
        state_features(batch, 0, 0)
    with pytest.raises(InputError, match="max_objects"):
        state_features(batch, 0, N_TASKS, max_objects=-1)


def test_without_joint_velocities_only_that_block_is_zero() -> None:
    batch = episodes(6)[0].obs
    full = state_features(batch, 0, 4)
    quiet = state_features(batch, 0, 4, joint_velocity=False)
    joints = batch["joint_pos"].shape[1]
    assert full.shape == quiet.shape
    np.testing.assert_array_equal(quiet[:, joints : 2 * joints], 0.0)
    np.testing.assert_array_equal(
        np.delete(quiet, np.s_[joints : 2 * joints], axis=1), np.delete(full, np.s_[joints : 2 * joints], axis=1)
    )
