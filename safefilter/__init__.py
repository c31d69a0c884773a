"""safefilter: a layered safety filter for the action chunks that learned robot policies propose.

Layers: a kinematic precheck (Pinocchio + coal), a learned verifier, an OSQP repair and a resampling scheduler.

The public names below load lazily (PEP 562): ``import safefilter`` or ``import safefilter.data.labels`` loads no
Pinocchio, coal, torch or PyBullet until a name that needs one is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from safefilter.core import CheckpointError, DatasetError, InputError, State, Status, Verdict, Violation, ViolationKind

if TYPE_CHECKING:
    from safefilter.filter import SafetyFilter
    from safefilter.kinematic.action_space import ActionSpace, EEDelta, JointDelta, JointPosition
    from safefilter.kinematic.checker import KinematicChecker
    from safefilter.kinematic.repair import Repair
    from safefilter.kinematic.robot import Robot
    from safefilter.kinematic.scene import Scene
    from safefilter.scheduler.scheduler import Decision, Scheduler

_LAZY = {
    "ActionSpace": "safefilter.kinematic.action_space",
    "EEDelta": "safefilter.kinematic.action_space",
    "JointDelta": "safefilter.kinematic.action_space",
    "JointPosition": "safefilter.kinematic.action_space",
    "KinematicChecker": "safefilter.kinematic.checker",
    "Repair": "safefilter.kinematic.repair",
    "Robot": "safefilter.kinematic.robot",
    "Scene": "safefilter.kinematic.scene",
    "SafetyFilter": "safefilter.filter",
    "Decision": "safefilter.scheduler.scheduler",
    "Scheduler": "safefilter.scheduler.scheduler",
}

__all__ = [
    "ActionSpace",
    "CheckpointError",
    "DatasetError",
    "Decision",
    "EEDelta",
    "InputError",
    "JointDelta",
    "JointPosition",
    "KinematicChecker",
    "Repair",
    "Robot",
    "SafetyFilter",
    "Scene",
    "Scheduler",
    "State",
    "Status",
    "Verdict",
    "Violation",
    "ViolationKind",
]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
