"""The world-model gate against the simulator: a tiny real run with an untrained verifier and the shipped model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safefilter.core import InputError, State
from safefilter.eval.imagine import clamp_model_error, world_model_gate_report
from safefilter.learned.batch import StateSpec
from safefilter.learned.dynamics.model import LearnedDynamics
from safefilter.learned.model import VerifierConfig, build_model
from safefilter.learned.verifier import LearnedVerifier
from safefilter.paths import DEFAULT_DYNAMICS, DEFAULT_FILTER, DEFAULT_STATE_FILTER


class CountingModel:
    """The shipped dynamics model, counting the chunks it is asked to imagine."""

    def __init__(self) -> None:
        self.model = LearnedDynamics.load(DEFAULT_DYNAMICS)
        self.chunks: list[np.ndarray] = []

    def predict(self, state: State, chunk: np.ndarray) -> State:
        self.chunks.append(np.array(chunk))
        return self.model.predict(state, chunk)


def test_gated_imagination_calls_the_model_only_on_chosen_chunks() -> None:
    torch.set_num_threads(1)
    spec = StateSpec()
    config = VerifierConfig.embedded(state_dim=47, state_keys=spec.keys, state_groups=(9, 7, 28, 3), use_image=False)
    verifier = LearnedVerifier(build_model(config, seed=0), spec, tau_p=0.5)
    model = CountingModel()
    report = world_model_gate_report(verifier, model, families=("reach",), episodes=1, horizon_chunks=3)
    ungated, gated = report["ungated"], report["gated"]
    assert ungated["world_model_calls"] == ungated["imagined_steps"] <= 3
    assert gated["world_model_calls"] == gated["imagined_steps"] <= 3
    assert len(model.chunks) == ungated["world_model_calls"] + gated["world_model_calls"]
    # Every drawn candidate that was not imagined is a saved call.
    assert report["calls_saved_vs_imagining_every_candidate"] == gated["candidates_drawn"] - gated["world_model_calls"]
    assert all(np.isfinite(e) and e >= 0 for e in ungated["ee_error_mm_mean"])
    assert all(np.isfinite(m["max_limit_overshoot_mm_or_mrad"]) for m in (ungated, gated))


def test_clamp_model_error_moves_only_small_overshoots_onto_the_limits() -> None:
    lower, upper = np.array([-1.0, -1.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.04, 0.04])
    q = np.array([1.004, -1.2, 0.5, 0.02])  # a hair over, far under, far over, inside
    clamped = clamp_model_error(q, lower, upper, tolerance=5e-3)
    np.testing.assert_array_equal(clamped, [1.0, -1.2, 0.5, 0.02])
    # Exactly at the tolerance still counts as model error.
    np.testing.assert_array_equal(clamp_model_error(np.array([1.25]), lower[:1], upper[:1], 0.25), [1.0])


def test_an_image_verifier_cannot_gate_imagined_rollouts_and_the_default_gate_reads_the_state() -> None:
    # The learned dynamics predict no pixels: an imagined state has no image to score.
    with pytest.raises(InputError, match="verifier: reads the camera image, which the learned dynamics do not"):
        world_model_gate_report(LearnedVerifier.from_checkpoint(DEFAULT_FILTER), CountingModel(), episodes=1)
    assert not LearnedVerifier.from_checkpoint(DEFAULT_STATE_FILTER).uses_image
