"""The rollouts file format: episode and env_args validation before anything is written."""

from __future__ import annotations

import numpy as np
import pytest
from _rollouts_data import episode_a, episode_b

from safefilter.core import InputError
from safefilter.data.rollouts.format import check_episode, check_numeric_array, demo_name, env_args_json


def test_a_valid_episode_gives_its_length() -> None:
    assert check_episode(episode_a(), "episodes[0]") == 6
    assert check_episode(episode_b(), "episodes[1]") == 4
    assert demo_name(3) == "demo_3"


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("task_id", True, r"episodes\[0\]\.task_id: expected an int"),
        ("success", 2, r"\.success: expected a bool"),
        ("instruction", None, r"\.instruction: expected a str"),
        ("t_fail", 9, r"\.t_fail: expected 0 <= t_fail <= T = 6"),
        ("obs", {"a/b": np.zeros(7)}, "without '/'"),
        ("collisions", np.zeros(6), r"\.collisions: expected shape \(7,\)"),
    ],
)
def test_a_malformed_episode_names_the_field(field: str, value: object, message: str) -> None:
    episode = episode_a()
    setattr(episode, field, value)
    with pytest.raises(InputError, match=message):
        check_episode(episode, "episodes[0]")


def test_candidate_groups_are_checked_against_the_episode() -> None:
    episode = episode_b()
    episode.candidates[0].executed = 2
    with pytest.raises(InputError, match=r"candidates\[0\]\.executed: expected an int in \[0, 1\]"):
        check_episode(episode, "e")
    episode = episode_b()
    del episode.candidates[0].end_obs["goal"]
    with pytest.raises(InputError, match=r"end_obs: expected the episode's obs keys"):
        check_episode(episode, "e")


def test_numeric_arrays_keep_their_dtype() -> None:
    assert check_numeric_array(np.zeros(3, dtype=np.uint8), "x", (3,)).dtype == np.uint8
    assert check_numeric_array([True, False], "x", (None,)).dtype == np.bool_
    with pytest.raises(InputError, match="finite"):
        check_numeric_array([np.nan], "x", (1,))
    with pytest.raises(InputError, match=r"x: expected shape \(2,\)"):
        check_numeric_array([1.0], "x", (2,))


def test_env_args_text() -> None:
    assert env_args_json(None) == "{}"
    assert env_args_json({"b": 1, "a": [2]}) == '{"a": [2], "b": 1}'
    assert env_args_json('{"x": 1}') == '{"x": 1}'
    with pytest.raises(InputError, match="env_args"):
        env_args_json("{not json")
    with pytest.raises(InputError, match="env_args"):
        env_args_json({"f": object()})
