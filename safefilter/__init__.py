"""safefilter: a layered safety filter for the action chunks that learned robot policies propose.

Layers: a kinematic precheck (Pinocchio + coal), a learned verifier, an OSQP repair and a resampling scheduler.
"""

from safefilter.core import InputError, State, Status, Verdict, Violation, ViolationKind
from safefilter.filter import SafetyFilter
from safefilter.kinematic.action_space import ActionSpace, EEDelta, JointDelta, JointPosition
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.repair import Repair
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene
from safefilter.scheduler.scheduler import Decision, Scheduler

__all__ = [
    "ActionSpace",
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
