"""The joint chain of a robot as the compiled kernels read it (1-dof revolute and prismatic joints)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from safefilter.kinematic import _kernels

_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


def compiled_chain(model: pin.Model) -> tuple[np.ndarray, ...] | None:
    """The joint description of :func:`_kernels.joint_placements`, or None when a joint is not 1-dof R / P."""
    njoints = model.njoints
    parents = np.array(model.parents, dtype=np.int64)
    static = np.array([model.jointPlacements[j].homogeneous for j in range(njoints)])
    kinds = np.zeros(njoints, dtype=np.int64)
    axes = np.zeros((njoints, 3))
    idx_q = np.zeros(njoints, dtype=np.int64)
    for j in range(1, njoints):
        joint = model.joints[j]
        name = joint.shortname().removeprefix("JointModel")
        if joint.nq != 1 or joint.nv != 1:
            return None
        if name in ("RX", "RY", "RZ", "PX", "PY", "PZ"):
            kinds[j] = _kernels.REVOLUTE if name[0] == "R" else _kernels.PRISMATIC
            axes[j] = _AXES[name[1]]
        elif name in ("RevoluteUnaligned", "PrismaticUnaligned"):
            kinds[j] = _kernels.REVOLUTE if name[0] == "R" else _kernels.PRISMATIC
            axes[j] = np.asarray(joint.extract().axis, dtype=np.float64)
        else:
            return None
        idx_q[j] = joint.idx_q
    return parents, static, kinds, axes, idx_q
