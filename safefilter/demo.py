"""``make demo``: the kinematic precheck on a Panda at a table with boxes."""

from __future__ import annotations

import time

import numpy as np

import safefilter as sf
from safefilter.bench import policy_like_cases


def _hand_made(robot: sf.Robot) -> list[tuple[str, sf.KinematicChecker | None, np.ndarray, sf.State]]:
    """(title, checker or None for the default one, chunk, state)."""
    home = robot.home
    still = np.repeat(home[None], 5, axis=0)
    reach = still.copy()
    reach[:, 1] += np.linspace(0.02, 0.1, 5)  # lean forward over the table, 0.4 rad/s
    near_limit = home.copy()
    near_limit[3] = robot.upper[3] - 0.05
    beyond = np.repeat(near_limit[None], 5, axis=0)
    beyond[:, 3] += np.linspace(0.02, 0.1, 5)  # the elbow creeps past its upper limit at step 3
    fast = still.copy()
    fast[:, 0] += np.linspace(0.2, 1.0, 5)  # 4 rad/s shoulder swing
    folded = np.array([-1.966, 1.657, 0.093, -2.724, 0.716, 2.911, 0.655, 0.04, 0.04])
    fold = np.linspace(home, folded, 6)[1:]
    # Bring the hand to 6 cm above the table top, then descend 2 cm per step: the table is reached at step 3.
    ee_space = sf.EEDelta(dt=0.05, ik_iterations=3)
    drop = robot.frame_pose(home)[2, 3] - 0.06
    low = ee_space.waypoints(np.tile([0, 0, -drop / 40, 0, 0, 0, -1.0], (40, 1)), home, robot)[-1]
    descend = np.tile([0.0, 0.0, -0.02, 0.0, 0.0, 0.0, -1.0], (5, 1))
    no_limits = sf.Robot.from_preset(robot.name, velocity_limit=1e3, acceleration_limit=1e4)
    return [
        ("hold still at home", None, still, sf.State(home)),
        ("lean forward slowly", None, reach, sf.State(home)),
        ("elbow creeps past its limit", None, beyond, sf.State(near_limit)),
        ("shoulder swing too fast", None, fast, sf.State(home)),
        ("fold into itself (limits off)", sf.KinematicChecker(no_limits, sf.Scene()), fold, sf.State(home)),
        (
            "EEDelta: descend onto the table",
            sf.KinematicChecker(robot, sf.Scene.table_with_boxes(0), ee_space),
            descend,
            sf.State(low),
        ),
    ]


def run_demo() -> None:
    robot = sf.Robot.from_preset("panda")
    scene = sf.Scene.table_with_boxes(10, seed=0)
    action_space = sf.JointPosition(dt=0.05)
    checker = sf.KinematicChecker(robot, scene, action_space, margin=0.01)
    print(f"{robot}\nscene: table + {len(scene) - 1} boxes; {checker.collision.n_pairs} collision pairs")
    print(f"checker: margin {checker.margin * 1e3:.0f} mm, certified sweep between waypoints, dt {action_space.dt} s\n")
    for title, special, chunk, state in _hand_made(robot):
        verdict = (special or checker).check(chunk, state)
        print(f"- {title}: flags {verdict.flags.astype(int).tolist()}, {verdict.timings['total'] * 1e3:.2f} ms")
        print("    " + verdict.summary().replace("\n", "\n    "))
    fast_robot = sf.Robot.from_preset("panda", velocity_limit=1e3, acceleration_limit=1e4)

    print("\ntunnelling: a 4 mm wall between two free waypoints")
    wall = sf.Scene().add_box("wall", (0.3, 0.004, 0.4), ((0.45, 0.0, 0.35), (0, 0, 0, 1)))
    q_left, q_right = robot.home.copy(), robot.home.copy()
    q_left[0], q_right[0] = -0.5, 0.5
    for sweep in (False, True):
        tunnel = sf.KinematicChecker(fast_robot, wall, action_space, margin=0.0, sweep=sweep)
        verdict = tunnel.check(q_right[None], sf.State(q_left))
        print(f"- sweep {'on ' if sweep else 'off'}: " + verdict.summary().replace("\n", "\n    "))

    cases = policy_like_cases(checker, 300, K=5, seed=1)
    times, passed = [], 0
    for case in cases:
        start = time.perf_counter()
        passed += checker.check(case.chunk, case.state).passed
        times.append(time.perf_counter() - start)
    latency = np.array(times) * 1e3
    print(
        f"\n{len(cases)} random policy-like chunks (K=5): {passed} pass, {len(cases) - passed} reject; "
        f"check() p50 {np.median(latency):.3f} ms, p99 {np.percentile(latency, 99):.3f} ms"
    )


def run_episode_demo(family: str = "pick_place", seed: int = 1) -> None:
    """One episode of the noisy base policy in the PyBullet suite, chunk by chunk, with the precheck's flags."""
    from safefilter.data.policy import ScriptedPolicy
    from safefilter.data.rollout import candidate_seed
    from safefilter.data.sim import TaskEnv

    env = TaskEnv(family, render_images=False)
    policy = ScriptedPolicy(family)
    obs, info = env.reset(seed=seed)
    print(f"\none {family} episode ({info['instruction']!r}), seed {seed}: per chunk, the d^collision flags")
    step, done, outcome = 0, False, {}
    while not done:
        chunk = policy.sample(obs, candidate_seed(seed, step, 0))
        flags = []
        for action in chunk:
            obs, _, terminated, truncated, outcome = env.step(action)
            flags.append(int(outcome["collision"]))
            step += 1
            done = terminated or truncated
            if done:
                break
        print(
            f"  t={step - len(flags):3d} flags {flags}" + (f"  -> {outcome['failure']}" if outcome["failure"] else "")
        )
    result = "success" if outcome.get("success") else (outcome.get("failure") or "timeout")
    print(f"  episode ends after {step} steps: {result}")
    env.close()
