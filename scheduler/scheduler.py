"""The dual-mode preemptive resampling scheduler (the paper's "Dual-Mode Preemptive Resampling Scheduler").

At planning step t, with warm-up horizon :math:`T_w`, budget N and threshold :math:`\\tau_p`:

1. **Warm-up.** The learned verifier runs only when :math:`t \\ge T_w`
   (:math:`\\text{use\\_verifier} = \\mathbb{I}[t \\ge T_w]`); the kinematic precheck always runs.
2. **Preemptive resampling.** Candidates :math:`a^K_{t,i} \\sim \\pi_\\theta(\\cdot \\mid x_t; \\xi_i)`,
   i = 0..N-1, are drawn and filtered in turn; the first that passes every layer that runs (p ≥ τ_p with the
   verifier on) is accepted.
3. **Fallback.** When none of the N passes, the kinematic near-misses are repaired in draw order until
   ``max_repairs`` repairs have succeeded (one by default; the repairs scored), then the scheduler takes

   .. math::

       a^{K,*}_t = \\arg\\max_{i \\in \\mathcal{A}} \\hat A^K_{t,i},

   over the set :math:`\\mathcal{A}` of kinematically admissible candidates with a valid score, repaired ones
   included. During warm-up (no scores) it takes the first admissible repair.
4. **Safe hold.** When :math:`\\mathcal{A}` is empty: stay at the current joints, gripper unchanged, or brake
   along the last step within the acceleration limit when the robot is too fast to stop at once
   (:func:`safefilter.kinematic.hold.hold_chunk`); when that hold fails the kinematic check, the filter takes an
   alternative that passes, the fingers held at their opening (:func:`safefilter.kinematic.hold.hold_chunks`).
5. **Imagine mode.** The chosen chunk, and only it, goes to ``world_model.predict``; when the fallback's best
   :math:`\\hat A` is below ``tau_trunc``, or when the scheduler holds, the imagined rollout is truncated instead.

A candidate whose verifier call failed (raised, timed out, non-finite) has no valid score: it is never accepted and
never chosen by the fallback, so a broken verifier ends in the safe hold (or a kinematics-only repair in warm-up),
never in a pass. Whatever the mode, the returned chunk is one whose final verdict passed the full kinematic check, or
the hold: :func:`_certify` raises otherwise.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from safefilter.core import InputError, State, Verdict, Violation, ViolationKind, check_int, check_real
from safefilter.scheduler.compatibility import check_world_model_fits
from safefilter.scheduler.world_model import GateCounter, WorldModel, gated_predict

Sampler = Callable[[State, int], np.ndarray]
BatchSampler = Callable[[State, int], np.ndarray]
MODES = ("execute", "imagine")
TIMING_KEYS = ("sample", "kinematic", "verifier", "repair", "world_model")
#: The fallback stops after one successful repair (None: every kinematic reject is repaired). On 200 validation
#: layouts (docs/results.md, "Capping the fallback's repairs") one repair kept the success rate (84.0 % against 83.5 %);
#: `safefilter bench scheduler` puts the uncapped reference beside it (p99 about halved, docs/performance.md).
DEFAULT_MAX_REPAIRS: int | None = 1


@runtime_checkable
class LayeredFilter(Protocol):
    """What the scheduler needs of the layered filter; :class:`safefilter.SafetyFilter` is the implementation.

    The scheduler depends on this protocol, not on the face: ``SafetyFilter`` composes the kinematic, learned and
    repair layers (and loads checkpoints), so it sits above the scheduler in the face, and the scheduler imports no
    layer above ``core``.

    Attributes:
        checker: The kinematic checker (``checker.check(chunk, state)`` checks the hold).
        verifier: The learned verifier, or None.
        verifier_calls: Calls made to the verifier so far.
    """

    checker: Any
    verifier: Any
    verifier_calls: int

    def check(self, chunk: Any, state: State, use_verifier: bool = True, use_repair: bool = True) -> Verdict: ...

    def check_many(
        self, chunks: Any, state: State, use_verifier: bool = True, use_repair: bool = True
    ) -> list[Verdict]: ...

    def repair_rejected(
        self, verdicts: Any, state: State, use_verifier: bool = True, max_repaired: int | None = None
    ) -> list[Verdict | None]: ...

    def hold(self, state: State, n_steps: int) -> np.ndarray: ...


@dataclass(frozen=True)
class CandidateLog:
    """One candidate as the scheduler saw it.

    Attributes:
        index: The candidate's draw index i (a repair keeps the index of the chunk it repaired).
        repaired: True for the repair of candidate ``index``.
        kinematic_passed: The chunk passed the full kinematic check.
        passed: The chunk passed every layer that ran.
        p: Safety confidence, or NaN when the verifier did not run or failed.
        a_hat: Predicted advantage, or NaN likewise.
        fault: The verifier's fault, when it failed on this chunk, or why the candidate could not be drawn or
            checked (the sampler raised, or returned a malformed chunk).
    """

    index: int
    repaired: bool
    kinematic_passed: bool
    passed: bool
    p: float
    a_hat: float
    fault: str | None = None


@dataclass
class Decision:
    """What the scheduler decided at one step.

    Attributes:
        chunk: The chunk to execute (or imagine): an admitted candidate, a repair, or the safe hold.
        verdict: The filter's verdict on ``chunk``; for the hold, the kinematic check of the hold itself. A fallback
            choice fell short of τ_p, so its verdict is a rejection (``verdict.passed`` False) whose
            ``info["kinematic_passed"]`` is True: execute ``chunk``, do not re-decide from ``verdict.passed``.
        attempts: Candidates drawn (sequential) or the draw index of the accepted one + 1 (batched: what the
            sequential scheduler would have drawn); N whenever the fallback ran.
        used_verifier: The learned verifier ran (t ≥ T_w and a verifier is set).
        used_fallback: No candidate passed within N: the chunk came from the fallback (or the hold).
        used_repair: The chunk is a repair.
        used_hold: No admissible candidate: the chunk is the safe hold.
        truncated: Imagine mode only: the imagined rollout stops here (nothing was sent to the world model).
        predicted_state: Imagine mode: the world model's prediction for ``chunk``, or None.
        timings: Seconds per layer (``sample``, ``kinematic``, ``verifier``, ``repair``, ``world_model``), their
            ``total``, and ``decision`` = total minus sampling and world model (the filter's own overhead).
        candidates: Every candidate scored, in the order seen (repairs after the N draws).
        verifier_calls: Calls made to the verifier at this step.
        info: Extras (``reason`` for the choice).
    """

    chunk: np.ndarray
    verdict: Verdict
    attempts: int
    used_verifier: bool
    used_fallback: bool = False
    used_repair: bool = False
    used_hold: bool = False
    truncated: bool = False
    predicted_state: State | None = None
    timings: dict[str, float] = field(default_factory=dict)
    candidates: list[CandidateLog] = field(default_factory=list)
    verifier_calls: int = 0
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def p(self) -> np.ndarray:
        """p of every logged candidate (NaN where not scored)."""
        return np.array([c.p for c in self.candidates])

    @property
    def a_hat(self) -> np.ndarray:
        """Â of every logged candidate (NaN where not scored)."""
        return np.array([c.a_hat for c in self.candidates])


def _log(index: int, verdict: Verdict) -> CandidateLog:
    fault = verdict.info.get("invalid_candidate")
    if verdict.info.get("verifier") == "fault":
        fault = verdict.reasons[0].detail if verdict.reasons else "fault"
    return CandidateLog(
        index=index,
        repaired=bool(verdict.info.get("repaired", False)),
        kinematic_passed=bool(verdict.info.get("kinematic_passed", False)),
        passed=verdict.passed,
        p=float("nan") if verdict.p is None else float(verdict.p),
        a_hat=float("nan") if verdict.a_hat is None else float(verdict.a_hat),
        fault=fault,
    )


def _invalid_candidate(detail: str) -> Verdict:
    """The verdict of a candidate that could not be drawn or checked: rejected, and never repaired or chosen."""
    reason = Violation(ViolationKind.INVALID_INPUT, step=0, detail=detail)
    return Verdict.reject([reason], info={"kinematic_passed": False, "invalid_candidate": detail})


def _certify(decision: Decision) -> Decision:
    """The structural guarantee: the chunk passed the full kinematic check, or it is the hold."""
    verdict = decision.verdict
    if decision.used_hold:
        return decision
    if not verdict.info.get("kinematic_passed", False) or verdict.chunk is None:
        raise RuntimeError("scheduler: refusing to return a chunk that did not pass the kinematic check")
    if not np.array_equal(decision.chunk, verdict.chunk):
        raise RuntimeError("scheduler: the returned chunk is not the one its verdict covers")
    return decision


class Scheduler:
    """Preemptive resampling over a :class:`~safefilter.SafetyFilter`, for execution or world-model imagination.

    Args:
        filter: The layered filter.
        n_max: N, the candidate budget per step.
        warmup: :math:`T_w`: for ``state.t < warmup`` the learned verifier is skipped.
        mode: ``"execute"`` or ``"imagine"``.
        world_model: Imagine mode: the model that predicts the state after the chosen chunk (None: decide and
            truncate only, predict nothing).
        tau_trunc: Imagine mode: truncate the rollout when the fallback's best Â is below it. None: truncate only
            when the scheduler holds.
        batched: ``step``'s sampler is a batch sampler ``sample_batch(state, n) -> (n, K, A)``, all N candidates
            drawn at once and scored in one verifier call. Default: sequential ``sample(state, i) -> (K, A)``.
        rng_seed: Seeds the generator that breaks exact ties of Â at random (ties are otherwise rare).
        max_repairs: Fallback: stop repairing once this many kinematic rejects, taken in draw order, were repaired
            (failed repairs do not count). It bounds the fallback's time: a successful collision repair can take
            milliseconds. Default :data:`DEFAULT_MAX_REPAIRS` (1); None: repair every reject.
    """

    def __init__(
        self,
        filter: LayeredFilter,  # the name the API promises (shadows the builtin)
        n_max: int = 5,
        warmup: int = 20,
        mode: str = "execute",
        world_model: WorldModel | None = None,
        tau_trunc: float | None = None,
        batched: bool = False,
        rng_seed: int | None = None,
        max_repairs: int | None = DEFAULT_MAX_REPAIRS,
    ) -> None:
        if not isinstance(filter, LayeredFilter):
            raise InputError(f"filter: expected a SafetyFilter, got {type(filter).__name__}")
        n_max = check_int(n_max, "n_max", minimum=1)
        warmup = check_int(warmup, "warmup", minimum=0)
        if mode not in MODES:
            raise InputError(f"mode: expected one of {MODES}, got {mode!r}")
        if world_model is not None and not callable(getattr(world_model, "predict", None)):
            raise InputError(f"world_model: expected an object with predict(state, chunk), got {type(world_model)}")
        if world_model is not None:
            check_world_model_fits(filter.checker, filter.verifier, world_model)
        if tau_trunc is not None:
            tau_trunc = check_real(tau_trunc, "tau_trunc")
        if max_repairs is not None:
            max_repairs = check_int(max_repairs, "max_repairs", minimum=1)
        self.filter = filter
        self.n_max = int(n_max)
        self.warmup = int(warmup)
        self.mode = mode
        self.world_model = world_model
        self.tau_trunc = None if tau_trunc is None else float(tau_trunc)
        self.batched = bool(batched)
        self.max_repairs = max_repairs
        self.rng = np.random.default_rng(rng_seed)
        self.gate = GateCounter()

    def step(self, sample: Sampler | BatchSampler, state: State) -> Decision:
        """Decide the chunk for ``state``.

        Args:
            sample: ``sample(state, i)`` drawing candidate i with fresh noise, or, with ``batched=True``,
                ``sample_batch(state, n)`` drawing n candidates at once, shape (n, K, action_dim).
            state: The current state; ``state.t`` drives the warm-up.
        """
        if not isinstance(state, State):
            raise InputError(f"state: expected a safefilter.State, got {type(state).__name__}")
        t_start = time.perf_counter()
        timings = dict.fromkeys(TIMING_KEYS, 0.0)
        calls_before = self.filter.verifier_calls
        use_verifier = self.filter.verifier is not None and state.t >= self.warmup
        draws = self._draw_batched(sample, state, use_verifier, timings) if self.batched else None
        verdicts: list[Verdict] = []
        accepted: int | None = None
        for i in range(self.n_max):
            verdict = draws[i] if draws is not None else self._candidate(sample, state, i, use_verifier, timings)
            verdicts.append(verdict)
            if verdict.passed:
                accepted = i
                break
        logs = [_log(i, v) for i, v in enumerate(verdicts)]
        if accepted is not None:
            decision = Decision(
                chunk=np.asarray(verdicts[accepted].chunk),
                verdict=verdicts[accepted],
                attempts=accepted + 1,
                used_verifier=use_verifier,
                candidates=logs,
                info={"reason": "accepted"},
            )
        else:
            decision = self._fallback(verdicts, logs, state, use_verifier, timings)
        decision.used_verifier = use_verifier
        decision = _certify(decision)
        if self.mode == "imagine":
            self._imagine(decision, state, timings)
        decision.verifier_calls = self.filter.verifier_calls - calls_before
        timings["total"] = time.perf_counter() - t_start
        timings["decision"] = timings["total"] - timings["sample"] - timings["world_model"]
        decision.timings = timings
        return decision

    # ------------------------------------------------------------------------------------------- parts
    def _candidate(
        self, sample: Sampler, state: State, i: int, use_verifier: bool, timings: dict[str, float]
    ) -> Verdict:
        """Draw candidate i and check it; a draw or a check that fails is a rejected candidate, not an abort."""
        t = time.perf_counter()
        try:
            chunk = sample(state, i)
        except Exception as error:
            return _invalid_candidate(f"sample raised {type(error).__name__}: {error}")
        finally:
            timings["sample"] += time.perf_counter() - t
        try:
            verdict = self.filter.check(chunk, state, use_verifier=use_verifier, use_repair=False)
        except Exception as error:  # InputError for a malformed chunk; anything else fails closed the same way
            return _invalid_candidate(f"{type(error).__name__}: {error}")
        _add_timings(timings, verdict)
        return verdict

    def _draw_batched(
        self, sample_batch: BatchSampler, state: State, use_verifier: bool, timings: dict[str, float]
    ) -> list[Verdict]:
        t = time.perf_counter()
        try:
            try:
                chunks = np.asarray(sample_batch(state, self.n_max), dtype=np.float64)
            finally:
                # Only the draw is sampling time: the checks below are the decision's.
                timings["sample"] += time.perf_counter() - t
            if chunks.ndim != 3 or chunks.shape[0] != self.n_max:
                raise InputError(f"sample_batch: expected shape ({self.n_max}, K, action_dim), got {chunks.shape}")
            verdicts = self.filter.check_many(chunks, state, use_verifier=use_verifier, use_repair=False)
        except Exception as error:  # a failed batch is N rejected candidates: the step still decides (hold)
            return [_invalid_candidate(f"{type(error).__name__}: {error}")] * self.n_max
        for verdict in verdicts:
            _add_timings(timings, verdict)
        return verdicts

    def _fallback(
        self,
        verdicts: list[Verdict],
        logs: list[CandidateLog],
        state: State,
        use_verifier: bool,
        timings: dict[str, float],
    ) -> Decision:
        repairs = self.filter.repair_rejected(verdicts, state, use_verifier=use_verifier, max_repaired=self.max_repairs)
        pool: list[tuple[int, Verdict]] = [(i, v) for i, v in enumerate(verdicts)]
        for i, repaired in enumerate(repairs):
            if repaired is not None:
                _add_timings(timings, repaired)
                if repaired.info.get("kinematic_passed", False):
                    pool.append((i, repaired))
                    logs.append(_log(i, repaired))
        admissible = [(i, v) for i, v in pool if v.info.get("kinematic_passed", False)]
        common = {"attempts": len(verdicts), "used_verifier": use_verifier, "used_fallback": True, "candidates": logs}
        chosen: tuple[int, Verdict] | None = None
        if use_verifier:
            # Only candidates with a valid score compete: a verifier fault is never a reason to execute.
            scored = [(i, v) for i, v in admissible if v.a_hat is not None and v.info.get("verifier") != "fault"]
            if scored:
                values = np.array([v.a_hat for _, v in scored], dtype=np.float64)
                ties = np.flatnonzero(values == values.max())
                chosen = scored[int(ties[0] if len(ties) == 1 else self.rng.choice(ties))]
        else:
            # Without scores every kinematically admissible verdict passed, and only repairs reach the fallback.
            passing = [(i, v) for i, v in admissible if v.passed]
            chosen = passing[0] if passing else None
        if chosen is None:
            return self._hold(verdicts, state, timings, common)
        index, verdict = chosen
        return Decision(
            chunk=np.asarray(verdict.chunk),
            verdict=verdict,
            used_repair=bool(verdict.info.get("repaired", False)),
            info={"reason": "argmax_a_hat" if use_verifier else "repair", "index": index},
            **common,  # type: ignore[arg-type]
        )

    def _hold(self, verdicts: list[Verdict], state: State, timings: dict[str, float], common: dict) -> Decision:
        lengths = [len(np.asarray(v.chunk)) for v in verdicts if v.chunk is not None]
        n_steps = lengths[0] if lengths else 1  # no valid candidate: the shortest hold
        chunk = self.filter.hold(state, n_steps)
        t = time.perf_counter()
        verdict = self.filter.checker.check(chunk, state)
        timings["kinematic"] += time.perf_counter() - t
        verdict.info["hold"] = True
        verdict.info["kinematic_passed"] = verdict.passed
        return Decision(chunk=chunk, verdict=verdict, used_hold=True, info={"reason": "hold"}, **common)

    def _imagine(self, decision: Decision, state: State, timings: dict[str, float]) -> None:
        """Gate the world model: only the chosen chunk, never a hold or a truncated rollout's best guess."""
        if decision.used_hold:
            decision.truncated = True
        elif decision.used_fallback and self.tau_trunc is not None:
            a_hat = decision.verdict.a_hat
            decision.truncated = a_hat is None or not a_hat >= self.tau_trunc
        rejected = sum(1 for c in decision.candidates if not c.passed)
        if self.world_model is None:
            return
        t = time.perf_counter()
        decision.predicted_state = gated_predict(
            self.world_model, state, decision.chunk, not decision.truncated, self.gate, rejected
        )
        timings["world_model"] += time.perf_counter() - t


def _add_timings(timings: dict[str, float], verdict: Verdict) -> None:
    for key in ("kinematic", "verifier", "repair"):
        timings[key] += float(verdict.timings.get(key, 0.0))
