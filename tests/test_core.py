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
