"""Scheduler logic on synthetic samplers and verifiers, over the real kinematic checker and repair (Panda).

Candidates are built from a state whose wrist joint (panda_joint7) sits 25 mm below its upper limit:

- ``ok``: hold the joints, shoulder (joint 1) offset by ``CODE_STEP * code`` [rad]: admissible;
- ``near``: the same, plus the wrist creeping 10 mm past its limit: a near-miss the repair fixes (the repair leaves
  the shoulder offset alone, so the code survives it);
- ``far``: a 3 rad jump of joint 2 in one step, 0.45 rad past its limit: far beyond the repair radii (a jump
  inside the limits would be retimed, whatever its speed).

The synthetic verifier reads the code back from the chunk and returns fixed (p, Â) from a table, so every decision
can be predicted by hand.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

import safefilter as sf
from safefilter.eval.bench.scheduler import bench_scheduler_batching
from safefilter.filter import SafetyFilter
from safefilter.kinematic.repair import Repair
from safefilter.scheduler.scheduler import Decision, Scheduler, _certify
from safefilter.scheduler.world_model import GateCounter, WorldModel, gated_predict

torch.set_num_threads(1)
K = 5
CODE_STEP = 0.002  # [rad] of shoulder offset per code unit
TAU_P = 0.275


@pytest.fixture(scope="module")
def setup() -> tuple[sf.KinematicChecker, Repair, np.ndarray]:
    robot = sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(robot, sf.Scene.table_with_boxes(10, seed=0), sf.JointPosition(dt=0.05), margin=0.01)
    q0 = robot.home.copy()
    q0[6] = robot.upper[6] - 0.025
    return checker, Repair(checker), q0


def make_chunk(robot: sf.Robot, q0: np.ndarray, kind: str, code: int) -> np.ndarray:
    chunk = np.repeat(q0[None], K, axis=0)
    chunk[:, 0] += CODE_STEP * code
    if kind == "near":
        ramp = np.linspace(0.0, 1.0, K + 1)[1:]
        chunk[:, 6] = q0[6] + ramp * (robot.upper[6] + 0.01 - q0[6])
    elif kind == "far":
        chunk[2:, 1] += 3.0
    return chunk


class TableVerifier:
    """Fixed (p, Â) per code; records every batch it scores."""

    def __init__(self, q0: np.ndarray, table: dict[int, tuple[float, float]], tau_p: float = TAU_P) -> None:
        self.q0, self.table, self.tau_p = q0, table, tau_p
        self.batches: list[np.ndarray] = []

    def code(self, chunk: np.ndarray) -> int:
        return round(float(chunk[-1, 0] - self.q0[0]) / CODE_STEP)

    def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
        self.batches.append(chunks.copy())
        values = np.array([self.table[self.code(c)] for c in chunks], dtype=np.float64)
        return values[:, 0], values[:, 1]


class RaisingVerifier:
    tau_p = TAU_P

    def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
        raise RuntimeError("GPU fell off")


class NaNVerifier:
    tau_p = TAU_P

    def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
        return np.full(len(chunks), np.nan), np.ones(len(chunks))


class SlowVerifier:
    tau_p = TAU_P

    def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
        time.sleep(0.03)
        return np.ones(len(chunks)), np.ones(len(chunks))


class RecordingWorldModel:
    def __init__(self) -> None:
        self.chunks: list[np.ndarray] = []

    def predict(self, state: sf.State, chunk: np.ndarray) -> sf.State:
        self.chunks.append(chunk.copy())
        return sf.State(state.q, t=state.t + 1)


def samplers(checker: sf.KinematicChecker, q0: np.ndarray, spec: list[tuple[str, int]]) -> tuple:
    """Sequential and batch samplers over a fixed candidate list; the sequential one counts its draws."""
    chunks = [make_chunk(checker.robot, q0, kind, code) for kind, code in spec]
    drawn: list[int] = []

    def sample(state: sf.State, i: int) -> np.ndarray:
        drawn.append(i)
        return chunks[i]

    def sample_batch(state: sf.State, n: int) -> np.ndarray:
        return np.stack(chunks[:n])

    return sample, sample_batch, drawn, chunks


def scheduler(checker: sf.KinematicChecker, repair: Repair | None, verifier: object, **kwargs: object) -> Scheduler:
    budget = kwargs.pop("verifier_budget_s", None)
    return Scheduler(SafetyFilter(checker, verifier, repair, verifier_budget_s=budget), **kwargs)  # type: ignore[arg-type]


def is_admissible(checker: sf.KinematicChecker, decision: Decision, state: sf.State) -> bool:
    return checker.check(decision.chunk, state).passed


# --------------------------------------------------------------------------------------------------- warm-up
def test_warmup_skips_the_verifier_but_not_the_kinematics(setup: tuple) -> None:
    checker, repair, q0 = setup
    verifier = TableVerifier(q0, {1: (0.0, 0.0), 2: (0.0, 0.5)})  # would reject everything
    sample, _, drawn, chunks = samplers(checker, q0, [("far", 0), ("ok", 1), ("ok", 2)])
    sched = scheduler(checker, repair, verifier, n_max=3, warmup=20)
    decision = sched.step(sample, sf.State(q0, t=19))
    assert drawn == [0, 1] and decision.attempts == 2 and not decision.used_verifier
    np.testing.assert_array_equal(decision.chunk, chunks[1])
    assert verifier.batches == [] and decision.verifier_calls == 0 and np.isnan(decision.p).all()
    assert decision.verdict.passed and not decision.used_fallback

    drawn.clear()
    decision = sched.step(sample, sf.State(q0, t=20))  # t = T_w: the verifier is on, and rejects both
    assert decision.used_verifier and decision.verifier_calls == 2 and decision.used_fallback
    assert drawn == [0, 1, 2] and decision.info["index"] == 2


def test_warmup_fallback_takes_the_first_repair(setup: tuple) -> None:
    checker, repair, q0 = setup
    sample, _, _, _ = samplers(checker, q0, [("far", 0), ("near", 3), ("near", 4)])
    decision = scheduler(checker, repair, None, n_max=3).step(sample, sf.State(q0, t=0))
    assert decision.used_fallback and decision.used_repair and decision.verdict.status == sf.Status.REPAIRED
    assert decision.info["index"] == 1 and is_admissible(checker, decision, sf.State(q0))


# ------------------------------------------------------------------------------------------------ acceptance
def test_accepts_the_first_candidate_at_exactly_tau_p(setup: tuple) -> None:
    checker, repair, q0 = setup
    table = {0: (0.1, 5.0), 1: (TAU_P, 0.0), 2: (0.9, 1.0)}
    sample, _, drawn, chunks = samplers(checker, q0, [("ok", 0), ("ok", 1), ("ok", 2)])
    decision = scheduler(checker, repair, TableVerifier(q0, table), warmup=0).step(sample, sf.State(q0))
    assert drawn == [0, 1] and decision.attempts == 2 and not decision.used_fallback
    np.testing.assert_array_equal(decision.chunk, chunks[1])
    assert decision.verdict.p == TAU_P and decision.p.tolist() == [0.1, TAU_P]

    below = {0: (0.1, 5.0), 1: (float(np.nextafter(TAU_P, 0.0)), 0.0), 2: (0.9, 1.0)}
    drawn.clear()
    decision = scheduler(checker, repair, TableVerifier(q0, below), warmup=0).step(sample, sf.State(q0))
    assert drawn == [0, 1, 2] and decision.attempts == 3
    np.testing.assert_array_equal(decision.chunk, chunks[2])


# -------------------------------------------------------------------------------------------------- fallback
def test_fallback_repairs_then_takes_argmax_a_hat_over_admissible(setup: tuple) -> None:
    checker, repair, q0 = setup
    spec = [("ok", 0), ("far", 1), ("ok", 2), ("near", 3), ("ok", 4)]
    # The far candidate would score highest but is never scored; the repair of candidate 3 has the best Â.
    table = {0: (0.1, 0.1), 1: (0.2, 9.0), 2: (0.2, 0.3), 3: (0.1, 0.9), 4: (0.2, 0.2)}
    sample, _, drawn, chunks = samplers(checker, q0, spec)
    verifier = TableVerifier(q0, table)
    decision = scheduler(checker, repair, verifier, warmup=0).step(sample, sf.State(q0))
    assert drawn == [0, 1, 2, 3, 4] and decision.attempts == 5
    assert decision.used_fallback and decision.used_repair and not decision.used_hold
    assert decision.info == {"reason": "argmax_a_hat", "index": 3}
    assert decision.verdict.a_hat == 0.9 and not decision.verdict.passed  # p = 0.1 < τ_p: a fallback, not a pass
    assert not np.array_equal(decision.chunk, chunks[3]) and is_admissible(checker, decision, sf.State(q0))
    # Candidates 0, 2, 4 scored one by one, then the repair of 3: code 1 (far) never reached the verifier.
    assert [[verifier.code(c) for c in b] for b in verifier.batches] == [[0], [2], [4], [3]]
    assert [(c.index, c.repaired) for c in decision.candidates] == [(0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (3, 1)]
    np.testing.assert_array_equal(decision.a_hat, [0.1, np.nan, 0.3, np.nan, 0.2, 0.9])

    # With the repair's Â lower, the best original admissible candidate wins.
    table[3] = (0.1, 0.0)
    decision = scheduler(checker, repair, TableVerifier(q0, table), warmup=0).step(sample, sf.State(q0))
    assert decision.info["index"] == 2 and not decision.used_repair
    np.testing.assert_array_equal(decision.chunk, chunks[2])


def test_max_repairs_stops_the_fallback_after_the_first_successful_repair(setup: tuple) -> None:
    checker, repair, q0 = setup
    spec = [("far", 1), ("near", 3), ("ok", 0), ("near", 4), ("ok", 2)]
    table = {0: (0.1, 0.1), 1: (0.2, 9.0), 2: (0.2, 0.3), 3: (0.1, 0.5), 4: (0.1, 0.9)}
    sample, _, _, _ = samplers(checker, q0, spec)
    verifier = TableVerifier(q0, table)
    every = scheduler(checker, repair, verifier, warmup=0, max_repairs=None).step(sample, sf.State(q0))
    assert every.info == {"reason": "argmax_a_hat", "index": 3} and every.used_repair  # the repair of code 4
    verifier.batches.clear()
    capped = scheduler(checker, repair, verifier, warmup=0).step(sample, sf.State(q0))  # the default: one repair
    # The far miss fails its repair and does not count; candidate 1's repair ends the repairs, so 3 is never tried.
    assert capped.info == {"reason": "argmax_a_hat", "index": 1} and capped.used_repair
    assert [(c.index, c.repaired) for c in capped.candidates][5:] == [(1, 1)]
    assert [verifier.code(c) for c in verifier.batches[-1]] == [3]
    assert is_admissible(checker, capped, sf.State(q0))
    with pytest.raises(sf.InputError, match="max_repairs"):
        scheduler(checker, repair, verifier, max_repairs=0)


def test_a_repaired_candidate_that_passes_the_verifier_is_not_accepted_early(setup: tuple) -> None:
    checker, repair, q0 = setup
    table = {0: (0.1, 0.5), 3: (0.99, 0.4)}
    sample, _, _, chunks = samplers(checker, q0, [("near", 3), ("ok", 0)])
    decision = scheduler(checker, repair, TableVerifier(q0, table), n_max=2, warmup=0).step(sample, sf.State(q0))
    # Repair waits for the fallback, which ranks by Â only: candidate 0 (Â 0.5) beats the passing repair (0.4).
    np.testing.assert_array_equal(decision.chunk, chunks[1])
    assert decision.used_fallback and not decision.used_repair


# ------------------------------------------------------------------------------------------------------ hold
def test_safe_hold_when_nothing_is_admissible(setup: tuple) -> None:
    checker, repair, q0 = setup
    sample, _, _, _ = samplers(checker, q0, [("far", i) for i in range(5)])
    decision = scheduler(checker, repair, TableVerifier(q0, {}), warmup=0).step(sample, sf.State(q0))
    assert decision.used_hold and decision.used_fallback and not decision.used_repair
    np.testing.assert_array_equal(decision.chunk, np.repeat(q0[None], K, axis=0))
    assert decision.verdict.info["hold"] and decision.verdict.passed  # standing still is admissible here
    assert decision.info["reason"] == "hold" and decision.attempts == 5


@pytest.mark.parametrize("verifier", [RaisingVerifier(), NaNVerifier(), SlowVerifier()], ids=["raise", "nan", "slow"])
def test_faulty_verifier_is_conservative(setup: tuple, verifier: object) -> None:
    checker, repair, q0 = setup
    sample, _, _, _ = samplers(checker, q0, [("ok", 0), ("near", 3), ("ok", 2)])
    sched = scheduler(checker, repair, verifier, n_max=3, warmup=0, verifier_budget_s=0.01)
    decision = sched.step(sample, sf.State(q0))
    assert decision.used_hold and not decision.used_repair
    faults = [c for c in decision.candidates if c.fault is not None]
    assert len(faults) == 3 and all(not c.passed for c in decision.candidates)  # two originals and one repair
    np.testing.assert_array_equal(decision.chunk, np.repeat(q0[None], K, axis=0))


# ---------------------------------------------------------------------------------------------- imagine mode
def test_imagine_mode_gates_the_world_model_and_truncates(setup: tuple) -> None:
    checker, repair, q0 = setup
    spec = [("far", 0), ("ok", 1), ("near", 2), ("ok", 3), ("ok", 4)]
    sample, _, _, chunks = samplers(checker, q0, spec)
    model = RecordingWorldModel()
    assert isinstance(model, WorldModel)

    def run(table: dict[int, tuple[float, float]], sample_fn: object = sample) -> Decision:
        verifier = TableVerifier(q0, table)
        sched = scheduler(checker, repair, verifier, warmup=0, mode="imagine", world_model=model, tau_trunc=0.0)
        return sched.step(sample_fn, sf.State(q0, t=3))  # type: ignore[arg-type]

    accepted = run({1: (0.1, -5.0), 2: (0.1, -5.0), 3: (0.5, -5.0), 4: (0.1, 1.0)})
    assert not accepted.truncated and accepted.predicted_state is not None and accepted.predicted_state.t == 4
    np.testing.assert_array_equal(model.chunks[-1], chunks[3])  # accepted even with Â < tau_trunc: it passed

    fallback = run({1: (0.1, 0.2), 2: (0.1, -1.0), 3: (0.1, 0.1), 4: (0.1, -0.5)})
    assert fallback.used_fallback and not fallback.truncated and fallback.info["index"] == 1
    np.testing.assert_array_equal(model.chunks[-1], chunks[1])

    truncated = run({1: (0.1, -0.2), 2: (0.1, -1.0), 3: (0.1, -0.1), 4: (0.1, -0.5)})
    assert truncated.used_fallback and truncated.truncated and truncated.predicted_state is None
    assert truncated.verdict.a_hat == -0.1 and len(model.chunks) == 2

    far_only, _, _, _ = samplers(checker, q0, [("far", i) for i in range(5)])
    held = run({}, far_only)
    assert held.used_hold and held.truncated and held.predicted_state is None and len(model.chunks) == 2
    # No chunk the kinematic layer rejected ever reached the world model, and only chosen chunks did.
    assert all(checker.check(c, sf.State(q0)).passed for c in model.chunks)
    assert not any(np.array_equal(c, chunks[0]) or np.array_equal(c, chunks[2]) for c in model.chunks)


def test_gate_counter() -> None:
    model = RecordingWorldModel()
    counter = GateCounter()
    state = sf.State(np.zeros(3))
    assert gated_predict(model, state, np.zeros((2, 3)), False, counter, candidates_rejected=4) is None
    assert gated_predict(model, state, np.zeros((2, 3)), True, counter, candidates_rejected=1) is not None
    assert (counter.calls, counter.gated, counter.candidates_rejected, counter.saved) == (1, 1, 5, 6)
    assert len(model.chunks) == 1


# -------------------------------------------------------------------------------------------- random cases
def random_case(rng: np.random.Generator) -> tuple[list[tuple[str, int]], dict[int, tuple[float, float]]]:
    # Mostly low p and many kinematic rejects, and now and then nothing admissible: every branch gets exercised.
    kinds = rng.choice(["ok", "near", "far"], size=5, p=[0.25, 0.35, 0.4]) if rng.random() < 0.8 else ["far"] * 5
    spec = [(str(kind), i) for i, kind in enumerate(kinds)]
    p = [float(rng.choice([rng.uniform(0, 0.3), TAU_P], p=[0.85, 0.15])) for _ in range(5)]
    table = {i: (p[i], float(rng.normal())) for i in range(5)}
    return spec, table


def test_no_infeasible_chunk_is_ever_returned(setup: tuple) -> None:
    checker, repair, q0 = setup
    rng = np.random.default_rng(7)
    outcomes = set()
    for _ in range(40):
        spec, table = random_case(rng)
        sample, sample_batch, _, _ = samplers(checker, q0, spec)
        batched = bool(rng.random() < 0.5)
        sched = scheduler(
            checker,
            repair if rng.random() < 0.7 else None,
            TableVerifier(q0, table),
            warmup=int(rng.integers(0, 2)),
            mode=str(rng.choice(["execute", "imagine"])),
            world_model=RecordingWorldModel(),
            tau_trunc=0.0,
            batched=batched,
        )
        state = sf.State(q0, t=int(rng.integers(0, 2)))
        decision = sched.step(sample_batch if batched else sample, state)
        if decision.used_hold:
            np.testing.assert_array_equal(decision.chunk, np.repeat(q0[None], K, axis=0))
        else:
            assert is_admissible(checker, decision, state) and decision.verdict.info["kinematic_passed"]
        outcomes.add((decision.used_fallback, decision.used_repair, decision.used_hold))
    assert len(outcomes) == 4  # accept, fallback with and without repair, and hold all occur


def test_batched_and_sequential_decide_alike(setup: tuple) -> None:
    checker, repair, q0 = setup
    rng = np.random.default_rng(11)
    outcomes = set()
    for _ in range(8):
        spec, table = random_case(rng)
        sample, sample_batch, _, _ = samplers(checker, q0, spec)
        decisions = []
        for batched, fn in ((False, sample), (True, sample_batch)):
            sched = scheduler(checker, repair, TableVerifier(q0, table), warmup=0, batched=batched, rng_seed=0)
            decisions.append(sched.step(fn, sf.State(q0)))
        sequential, batched_decision = decisions
        # The repair's OSQP workspace is warm-started from its previous solve: repairs agree to solver precision.
        np.testing.assert_allclose(sequential.chunk, batched_decision.chunk, rtol=0, atol=1e-8)
        for name in ("attempts", "used_fallback", "used_repair", "used_hold"):
            assert getattr(sequential, name) == getattr(batched_decision, name), name
        # One call for the N draws, plus one for the repairs when the fallback repaired anything.
        repaired = any(c.repaired for c in batched_decision.candidates)
        assert batched_decision.verifier_calls == (1 if any(k != "far" for k, _ in spec) else 0) + int(repaired)
        outcomes.add((sequential.used_fallback, sequential.used_repair, sequential.used_hold))
    assert {(False, False, False), (True, True, False)} <= outcomes


def test_batched_draws_count_as_sampling_and_their_checks_as_the_decision(setup: tuple) -> None:
    checker, _, q0 = setup
    spec = [("near", i) for i in range(5)]  # all rejected: every candidate is checked, then the hold
    _, sample_batch, _, _ = samplers(checker, q0, spec)

    def slow_batch(state: sf.State, n: int) -> np.ndarray:
        time.sleep(0.02)
        return sample_batch(state, n)

    decision = scheduler(checker, None, None, warmup=0, batched=True).step(slow_batch, sf.State(q0))
    timings = decision.timings
    assert decision.used_hold and 0.02 <= timings["sample"] < 0.03
    # The N checks are the decision's: it takes at least as long as the kinematic stage it ran.
    assert timings["decision"] >= timings["kinematic"] > 0.0


def test_bench_scheduler_batching_runs(setup: tuple) -> None:
    checker, repair, q0 = setup
    spec = [("ok", i) for i in range(5)]
    table = {i: (0.1, float(i)) for i in range(5)}
    sample, sample_batch, _, _ = samplers(checker, q0, spec)
    result = bench_scheduler_batching(
        lambda batched: scheduler(checker, repair, TableVerifier(q0, table), warmup=0, batched=batched),
        sample,
        sample_batch,
        [sf.State(q0)] * 2,
    )
    assert result["same_decisions"] == 1.0
    assert result["sequential"]["verifier_calls_mean"] == 5 and result["batched"]["verifier_calls_mean"] == 1
    sequential, batched = result["sequential"]["decision_ms_p50"], result["batched"]["decision_ms_p50"]
    assert result["speedup_p50"] == pytest.approx(sequential / batched)


def test_bad_arguments(setup: tuple) -> None:
    checker, _, q0 = setup
    flt = SafetyFilter(checker)
    for kwargs in ({"n_max": 0}, {"warmup": -1}, {"mode": "dream"}, {"tau_trunc": float("nan")}):
        with pytest.raises(sf.InputError):
            Scheduler(flt, **kwargs)  # type: ignore[arg-type]
    # A batch of the wrong shape is N rejected candidates: the step still decides, with the hold.
    decision = Scheduler(flt, batched=True).step(lambda s, n: np.zeros((2, K, 9)), sf.State(q0))
    assert decision.used_hold and decision.attempts == 5
    assert [c.fault is not None and "sample_batch: expected shape" in c.fault for c in decision.candidates] == [
        True
    ] * 5


def _bad_draws(i: int, good: np.ndarray) -> object:
    """Candidate 0 raises, 1 is NaN, 2 is None, 3 has the wrong shape, 4 is a string; 5 on is fine."""
    bad = [RuntimeError("sampler crashed"), np.full_like(good, np.nan), None, good[:, :4], "chunk"]
    if i < len(bad):
        if isinstance(bad[i], Exception):
            raise bad[i]
        return bad[i]
    return good


def test_one_bad_candidate_is_a_rejected_candidate_not_an_abort(setup: tuple) -> None:
    checker, _, q0 = setup
    good = np.repeat(q0[None], K, axis=0)
    flt = SafetyFilter(checker)
    decision = Scheduler(flt, n_max=6, warmup=0).step(lambda s, i: _bad_draws(i, good), sf.State(q0))
    assert decision.attempts == 6 and decision.info["reason"] == "accepted" and not decision.used_fallback
    np.testing.assert_array_equal(decision.chunk, good)
    faults = [c.fault or "" for c in decision.candidates[:5]]
    assert "sampler crashed" in faults[0] and "finite" in faults[1] and all(faults)
    assert decision.candidates[5].fault is None and decision.candidates[5].passed
    # Only bad candidates: the step ends in the hold, never in an exception.
    held = Scheduler(flt, n_max=5, warmup=0).step(lambda s, i: _bad_draws(i, good), sf.State(q0))
    assert held.used_hold and held.attempts == 5 and held.chunk.shape == (1, 9)


def test_imagine_truncates_below_tau_trunc_but_not_at_it(setup: tuple) -> None:
    checker, repair, q0 = setup
    sample, _, _, _ = samplers(checker, q0, [("far", 0), ("ok", 1), ("near", 2), ("ok", 3), ("ok", 4)])

    def run(best: float) -> Decision:
        # p < tau_p everywhere: the fallback takes candidate 1, whose Â is `best`, and compares it with tau_trunc.
        verifier = TableVerifier(q0, {1: (0.1, best), 2: (0.1, -1.0), 3: (0.1, -1.0), 4: (0.1, -1.0)})
        model = RecordingWorldModel()
        sched = scheduler(checker, repair, verifier, warmup=0, mode="imagine", world_model=model, tau_trunc=0.25)
        return sched.step(sample, sf.State(q0, t=3))  # type: ignore[arg-type]

    at = run(0.25)  # exactly representable, so Â == tau_trunc exactly
    assert at.used_fallback and at.info["index"] == 1 and at.verdict.a_hat == 0.25
    assert not at.truncated and at.predicted_state is not None
    below = run(0.125)
    assert below.used_fallback and below.truncated and below.predicted_state is None


def test_certify_refuses_an_unchecked_or_swapped_chunk(setup: tuple) -> None:
    checker, _, q0 = setup
    chunk = make_chunk(checker.robot, q0, "ok", 0)
    passed = checker.check(chunk, sf.State(q0))
    passed.info["kinematic_passed"] = True
    assert _certify(Decision(chunk=chunk, verdict=passed, attempts=1, used_verifier=False)).chunk is chunk
    unchecked = sf.Verdict.reject([sf.Violation(sf.ViolationKind.INVALID_INPUT, step=0)], chunk=chunk)
    with pytest.raises(RuntimeError, match="did not pass the kinematic check"):
        _certify(Decision(chunk=chunk, verdict=unchecked, attempts=1, used_verifier=False))
    with pytest.raises(RuntimeError, match="not the one its verdict covers"):
        _certify(Decision(chunk=chunk + 0.01, verdict=passed, attempts=1, used_verifier=False))
