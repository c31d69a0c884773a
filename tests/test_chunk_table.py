"""ChunkTable: the labelled chunks of a rollouts file, read through data.rollouts.read, against the file itself."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from _learned_data import tiny_rollouts

from safefilter.core import InputError
from safefilter.learned.batch import StateSpec
from safefilter.learned.chunk_table import ChunkTable


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_rollouts(tmp_path_factory.mktemp("sampler") / "tiny.h5")


def test_chunk_table_matches_the_file(rollouts: Path) -> None:
    table = ChunkTable.from_files(rollouts, progress=False)
    with h5py.File(rollouts, "r") as f:
        rows = sum(f[f"data/demo_{i}/labels/chunk_start"].shape[0] for i in range(12))
        demo = f["data/demo_1"]
        labels = {k: demo["labels"][k][()] for k in ("chunk_start", "candidate_index", "binary")}
        actions, cand = demo["actions"][()], demo["candidates/chunks"][()]
        obs = {k: demo["obs"][k][()] for k in demo["obs"]}
    assert len(table) == rows and table.chunk_len == 5 and table.action_dim == 7 and table.state_dim == 47
    assert table.state_sizes == (9, 7, 28, 3)
    mine = np.flatnonzero(table.episode == 1)
    np.testing.assert_array_equal(table.chunk_start[mine], labels["chunk_start"])
    np.testing.assert_array_equal(table.binary[mine], labels["binary"])
    for j, (t, n) in zip(mine, zip(labels["chunk_start"], labels["candidate_index"])):
        want = actions[t : t + 5] if n < 0 else cand[[5, 10].index(t), n]
        np.testing.assert_allclose(table.chunks[j], want.astype(np.float32))
        np.testing.assert_allclose(table.context_states[table.context[j]], StateSpec().vector_from_obs(obs, int(t)))
        np.testing.assert_array_equal(table.context_images[table.context[j]], obs["agentview_rgb"][t])
    # Candidates and the executed chunk at t = 5 share one context (= group id).
    at5 = mine[table.chunk_start[mine] == 5]
    assert len(at5) == 4 and len(set(table.context[at5].tolist())) == 1
    assert table.tasks == {0: "reach", 1: "push"} and table.episode_success.tolist()[:3] == [False, True, True]
    batch = table.batch(mine[:3])
    assert batch.images.shape == (3, 64, 64, 3) and batch.instructions == ["push the block"] * 3
    no_images = ChunkTable.from_files(rollouts, progress=False, with_images=False, max_episodes=2)
    assert no_images.context_images is None and set(no_images.episode.tolist()) == {0, 1}
    with pytest.raises(InputError, match="obs"):
        ChunkTable.from_files(rollouts, StateSpec(("joint_pos", "wrist_camera")), progress=False)
