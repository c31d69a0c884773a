"""Core records: State validation and the Verdict's fail-closed invariants."""

from __future__ import annotations

import re

import numpy as np
import pytest

import safefilter as sf
from safefilter.core import as_float_array


def test_input_error_is_value_error() -> None:
    assert issubclass(sf.InputError, ValueError)


@pytest.mark.parametrize(
    ("q", "message"),
    [
        ([0.0, np.nan], "finite"),
        ([0.0, np.inf], "finite"),
        ("abc", "numeric array"),
        ([[0.0, 1.0]], "shape"),
        (np.array(["a", "b"]), "dtype"),
        (None, "numeric array"),
    ],
)
def test_state_rejects_malformed_q(q: object, message: str) -> None:
    with pytest.raises(sf.InputError, match=message) as error:
        sf.State(q)  # type: ignore[arg-type]
    assert "state.q" in str(error.value)


def test_state_rejects_dq_of_wrong_size_and_bad_t() -> None:
    with pytest.raises(sf.InputError, match=r"state\.dq.*shape \(3\)"):
        sf.State(np.zeros(3), dq=np.zeros(2))
    with pytest.raises(sf.InputError, match="state.t"):
        sf.State(np.zeros(3), t=-1)
    with pytest.raises(sf.InputError, match="state.image"):
        sf.State(np.zeros(3), image=np.zeros((4, 4)))


def test_state_copies_q() -> None:
    q = np.zeros(3)
    state = sf.State(q)
    q[0] = 1.0
    assert state.q[0] == 0.0


def test_verdict_cannot_pass_with_reasons() -> None:
    reason = sf.Violation(sf.ViolationKind.JOINT_LIMIT, step=1, joint="j", amount=0.1)
    with pytest.raises(ValueError):
        sf.Verdict(passed=True, status=sf.Status.PASS, reasons=[reason])
    with pytest.raises(ValueError):
        sf.Verdict(passed=True, status=sf.Status.REJECT)
    verdict = sf.Verdict.reject([reason])
    assert not verdict.passed and verdict.status == "reject"
    assert "joint_limit at step 1: j" in verdict.summary()


def test_as_float_array_accepts_ints_and_any_sizes() -> None:
    out = as_float_array([[1, 2], [3, 4]], "x", (None, 2))
    assert out.dtype == np.float64 and out.shape == (2, 2)
    with pytest.raises(sf.InputError, match=r"x: expected shape \(any, 3\)"):
        as_float_array([[1, 2]], "x", (None, 3))


def test_state_obs_are_flat_float_arrays_and_malformed_ones_raise() -> None:
    State, InputError = sf.State, sf.InputError
    state = State(q=np.zeros(3), obs={"goal": [0.1, 0.2, 0.3], "ee_pose": np.ones((1, 7))})
    assert state.obs["goal"].shape == (3,) and state.obs["ee_pose"].shape == (7,)
    assert State(q=np.zeros(3)).obs == {}
    for bad, needle in (({"goal": "abc"}, "state.obs['goal']"), ({"goal": [np.nan]}, "finite"), ([1.0], "mapping")):
        with pytest.raises(InputError, match=re.escape(needle)):
            State(q=np.zeros(3), obs=bad)


def test_a_state_cannot_be_mutated_into_an_invalid_one() -> None:
    state = sf.State(q=np.zeros(9), dq=np.zeros(9), image=np.zeros((4, 4, 3), np.uint8), obs={"goal": [1.0, 2.0, 3.0]})
    for array in (state.q, state.dq, state.image, state.obs["goal"]):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = np.nan
    with pytest.raises(sf.InputError, match="state.q: expected finite values"):
        state.q = np.full(9, np.nan)
    with pytest.raises(sf.InputError, match="state.dq: expected finite values"):
        state.dq = np.full(9, np.nan)
    with pytest.raises(sf.InputError, match=r"state.q: expected shape \(9,\) to match state.dq"):
        state.q = np.zeros(7)
    with pytest.raises(sf.InputError, match="state.t"):
        state.t = -1
    with pytest.raises(sf.InputError, match="state.obs"):
        state.obs = {"goal": [np.inf]}
    with pytest.raises(AttributeError, match="no field 'qq'"):
        state.qq = np.zeros(9)
    state.q = np.ones(9)  # a valid assignment is validated and stored read-only too
    assert state.q.tolist() == [1.0] * 9 and not state.q.flags.writeable
    assert state.dq is not None and state.dq.tolist() == [0.0] * 9
    with pytest.raises(TypeError, match="does not support item assignment"):
        state.obs["goal"] = np.full(3, np.nan)  # the obs mapping itself is read-only: no key added or replaced
    with pytest.raises(TypeError, match="does not support item assignment"):
        state.obs["object_poses"] = np.zeros(7)
    assert list(state.obs) == ["goal"]


def test_a_state_copies_and_pickles_through_validation() -> None:
    import copy
    import pickle

    state = sf.State(q=np.zeros(3), dq=np.ones(3), instruction="pick", t=4, obs={"goal": [1.0, 2.0]})
    for clone in (copy.deepcopy(state), pickle.loads(pickle.dumps(state))):
        assert clone.q.tolist() == [0.0] * 3 and clone.dq.tolist() == [1.0] * 3 and clone.t == 4
        assert clone.instruction == "pick" and clone.obs["goal"].tolist() == [1.0, 2.0]
        assert not clone.q.flags.writeable and not clone.obs["goal"].flags.writeable
        with pytest.raises(TypeError):
            clone.obs["goal"] = np.zeros(2)  # type: ignore[index]


def test_scheduler_refuses_a_chunk_from_a_state_set_to_nan() -> None:
    robot = sf.Robot.from_preset("panda")
    checker = sf.KinematicChecker(robot, sf.Scene(), sf.JointPosition(dt=0.05))
    state = sf.State(q=robot.home.copy())
    with pytest.raises(ValueError, match="read-only"):
        state.q[0] = np.nan  # the mutation that used to pass silently
    chunk = np.repeat(robot.home[None], 5, axis=0)
    chunk[:, 0] += 0.3
    assert not checker.check(chunk, state).passed  # 0.3 rad in one 50 ms step exceeds joint 1's velocity limit


def test_check_int_refuses_bools_floats_and_out_of_range_values() -> None:
    from safefilter.core import check_int

    assert check_int(np.int64(3), "n", minimum=1) == 3 and type(check_int(np.int64(3), "n")) is int
    assert check_int(0, "n", minimum=0, maximum=0) == 0
    for value, message in (
        (True, "n: expected an int >= 1, got True"),
        (2.0, "n: expected an int >= 1, got 2.0"),
        ("3", "n: expected an int >= 1, got '3'"),
        (0, "n: expected an int >= 1, got 0"),
    ):
        with pytest.raises(sf.InputError, match=re.escape(message)):
            check_int(value, "n", minimum=1)
    with pytest.raises(sf.InputError, match=re.escape("k: expected an int in [1, 5], got 6")):
        check_int(6, "k", minimum=1, maximum=5)


def test_check_real_and_check_probability_refuse_nan_inf_bools_and_open_bounds() -> None:
    from safefilter.core import check_probability, check_real

    assert check_real(np.float32(0.5), "x") == 0.5 and check_real(2, "x", 0.0) == 2.0
    for value in (float("nan"), float("inf"), -float("inf"), True, "0.5", None):
        with pytest.raises(sf.InputError, match="x: expected a finite number"):
            check_real(value, "x")
    with pytest.raises(sf.InputError, match=re.escape("lr: expected a finite number with 0.0 < lr, got 0.0")):
        check_real(0.0, "lr", 0.0, open_minimum=True)
    with pytest.raises(sf.InputError, match=re.escape("f: expected a finite number with 0.0 <= f < 1.0, got 1.0")):
        check_real(1.0, "f", 0.0, 1.0, open_maximum=True)
    assert check_probability(0, "p") == 0.0 and check_probability(1.0, "p") == 1.0
    for value in (-1e-12, 1.0 + 1e-12, float("nan"), True):
        with pytest.raises(sf.InputError, match="p: expected a finite number"):
            check_probability(value, "p")
