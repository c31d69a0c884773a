"""safefilter: a layered safety filter for the action chunks that learned robot policies propose.

Layers: a kinematic precheck (Pinocchio + coal), a learned verifier, an OSQP repair and a resampling scheduler.
"""

from safefilter.core import InputError, State, Status, Verdict, Violation, ViolationKind
from safefilter.kinematic.action_space import ActionSpace, EEDelta, JointDelta, JointPosition
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.repair import Repair
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene

__all__ = [
    "ActionSpace",
    "EEDelta",
    "InputError",
    "JointDelta",
    "JointPosition",
    "KinematicChecker",
    "Repair",
    "Robot",
    "Scene",
    "State",
    "Status",
    "Verdict",
    "Violation",
    "ViolationKind",
]
__version__ = "0.1.0"
