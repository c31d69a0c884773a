"""The layered safety filter: kinematic precheck, learned verifier, OSQP repair, composed into one verdict.

For one chunk :math:`a^K` from state :math:`x_t`:

1. the kinematic precheck (:class:`~safefilter.KinematicChecker`) decides admissibility;
2. an admissible chunk goes to the learned verifier, which gives the safety confidence :math:`p` and the predicted
   advantage :math:`\\hat A`; it passes when

   .. math::

       p \\ge \\tau_p ;

3. a chunk the kinematic layer rejects goes to the repair (:class:`~safefilter.Repair`), which returns a chunk only
   once it has passed the full kinematic check; the repaired chunk then goes through the verifier too.

The filter fails closed: a verifier that raises, returns the wrong shape, a non-finite value or a p outside [0, 1],
or that takes longer than ``verifier_budget_s``, rejects the chunk with a ``verifier_fault`` reason (with
``verifier_deadline=True``, ``check`` returns at the budget instead of waiting for the late call). A repair that
raises rejects the chunk as unrepaired.

Every verdict's ``info`` says what each layer did (``info["kinematic_passed"]`` is True only when ``Verdict.chunk`` is
a chunk that the full kinematic check passed, original or repaired); its ``timings`` hold seconds per layer under
``kinematic``, ``verifier``, ``repair`` and their ``total``.

:meth:`SafetyFilter.from_pretrained` loads a pretrained filter folder (:mod:`safefilter.pretrained`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from safefilter.core import (
    InputError,
    State,
    Status,
    Verdict,
    Violation,
    ViolationKind,
    check_int,
    check_probability,
    check_real,
)
from safefilter.deadline import DeadlineRunner, Outcome
from safefilter.kinematic.action_space import ActionSpace
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.features import features_of_many
from safefilter.kinematic.hold import hold_chunks
from safefilter.kinematic.repair import Repair
from safefilter.kinematic.robot import Robot
from safefilter.paths import DEFAULT_FILTER
from safefilter.pretrained import filter_parts
from safefilter.scheduler.compatibility import (
    check_chunk_len,
    check_state_has,
    check_state_image,
    check_verifier_fits,
    required_obs,
)


class Verifier(Protocol):
    """The learned layer, duck-typed.

    Attributes:
        tau_p: The default acceptance threshold on p.
    """

    tau_p: float

    def score(self, chunks: np.ndarray, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Safety confidence p (N,) in [0, 1] and predicted advantage Â (N,) for chunks (N, K, action_dim)."""
        ...


class SafetyFilter:
    """Kinematic precheck, learned verifier and repair, composed; fails closed.

    Args:
        checker: The kinematic precheck.
        verifier: The learned verifier (``score`` and ``tau_p``), or None for a model-based filter. It must fit
            the checker (:func:`~safefilter.scheduler.compatibility.check_verifier_fits`: robot, action space, dt,
            action width); when it runs, each State must carry the observations it reads and each chunk its K.
        repair: The repair of near-misses, or None. It must repair against ``checker``.
        tau_p: Acceptance threshold on p; defaults to ``verifier.tau_p``.
        verifier_budget_s: Longest a verifier call may take [s]; a slower call rejects its chunks
            (``verifier_fault``). None: no budget.
        verifier_deadline: How the budget is enforced. False: the call runs in the caller's thread and its result
            is discarded once it returns late, so ``check`` takes as long as the verifier does. True: the call
            runs on a worker thread (:class:`~safefilter.deadline.DeadlineRunner`) and ``check`` stops waiting at
            the budget, so the decision is on time; the late call runs on in the background, and until it ends
            every further verifier call is refused at once (``verifier_fault``: busy).
    """

    def __init__(
        self,
        checker: KinematicChecker,
        verifier: Verifier | None = None,
        repair: Repair | None = None,
        tau_p: float | None = None,
        verifier_budget_s: float | None = None,
        verifier_deadline: bool = False,
    ) -> None:
        if not isinstance(checker, KinematicChecker):
            raise InputError(f"checker: expected a KinematicChecker, got {type(checker).__name__}")
        if repair is not None and getattr(repair, "checker", None) is not checker:
            raise InputError("repair: expected a Repair built on this filter's checker")
        if verifier is not None and not callable(getattr(verifier, "score", None)):
            raise InputError(f"verifier: expected an object with score(chunks, state), got {type(verifier).__name__}")
        if verifier is not None:
            check_verifier_fits(checker, verifier)
        if tau_p is None and verifier is not None:
            if not hasattr(verifier, "tau_p"):
                raise InputError("tau_p: not given, and the verifier has no tau_p attribute")
            tau_p = verifier.tau_p
        self.tau_p = None if tau_p is None else check_probability(tau_p, "tau_p")
        if verifier_budget_s is not None:
            verifier_budget_s = check_real(verifier_budget_s, "verifier_budget_s", 0.0, open_minimum=True)
        self.checker = checker
        self.verifier = verifier
        self.repair = repair
        if not isinstance(verifier_deadline, bool):
            raise InputError(f"verifier_deadline: expected True or False, got {verifier_deadline!r}")
        if verifier_deadline and verifier_budget_s is None:
            raise InputError("verifier_deadline: needs verifier_budget_s, the deadline [s]")
        self.verifier_budget_s = verifier_budget_s
        self._deadline = DeadlineRunner("safefilter-verifier") if verifier_deadline else None
        self.verifier_calls = 0
        self._verifier_obs = required_obs(verifier) if verifier is not None else ()
        self._verifier_chunk_len = getattr(verifier, "chunk_len", None)
        # A verifier that reads the precheck's margins gets them from this filter's own kinematic verdicts.
        self._reads_features = bool(getattr(verifier, "reads_precheck_features", False))

    @property
    def robot(self) -> Robot:
        return self.checker.robot

    @property
    def action_space(self) -> ActionSpace:
        return self.checker.action_space

    @property
    def uses_image(self) -> bool:
        """Whether the filter's verifier reads the camera: then every :class:`State` passed to :meth:`check` with
        the verifier on must carry ``image`` (an (H, W, 3) uint8 array), or the check raises
        :class:`InputError`."""
        return bool(getattr(self.verifier, "uses_image", False))

    # ------------------------------------------------------------------------------------------- checking
    def check(self, chunk: object, state: State, use_verifier: bool = True, use_repair: bool = True) -> Verdict:
        """Run the layers on one chunk. Malformed input raises :class:`~safefilter.InputError`.

        Args:
            chunk: The chunk (K, action_dim) in the checker's action space.
            state: The current state.
            use_verifier: Run the learned layer (the scheduler turns it off during warm-up).
            use_repair: Repair a kinematic reject (the scheduler defers repair to its fallback).
        """
        return self._after_kinematics([self.checker.check(chunk, state)], state, use_verifier, use_repair)[0]

    def check_many(
        self,
        chunks: Sequence[object] | np.ndarray,
        state: State,
        use_verifier: bool = True,
        use_repair: bool = True,
    ) -> list[Verdict]:
        """Run the layers on candidates from one state: one verifier call for all admissible chunks.

        The kinematic layer reuses its start-state cache across the candidates; the repaired chunks join the
        admissible ones in the same verifier call.
        """
        return self._after_kinematics(self.checker.check_many(chunks, state), state, use_verifier, use_repair)

    def repair_rejected(
        self,
        verdicts: Sequence[Verdict],
        state: State,
        use_verifier: bool = True,
        max_repaired: int | None = None,
    ) -> list[Verdict | None]:
        """Repair the kinematic rejects among earlier verdicts of this filter, and verify the repairs in one call.

        Args:
            verdicts: Verdicts that :meth:`check` or :meth:`check_many` gave for ``state`` with ``use_repair=False``.
            state: The same state.
            use_verifier: Run the learned layer on the repaired chunks.
            max_repaired: Stop once this many repairs have succeeded, taking the rejects in the order given (a
                failed repair does not count; most fail in microseconds, a successful collision repair can take
                milliseconds). None: repair every reject.

        Returns:
            One entry per verdict: None where there was nothing to repair (the kinematic layer passed it, no repair
            is set, or ``max_repaired`` was reached before it); otherwise the repaired chunk's verdict, or a
            rejection saying why the repair failed. Their ``timings["kinematic"]`` is 0: that check was spent (and
            counted) in the earlier verdict.
        """
        if max_repaired is not None:
            max_repaired = check_int(max_repaired, "max_repaired", minimum=1)
        out: list[Verdict | None] = [None] * len(verdicts)
        if self.repair is None:
            return out
        # A candidate that could not be checked (no kinematic verdict) has nothing a repair could start from.
        indices = [
            i
            for i, v in enumerate(verdicts)
            if not v.info.get("kinematic_passed", True) and "kinematic_verdict" in v.info
        ]
        kinematic = [verdicts[i].info["kinematic_verdict"] for i in indices]
        repairs, repair_time = self._repair_rejects(kinematic, state, max_repaired)
        tried = [j for j, r in enumerate(repairs) if r is not None]
        repaired = self._verify_and_compose(
            [kinematic[j] for j in tried],
            [repairs[j] for j in tried],
            repair_time[tried],
            state,
            use_verifier,
            kinematic_counted=True,
        )
        for j, verdict in zip(tried, repaired):
            out[indices[j]] = verdict
        return out

    # ------------------------------------------------------------------------------------------- layers
    def _after_kinematics(
        self, kinematic: list[Verdict], state: State, use_verifier: bool, use_repair: bool
    ) -> list[Verdict]:
        if use_repair:
            repairs, repair_time = self._repair_rejects(kinematic, state, None)
        else:
            repairs, repair_time = [None] * len(kinematic), np.zeros(len(kinematic))
        return self._verify_and_compose(kinematic, repairs, repair_time, state, use_verifier)

    def _repair_rejects(
        self, kinematic: list[Verdict], state: State, max_repaired: int | None
    ) -> tuple[list[Verdict | None], np.ndarray]:
        """The repair of each kinematic reject, in order, until ``max_repaired`` succeeded; and their seconds."""
        n = len(kinematic)
        repairs: list[Verdict | None] = [None] * n
        repair_time = np.zeros(n)
        if self.repair is None:
            return repairs, repair_time
        succeeded = 0
        for i, verdict in enumerate(kinematic):
            if verdict.passed:
                continue
            if max_repaired is not None and succeeded >= max_repaired:
                break
            start = time.perf_counter()
            repairs[i] = self._repair(verdict, state)
            repair_time[i] = time.perf_counter() - start
            succeeded += repairs[i].status == Status.REPAIRED
        return repairs, repair_time

    def _verify_and_compose(
        self,
        kinematic: list[Verdict],
        repairs: list[Verdict | None],
        repair_time: np.ndarray,
        state: State,
        use_verifier: bool,
        kinematic_counted: bool = False,
    ) -> list[Verdict]:
        if use_verifier and self.verifier is not None:
            # Input the verifier cannot read is malformed input, said plainly, not a verifier_fault on every call.
            check_state_has(state, self._verifier_obs)
            if self.uses_image:
                check_state_image(state, getattr(self.verifier, "image_size", None))
            for verdict in kinematic:
                if verdict.chunk is not None:
                    check_chunk_len(self._verifier_chunk_len, len(verdict.chunk), "the verifier")
        n = len(kinematic)
        admissible: list[Verdict | None] = [
            v if v.passed else (r if r is not None and r.status == Status.REPAIRED else None)
            for v, r in zip(kinematic, repairs)
        ]
        run_verifier = use_verifier and self.verifier is not None
        scores: list[tuple[float | None, float | None, str | None]] = [(None, None, None)] * n
        verifier_time = np.zeros(n)
        if run_verifier:
            scored = [i for i, v in enumerate(admissible) if v is not None]
            if scored:
                chosen = [admissible[i] for i in scored]
                results, elapsed = self._score([v.chunk for v in chosen], state, chosen)  # type: ignore[union-attr,misc]
                for i, result in zip(scored, results):
                    scores[i] = result
                    verifier_time[i] = elapsed / len(scored)  # the batched call's time, shared evenly
        out = []
        for i in range(n):
            kinematic_time = 0.0 if kinematic_counted else float(kinematic[i].timings.get("total", 0.0))
            timings = {
                "kinematic": kinematic_time,
                "verifier": float(verifier_time[i]),
                "repair": float(repair_time[i]),
            }
            timings["total"] = sum(timings.values())
            out.append(self._compose(kinematic[i], repairs[i], admissible[i], scores[i], run_verifier, timings))
        return out

    def _repair(self, verdict: Verdict, state: State) -> Verdict:
        assert self.repair is not None
        try:
            repaired = self.repair.repair(verdict.chunk, state, verdict)
        except Exception as error:  # fail closed: a crashing repair leaves the chunk rejected
            return Verdict.reject(
                list(verdict.reasons),
                chunk=verdict.chunk,
                waypoints=verdict.waypoints,
                info={"repair_failure": "error", "repair_detail": f"{type(error).__name__}: {error}"},
            )
        # The repair's contract: a repaired chunk has passed the full kinematic check. Hold it to that, and check
        # it again here: a repair (or a subclass) that claims success for a chunk that fails is not believed.
        if repaired.status == Status.REPAIRED and (repaired.chunk is None or repaired.reasons or not repaired.passed):
            return Verdict.reject(list(verdict.reasons), chunk=verdict.chunk, info={"repair_failure": "contract"})
        if repaired.passed:
            recheck = self.checker.check(repaired.chunk, state)
            if not recheck.passed:
                return Verdict.reject(
                    list(recheck.reasons),
                    chunk=verdict.chunk,
                    waypoints=verdict.waypoints,
                    info={"repair_failure": "recheck", "repair_detail": "the repaired chunk fails the kinematic check"},
                )
        return repaired

    def _score(
        self, chunks: list[np.ndarray], state: State, verdicts: list[Verdict]
    ) -> tuple[list[tuple[float | None, float | None, str | None]], float]:
        """One verifier call per chunk shape (one call in all for equal shapes): (p, Â, fault) each, and seconds.

        ``verdicts`` are the chunks' passing kinematic verdicts, whose margins a verifier may read.
        """
        assert self.verifier is not None
        results: list[tuple[float | None, float | None, str | None]] = [(None, None, None)] * len(chunks)
        groups: dict[tuple[int, ...], list[int]] = {}
        for i, chunk in enumerate(chunks):
            groups.setdefault(np.shape(chunk), []).append(i)
        start = time.perf_counter()
        for indices in groups.values():
            batch = np.stack([np.asarray(chunks[i], dtype=np.float64) for i in indices])
            features = None
            if self._reads_features:
                try:
                    features = features_of_many(self.checker, [verdicts[i] for i in indices], state)
                except Exception as error:  # fail closed: no margins, no score
                    for i in indices:
                        results[i] = (None, None, f"precheck features failed: {type(error).__name__}: {error}")
                    continue
            for i, result in zip(indices, self._score_batch(batch, state, features)):
                results[i] = result
        return results, time.perf_counter() - start

    def _score_batch(
        self, batch: np.ndarray, state: State, features: np.ndarray | None = None
    ) -> list[tuple[float | None, float | None, str | None]]:
        assert self.verifier is not None
        n = len(batch)
        start = time.perf_counter()
        self.verifier_calls += 1
        verifier = self.verifier
        extra = {} if features is None else {"precheck_features": features}
        if self._deadline is not None:
            assert self.verifier_budget_s is not None
            outcome, output = self._deadline.run(
                lambda: verifier.score(batch.copy(), state, **extra), self.verifier_budget_s
            )
            if outcome is Outcome.LATE:
                return [(None, None, f"verifier missed its {self.verifier_budget_s * 1e3:.1f} ms deadline")] * n
            if outcome is Outcome.BUSY:
                return [(None, None, "verifier busy: a call that missed its deadline is still running")] * n
            if outcome is Outcome.RAISED:
                return [(None, None, f"verifier raised {type(output).__name__}: {output}")] * n
        else:
            try:
                output = verifier.score(batch.copy(), state, **extra)
            except Exception as error:  # fail closed: any verifier error rejects its chunks
                return [(None, None, f"verifier raised {type(error).__name__}: {error}")] * n
        elapsed = time.perf_counter() - start
        if self.verifier_budget_s is not None and elapsed > self.verifier_budget_s:
            return [
                (None, None, f"verifier took {elapsed * 1e3:.1f} ms > budget {self.verifier_budget_s * 1e3:.1f} ms")
            ] * n
        try:
            if not isinstance(output, (tuple, list)) or len(output) != 2:
                raise ValueError("expected a pair (p, a_hat)")
            p, a_hat = (np.asarray(x) for x in output)
            for name, values in (("p", p), ("a_hat", a_hat)):
                # Only real numbers count: a string "0.99" or a bool True is a fault, never coerced into a pass.
                if values.dtype.kind not in "fiu":
                    raise ValueError(f"expected real numbers for {name}, got dtype {values.dtype}")
            p, a_hat = p.astype(np.float64), a_hat.astype(np.float64)
            if p.shape != (n,) or a_hat.shape != (n,):
                raise ValueError(f"expected p and a_hat of shape ({n},), got {p.shape} and {a_hat.shape}")
        except (TypeError, ValueError, RuntimeError) as error:
            return [(None, None, f"verifier output malformed: {error}")] * n
        results: list[tuple[float | None, float | None, str | None]] = []
        for p_i, a_i in zip(p.tolist(), a_hat.tolist()):
            if not (math.isfinite(p_i) and math.isfinite(a_i)):
                results.append((None, None, f"verifier returned non-finite p={p_i}, a_hat={a_i}"))
            elif not 0.0 <= p_i <= 1.0:
                results.append((None, None, f"verifier returned p={p_i} outside [0, 1]"))
            else:
                results.append((p_i, a_i, None))
        return results

    def _compose(
        self,
        kinematic: Verdict,
        repaired: Verdict | None,
        admissible: Verdict | None,
        score: tuple[float | None, float | None, str | None],
        ran_verifier: bool,
        timings: dict[str, float],
    ) -> Verdict:
        layer_reasons: dict[str, list[Violation]] = {"kinematic": list(kinematic.reasons), "verifier": []}
        info: dict[str, Any] = {
            "kinematic_verdict": kinematic,
            "kinematic_passed": admissible is not None,
            "repaired": admissible is not None and admissible is repaired,
            "layer_reasons": layer_reasons,
            "kinematic_timings": dict(kinematic.timings),
        }
        if repaired is not None:
            info["repair"] = repaired.info
            if repaired.status != Status.REPAIRED:
                info["repair_failure"] = repaired.info.get("repair_failure", "unknown")
        if admissible is None:
            info["verifier"] = "not run"
            return Verdict.reject(
                list(kinematic.reasons),
                flags=kinematic.flags,
                min_distance=kinematic.min_distance,
                timings=timings,
                chunk=kinematic.chunk,
                waypoints=kinematic.waypoints,
                info=info,
            )
        common: dict[str, Any] = {
            "flags": admissible.flags,
            "min_distance": admissible.min_distance,
            "timings": timings,
            "chunk": admissible.chunk,
            "waypoints": admissible.waypoints,
        }
        status = Status.REPAIRED if info["repaired"] else Status.PASS
        if not ran_verifier:
            info["verifier"] = "skipped"
            return Verdict(passed=True, status=status, info=info, **common)
        p, a_hat, fault = score
        if fault is not None:
            info["verifier"] = "fault"
            reason = Violation(ViolationKind.VERIFIER_FAULT, step=0, detail=fault)
            layer_reasons["verifier"].append(reason)
            return Verdict.reject([reason], info=info, **common)
        assert p is not None and a_hat is not None and self.tau_p is not None
        if not p >= self.tau_p:
            info["verifier"] = "reject"
            reason = Violation(
                ViolationKind.VERIFIER_REJECT,
                step=0,
                amount=self.tau_p - p,
                detail=f"p={p:.4f} < tau_p={self.tau_p:.4f}",
            )
            layer_reasons["verifier"].append(reason)
            return Verdict.reject([reason], p=p, a_hat=a_hat, info=info, **common)
        info["verifier"] = "pass"
        return Verdict(passed=True, status=status, p=p, a_hat=a_hat, info=info, **common)

    def hold(self, state: State, n_steps: int) -> np.ndarray:
        """The safe-hold chunk in this filter's action space: :func:`hold_chunk`, or, when it fails the kinematic
        check, the first of its alternatives that passes (:func:`hold_chunks`: the fingers held where they are)."""
        chunks = hold_chunks(self.action_space, self.robot, state, n_steps)
        if len(chunks) > 1 and not self.checker.check(chunks[0], state).passed:
            for chunk in chunks[1:]:
                if self.checker.check(chunk, state).passed:
                    return chunk
        return chunks[0]

    # ------------------------------------------------------------------------------------------- checkpoints
    @classmethod
    def from_pretrained(cls, path: str | Path | None = None) -> SafetyFilter:
        """Load a filter from a pretrained filter folder (see :mod:`safefilter.pretrained`).

        Without ``path``, the bundled default (:data:`safefilter.paths.DEFAULT_FILTER`, shipped in the wheel): the
        Panda filter of this project's tasks, whose verifier reads the camera image and the state.

        The folder holds ``filter.json`` (robot preset, action space, scene, margins, thresholds, repair) and,
        when ``"verifier": true``, the learned verifier's checkpoint, loaded by
        ``LearnedVerifier.from_checkpoint(path, robot_hash=...)``.

        Raises:
            CheckpointError: for a missing or malformed ``filter.json`` (or one of another format or version), or a
                robot model that differs from the one the checkpoint was written for.
            InputError: for field values the filter's parts refuse.
        """
        return cls(**filter_parts(DEFAULT_FILTER if path is None else path))

    def __repr__(self) -> str:
        verifier = type(self.verifier).__name__ if self.verifier is not None else None
        return (
            f"SafetyFilter({self.checker!r}, verifier={verifier}, repair={self.repair is not None}, tau_p={self.tau_p})"
        )
