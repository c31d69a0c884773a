"""``safefilter bench kinematic``: ``check()`` latency against the PyBullet route, and its growth with K, scene
objects and robot; also the policy-like chunks the other benches and the demo start from."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

import safefilter as sf
from safefilter.eval.bench.report import percentiles_ms, report_title


@dataclass
class Case:
    """One benchmark chunk: a start state and K joint waypoints."""

    state: sf.State
    chunk: np.ndarray


def policy_like_cases(
    checker: sf.KinematicChecker, n: int, K: int, seed: int, speed_fraction: float = 0.5, spread: float = 0.35
) -> list[Case]:
    """Smooth chunks like a policy's: constant acceleration from a start velocity, from collision-free starts.

    Start configurations scatter around the robot's home (normal, ``spread`` [rad] per joint, so that the arm works
    above the table, among the boxes); velocities stay within ``speed_fraction`` of the limits and accelerations are
    drawn at a third of theirs, so most chunks respect the limits and the verdicts are decided by the collision checks.
    """
    robot = checker.robot
    rng = np.random.default_rng(seed)
    dt = checker.action_space.dt
    v_max = np.where(np.isfinite(robot.velocity_limit), robot.velocity_limit, 1.0)
    a_max = np.where(np.isfinite(robot.acceleration_limit), robot.acceleration_limit, 10.0)
    cases: list[Case] = []
    while len(cases) < n:
        q0 = np.clip(robot.home + rng.normal(0.0, spread, robot.nq), robot.lower, robot.upper)
        q0[robot.gripper_indices] = robot.home[robot.gripper_indices]
        if not checker.check(q0[None], sf.State(q0)).passed:
            continue
        v0 = rng.uniform(-speed_fraction, speed_fraction, robot.nq) * v_max
        acceleration = rng.normal(0.0, a_max / 3.0)
        v0[robot.gripper_indices] = 0.0
        acceleration[robot.gripper_indices] = 0.0
        times = dt * np.arange(1, K + 1)[:, None]
        # Velocities saturate at speed_fraction of the limits, so per-step motion stays alike for every K.
        velocity = np.clip(v0 + acceleration * times, -speed_fraction * v_max, speed_fraction * v_max)
        chunk = q0 + dt * np.cumsum(velocity, axis=0)
        cases.append(Case(sf.State(q0, dq=v0), np.clip(chunk, robot.lower, robot.upper)))
    return cases


def latency(checker: sf.KinematicChecker, cases: list[Case], repeats: int = 1) -> tuple[np.ndarray, list[sf.Verdict]]:
    """Seconds per ``check`` call, and the verdicts."""
    times, verdicts = [], []
    for _ in range(repeats):
        for case in cases:
            start = time.perf_counter()
            verdict = checker.check(case.chunk, case.state)
            times.append(time.perf_counter() - start)
            verdicts.append(verdict)
    return np.array(times), verdicts[: len(cases)]


def limits_pass(checker: sf.KinematicChecker, path: np.ndarray, dq0: np.ndarray | None) -> bool:
    """The reference routes' limit test: the checker's limit classes (position, velocity, acceleration, braking)
    in NumPy, as a user without safefilter would write them."""
    return not (
        checker.position_limit.violations(path)
        or checker.velocity_limit.violations(path)
        or checker.acceleration_limit.violations(path, dq0)
        or checker.braking_limit.violations(path)
    )


def _checker(robot_name: str, n_objects: int, seed: int = 0) -> sf.KinematicChecker:
    robot = sf.Robot.from_preset(robot_name)
    scene = sf.Scene.table_with_boxes(n_objects, seed=seed)
    return sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)


def _against_pybullet(checker: sf.KinematicChecker, cases: list[Case], verdicts: list[sf.Verdict]) -> list[str]:
    """The PyBullet route on the first cases, timed against ``check()`` on the same chunks."""
    from safefilter.kinematic.reference.pybullet_route import PyBulletReference

    reference = PyBulletReference(checker.robot, checker.scene, margin=checker.margin)
    ref_times, paired, agree = [], [], 0
    # Interleaved, chunk by chunk: a drift in this shared machine's speed then slows both routes alike.
    for case, verdict in tqdm(list(zip(cases, verdicts)), desc="pybullet route", leave=False):
        start = time.perf_counter()
        checker.check(case.chunk, case.state)
        paired.append(time.perf_counter() - start)
        start = time.perf_counter()
        path = np.vstack([case.state.q, case.chunk])
        limits_ok = limits_pass(checker, path, case.state.dq)
        result = reference.check_path(path, resolution_m=0.01)
        ref_times.append(time.perf_counter() - start)
        agree += (limits_ok and not result.collides) == verdict.passed
    reference.close()
    # And each route in its own steady state (warm caches, as in a control loop), back to back.
    steady, _ = latency(checker, cases)
    ref, own = np.array(ref_times), np.array(paired)
    return [
        f"- PyBullet route (limits + getClosestPoints sampled every 1 cm of EE travel), {len(ref)} chunks:"
        f" {percentiles_ms(ref)}",
        f"- safefilter check() on the same chunks, right after: {percentiles_ms(steady)}",
        f"- ratio (PyBullet p50 / safefilter p50): {np.median(ref) / np.median(steady):.1f}x;"
        f" verdicts agree on {agree}/{len(ref)}",
        f"- interleaved chunk by chunk (each route on caches the other just used): safefilter {percentiles_ms(own)},"
        f" ratio {np.median(ref) / np.median(own):.1f}x",
    ]


def _growth_times(checker: sf.KinematicChecker, n_chunks: int, K: int, seed: int) -> np.ndarray:
    """Seconds per ``check`` call on a fifth of the headline's chunk count (at least 50)."""
    return latency(checker, policy_like_cases(checker, max(50, n_chunks // 5), K=K, seed=seed))[0]


def _growth(checker: sf.KinematicChecker, n_chunks: int, seed: int) -> list[str]:
    """Latency against chunk length K, scene objects and robot."""
    lines = ["## Latency against chunk length K (Panda, 10 boxes)"]
    for K in (1, 5, 10, 20):
        times = _growth_times(checker, n_chunks, K, seed + K)
        lines.append(f"- K={K:3d}: {percentiles_ms(times)}   per step {np.median(times) / K * 1e3:.3f} ms")
    lines += ["", "## Latency against scene objects (Panda, K=5)"]
    for n_objects in (0, 10, 50, 200):
        o_checker = _checker("panda", n_objects, seed)
        times = _growth_times(o_checker, n_chunks, 5, seed + 1)
        lines.append(f"- {n_objects:3d} boxes (+ table): {percentiles_ms(times)}   pairs {o_checker.collision.n_pairs}")
    lines += ["", "## Latency against robot (10 boxes, K=5)"]
    for robot_name in ("panda", "ur5"):
        r_checker = _checker(robot_name, 10, seed)
        times = _growth_times(r_checker, n_chunks, 5, seed + 2)
        lines.append(f"- {robot_name:6s}: {percentiles_ms(times)}   pairs {r_checker.collision.n_pairs}")
    return lines


def bench_kinematic(n_chunks: int = 1000, n_reference: int = 200, seed: int = 0, quick: bool = False) -> str:
    """Latency of ``check()`` against the PyBullet route, and how the cost grows with K, objects and robot.

    Args:
        n_chunks: Chunks of the headline run (a fifth of them, at least 50, per growth point).
        n_reference: Chunks also run through the PyBullet route.
        seed: Seed of the scene and the chunks.
        quick: A small run (100 chunks, 20 through PyBullet), for smoke tests.

    Returns:
        A Markdown report (also printed by the CLI).
    """
    if quick:
        n_chunks, n_reference = 100, 20
    lines = [report_title("kinematic"), ""]
    checker = _checker("panda", 10, seed)
    cases = policy_like_cases(checker, n_chunks, K=5, seed=seed)
    checker.check(cases[0].chunk, cases[0].state)  # warm caches outside the timing
    times, verdicts = latency(checker, tqdm(cases, desc="safefilter check", leave=False))  # type: ignore[arg-type]
    passed = sum(v.passed for v in verdicts)
    lines += [
        "## Headline: Panda, table + 10 boxes, K=5, JointPosition at 20 Hz, margin 10 mm, certified sweep on",
        f"- chunks: {len(cases)} ({passed} pass, {len(cases) - passed} reject)",
        f"- safefilter check():            {percentiles_ms(times)}",
    ]
    lines += _against_pybullet(checker, cases[:n_reference], verdicts)
    lines += [""] + _growth(checker, n_chunks, seed)
    return "\n".join(lines)
