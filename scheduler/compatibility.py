"""Do the layers fit together? Checked once, when the filter or the scheduler is built, and per state for the
observations the verifier reads.

A verifier trained on 7-D EEDelta chunks cannot score 9-D joint targets, and one trained for another robot, or on
observations a ``State`` does not carry, cannot say anything about this one. Each would fail closed at every call
(a ``verifier_fault`` reject), which a user learns only from the verdicts' reasons; these checks say it once, at
construction, naming both sides.

The layers are duck-typed: a verifier or world model that does not declare an attribute (``robot_hash``,
``action_space``, ``action_dim``, ``chunk_len``, ``required_obs_keys``, ``uses_image``, ``image_size``) is not
checked on it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from safefilter.core import InputError, State


def describe_action_space(config: dict[str, Any] | None, action_dim: int | None) -> str:
    """``"EEDelta (dt=0.05 s, 7-D actions)"`` from an action-space config and width; parts that are unknown drop."""
    name = str(config.get("type", "an action space")) if isinstance(config, dict) else "an action space"
    details = []
    if isinstance(config, dict) and isinstance(config.get("dt"), (int, float)):
        details.append(f"dt={config['dt']:g} s")
    if action_dim is not None:
        details.append(f"{action_dim}-D actions")
    return name + (f" ({', '.join(details)})" if details else "")


def check_verifier_fits(checker: Any, verifier: Any) -> None:
    """Refuse a verifier trained for another robot, action space, control period or action width.

    Args:
        checker: The filter's :class:`~safefilter.KinematicChecker`.
        verifier: The learned verifier.

    Raises:
        InputError: naming the verifier's and the checker's robot or action space.
    """
    robot, space = checker.robot, checker.action_space
    # The robot the verifier knows is its kinematic model; the limits are the checker's. Without a recorded
    # kinematic hash, the full model hash (limits included) must match.
    recorded_kinematic = getattr(verifier, "robot_kinematic_hash", None)
    recorded_hash = getattr(verifier, "robot_hash", None)
    if recorded_kinematic is not None:
        ours, theirs = robot.kinematic_hash(), recorded_kinematic
    else:
        ours, theirs = robot.model_hash(), recorded_hash
    if theirs is not None and theirs != ours:
        raise InputError(
            f"verifier: trained for robot model {str(theirs)[:12]}..., the checker's robot {robot.name} is "
            f"{ours[:12]}...; a verifier does not transfer between robots"
        )
    checker_config = space.to_config()
    checker_dim = space.action_dim(robot)
    recorded = getattr(verifier, "action_space", None)
    recorded_dim = getattr(verifier, "action_dim", None)
    ours = describe_action_space(checker_config, checker_dim)
    theirs = describe_action_space(recorded, recorded_dim)
    if isinstance(recorded, dict) and "type" in recorded and recorded["type"] != checker_config["type"]:
        raise InputError(f"verifier: trained on {theirs} chunks, the checker's action space is {ours}")
    if isinstance(recorded, dict) and isinstance(recorded.get("dt"), (int, float)):
        if not math.isclose(float(recorded["dt"]), space.dt, rel_tol=1e-9):
            raise InputError(f"verifier: trained on {theirs} chunks, the checker's action space is {ours}")
    if recorded_dim is not None and recorded_dim != checker_dim:
        raise InputError(f"verifier: trained on {theirs} chunks, the checker's action space is {ours}")


def required_obs(verifier: Any) -> tuple[str, ...]:
    """The observation keys the verifier reads from each State (``joint_pos`` is ``State.q``, ``joint_vel`` is
    ``State.dq`` or ``obs["joint_vel"]``, every other key is ``State.obs[key]``)."""
    keys: Sequence[str] = getattr(verifier, "required_obs_keys", ()) or ()
    return tuple(keys)


def check_state_has(state: State, keys: Sequence[str]) -> None:
    """Raise an :class:`InputError` naming the first observation the verifier reads that ``state`` lacks."""
    if not isinstance(state, State):
        raise InputError(f"state: expected a safefilter.State, got {type(state).__name__}")
    missing = [
        key
        for key in keys
        if key != "joint_pos" and key not in state.obs and not (key == "joint_vel" and state.dq is not None)
    ]
    if missing:
        where = "State.dq or State.obs" if missing[0] == "joint_vel" else "State.obs"
        raise InputError(
            f"state.obs[{missing[0]!r}]: the verifier reads {list(keys)}; {missing[0]!r} comes from {where}, and "
            f"this state has obs {sorted(state.obs)}"
        )


def check_state_image(state: State, image_size: int | None) -> None:
    """Raise an :class:`InputError` when a verifier that reads the camera gets a state without a usable image.

    Args:
        state: The state to score.
        image_size: The side of the square image the verifier reads [px], or None if any (H, W, 3) size will do.
    """
    image = state.image
    if image is None:
        raise InputError(
            "state.image: the verifier reads the camera image, an (H, W, 3) uint8 array; the state has none"
        )
    if image.dtype != np.uint8:
        raise InputError(f"state.image: the verifier reads a uint8 camera image, got dtype {image.dtype}")
    if image_size is not None and image.shape[:2] != (image_size, image_size):
        raise InputError(
            f"state.image: the verifier reads {image_size} x {image_size} camera images, got {image.shape[0]} x"
            f" {image.shape[1]}"
        )


def check_chunk_len(chunk_len: int | None, K: int, who: str) -> None:
    """Refuse a chunk of K actions where ``who`` (the verifier, the world model) takes ``chunk_len``."""
    if chunk_len is not None and K != chunk_len:
        raise InputError(f"chunk: {who} takes chunks of K={chunk_len} actions, got K={K}")


def check_world_model_fits(checker: Any, verifier: Any, world_model: Any) -> None:
    """Refuse a world model whose chunk length or action width differs from the verifier's or the checker's.

    Raises:
        InputError: naming both sides.
    """
    model_dim = getattr(world_model, "action_dim", None)
    model_len = getattr(world_model, "chunk_len", None)
    checker_dim = checker.action_space.action_dim(checker.robot)
    if model_dim is not None and model_dim != checker_dim:
        raise InputError(
            f"world_model: predicts from {model_dim}-D actions, the checker's action space "
            f"{describe_action_space(checker.action_space.to_config(), checker_dim)} gives {checker_dim}-D ones"
        )
    verifier_len = getattr(verifier, "chunk_len", None) if verifier is not None else None
    if model_len is not None and verifier_len is not None and model_len != verifier_len:
        raise InputError(f"world_model: takes chunks of K={model_len} actions, the verifier K={verifier_len}")
