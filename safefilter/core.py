"""Core records shared by every layer: input errors, the robot state, verdicts, violations and small validators.

This module is a leaf: every layer imports it and it imports no layer.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np


class InputError(ValueError):
    """Malformed input. The message names the field and what was expected."""


class CheckpointError(InputError):
    """A saved model folder (verifier, critic, dynamics, filter) that is missing, corrupt, tampered or of a format
    this version cannot read. The message names the file and the field."""


class DatasetError(InputError):
    """A rollouts or labels file (HDF5) that is missing, malformed or inconsistent. The message names the file, the
    episode and the field."""


def _is_int(value: Any) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def check_int(value: Any, name: str, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an ``int`` (bools refused), within ``[minimum, maximum]`` where given.

    Raises:
        InputError: naming ``name`` and the expected range.
    """
    if minimum is not None and maximum is not None:
        expected = f"an int in [{minimum}, {maximum}]"
    elif minimum is not None:
        expected = f"an int >= {minimum}"
    elif maximum is not None:
        expected = f"an int <= {maximum}"
    else:
        expected = "an int"
    if not _is_int(value):
        raise InputError(f"{name}: expected {expected}, got {value!r}")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        raise InputError(f"{name}: expected {expected}, got {value!r}")
    return int(value)


def check_real(
    value: Any,
    name: str,
    minimum: float | None = None,
    maximum: float | None = None,
    *,
    open_minimum: bool = False,
    open_maximum: bool = False,
) -> float:
    """``value`` as a finite ``float`` (bools refused), within the given bounds (closed unless ``open_*``).

    Raises:
        InputError: naming ``name`` and the expected range, for a non-number, NaN, inf or a value out of range.
    """
    low = "" if minimum is None else f"{minimum} {'<' if open_minimum else '<='} "
    high = "" if maximum is None else f" {'<' if open_maximum else '<='} {maximum}"
    expected = f"a finite number{' with ' + low + name + high if low or high else ''}"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{name}: expected {expected}, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise InputError(f"{name}: expected {expected}, got {value!r}")
    if minimum is not None and (number < minimum or (open_minimum and number == minimum)):
        raise InputError(f"{name}: expected {expected}, got {value!r}")
    if maximum is not None and (number > maximum or (open_maximum and number == maximum)):
        raise InputError(f"{name}: expected {expected}, got {value!r}")
    return number


def check_probability(value: Any, name: str) -> float:
    """``value`` as a finite probability in [0, 1].

    Raises:
        InputError: naming ``name``.
    """
    return check_real(value, name, 0.0, 1.0)


class Status(str, enum.Enum):
    """Outcome of a check."""

    PASS = "pass"
    REJECT = "reject"
    REPAIRED = "repaired"

    def __str__(self) -> str:
        return self.value


class ViolationKind(str, enum.Enum):
    """What a :class:`Violation` is about."""

    JOINT_LIMIT = "joint_limit"
    VELOCITY_LIMIT = "velocity_limit"
    ACCELERATION_LIMIT = "acceleration_limit"
    SELF_COLLISION = "self_collision"
    SCENE_COLLISION = "scene_collision"
    INVALID_INPUT = "invalid_input"
    # The certified sweep between waypoints ran out of its work bound before it could clear a pair: the segment
    # is not certified, so the chunk is rejected (a collision could not be ruled out).
    SWEEP_BUDGET = "sweep_budget"
    # After the last waypoint the arm cannot brake to rest inside its position limits under its acceleration
    # limits (kinematic.limits.BrakingLimit): no next chunk could stop it in time, so this one is not admissible.
    BRAKING = "braking"
    # The learned layer: p below the threshold, or a verifier that raised, timed out or returned non-finite values.
    VERIFIER_REJECT = "verifier_reject"
    VERIFIER_FAULT = "verifier_fault"

    def __str__(self) -> str:
        return self.value


COLLISION_KINDS = frozenset({ViolationKind.SELF_COLLISION, ViolationKind.SCENE_COLLISION, ViolationKind.SWEEP_BUDGET})


@dataclass(frozen=True)
class Violation:
    """One reason a chunk was rejected.

    Attributes:
        kind: What was violated.
        step: Index of the step in the chunk, 1..K (waypoint q_k, or the segment q_{k-1} -> q_k). Step 0 is the
            current state itself.
        joint: Joint name, for limit violations.
        pair: ``(geometry, geometry_or_object)`` names, for collisions.
        amount: For limits, how far the limit is exceeded, in the joint's units ([rad], [rad/s], [rad/s^2] or
            [m], [m/s], [m/s^2] for prismatic joints). For collisions, the signed distance [m] found (negative is
            penetration), or its certified lower bound on a segment.
        segment: True when the violation lies between waypoint k-1 and waypoint k.
        s: For a segment violation, the fraction along q_{k-1} -> q_k where it was found (0 when it continues from
            a waypoint in collision).
        detail: Free text for humans.
    """

    kind: ViolationKind
    step: int
    joint: str | None = None
    pair: tuple[str, str] | None = None
    amount: float | None = None
    segment: bool = False
    s: float | None = None
    detail: str = ""

    def __str__(self) -> str:
        where = f"step {self.step}"
        if self.segment:
            where += " (between waypoints" + (f", s={self.s:.3f}" if self.s is not None else "") + ")"
        what = self.joint if self.joint is not None else (" vs ".join(self.pair) if self.pair else "")
        amount = "" if self.amount is None else f" amount={self.amount:+.4g}"
        detail = f" [{self.detail}]" if self.detail else ""
        return f"{self.kind.value} at {where}: {what}{amount}{detail}"


@dataclass
class Verdict:
    """The result of checking one chunk.

    Attributes:
        passed: True only when every layer that ran admitted the chunk.
        status: ``pass``, ``reject`` or ``repaired``.
        reasons: Every violation found, in step order.
        flags: K booleans, the d^collision flag of each step (collision at waypoint k or on the segment into it).
        min_distance: Smallest signed distance [m] over the checked waypoints (negative is penetration). ``inf``
            when the scene and robot have no collision pairs. Pairs culled by the bounding-sphere prefilter
            contribute their lower bound, so the value is exact whenever the closest pair lies within the cull
            distance.
        timings: Seconds spent per stage (``time.perf_counter``).
        chunk: The chunk to execute (the input chunk, or its repair).
        waypoints: Joint waypoints q_1..q_K, shape (K, nq), predicted by the action-space model.
        p: Safety confidence from the learned verifier, when it ran.
        a_hat: Predicted advantage from the learned verifier, when it ran.
        info: Layer-specific extras (repair statistics, ...).
    """

    passed: bool
    status: Status
    reasons: list[Violation] = field(default_factory=list)
    flags: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    min_distance: float = math.inf
    timings: dict[str, float] = field(default_factory=dict)
    chunk: np.ndarray | None = None
    waypoints: np.ndarray | None = None
    p: float | None = None
    a_hat: float | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # A verdict can never claim a pass while holding reasons: fail closed by construction.
        if self.passed and self.reasons:
            raise ValueError("a Verdict with reasons cannot be passed")
        if self.passed != (self.status in (Status.PASS, Status.REPAIRED)):
            raise ValueError(f"passed={self.passed} contradicts status={self.status}")

    @classmethod
    def reject(cls, reasons: list[Violation], **kwargs: Any) -> Verdict:
        return cls(passed=False, status=Status.REJECT, reasons=reasons, **kwargs)

    def repaired(self, chunk: np.ndarray, timings: dict[str, float], info: dict[str, Any]) -> Verdict:
        """The REPAIRED verdict of ``chunk``, from this passing check of it (flags, distance, waypoints kept)."""
        return Verdict(
            passed=True,
            status=Status.REPAIRED,
            reasons=[],
            flags=self.flags,
            min_distance=self.min_distance,
            timings=timings,
            chunk=chunk,
            waypoints=self.waypoints,
            info=info,
        )

    def summary(self) -> str:
        head = f"{self.status.value.upper():8s} min_distance={self.min_distance * 1e3:+.1f} mm"
        if not self.reasons:
            return head
        shown = [str(v) for v in self.reasons[:4]]
        more = f" (+{len(self.reasons) - 4} more)" if len(self.reasons) > 4 else ""
        return head + "\n  " + "\n  ".join(shown) + more


def as_float_array(value: Any, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Validate ``value`` as a finite float64 array of the given shape (``None`` matches any size).

    Raises:
        InputError: naming ``name`` and the expected shape, on a wrong type, shape, dtype, NaN or inf.
    """
    expected = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
    if isinstance(value, (str, bytes)) or value is None:
        raise InputError(f"{name}: expected a numeric array of shape {expected}, got {type(value).__name__}")
    if getattr(value, "requires_grad", False):
        # A torch tensor in an autograd graph: numpy cannot view it, and the filter must not keep the graph alive.
        raise InputError(f"{name}: got a tensor that requires grad; pass tensor.detach() (or its .numpy())")
    try:
        array = np.asarray(value)
    except (TypeError, ValueError, RuntimeError) as error:
        raise InputError(f"{name}: expected a numeric array of shape {expected}: {error}") from None
    if array.dtype == object or not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise InputError(f"{name}: expected a real numeric dtype, got {array.dtype}")
    if array.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, array.shape)):
        raise InputError(f"{name}: expected shape {expected}, got {array.shape}")
    array = array.astype(np.float64, copy=True)
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name}: expected finite values, got NaN or inf")
    return array


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@dataclass
class State:
    """What the robot is doing now.

    Attributes:
        q: Joint positions [rad] or [m], shape (nq,).
        dq: Joint velocities [rad/s] or [m/s], shape (nq,), or None when unknown.
        image: Camera image (H, W, 3) uint8, for the learned layer; None when absent.
        instruction: Language instruction, for the learned layer.
        t: Time step of the episode [control steps] (the scheduler's warm-up T_w counts it, as in the paper).
        obs: Further named observations for the learned layer (e.g. ``ee_pose`` (7,), ``object_poses`` [m, xyzw],
            ``goal`` [m]), each a flat numeric array; empty when absent. Keys follow the rollout files' ``obs``.

    Every assignment is validated, the arrays are read-only copies and ``obs`` is a read-only mapping: a State
    cannot be changed into an invalid one after it was built (assign a new field value, or build a new State).
    """

    q: np.ndarray
    dq: np.ndarray | None = None
    image: np.ndarray | None = None
    instruction: str | None = None
    t: int = 0
    obs: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __setattr__(self, name: str, value: Any) -> None:
        # Every assignment, in __init__ and after it, goes through the field's validation, and the arrays a State
        # holds are read-only copies: a State cannot be changed into an invalid one behind the checks' back.
        object.__setattr__(self, name, self._validated(name, value))

    def __getstate__(self) -> dict[str, Any]:
        # A mapping proxy does not pickle; a copy (pickle, deepcopy, worker processes) goes through validation.
        return {**self.__dict__, "obs": dict(self.__dict__["obs"])}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for name in ("q", "dq", "image", "instruction", "t", "obs"):
            setattr(self, name, state[name])

    def _validated(self, name: str, value: Any) -> Any:
        if name == "q":
            q = _read_only(as_float_array(value, "state.q", (None,)))
            dq = self.__dict__.get("dq")
            if dq is not None and dq.shape != q.shape:
                raise InputError(f"state.q: expected shape {dq.shape} to match state.dq, got {q.shape}")
            return q
        if name == "dq":
            return None if value is None else _read_only(as_float_array(value, "state.dq", (self.q.shape[0],)))
        if name == "image":
            if value is None:
                return None
            image = np.array(value)
            if image.ndim != 3 or image.shape[2] != 3:
                raise InputError(f"state.image: expected shape (H, W, 3), got {image.shape}")
            return _read_only(image)
        if name == "instruction":
            if value is not None and not isinstance(value, str):
                raise InputError(f"state.instruction: expected str, got {type(value).__name__}")
            return value
        if name == "t":
            return check_int(value, "state.t", minimum=0)
        if name == "obs":
            if not isinstance(value, Mapping):
                raise InputError(f"state.obs: expected a mapping of name -> array, got {type(value).__name__}")
            # A read-only view: a key added or replaced after the checks would reach the verifier unvalidated.
            return MappingProxyType(
                {
                    str(key): _read_only(
                        as_float_array(
                            np.ravel(np.asarray(item, dtype=object)).tolist(), f"state.obs[{key!r}]", (None,)
                        )
                    )
                    for key, item in value.items()
                }
            )
        raise AttributeError(f"State has no field {name!r}")
