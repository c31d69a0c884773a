"""Property-based: arbitrary arrays, dtypes, NaN, inf, values up to 1e308 and state mutations never pass a chunk that
an independent limit check rejects, and every call returns within its bound.

The independent check below is plain numpy on the robot's declared limits; it shares no code with
:mod:`safefilter.kinematic.limits`. The number of examples is bounded so that the file runs in about a minute.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import safefilter as sf
from safefilter.filter import SafetyFilter
from safefilter.kinematic.repair import Repair

ROBOT = sf.Robot.from_preset("panda")
NQ = ROBOT.nq
DT = 0.05
SCENE = sf.Scene.table_with_boxes(6, seed=0)
CHECKERS = {
    "JointPosition": sf.KinematicChecker(ROBOT, SCENE, sf.JointPosition(dt=DT), margin=0.01),
    "JointDelta": sf.KinematicChecker(ROBOT, SCENE, sf.JointDelta(dt=DT), margin=0.01),
}
REPAIRS = {name: Repair(checker) for name, checker in CHECKERS.items()}
TIME_BOUND_S = {"check": 1.0, "repair": 3.0, "filter": 3.0}
PROPERTY = settings(
    max_examples=40,
    deadline=None,  # the bounds are asserted below, on each call, not on the whole example
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,  # the same examples on every run: a CI failure reproduces here
)


class PassingVerifier:
    """Passes everything: the properties must hold on the model-based layers alone."""

    tau_p = 0.5

    def score(self, chunks: np.ndarray, state: sf.State) -> tuple[np.ndarray, np.ndarray]:
        return np.ones(len(chunks)), np.zeros(len(chunks))


def independent_limits_ok(path: np.ndarray, dq0: np.ndarray | None) -> bool:
    """Position, velocity and acceleration limits on q_0..q_K from the robot's arrays, in plain numpy."""
    tol = 1e-9
    with np.errstate(over="ignore", invalid="ignore"):
        if not np.all(np.isfinite(path)):
            return False
        if not np.all((path >= ROBOT.lower - tol) & (path <= ROBOT.upper + tol)):
            return False
        velocity = np.diff(path, axis=0) / DT
        if not np.all(np.abs(velocity) <= ROBOT.velocity_limit + tol):
            return False
        if dq0 is not None:
            velocity = np.vstack([dq0, velocity])
        acceleration = np.diff(velocity, axis=0) / DT
        return bool(np.all(np.abs(acceleration) <= ROBOT.acceleration_limit + tol))


def independent_path(space: str, chunk: np.ndarray, q0: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        waypoints = chunk if space == "JointPosition" else q0 + np.cumsum(chunk, axis=0)
    return np.vstack([q0, waypoints])


# Values: mostly small motions about a reachable start (so that some chunks pass), mixed with anything a float64
# can hold, NaN and inf included.
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
SMALL = st.floats(-0.02, 0.02)
DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.float16])


@st.composite
def chunks(draw: st.DrawFn, space: str) -> tuple[object, np.ndarray]:
    """A candidate chunk (anything: arrays of any shape and dtype, lists, None), and the start q0."""
    q0 = ROBOT.home + np.array(draw(st.lists(st.floats(-0.3, 0.3), min_size=NQ, max_size=NQ)))
    q0 = np.clip(q0, ROBOT.lower, ROBOT.upper)
    kind = draw(st.sampled_from(["plausible", "plausible", "wild", "shape", "object"]))
    K = draw(st.integers(1, 6))
    if kind == "shape":
        shape = draw(hnp.array_shapes(min_dims=0, max_dims=3, max_side=10))
        return draw(hnp.arrays(draw(DTYPES), shape, elements=st.just(0))), q0
    if kind == "object":
        return draw(st.sampled_from([None, "0.1", [[0.0] * NQ, [0.0]], {"a": 1}, [[None] * NQ]])), q0
    steps = draw(hnp.arrays(np.float64, (K, NQ), elements=SMALL))
    chunk = np.tile(q0, (K, 1)) + np.cumsum(steps, axis=0) if space == "JointPosition" else steps
    if kind == "wild":
        n = draw(st.integers(1, 4))
        for _ in range(n):
            k, j = draw(st.integers(0, K - 1)), draw(st.integers(0, NQ - 1))
            chunk[k, j] = draw(ANY_FLOAT | st.sampled_from([1e6, 1e30, 1e300, 1e308, -1e308]))
        dtype = draw(DTYPES)
        with np.errstate(over="ignore", invalid="ignore"):
            chunk = chunk.astype(dtype)
    return chunk, q0


@st.composite
def states(draw: st.DrawFn, q0: np.ndarray) -> sf.State:
    """A State at q0, with a velocity or not; then an attempted mutation, which must be refused or validated."""
    dq = draw(st.none() | hnp.arrays(np.float64, (NQ,), elements=st.floats(-0.2, 0.2)))
    state = sf.State(q0, dq=dq)
    mutation = draw(st.sampled_from(["none", "write_q", "write_dq", "assign_q", "assign_dq"]))
    value = draw(ANY_FLOAT)
    try:
        if mutation == "write_q":
            state.q[draw(st.integers(0, NQ - 1))] = value
        elif mutation == "write_dq" and state.dq is not None:
            state.dq[:] = value
        elif mutation == "assign_q":
            state.q = np.full(NQ, value)
        elif mutation == "assign_dq":
            state.dq = np.full(NQ, value)
    except (ValueError, sf.InputError):
        pass  # a read-only array or a validated assignment refused it: the state is unchanged
    return state


def _timed(bound_s: float, call: Callable[[], sf.Verdict]) -> sf.Verdict | None:
    start = time.perf_counter()
    try:
        result = call()
    except sf.InputError:
        result = None
    elapsed = time.perf_counter() - start
    assert elapsed < bound_s, f"call took {elapsed:.2f} s > {bound_s} s"
    return result


def _assert_sound(space: str, verdict: sf.Verdict | None, state: sf.State, submitted: object) -> None:
    event("input error" if verdict is None else str(verdict.status))
    if verdict is None or not verdict.passed:
        return
    q0 = np.asarray(state.q)
    assert np.all(np.isfinite(q0)) and (state.dq is None or np.all(np.isfinite(state.dq)))
    executed = np.asarray(verdict.chunk, dtype=np.float64)
    assert independent_limits_ok(independent_path(space, executed, q0), state.dq), "a passed chunk breaks a limit"
    if verdict.status == sf.Status.PASS:
        np.testing.assert_array_equal(executed, np.asarray(submitted, dtype=np.float64))


def _call(layer: str, space: str, chunk: object, state: sf.State) -> Callable[[], sf.Verdict]:
    if layer == "check":
        return lambda: CHECKERS[space].check(chunk, state)
    if layer == "repair":
        return lambda: REPAIRS[space].repair(chunk, state)
    flt = SafetyFilter(CHECKERS[space], PassingVerifier(), REPAIRS[space])
    return lambda: flt.check(chunk, state)


@pytest.mark.parametrize("layer", ["check", "repair", "filter"])
@pytest.mark.parametrize("space", sorted(CHECKERS))
@PROPERTY
@given(data=st.data())
def test_no_layer_passes_what_the_independent_check_rejects(layer: str, space: str, data: st.DataObject) -> None:
    chunk, q0 = data.draw(chunks(space))
    state = data.draw(states(q0))
    verdict = _timed(TIME_BOUND_S[layer], _call(layer, space, chunk, state))
    _assert_sound(space, verdict, state, chunk)
