"""The repair problem as a nonlinear program, solved by the IPOPT that ships in casadi: the OSQP repair's reference.

The objective and the linear rows (limits, braking) are the QP's. Each clearance row of the QP's last iteration is
restated with the *nonlinear* kinematics of its witness points, held fixed on their links:

.. math::

    n^\\top \\big(p_b(q) - p_a(q)\\big) \\ge m + \\beta,

where :math:`p_x(q)` is the world position of witness point x (fixed in its joint frame) and n the normal at the
linearisation point; at that point the row's value is the signed distance, and its linearisation is the QP's row.

The PyPI ``pin`` wheel ships no ``pinocchio.casadi`` bindings, so the kinematics are written here in casadi from the
Pinocchio model (its joint placements and axes) and checked against Pinocchio in the tests.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from safefilter.core import State
from safefilter.kinematic.repair import DistanceRow, Repair


class CasadiKinematics:
    """Joint placements of a Pinocchio model (revolute and prismatic joints) as casadi expressions."""

    def __init__(self, model: pin.Model) -> None:
        self.njoints = int(model.njoints)
        self.nq = int(model.nq)
        self._joints = []
        for j in range(1, self.njoints):
            joint = model.joints[j]
            joint_data = joint.createData()
            joint.calc(joint_data, np.zeros(model.nq))
            subspace = np.array(joint_data.S).ravel()
            placement = model.jointPlacements[j]
            revolute = np.linalg.norm(subspace[3:]) > 0.5
            axis = subspace[3:] if revolute else subspace[:3]
            self._joints.append(
                (
                    int(model.parents[j]),
                    int(joint.idx_q),
                    np.array(placement.rotation),
                    np.array(placement.translation),
                    revolute,
                    axis / np.linalg.norm(axis),
                )
            )
        q = ca.SX.sym("q", self.nq)
        rotations, translations = self._symbolic(q)
        outputs = [ca.vertcat(ca.vec(rotations[j]), translations[j]) for j in range(self.njoints)]
        self.function = ca.Function("joint_placements", [q], outputs)

    def _symbolic(self, q: ca.SX) -> tuple[list[ca.SX], list[ca.SX]]:
        rotations: list[ca.SX] = [ca.SX.eye(3)]
        translations: list[ca.SX] = [ca.SX.zeros(3)]
        for parent, iq, r_placement, t_placement, revolute, axis in self._joints:
            if revolute:
                k = ca.SX(np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]))
                local = r_placement @ (ca.SX.eye(3) + ca.sin(q[iq]) * k + (1 - ca.cos(q[iq])) * (k @ k))
                offset = ca.SX(t_placement)
            else:
                local = ca.SX(r_placement)
                offset = t_placement + r_placement @ axis * q[iq]
            rotations.append(rotations[parent] @ local)
            translations.append(translations[parent] + rotations[parent] @ offset)
        return rotations, translations

    def placement(self, q: ca.MX, joint: int) -> tuple[ca.MX, ca.MX]:
        """(rotation 3x3, translation 3) of ``joint`` at configuration ``q``."""
        out = self.function(q)[joint]
        return ca.reshape(out[:9], 3, 3), out[9:12]


@dataclass
class ReferenceSolution:
    """IPOPT's solution of the repair NLP.

    Attributes:
        waypoints: q_1..q_K, shape (K, nq), or None when IPOPT failed.
        objective: The repair objective at the solution.
        status: IPOPT's return status.
        solve_s: Time in IPOPT [s].
        total_s: Building the NLP plus solving it [s].
    """

    waypoints: np.ndarray | None
    objective: float
    status: str
    solve_s: float
    total_s: float

    @property
    def solved(self) -> bool:
        return self.waypoints is not None


class IpoptReference:
    """Solves the repair problem of :class:`~safefilter.kinematic.repair.Repair` with IPOPT.

    Args:
        repair: The OSQP repair whose problem is restated.
        ipopt_options: Extra IPOPT options.
    """

    def __init__(self, repair: Repair, ipopt_options: dict[str, object] | None = None) -> None:
        self.repair = repair
        self.kinematics = CasadiKinematics(repair.robot.model)
        self.options = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-9}
        self.options.update({f"ipopt.{k}": v for k, v in (ipopt_options or {}).items()})

    def solve(self, state: State, target: np.ndarray, rows: list[DistanceRow]) -> ReferenceSolution:
        """Solve from ``state`` for the original waypoints ``target`` (K, nq) with the clearance ``rows``."""
        t_start = time.perf_counter()
        repair = self.repair
        n_steps, nq = target.shape
        fixed = repair.robot.gripper_indices if type(repair.checker.action_space).__name__ == "EEDelta" else None
        linear_a, lower, upper = repair.linear_rows(
            state.q, state.dq, n_steps, target, fixed if fixed is not None else np.zeros(0, dtype=int)
        )
        x = ca.MX.sym("x", n_steps * nq)
        waypoints = ca.reshape(x, nq, n_steps)  # column k is q_{k+1}
        correction = x - target.ravel()
        hessian = repair.hessian(n_steps)
        objective = 0.5 * ca.dot(correction, ca.mtimes(ca.DM(hessian), correction))
        constraints = [ca.mtimes(ca.DM(linear_a), x)]
        g_lower, g_upper = [lower], [upper]
        for row in rows:
            k = row.step - 1
            q_end = waypoints[:, k]
            q_start = ca.DM(state.q) if k == 0 else waypoints[:, k - 1]
            q = q_start + row.s * (q_end - q_start)
            point_a = self._point(q, row.joint_a, row.local_a)
            point_b = self._point(q, row.joint_b, row.local_b)
            constraints.append(ca.dot(ca.DM(row.normal), point_b - point_a))
            g_lower.append(np.array([row.required]))
            g_upper.append(np.array([np.inf]))
        solver = ca.nlpsol("repair", "ipopt", {"x": x, "f": objective, "g": ca.vertcat(*constraints)}, self.options)
        t_solve = time.perf_counter()
        result = solver(
            x0=np.clip(target, repair.robot.lower, repair.robot.upper).ravel(),
            lbg=np.concatenate(g_lower),
            ubg=np.concatenate(g_upper),
        )
        solve_s = time.perf_counter() - t_solve
        status = str(solver.stats()["return_status"])
        if not solver.stats()["success"]:
            return ReferenceSolution(None, np.inf, status, solve_s, time.perf_counter() - t_start)
        solution = np.array(result["x"]).ravel().reshape(n_steps, nq)
        return ReferenceSolution(
            solution, repair.objective(solution, target), status, solve_s, time.perf_counter() - t_start
        )

    def _point(self, q: ca.MX, joint: int, local: np.ndarray) -> ca.MX:
        if joint == 0:
            return ca.DM(local)
        rotation, translation = self.kinematics.placement(q, joint)
        return ca.mtimes(rotation, ca.DM(local)) + translation
