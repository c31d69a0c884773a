"""A synthetic, exactly known system for the world-model tests (tests/test_dynamics.py, tests/test_rollout_error.py).

The end effector moves by the action's xyz and turns by its yaw, every arm joint moves by 0.1 · dx, and object
slot 0 is pushed along y by 0.5 · dx; slot 1 is static and slots 2, 3 are padding. With the constant action
dx = 0.01 m, dyaw = 0.02 rad the errors of the "nothing moves" reference after h chunks of K = 5 steps are, by
hand: end effector 0.05 h [m], worst object 0.025 h [m], arm joints √7 · 0.005 h [rad].
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from safefilter.data.episode import CandidateGroup, Episode

K = 5
CONSTANT_ACTION = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.02, 1.0])


def start_state() -> dict[str, np.ndarray]:
    """x_0: 9 joints, ee pose, 4 object slots (2 real, 2 padding), goal."""
    objects = np.zeros(28)
    objects[0:7] = [0.5, -0.1, 0.02, 0.0, 0.0, 0.0, 1.0]
    objects[7:14] = [0.4, 0.2, 0.02, *Rotation.from_euler("z", 0.3).as_quat()]
    return {
        "joint_pos": np.array([0.0, -0.7, 0.0, -2.3, 0.0, 1.5, 0.8, 0.04, 0.04]),
        "ee_pose": np.array([0.3, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]),  # pointing down: π about x
        "object_poses": objects,
        "goal": np.array([0.5, 0.1, 0.1]),
    }


def step(x: dict[str, np.ndarray], action: np.ndarray) -> dict[str, np.ndarray]:
    """The synthetic system: x_{j+1} from x_j and a_j."""
    out = {key: value.copy() for key, value in x.items()}
    out["ee_pose"][:3] += action[:3]
    turned = Rotation.from_euler("z", action[5]) * Rotation.from_quat(x["ee_pose"][3:])
    out["ee_pose"][3:] = turned.as_quat()
    out["joint_pos"][:7] += 0.1 * action[0]
    out["object_poses"][1] += 0.5 * action[0]
    return out


def episode(rng: np.random.Generator, T: int, constant: bool, groups: list[int] = ()) -> Episode:
    """One synthetic episode; random actions unless ``constant``; candidate groups of N = 4 at steps ``groups``."""
    if constant:
        actions = np.tile(CONSTANT_ACTION, (T, 1))
    else:
        actions = np.zeros((T, 7))
        actions[:, :3] = rng.uniform(-0.01, 0.01, (T, 3))
        actions[:, 5] = rng.uniform(-0.03, 0.03, T)
        actions[:, 6] = rng.choice([-1.0, 1.0], T)
    states = [start_state()]
    states[0]["ee_pose"][:3] += rng.normal(0.0, 0.02, 3)
    for action in actions:
        states.append(step(states[-1], action))
    keys = ("joint_pos", "joint_vel", "ee_pose", "object_poses", "goal")
    obs = {key: np.stack([s[key] if key != "joint_vel" else np.zeros(9) for s in states]) for key in keys}
    candidates = []
    for t in groups:
        chunks = np.stack(
            [actions[t : t + K]] + [rng.uniform(-0.01, 0.01, (K, 7)) * [1, 1, 1, 0, 0, 2, 0] for _ in range(3)]
        )
        ends = []
        for chunk in chunks:
            x = states[t]
            for action in chunk:
                x = step(x, action)
            ends.append(x)
        rewards = np.zeros((4, K))
        rewards[2, 1] = 1.0  # branch 2 succeeded at its second step: it stopped early
        candidates.append(
            CandidateGroup(
                t=t,
                chunks=chunks,
                rewards=rewards,
                collisions=np.zeros((4, K + 1)),
                end_obs={key: np.stack([e[key] if key != "joint_vel" else np.zeros(9) for e in ends]) for key in keys},
                failed=np.array([False, True, False, False]),  # branch 1 failed: it stopped early too
                executed=0,
            )
        )
    return Episode(
        task="toy",
        task_id=0,
        instruction="push the block",
        seed=int(rng.integers(1000)),
        obs=obs,
        actions=actions,
        rewards=np.zeros(T),
        dones=np.r_[np.zeros(T - 1), 1.0],
        collisions=np.zeros(T + 1),
        success=False,
        failed=False,
        candidates=candidates,
    )
