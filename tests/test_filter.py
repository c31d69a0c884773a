"""SafetyFilter on the real kinematic checker (Panda, table scene) with tiny fixed-output verifiers."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

import safefilter as sf
from safefilter.filter import SafetyFilter
from safefilter.kinematic.hold import hold_chunk
from safefilter.kinematic.repair import Repair

torch.set_num_threads(1)
K = 5


class FixedVerifier:
    """Returns the same (p, Â) for every chunk; records the batches it saw."""

    def __init__(self, p: float, a_hat: float, tau_p: float = 0.5) -> None:
        self.p, self.a_hat, self.tau_p = p, a_hat, tau_p
        self.batches: list[np.ndarray] = []

    def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
        self.batches.append(chunks.copy())
        return np.full(len(chunks), self.p), np.full(len(chunks), self.a_hat)


class BrokenVerifier:
    """Misbehaves in the way named by ``how``."""

    tau_p = 0.5

    def __init__(self, how: str) -> None:
        self.how = how

    def score(self, chunks: np.ndarray, state: sf.State) -> object:
        n = len(chunks)
        if self.how == "raise":
            raise RuntimeError("boom")
        if self.how == "slow":
            time.sleep(0.03)
            return np.ones(n), np.ones(n)
        if self.how == "nan":
            return np.full(n, np.nan), np.ones(n)
        if self.how == "inf_a_hat":
            return np.ones(n), np.full(n, np.inf)
        if self.how == "shape":
            return np.ones(n + 1), np.ones(n + 1)
        if self.how == "range":
            return np.full(n, 1.5), np.ones(n)
        if self.how == "not_a_pair":
            return np.ones(n)
        if self.how == "string_p":
            return np.full(n, "0.99"), np.ones(n)
        if self.how == "bool_p":
            return np.full(n, True), np.ones(n)
        if self.how == "object_p":
            return [0.99] * (n - 1) + [None], np.ones(n)
        raise AssertionError(self.how)


@pytest.fixture(scope="module")
def setup() -> tuple[sf.KinematicChecker, Repair, np.ndarray]:
    robot = sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(robot, sf.Scene.table_with_boxes(10, seed=0), sf.JointPosition(dt=0.05), margin=0.01)
    q0 = robot.home.copy()
    q0[6] = robot.upper[6] - 0.025  # the wrist 25 mm below its limit: room for a near-miss
    return checker, Repair(checker), q0


def still(q0: np.ndarray) -> np.ndarray:
    return np.repeat(q0[None], K, axis=0)


def near_miss(robot: sf.Robot, q0: np.ndarray) -> np.ndarray:
    """The wrist creeping 10 mm past its upper limit (0.14 rad/s): within the repair's radii."""
    chunk = still(q0)
    chunk[:, 6] = q0[6] + np.linspace(0.0, 1.0, K + 1)[1:] * (robot.upper[6] + 0.01 - q0[6])
    return chunk


def far_miss(q0: np.ndarray) -> np.ndarray:
    chunk = still(q0)
    # 60 rad/s, and 0.45 rad past the shoulder's limit: far beyond the repair's radii (a jump inside the limits
    # would be retimed, whatever its speed).
    chunk[2:, 1] += 3.0
    return chunk


def test_admissible_chunk_passes_with_scores_and_timings(setup: tuple) -> None:
    checker, repair, q0 = setup
    verifier = FixedVerifier(0.8, 0.3)
    verdict = SafetyFilter(checker, verifier, repair).check(still(q0), sf.State(q0))
    assert verdict.passed and verdict.status == sf.Status.PASS and verdict.reasons == []
    assert (verdict.p, verdict.a_hat) == (0.8, 0.3)
    np.testing.assert_array_equal(verdict.chunk, still(q0))
    assert set(verdict.timings) == {"kinematic", "verifier", "repair", "total"} and verdict.timings["repair"] == 0
    assert verdict.timings["total"] == pytest.approx(sum(verdict.timings[k] for k in ("kinematic", "verifier")))
    assert verdict.info["kinematic_passed"] and verdict.info["verifier"] == "pass" and not verdict.info["repaired"]
    assert len(verifier.batches) == 1 and verifier.batches[0].shape == (1, K, 9)


def test_threshold_is_inclusive(setup: tuple) -> None:
    checker, _, q0 = setup
    assert SafetyFilter(checker, FixedVerifier(0.5, 0.0)).check(still(q0), sf.State(q0)).passed
    verdict = SafetyFilter(checker, FixedVerifier(0.45, -1.0)).check(still(q0), sf.State(q0))
    assert not verdict.passed and verdict.status == sf.Status.REJECT
    assert [v.kind for v in verdict.reasons] == [sf.ViolationKind.VERIFIER_REJECT]
    assert verdict.reasons[0].amount == pytest.approx(0.05)
    assert (verdict.p, verdict.a_hat) == (0.45, -1.0) and verdict.info["kinematic_passed"]
    # tau_p given explicitly overrides the verifier's own.
    assert SafetyFilter(checker, FixedVerifier(0.45, 0.0), tau_p=0.45).check(still(q0), sf.State(q0)).passed


def test_kinematic_reject_never_reaches_the_verifier(setup: tuple) -> None:
    checker, repair, q0 = setup
    verifier = FixedVerifier(1.0, 1.0)
    verdict = SafetyFilter(checker, verifier, repair).check(far_miss(q0), sf.State(q0))
    assert not verdict.passed and verifier.batches == []
    assert {v.kind for v in verdict.reasons} >= {sf.ViolationKind.VELOCITY_LIMIT}
    assert verdict.info["repair_failure"] == "not a near-miss" and not verdict.info["kinematic_passed"]
    assert verdict.info["layer_reasons"]["kinematic"] == verdict.reasons


@pytest.mark.parametrize(
    "how", ["raise", "slow", "nan", "inf_a_hat", "shape", "range", "not_a_pair", "string_p", "bool_p", "object_p"]
)
def test_faulty_verifier_rejects(setup: tuple, how: str) -> None:
    checker, repair, q0 = setup
    flt = SafetyFilter(checker, BrokenVerifier(how), repair, verifier_budget_s=0.01)
    verdict = flt.check(still(q0), sf.State(q0))
    assert not verdict.passed and verdict.status == sf.Status.REJECT
    assert [v.kind for v in verdict.reasons] == [sf.ViolationKind.VERIFIER_FAULT]
    assert verdict.p is None and verdict.a_hat is None and verdict.info["verifier"] == "fault"
    assert verdict.info["kinematic_passed"]  # the fault is the learned layer's, the chunk itself was admissible


def test_repaired_chunk_goes_through_the_verifier(setup: tuple) -> None:
    checker, repair, q0 = setup
    robot, state = checker.robot, sf.State(q0)
    chunk = near_miss(robot, q0)
    verifier = FixedVerifier(0.9, 0.2)
    verdict = SafetyFilter(checker, verifier, repair).check(chunk, state)
    assert verdict.passed and verdict.status == sf.Status.REPAIRED and verdict.reasons == []
    assert verdict.info["repaired"] and verdict.info["kinematic_passed"] and verdict.timings["repair"] > 0
    kinds = {v.kind for v in verdict.info["layer_reasons"]["kinematic"]}
    # The original chunk's reasons are kept: it ends past the wrist's limit, still moving outward.
    assert kinds == {sf.ViolationKind.JOINT_LIMIT, sf.ViolationKind.BRAKING}
    assert not np.allclose(verdict.chunk, chunk) and checker.check(verdict.chunk, state).passed
    assert verdict.chunk[:, 6].max() <= robot.upper[6]
    # The verifier scored the repaired chunk, not the original.
    assert len(verifier.batches) == 1
    np.testing.assert_array_equal(verifier.batches[0][0], verdict.chunk)

    rejecting = SafetyFilter(checker, FixedVerifier(0.1, -0.4), repair).check(chunk, state)
    assert not rejecting.passed and rejecting.info["repaired"] and rejecting.info["kinematic_passed"]
    assert [v.kind for v in rejecting.reasons] == [sf.ViolationKind.VERIFIER_REJECT]
    assert rejecting.a_hat == -0.4 and checker.check(rejecting.chunk, state).passed

    faulty = SafetyFilter(checker, BrokenVerifier("nan"), repair).check(chunk, state)
    assert not faulty.passed and faulty.info["repaired"] and faulty.reasons[0].kind == sf.ViolationKind.VERIFIER_FAULT

    unrepaired = SafetyFilter(checker, verifier, repair).check(chunk, state, use_repair=False)
    assert not unrepaired.passed and not unrepaired.info["kinematic_passed"]


def test_check_many_scores_in_one_call(setup: tuple) -> None:
    checker, repair, q0 = setup
    state = sf.State(q0)
    shifted = still(q0)
    shifted[:, 0] += 0.01
    chunks = [still(q0), far_miss(q0), near_miss(checker.robot, q0), shifted]
    verifier = FixedVerifier(0.7, 0.1)
    flt = SafetyFilter(checker, verifier, repair)
    verdicts = flt.check_many(chunks, state)
    assert [v.status for v in verdicts] == [sf.Status.PASS, sf.Status.REJECT, sf.Status.REPAIRED, sf.Status.PASS]
    assert len(verifier.batches) == 1 and verifier.batches[0].shape == (3, K, 9) and flt.verifier_calls == 1
    singles = [flt.check(c, state) for c in chunks]
    for one, many in zip(singles, verdicts):
        assert one.status == many.status and one.p == many.p
        np.testing.assert_allclose(one.chunk, many.chunk, atol=1e-8)
    # The batched call's time is shared evenly among the three scored chunks.
    shares = [v.timings["verifier"] for v in verdicts]
    assert shares[1] == 0 and shares[0] == shares[2] == shares[3] > 0


def test_repair_rejected_repairs_only_kinematic_rejects(setup: tuple) -> None:
    checker, repair, q0 = setup
    state = sf.State(q0)
    verifier = FixedVerifier(0.2, 0.5)
    flt = SafetyFilter(checker, verifier, repair)
    verdicts = flt.check_many([still(q0), near_miss(checker.robot, q0), far_miss(q0)], state, use_repair=False)
    assert [v.info["kinematic_passed"] for v in verdicts] == [True, False, False]
    repaired = flt.repair_rejected(verdicts, state)
    assert repaired[0] is None and repaired[1] is not None and repaired[2] is not None
    assert repaired[1].info["repaired"] and repaired[1].a_hat == 0.5 and repaired[1].timings["kinematic"] == 0
    assert not repaired[2].info["kinematic_passed"] and repaired[2].info["repair_failure"] == "not a near-miss"
    assert SafetyFilter(checker, verifier).repair_rejected(verdicts, state) == [None, None, None]


def test_repair_rejected_stops_after_max_repaired_successes(setup: tuple) -> None:
    checker, repair, q0 = setup
    state = sf.State(q0)
    verifier = FixedVerifier(0.2, 0.5)
    flt = SafetyFilter(checker, verifier, repair)
    chunks = [far_miss(q0), near_miss(checker.robot, q0), still(q0), near_miss(checker.robot, q0), far_miss(q0)]
    verdicts = flt.check_many(chunks, state, use_repair=False)
    capped = flt.repair_rejected(verdicts, state, max_repaired=1)
    # The far miss before the first success is tried (a failure does not count); nothing after the success is.
    assert capped[0] is not None and capped[0].info["repair_failure"] == "not a near-miss"
    assert capped[1] is not None and capped[1].info["repaired"] and capped[1].a_hat == 0.5
    assert capped[2:] == [None, None, None]
    assert len(verifier.batches[-1]) == 1  # only the repair is scored
    every = flt.repair_rejected(verdicts, state)
    assert every[3] is not None and every[3].info["repaired"] and every[4] is not None
    np.testing.assert_array_equal(every[1].chunk, capped[1].chunk)
    for bad in (0, -1, 1.5, "1"):
        with pytest.raises(sf.InputError, match="max_repaired"):
            flt.repair_rejected(verdicts, state, max_repaired=bad)  # type: ignore[arg-type]


def test_without_verifier_or_with_it_off(setup: tuple) -> None:
    checker, _, q0 = setup
    verdict = SafetyFilter(checker).check(still(q0), sf.State(q0))
    assert verdict.passed and verdict.p is None and verdict.info["verifier"] == "skipped"
    verifier = FixedVerifier(0.0, 0.0)
    verdict = SafetyFilter(checker, verifier).check(still(q0), sf.State(q0), use_verifier=False)
    assert verdict.passed and verifier.batches == []


def test_bad_arguments(setup: tuple) -> None:
    checker, repair, q0 = setup

    class NoThreshold:
        def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
            return np.ones(len(chunks)), np.ones(len(chunks))

    with pytest.raises(sf.InputError, match="tau_p"):
        SafetyFilter(checker, NoThreshold())
    with pytest.raises(sf.InputError, match="tau_p"):
        SafetyFilter(checker, FixedVerifier(1, 1), tau_p=1.5)
    with pytest.raises(sf.InputError, match="verifier_budget_s"):
        SafetyFilter(checker, FixedVerifier(1, 1), verifier_budget_s=0)
    other = sf.KinematicChecker(checker.robot)
    with pytest.raises(sf.InputError, match="repair"):
        SafetyFilter(other, repair=repair)
    with pytest.raises(sf.InputError, match="chunk"):
        SafetyFilter(checker, FixedVerifier(1, 1)).check(np.zeros((K, 3)), sf.State(q0))


def test_hold_chunks(setup: tuple) -> None:
    checker, _, q0 = setup
    robot = checker.robot
    state = sf.State(q0)
    hold = hold_chunk(sf.JointPosition(scale=2.0, offset=0.1), robot, state, 3)
    np.testing.assert_allclose(hold, np.tile((q0 - 0.1) / 2.0, (3, 1)))
    np.testing.assert_array_equal(hold_chunk(sf.JointDelta(), robot, state, 3), np.zeros((3, 9)))
    space = sf.EEDelta()
    half_open = q0.copy()
    half_open[robot.gripper_indices] = 0.01  # open 0.04, closed 0.0: g = 2 * (0.01 - 0.04) / (0 - 0.04) - 1 = 0.5
    hold = hold_chunk(space, robot, sf.State(half_open), 4)
    np.testing.assert_allclose(hold[:, :6], 0.0)
    np.testing.assert_allclose(hold[:, 6], 0.5)
    waypoints = space.waypoints(hold, half_open, robot)
    np.testing.assert_allclose(waypoints, np.tile(half_open, (4, 1)), atol=1e-12)
    # A command-driven grasp is held by repeating the last command, whatever the finger opening says.
    holding = hold_chunk(space, robot, sf.State(half_open, obs={"gripper_command": [1.0]}), 2)
    np.testing.assert_allclose(holding[:, 6], 1.0)


class LyingRepair(Repair):
    """Claims every chunk repaired and returns it unchanged (a repair that lies about its certificate)."""

    def repair(self, chunk: object, state: sf.State, verdict: sf.Verdict | None = None) -> sf.Verdict:
        return sf.Verdict(passed=True, status=sf.Status.REPAIRED, chunk=np.asarray(chunk, dtype=float).copy())


def test_the_filter_rechecks_what_a_repair_returns(setup: tuple) -> None:
    checker, _, q0 = setup
    chunk, state = near_miss(checker.robot, q0), sf.State(q0)
    flt = SafetyFilter(checker, FixedVerifier(0.9, 0.2), LyingRepair(checker))
    verdict = flt.check(chunk, state)
    assert not verdict.passed and verdict.info["repair_failure"] == "recheck"
    assert {v.kind for v in verdict.reasons} == {sf.ViolationKind.JOINT_LIMIT, sf.ViolationKind.BRAKING}
    decision = sf.Scheduler(flt, n_max=2, warmup=0).step(lambda s, i: chunk, state)
    assert not decision.used_repair and decision.used_hold  # the lie is never executed


class SleepyVerifier:
    """Sleeps ``seconds`` per call (a hung or overloaded model), then passes everything."""

    tau_p = 0.5

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.calls = 0

    def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
        self.calls += 1
        time.sleep(self.seconds)
        return np.ones(len(chunks)), np.ones(len(chunks))


def test_a_budget_without_deadline_waits_for_the_late_call(setup: tuple) -> None:
    checker, _, q0 = setup
    flt = SafetyFilter(checker, SleepyVerifier(0.5), verifier_budget_s=0.05)
    start = time.perf_counter()
    verdict = flt.check(still(q0), sf.State(q0))
    assert time.perf_counter() - start >= 0.5  # what the docstring says: the budget alone is not a deadline
    assert not verdict.passed and "> budget 50.0 ms" in verdict.reasons[0].detail


def test_the_deadline_returns_the_decision_on_time_and_refuses_while_the_late_call_runs(setup: tuple) -> None:
    checker, _, q0 = setup
    verifier = SleepyVerifier(1.0)
    flt = SafetyFilter(checker, verifier, verifier_budget_s=0.05, verifier_deadline=True)
    start = time.perf_counter()
    late = flt.check(still(q0), sf.State(q0))
    assert time.perf_counter() - start < 0.5  # the verifier sleeps 1 s; the decision came at the 50 ms deadline
    assert not late.passed and [v.kind for v in late.reasons] == [sf.ViolationKind.VERIFIER_FAULT]
    assert "missed its 50.0 ms deadline" in late.reasons[0].detail
    busy = flt.check(still(q0), sf.State(q0))  # the late call still holds the worker: refused, nothing started
    assert not busy.passed and "busy" in busy.reasons[0].detail and verifier.calls == 1
    time.sleep(1.1)
    verifier.seconds = 0.0
    verdict = flt.check(still(q0), sf.State(q0))  # once it has ended, an on-time verifier is heard again
    assert verdict.passed and verdict.p == 1.0 and verifier.calls == 2


def test_the_deadline_worker_reports_a_raising_verifier(setup: tuple) -> None:
    checker, _, q0 = setup
    flt = SafetyFilter(checker, BrokenVerifier("raise"), verifier_budget_s=0.5, verifier_deadline=True)
    verdict = flt.check(still(q0), sf.State(q0))
    assert not verdict.passed and verdict.reasons[0].detail == "verifier raised RuntimeError: boom"


def test_a_deadline_needs_a_budget(setup: tuple) -> None:
    checker, _, _ = setup
    with pytest.raises(sf.InputError, match="verifier_deadline: needs verifier_budget_s"):
        SafetyFilter(checker, FixedVerifier(1, 1), verifier_deadline=True)
    with pytest.raises(sf.InputError, match="verifier_deadline: expected True or False"):
        SafetyFilter(checker, FixedVerifier(1, 1), verifier_budget_s=0.1, verifier_deadline="yes")


class RaisingRepair(Repair):
    """A repair that crashes."""

    def repair(self, chunk: object, state: sf.State, verdict: sf.Verdict | None = None) -> sf.Verdict:
        raise RuntimeError("solver segfault")


class ContractBreakingRepair(Repair):
    """Says REPAIRED but returns no chunk: a verdict that breaks the repair's contract."""

    def repair(self, chunk: object, state: sf.State, verdict: sf.Verdict | None = None) -> sf.Verdict:
        return sf.Verdict(passed=True, status=sf.Status.REPAIRED, chunk=None)


def _near_miss_through(setup: tuple, repair_class: type[Repair]) -> sf.Verdict:
    """The filter's verdict on the wrist near-miss, repaired by ``repair_class``."""
    checker, _, q0 = setup
    flt = SafetyFilter(checker, FixedVerifier(0.9, 0.2), repair_class(checker))
    return flt.check(near_miss(checker.robot, q0), sf.State(q0))


def test_a_raising_repair_leaves_the_chunk_rejected(setup: tuple) -> None:
    verdict = _near_miss_through(setup, RaisingRepair)
    assert not verdict.passed and verdict.status == sf.Status.REJECT
    assert verdict.info["repair_failure"] == "error"
    assert verdict.info["repair"]["repair_detail"] == "RuntimeError: solver segfault"
    assert {v.kind for v in verdict.reasons} == {sf.ViolationKind.JOINT_LIMIT, sf.ViolationKind.BRAKING}


def test_a_repair_breaking_its_contract_is_not_believed(setup: tuple) -> None:
    verdict = _near_miss_through(setup, ContractBreakingRepair)
    assert not verdict.passed and verdict.status == sf.Status.REJECT
    assert verdict.info["repair_failure"] == "contract"


def test_a_hold_whose_closing_fingers_would_collide_holds_them_where_they_are(panda: sf.Robot) -> None:
    """The gripper straddles a thin plate with its fingers closing: repeating the close command runs a finger into
    the plate, so the filter holds with the fingers braked at their opening, which the check passes."""
    from safefilter.kinematic.hold import hold_chunks

    q = panda.home.copy()
    q[panda.gripper_indices] = 0.03
    tcp = panda.frame_pose(q)
    plate = tcp.copy()
    plate[:3, 3] = tcp[:3, 3] - 0.01 * tcp[:3, 2]  # between the finger pads, thin across the closing direction
    scene = sf.Scene().add_box("plate", (0.02, 0.004, 0.02), plate)  # 28 mm from each finger, 17 mm from the hand
    checker = sf.KinematicChecker(panda, scene, sf.EEDelta(), margin=0.005)
    dq = np.zeros(panda.nq)
    dq[panda.gripper_indices] = -0.2  # closing at 0.2 m/s
    state = sf.State(q, dq=dq, obs={"gripper_command": [1.0]})
    repeated, held = hold_chunks(checker.action_space, panda, state, 5)
    assert np.all(repeated[:, 6] == 1.0) and np.allclose(held[:, 6], -0.5)  # opening 0.03 of 0.04: g = -0.5
    assert not checker.check(repeated, state).passed and checker.check(held, state).passed
    np.testing.assert_array_equal(SafetyFilter(checker).hold(state, 5), held)
    # Where the repeated command is admissible it stays the hold.
    free = sf.KinematicChecker(panda, sf.Scene(), sf.EEDelta(), margin=0.005)
    np.testing.assert_array_equal(SafetyFilter(free).hold(state, 5), repeated)
