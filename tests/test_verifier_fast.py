"""The verifier's fused inference path (learned/fused.py): the eager model's outputs within 1e-5 on the shipped
checkpoints and on fresh models, rebuilt when the weights change, and fail closed like eager."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from safefilter.core import InputError, State
from safefilter.learned import LearnedVerifier, StateSpec, VerifierConfig, build_model
from safefilter.learned.batch import PRECHECK_FEATURES, ContextBatch

torch.set_num_threads(1)

DEFAULTS = Path(__file__).resolve().parents[1] / "data" / "defaults"
#: The issue's bound on |fast − eager| of the logit and of Â.
TOLERANCE = 1e-5


def eager_twin(verifier: LearnedVerifier) -> LearnedVerifier:
    """The same model, calibration and threshold, scored by the nn.Module."""
    return LearnedVerifier(verifier.model, verifier.state_spec, verifier.calibration, verifier.tau_p, fast=False)


def state_like_training(verifier: LearnedVerifier, rng: np.random.Generator, **changes: object) -> State:
    """A state drawn around the model's input standardization (mean ± std), so that logits are of the size the
    checkpoint meets at run time, with the keys, image and instruction its spec reads."""
    model = verifier.model
    vector = rng.normal(model.state_mean.numpy(), model.state_std.numpy())
    sizes = model.backbone.state_groups
    pieces = dict(zip(verifier.state_spec.context_keys, np.split(vector, np.cumsum(sizes)[:-1]), strict=False))
    fields: dict[str, object] = {
        "q": pieces.pop("joint_pos"),
        "obs": pieces,
        "image": rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8),
        "instruction": "put the red cube in the bin",
    }
    fields.update(changes)
    return State(**fields)  # type: ignore[arg-type]


def chunks_like_training(verifier: LearnedVerifier, rng: np.random.Generator, n: int) -> np.ndarray:
    model = verifier.model
    return rng.normal(model.action_mean.numpy(), model.action_std.numpy(), size=(n, verifier.chunk_len, 7))


def assert_paths_agree(fast: LearnedVerifier, batch: ContextBatch) -> None:
    assert fast.fast_path is not None and fast.fast_path.supports(batch)
    eager = eager_twin(fast)
    for got, want in zip(fast.score_logits(batch), eager.score_logits(batch), strict=True):
        assert got.shape == want.shape == (len(batch),) and got.dtype == np.float64
        np.testing.assert_allclose(got, want, rtol=0.0, atol=TOLERANCE)


@pytest.mark.parametrize("folder", ["filter", "filter_state"])
@pytest.mark.parametrize("n", [1, 5])
def test_the_fast_path_equals_eager_on_the_shipped_checkpoints(folder: str, n: int) -> None:
    fast = LearnedVerifier.from_checkpoint(DEFAULTS / folder)
    assert fast.uses_image == (folder == "filter")
    rng = np.random.default_rng(n)
    for instruction in ("put the red cube in the bin", "", None):
        state = state_like_training(fast, rng, instruction=instruction)
        assert_paths_agree(fast, fast.make_batch(chunks_like_training(fast, rng, n), state))
    # Through score: the calibrated p and the fail-closed Â of both paths agree too.
    state, chunks = state_like_training(fast, rng), chunks_like_training(fast, rng, n)
    for got, want in zip(fast.score(chunks, state), eager_twin(fast).score(chunks, state), strict=True):
        np.testing.assert_allclose(got, want, rtol=0.0, atol=TOLERANCE)
    assert LearnedVerifier.from_checkpoint(DEFAULTS / folder, fast=False).fast_path is None


@pytest.fixture(scope="module")
def precheck_verifier() -> LearnedVerifier:
    """A fresh model that reads the camera and the precheck's margins, with a head-dimension of 8 (an attention
    scale that is not a power of two) and a non-trivial input standardization."""
    spec = StateSpec(("joint_pos", "goal", PRECHECK_FEATURES))
    config = VerifierConfig.embedded(
        state_dim=9 + 3 + 5, state_keys=spec.keys, state_groups=(9, 3, 5), d_model=32, n_heads=4, n_layers=3
    )
    model = build_model(config, seed=3)
    rng = np.random.default_rng(3)
    model.set_input_normalization(rng.normal(size=17), rng.uniform(0.5, 2, 17), rng.normal(size=7), np.ones(7))
    return LearnedVerifier(model, spec)


@pytest.mark.parametrize("n", [1, 5])
def test_the_fast_path_equals_eager_on_a_fresh_model_with_precheck_features(
    precheck_verifier: LearnedVerifier, n: int
) -> None:
    rng = np.random.default_rng(10 + n)
    state = State(
        q=rng.normal(size=9), obs={"goal": rng.normal(size=3)}, image=rng.integers(0, 256, (64, 64, 3), np.uint8)
    )
    features = rng.normal(size=(n, 5))
    batch = precheck_verifier.make_batch(rng.normal(size=(n, 5, 7)), state, precheck_features=features)
    assert batch.states.stride(0) != 0  # one state row per chunk: the rows are not shared
    assert_paths_agree(precheck_verifier, batch)


def test_a_batch_of_distinct_images_and_a_batch_of_several_instructions(precheck_verifier: LearnedVerifier) -> None:
    rng = np.random.default_rng(20)
    batch = ContextBatch(
        instructions=["open the drawer"] * 3,
        states=torch.from_numpy(rng.normal(size=(3, 17)).astype(np.float32)),
        chunks=torch.from_numpy(rng.normal(size=(3, 5, 7)).astype(np.float32)),
        images=torch.from_numpy(rng.integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)),
    )
    assert_paths_agree(precheck_verifier, batch)
    # Rows of different instructions need the eager padding masks: the fast path leaves them to the model.
    batch.instructions = ["open the drawer", "push the red cube", ""]
    assert precheck_verifier.fast_path is not None and not precheck_verifier.fast_path.supports(batch)
    np.testing.assert_array_equal(
        precheck_verifier.score_logits(batch)[0], eager_twin(precheck_verifier).score_logits(batch)[0]
    )


def test_the_snapshot_follows_in_place_weight_changes_and_training_mode() -> None:
    config = VerifierConfig.embedded(state_dim=12, state_keys=("joint_pos", "goal"), state_groups=(9, 3))
    verifier = LearnedVerifier(build_model(config, seed=0), config.state_spec)
    rng = np.random.default_rng(30)
    state = State(q=rng.normal(size=9), obs={"goal": rng.normal(size=3)}, image=np.zeros((64, 64, 3), np.uint8))
    batch = verifier.make_batch(rng.normal(size=(2, 5, 7)), state)
    first = verifier.fast_path
    with torch.no_grad():
        verifier.model.head.output_bias.add_(1.0)  # as an optimizer step or load_state_dict would
    assert verifier.fast_path is not first
    assert_paths_agree(verifier, batch)
    verifier.model = build_model(config, seed=1).eval()  # a replaced model is seen too
    assert verifier.fast_path is not None and verifier.fast_path.model is verifier.model
    assert_paths_agree(verifier, batch)
    verifier.model.train()
    assert verifier.fast_path is None  # dropout: training keeps the nn.Module
    verifier.model.eval()
    verifier.fast = False
    assert verifier.fast_path is None


def test_the_fast_path_fails_closed(precheck_verifier: LearnedVerifier) -> None:
    rng = np.random.default_rng(40)
    state = State(q=rng.normal(size=9), obs={"goal": rng.normal(size=3)}, image=np.zeros((64, 64, 3), np.uint8))
    features = np.zeros((2, 5))
    # A State refuses non-finite values itself; the chunks, the margins and the image are checked here.
    with pytest.raises(InputError, match="chunks"):
        precheck_verifier.score(np.full((2, 5, 7), np.nan), state, precheck_features=features)
    with pytest.raises(InputError, match="state.image"):
        precheck_verifier.score(np.zeros((2, 5, 7)), State(q=state.q, obs=state.obs), precheck_features=features)
    with pytest.raises(InputError, match="precheck_features"):
        precheck_verifier.score(np.zeros((2, 5, 7)), state, precheck_features=np.full((2, 5), np.nan))
    batch = precheck_verifier.make_batch(np.zeros((2, 5, 7)), state, precheck_features=features)
    batch.images = torch.zeros(2, 32, 32, 3, dtype=torch.uint8)
    with pytest.raises(InputError, match="batch.images"):
        precheck_verifier.score_logits(batch)
    batch.states = torch.zeros(2, 16)
    with pytest.raises(InputError, match="state dimension"):
        precheck_verifier.score_logits(batch)
    # A hand-made batch is not checked for finite values (nor is it by the eager model): a NaN state gives NaN
    # logits, which the verifier turns into p = 0.
    batch = precheck_verifier.make_batch(np.zeros((2, 5, 7)), state, precheck_features=features)
    batch.states = torch.full((2, 17), float("nan"))
    logits, _ = precheck_verifier.score_logits(batch)
    assert not np.isfinite(logits).any() and precheck_verifier.probabilities(logits).tolist() == [0.0, 0.0]
    # Non-finite weights give non-finite outputs: p = 0 and Â = −inf, through the fast path.
    broken = build_model(precheck_verifier.model.config, seed=0)
    with torch.no_grad():
        broken.head.output_bias.fill_(float("nan"))
    verifier = LearnedVerifier(broken, precheck_verifier.state_spec)
    assert verifier.fast_path is not None
    p, a_hat = verifier.score(np.zeros((2, 5, 7)), state, precheck_features=features)
    assert p.tolist() == [0.0, 0.0] and a_hat.tolist() == [-np.inf, -np.inf]
