"""ContextBatch and StateSpec: state vectors from run-time states and from rollout observations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safefilter.core import InputError, State
from safefilter.learned import ContextBatch, StateSpec

torch.set_num_threads(1)

OBS = {
    "joint_pos": np.arange(12.0).reshape(4, 3),  # T + 1 = 4 rows of 3 joints
    "ee_pose": 100 + np.arange(8.0).reshape(4, 2),
    "goal": np.full((4, 1), -1.0),
}


def test_vector_from_obs_rows_and_arrays() -> None:
    spec = StateSpec(("joint_pos", "ee_pose", "goal"))
    np.testing.assert_array_equal(spec.vector_from_obs(OBS, 2), [6, 7, 8, 104, 105, -1])
    rows = spec.vector_from_obs(OBS, np.array([0, 3]))
    assert rows.shape == (2, 6) and rows.dtype == np.float32
    np.testing.assert_array_equal(rows[1], [9, 10, 11, 106, 107, -1])
    assert spec.sizes_from_obs(OBS) == (3, 2, 1)
    with pytest.raises(InputError, match="obs\\['object_poses'\\]"):
        StateSpec(("joint_pos", "object_poses")).vector_from_obs(OBS, 0)
    with pytest.raises(InputError, match="out of range"):
        spec.vector_from_obs(OBS, 4)
    with pytest.raises(InputError, match="integer"):
        spec.vector_from_obs(OBS, 1.5)  # type: ignore[arg-type]


def test_vector_from_state_maps_q_and_dq() -> None:
    state = State(q=[1.0, 2.0], dq=[0.5, 0.25], obs={"goal": [3.0, 4.0, 5.0], "joint_vel": [9.0, 9.0]})
    spec = StateSpec(("joint_pos", "joint_vel", "goal"))
    # joint_pos is State.q; joint_vel is obs["joint_vel"] when given (the quantity rollout files record), else dq.
    np.testing.assert_array_equal(spec.vector_from_state(state), [1, 2, 9, 9, 3, 4, 5])
    only_dq = State(q=[1.0, 2.0], dq=[0.5, 0.25], obs={"goal": [3.0, 4.0, 5.0]})
    np.testing.assert_array_equal(spec.vector_from_state(only_dq), [1, 2, 0.5, 0.25, 3, 4, 5])
    assert spec.sizes_from_state(state) == (2, 2, 3)
    no_dq = State(q=[1.0, 2.0], obs={"joint_vel": [9.0, 8.0]})
    np.testing.assert_array_equal(StateSpec(("joint_vel",)).vector_from_state(no_dq), [9, 8])
    with pytest.raises(InputError, match="state.obs\\['ee_pose'\\]"):
        StateSpec().vector_from_state(state)
    assert StateSpec(()).vector_from_state(state).shape == (0,)


def test_state_spec_validation() -> None:
    with pytest.raises(InputError, match="duplicate"):
        StateSpec(("goal", "goal"))
    with pytest.raises(InputError, match="StateSpec.keys"):
        StateSpec("goal")  # type: ignore[arg-type]


def test_context_batch_len_to_and_validate() -> None:
    batch = ContextBatch(["a", "b"], torch.zeros(2, 3), torch.zeros(2, 5, 7), masks={"text": torch.ones(2, 4)})
    assert len(batch) == 2
    moved = batch.to("cpu")
    assert moved.instructions is batch.instructions and moved.masks is not None and moved.masks["text"].shape == (2, 4)
    batch.validate(chunk_len=5, action_dim=7, state_dim=3)
    with pytest.raises(InputError, match="batch.states"):
        ContextBatch(["a"], torch.zeros(2, 3), torch.zeros(1, 5, 7)).validate()
    with pytest.raises(InputError, match="batch.chunks"):
        ContextBatch(["a"], torch.zeros(1, 3), torch.zeros(5, 7)).validate()
