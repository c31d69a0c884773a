"""The precheck's margins as verifier input: recorded in a real scored rollout, loaded per chunk, trained on, and
handed to the verifier by SafetyFilter from its own kinematic verdicts."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import safefilter as sf
from safefilter.core import DatasetError, InputError
from safefilter.data.label_file import label_file
from safefilter.data.labels import LabelConfig
from safefilter.data.outcomes import OutcomeConfig
from safefilter.data.policy import env_and_policy
from safefilter.data.rollout import RolloutConfig, rollout_episode
from safefilter.data.rollouts.read import candidate_outcomes, demo_groups, open_rollouts
from safefilter.data.rollouts.write import write_episodes
from safefilter.filter import SafetyFilter
from safefilter.kinematic.features import chunk_features
from safefilter.learned.batch import PRECHECK_FEATURES, StateSpec
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.model import VerifierConfig
from safefilter.learned.train import TrainConfig, train
from safefilter.learned.verifier import LearnedVerifier

SPEC = StateSpec(("joint_pos", "goal", PRECHECK_FEATURES))


@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory) -> Path:
    env, policy = env_and_policy("reach", render_images=False)
    config = RolloutConfig(render_images=False, outcomes=OutcomeConfig(horizon=5))
    episodes = [rollout_episode(env, policy, seed, config) for seed in (1, 2)]
    env.close()
    path = tmp_path_factory.mktemp("scored") / "rollouts.h5"
    write_episodes(path, episodes)
    label_file(path, None, LabelConfig(mode="causal"))
    return path


def test_the_spec_puts_the_features_last_and_reads_the_rest_from_the_state() -> None:
    assert SPEC.reads_precheck_features and SPEC.context_keys == ("joint_pos", "goal")
    with pytest.raises(InputError, match="must be the last key"):
        StateSpec((PRECHECK_FEATURES, "joint_pos"))


def test_the_table_appends_each_chunks_recorded_features(scored: Path) -> None:
    table = ChunkTable.from_files(scored, state_spec=SPEC, with_images=False, progress=False)
    assert table.precheck_features is not None and table.precheck_features.shape == (len(table), 5)
    assert table.state_dim == 9 + 3 + 5 and table.state_sizes == (9, 3, 5)
    rows = np.arange(len(table))
    np.testing.assert_array_equal(table.row_states(rows)[:, 12:], table.precheck_features)
    np.testing.assert_array_equal(table.batch(rows[:4], with_images=False).states.numpy(), table.row_states(rows[:4]))
    with open_rollouts(scored) as handle:
        recorded = candidate_outcomes(next(iter(demo_groups(handle).values())))
    assert recorded is not None and recorded["precheck_features"].shape[-1] == 5
    context_only = StateSpec(("joint_pos", "goal"))
    plain = ChunkTable.from_files(scored, state_spec=context_only, with_images=False, progress=False)
    assert plain.precheck_features is None and plain.state_dim == 12


def test_a_file_without_recorded_features_is_refused_by_name(scored: Path, tmp_path: Path) -> None:
    older = tmp_path / "older.h5"
    older.write_bytes(scored.read_bytes())
    with h5py.File(older, "r+") as handle:
        for demo in handle["data"].values():
            del demo["candidates/outcomes/precheck_features"]
    with pytest.raises(DatasetError, match="no candidates/outcomes/precheck_features"):
        ChunkTable.from_files(older, state_spec=SPEC, with_images=False, progress=False)


def test_the_filter_hands_a_trained_verifier_the_margins_of_its_own_check(scored: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    table = ChunkTable.from_files(scored, state_spec=SPEC, with_images=False, progress=False)
    model_config = VerifierConfig.embedded(
        state_dim=table.state_dim, state_keys=SPEC.keys, state_groups=table.state_sizes, use_image=False
    )
    result = train(table, model_config, TrainConfig(epochs=1, batch_size=32, seed=0), tmp_path, progress=False)
    # The features' normalisation statistics come from the chunk rows.
    mean = result.model.state_mean.numpy()
    np.testing.assert_allclose(mean[12:], table.precheck_features.astype(np.float64).mean(0), rtol=1e-5, atol=1e-6)
    verifier = LearnedVerifier(result.model, SPEC, tau_p=0.5)
    assert verifier.reads_precheck_features and verifier.required_obs_keys == ("joint_pos", "goal")

    env, policy = env_and_policy("reach", render_images=False)
    obs, _ = env.reset(seed=3)
    checker = sf.KinematicChecker(env.robot, env.checker.scene, env.world.action_space, margin=0.01)
    state = env.filter_state(obs, False, -1.0, env.world.q.copy())
    chunk = policy.sample(obs, seed=0)
    verdict = SafetyFilter(checker, verifier=verifier).check(chunk, state)
    features = chunk_features(checker, checker.check(chunk, state), state)[None]
    p, a_hat = verifier.score(chunk[None], state, precheck_features=features)
    assert verdict.p == pytest.approx(float(p[0]), abs=1e-6) and verdict.a_hat == pytest.approx(float(a_hat[0]))
    with pytest.raises(InputError, match="precheck_features: the verifier reads the precheck's margins"):
        verifier.score(chunk[None], state)
    env.close()


def test_failing_margins_reject_the_chunk(scored: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import safefilter.filter as filter_module

    torch.set_num_threads(1)
    table = ChunkTable.from_files(scored, state_spec=SPEC, with_images=False, progress=False)
    config = VerifierConfig.embedded(
        state_dim=table.state_dim, state_keys=SPEC.keys, state_groups=table.state_sizes, use_image=False
    )
    trained = train(table, config, TrainConfig(epochs=1, batch_size=32), tmp_path, progress=False)
    verifier = LearnedVerifier(trained.model, SPEC, tau_p=0.0)
    env, policy = env_and_policy("reach", render_images=False)
    obs, _ = env.reset(seed=3)
    checker = sf.KinematicChecker(env.robot, env.checker.scene, env.world.action_space, margin=0.01)
    state = env.filter_state(obs, False, -1.0, env.world.q.copy())
    chunk = policy.sample(obs, seed=0)
    flt = SafetyFilter(checker, verifier=verifier)
    assert flt.check(chunk, state).passed  # tau_p = 0: any score passes

    def broken(*args: object, **kwargs: object) -> np.ndarray:
        raise FloatingPointError("margin")

    monkeypatch.setattr(filter_module, "features_of_many", broken)
    verdict = flt.check(chunk, state)
    assert not verdict.passed and [v.kind for v in verdict.reasons] == [sf.ViolationKind.VERIFIER_FAULT]
    env.close()
