"""Benchmarks: ``safefilter bench kinematic``. Speed targets are checked here, not in timed tests."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

import safefilter as sf


@dataclass
class Case:
    """One benchmark chunk: a start state and K joint waypoints."""

    state: sf.State
    chunk: np.ndarray


def machine_description() -> str:
    """CPU model and core count, for the performance log."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as stream:
            for line in stream:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def policy_like_cases(
    checker: sf.KinematicChecker, n: int, K: int, seed: int, speed_fraction: float = 0.5
) -> list[Case]:
    """Smooth chunks like a policy's: constant acceleration from a start velocity, from collision-free starts.

    Start configurations scatter around the robot's home (so that the arm works above the table, among the boxes);
    velocities stay within ``speed_fraction`` of the limits and accelerations are drawn at a third of theirs, so most
    chunks respect the limits and the verdicts are decided by the collision checks.
    """
    robot = checker.robot
    rng = np.random.default_rng(seed)
    dt = checker.action_space.dt
    v_max = np.where(np.isfinite(robot.velocity_limit), robot.velocity_limit, 1.0)
    a_max = np.where(np.isfinite(robot.acceleration_limit), robot.acceleration_limit, 10.0)
    cases: list[Case] = []
    while len(cases) < n:
        q0 = np.clip(robot.home + rng.normal(0.0, 0.35, robot.nq), robot.lower, robot.upper)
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


def _ms(times: np.ndarray) -> str:
    return f"p50 {np.median(times) * 1e3:7.3f} ms   p99 {np.percentile(times, 99) * 1e3:7.3f} ms"


def _checker(robot_name: str, n_objects: int, seed: int = 0) -> sf.KinematicChecker:
    robot = sf.Robot.from_preset(robot_name)
    scene = sf.Scene.table_with_boxes(n_objects, seed=seed)
    return sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)


def bench_kinematic(n_chunks: int = 1000, n_reference: int = 200, seed: int = 0, quick: bool = False) -> str:
    """Latency of ``check()`` against the PyBullet route, and how the cost grows with K, objects and robot.

    Returns:
        A Markdown report (also printed by the CLI).
    """
    from safefilter.kinematic.reference.pybullet_route import PyBulletReference

    if quick:
        n_chunks, n_reference = 100, 20
    lines = [f"# safefilter bench kinematic ({time.strftime('%Y-%m-%d')}, {machine_description()})", ""]
    checker = _checker("panda", 10, seed)
    cases = policy_like_cases(checker, n_chunks, K=5, seed=seed)
    checker.check(cases[0].chunk, cases[0].state)  # warm caches outside the timing
    times, verdicts = latency(checker, tqdm(cases, desc="safefilter check", leave=False))  # type: ignore[arg-type]
    passed = sum(v.passed for v in verdicts)
    lines += [
        "## Headline: Panda, table + 10 boxes, K=5, JointPosition at 20 Hz, margin 10 mm, certified sweep on",
        f"- chunks: {len(cases)} ({passed} pass, {len(cases) - passed} reject)",
        f"- safefilter check():            {_ms(times)}",
    ]
    reference = PyBulletReference(checker.robot, checker.scene, margin=checker.margin)
    ref_times, paired, agree = [], [], 0
    # Interleaved, chunk by chunk: a drift in this shared machine's speed then slows both routes alike.
    for case, verdict in tqdm(list(zip(cases[:n_reference], verdicts)), desc="pybullet route", leave=False):
        start = time.perf_counter()
        checker.check(case.chunk, case.state)
        paired.append(time.perf_counter() - start)
        start = time.perf_counter()
        path = np.vstack([case.state.q, case.chunk])
        limits_ok = not (
            checker.position_limit.violations(path)
            or checker.velocity_limit.violations(path)
            or checker.acceleration_limit.violations(path, case.state.dq)
        )
        result = reference.check_path(path, resolution_m=0.01)
        ref_times.append(time.perf_counter() - start)
        agree += (limits_ok and not result.collides) == verdict.passed
    reference.close()
    # And each route in its own steady state (warm caches, as in a control loop), back to back.
    steady, _ = latency(checker, cases[:n_reference])
    ref, own = np.array(ref_times), np.array(paired)
    lines += [
        f"- PyBullet route (limits + getClosestPoints sampled every 1 cm of EE travel), {len(ref)} chunks: {_ms(ref)}",
        f"- safefilter check() on the same chunks, right after: {_ms(steady)}",
        f"- ratio (PyBullet p50 / safefilter p50): {np.median(ref) / np.median(steady):.1f}x;"
        f" verdicts agree on {agree}/{len(ref)}",
        f"- interleaved chunk by chunk (each route on caches the other just used): safefilter {_ms(own)},"
        f" ratio {np.median(ref) / np.median(own):.1f}x",
        "",
        "## Latency against chunk length K (Panda, 10 boxes)",
    ]
    for K in (1, 5, 10, 20):
        k_cases = policy_like_cases(checker, max(50, n_chunks // 5), K=K, seed=seed + K)
        k_times, _ = latency(checker, k_cases)
        lines.append(f"- K={K:3d}: {_ms(k_times)}   per step {np.median(k_times) / K * 1e3:.3f} ms")
    lines += ["", "## Latency against scene objects (Panda, K=5)"]
    for n_objects in (0, 10, 50, 200):
        o_checker = _checker("panda", n_objects, seed)
        o_cases = policy_like_cases(o_checker, max(50, n_chunks // 5), K=5, seed=seed + 1)
        o_times, _ = latency(o_checker, o_cases)
        lines.append(f"- {n_objects:3d} boxes (+ table): {_ms(o_times)}   pairs {o_checker.collision.n_pairs}")
    lines += ["", "## Latency against robot (10 boxes, K=5)"]
    for robot_name in ("panda", "ur5"):
        r_checker = _checker(robot_name, 10, seed)
        r_cases = policy_like_cases(r_checker, max(50, n_chunks // 5), K=5, seed=seed + 2)
        r_times, _ = latency(r_checker, r_cases)
        lines.append(f"- {robot_name:6s}: {_ms(r_times)}   pairs {r_checker.collision.n_pairs}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ repair
OBSTACLE = "near_miss_obstacle"
_PARKED = ((0.0, 0.0, -10.0), (0.0, 0.0, 0.0, 1.0))


@dataclass
class NearMiss:
    """A near-miss chunk: its kind, start state, chunk, and the obstacle pose it needs (or None)."""

    kind: str
    state: sf.State
    chunk: np.ndarray
    obstacle_pose: np.ndarray | None


def near_miss_scene(n_boxes: int = 10, seed: int = 0) -> sf.Scene:
    """The repair bench's scene: a table, boxes, and one 5 cm obstacle that the collision near-misses move."""
    scene = sf.Scene.table_with_boxes(n_boxes, seed=seed)
    scene.add_box(OBSTACLE, (0.05, 0.05, 0.05), _PARKED)
    return scene


def place_obstacle(scene: sf.Scene, pose: np.ndarray | None) -> None:
    scene.set_pose(OBSTACLE, pose if pose is not None else _PARKED)


def near_miss_cases(repair: object, n: int, K: int = 5, seed: int = 0) -> list[NearMiss]:
    """Chunks that fail the check by a little, every violation within the repair's radii.

    Four kinds, in turn: a joint creeping past a position limit, a chunk sped up past a velocity limit, a sharper
    turn past an acceleration limit, and an obstacle placed so that the arm comes within the margin (or touches).
    Each candidate is kept only if the checker rejects it and the repair calls it a near-miss.
    """
    from safefilter.kinematic.repair import Repair

    assert isinstance(repair, Repair)
    checker, robot = repair.checker, repair.robot
    rng = np.random.default_rng(seed)
    bases = policy_like_cases(checker, 4 * n, K=K, seed=seed, speed_fraction=0.3)
    bases = [b for b in bases if checker.check(b.chunk, b.state).passed]
    arm = robot.arm_indices
    kinds = ("joint", "velocity", "acceleration", "collision")
    cases: list[NearMiss] = []
    attempts = 0
    while len(cases) < n and attempts < 40 * n:
        base = bases[attempts % len(bases)]
        kind = kinds[attempts % 4]
        attempts += 1
        q0, chunk, pose = base.state.q, base.chunk.copy(), None
        if kind == "joint":
            i = int(rng.choice(arm))
            overshoot = rng.uniform(0.2, 0.9) * repair.joint_radius
            ramp = np.linspace(0.0, 1.0, K + 1)[1:]
            upper = rng.random() < 0.5
            limit = robot.upper[i] if upper else robot.lower[i]
            start = limit - (0.5 * repair.joint_radius if upper else -0.5 * repair.joint_radius)
            q0 = q0.copy()
            q0[i] = start
            chunk[:, i] = start + ramp * (limit + (overshoot if upper else -overshoot) - start)
        elif kind == "velocity":
            # Cruise at constant velocity (so no acceleration), one joint a little faster than its limit.
            i = int(rng.choice(arm))
            velocity = np.zeros(robot.nq)
            velocity[arm] = rng.uniform(-0.2, 0.2, len(arm)) * robot.velocity_limit[arm]
            velocity[i] = rng.choice([-1.0, 1.0]) * (1.0 + rng.uniform(0.05, 0.8) * repair.velocity_fraction)
            velocity[i] *= robot.velocity_limit[i]
            chunk = q0 + checker.action_space.dt * np.arange(1, K + 1)[:, None] * velocity
            # The robot already cruises just inside its limits, so the first step need not brake harder than
            # the acceleration limits allow.
            current = np.clip(velocity, -0.95 * robot.velocity_limit, 0.95 * robot.velocity_limit)
            base = Case(sf.State(q0, dq=current), chunk)
        elif kind == "acceleration":
            i = int(rng.choice(arm))
            bump = np.zeros(K)
            bump[K // 2] = 1.0
            excess = (1.0 + rng.uniform(0.05, 0.8) * repair.acceleration_fraction) * robot.acceleration_limit[i]
            chunk[:, i] += 0.5 * bump * excess * checker.action_space.dt**2
        else:
            pose = _obstacle_pose_near(checker, rng, q0, chunk, repair.distance_radius)
            if pose is None:
                continue
        place_obstacle(checker.scene, pose)
        state = sf.State(q0, dq=base.state.dq)
        verdict = checker.check(chunk, state)
        if not verdict.passed and not repair.beyond_radii(verdict):
            cases.append(NearMiss(kind, state, chunk, pose))
    place_obstacle(checker.scene, None)
    return cases


def _obstacle_pose_near(
    checker: sf.KinematicChecker, rng: np.random.Generator, q0: np.ndarray, chunk: np.ndarray, radius: float
) -> np.ndarray | None:
    """A pose for the obstacle that leaves the chunk's closest approach a little inside the margin."""
    robot = checker.robot
    k = int(rng.integers(len(chunk)))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    anchor = robot.frame_pose(chunk[k], rng.choice(["panda_hand", "panda_link6", "panda_link5"]))[:3, 3]
    if robot.name != "panda":
        anchor = robot.frame_pose(chunk[k])[:3, 3]
    target = checker.margin - rng.uniform(0.1, 0.9) * radius
    offset = 0.2
    pose = np.eye(4)
    collision = checker.collision
    for _ in range(6):
        pose[:3, 3] = anchor + offset * direction
        place_obstacle(checker.scene, pose)
        collision = checker.collision
        pairs = np.array([i for i, (_, b) in enumerate(collision.pair_names) if b == OBSTACLE])
        closest = min(collision.distances(q, pairs).min() for q in np.vstack([q0, chunk]))
        offset += target - closest
        if abs(target - closest) < 2e-4:
            return pose.copy()
    return None


def bench_repair(n_cases: int = 1000, n_reference: int | None = None, seed: int = 0, quick: bool = False) -> str:
    """Repair success, deviation and latency on generated near-misses, against the IPOPT reference, in one run."""
    from collections import Counter

    from safefilter.kinematic.reference.ipopt_repair import IpoptReference
    from safefilter.kinematic.repair import Repair

    if quick:
        n_cases = 40
    robot = sf.Robot.from_preset("panda")
    scene = near_miss_scene(10, seed)
    checker = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
    repair = Repair(checker)
    reference = IpoptReference(repair)
    cases = near_miss_cases(repair, n_cases, K=5, seed=seed)
    n_reference = len(cases) if n_reference is None else min(n_reference, len(cases))
    # Warm the OSQP workspaces once, outside the timing, as a long-running filter would have them.
    for case in cases[:8]:
        place_obstacle(scene, case.obstacle_pose)
        repair.repair(case.chunk, case.state)
    latency, with_check, deviation_max, deviation_rms, gaps, ipopt_solve, ipopt_total = [], [], [], [], [], [], []
    outcome: Counter[str] = Counter()
    by_kind: Counter[tuple[str, bool]] = Counter()
    repaired_cases = []
    # Pass 1: the OSQP repair on every case. Pass 2: IPOPT on the same problems. Same run, not interleaved, so
    # that neither solver runs on caches the other has just evicted.
    for case in tqdm(cases, desc="OSQP repair", leave=False):
        place_obstacle(scene, case.obstacle_pose)
        start = time.perf_counter()
        original = checker.check(case.chunk, case.state)
        middle = time.perf_counter()
        verdict = repair.repair(case.chunk, case.state, verdict=original)
        end = time.perf_counter()
        latency.append(end - middle)
        with_check.append(end - start)
        repaired = verdict.status == sf.Status.REPAIRED
        by_kind[(case.kind, repaired)] += 1
        outcome["repaired" if repaired else str(verdict.info.get("repair_failure"))] += 1
        if repaired:
            deviation = np.abs(verdict.waypoints - original.waypoints)
            deviation_max.append(deviation.max())
            deviation_rms.append(np.sqrt((deviation**2).mean()))
            repaired_cases.append((case, original, verdict))
    for case, original, verdict in tqdm(repaired_cases[:n_reference], desc="IPOPT reference", leave=False):
        place_obstacle(scene, case.obstacle_pose)
        solution = reference.solve(case.state, original.waypoints, verdict.info["repair"].rows)
        ipopt_solve.append(solution.solve_s)
        ipopt_total.append(solution.total_s)
        if solution.solved:
            objective = repair.objective(verdict.waypoints, original.waypoints)
            gaps.append((objective - solution.objective) / max(solution.objective, 1e-12))
    place_obstacle(scene, None)
    lat, full = np.array(latency), np.array(with_check)
    solve, total = np.array(ipopt_solve), np.array(ipopt_total)
    gap = np.array(gaps)
    kinds = sorted({kind for kind, _ in by_kind})
    per_kind = ", ".join(f"{k} {by_kind[(k, True)]}/{by_kind[(k, True)] + by_kind[(k, False)]}" for k in kinds)
    lines = [
        f"# safefilter bench repair ({time.strftime('%Y-%m-%d')}, {machine_description()})",
        "",
        "Panda, table + 10 boxes + one 5 cm obstacle, K=5 JointPosition at 20 Hz, margin 10 mm; radii:"
        f" joint {repair.joint_radius} rad, velocity {repair.velocity_fraction:.0%}, acceleration"
        f" {repair.acceleration_fraction:.0%}, clearance {repair.distance_radius * 1e3:.0f} mm.",
        "",
        f"- near-miss chunks: {len(cases)} ({per_kind})",
        f"- repaired (passed the full check, sweep included): {outcome['repaired']}/{len(cases)}"
        f" = {outcome['repaired'] / len(cases):.1%}; failures: "
        + (", ".join(f"{k} {v}" for k, v in outcome.items() if k != "repaired") or "none"),
        f"- deviation from the original, max |dq| per chunk: mean {np.mean(deviation_max):.4f} rad,"
        f" p95 {np.percentile(deviation_max, 95):.4f} rad; RMS per chunk: mean {np.mean(deviation_rms):.4f} rad,"
        f" p95 {np.percentile(deviation_rms, 95):.4f} rad",
        f"- OSQP repair latency (given the rejecting verdict): p50 {np.median(lat) * 1e3:.3f} ms,"
        f" p99 {np.percentile(lat, 99) * 1e3:.3f} ms",
        f"- check + repair: p50 {np.median(full) * 1e3:.3f} ms, p99 {np.percentile(full, 99) * 1e3:.3f} ms",
        f"- IPOPT reference ({len(solve)} cases): solve p50 {np.median(solve) * 1e3:.2f} ms,"
        f" p99 {np.percentile(solve, 99) * 1e3:.2f} ms; build + solve p50 {np.median(total) * 1e3:.2f} ms",
        f"- speed-up, IPOPT solve p50 / OSQP repair p50: {np.median(solve) / np.median(lat):.1f}x;"
        f" IPOPT build + solve p50 / OSQP repair p50: {np.median(total) / np.median(lat):.1f}x",
        f"- objective gap (OSQP - IPOPT) / IPOPT on the {len(gap)} cases both solve: median {np.median(gap):+.2%},"
        f" p95 |gap| {np.percentile(np.abs(gap), 95):.2%}, share within 5%: {np.mean(np.abs(gap) <= 0.05):.1%}",
    ]
    return "\n".join(lines)


def bench_data(episodes_per_family: int = 10, seed: int = 0, quick: bool = False, profile: str | None = None) -> str:
    """Labelled chunks per second on one core: rollouts plus labelling, with and without images.

    A labelled chunk is one row of the label datasets: every executed window of K actions (stride 1) plus, with
    counterfactual branches, every candidate of every planning step. ``profile``: the base policy's pace (None:
    the default).
    """
    import tempfile
    from pathlib import Path

    import torch

    from safefilter.data import dataset
    from safefilter.data.critic import Critic, ValueNetwork, feature_dim
    from safefilter.data.parallel import RunSpec, generate
    from safefilter.data.policy import get_profile
    from safefilter.data.rollout import RolloutConfig

    pace = get_profile(profile).name
    torch.set_num_threads(1)
    if quick:
        episodes_per_family = 1
    lines = [f"# safefilter bench data ({time.strftime('%Y-%m-%d')}, {machine_description()})", ""]
    lines.append(
        f"One process (one core), all four families x {episodes_per_family} episodes (one shard each, as in a run),"
        f" K=5, N=5 candidates, 64x64 camera at planning steps, base-policy profile {pace}."
    )
    lines.append("")
    for images in (False, True):
        for counterfactual in (False, True):
            spec = RunSpec(
                episodes_per_family=episodes_per_family,
                seed=seed,
                shard_size=episodes_per_family,
                rollout=RolloutConfig(counterfactual=counterfactual, render_images=images, profile=pace),
            )
            with tempfile.TemporaryDirectory(prefix="safefilter_bench_data_") as folder:
                start = time.perf_counter()
                merged = generate(spec, folder, workers=1, progress=False)
                rolled = time.perf_counter() - start
                network = ValueNetwork(feature_dim(9, 4))
                critic = Critic(network, n_tasks=4, n_joints=9)
                summary = dataset.label_file(Path(merged), critic, task_count=4, stride=1)
                total = time.perf_counter() - start
            rows = int(summary["rows"])
            lines.append(
                f"- images {'on ' if images else 'off'}, counterfactual {'on ' if counterfactual else 'off'}:"
                f" {rows} labelled chunks in {total:.1f} s (rollouts {rolled:.1f} s) ="
                f" **{rows / total:.0f} chunks/s/core**"
            )
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------- learned layer
def _recorded_states(
    n_states: int, seed: int = 0, profile: str | None = None
) -> list[tuple[sf.State, dict[str, np.ndarray], object]]:
    """(state, obs, env) at the planning steps of base-policy episodes: the verifier's and scheduler's real input."""
    from safefilter.data.policy import env_and_policy
    from safefilter.data.rollout import candidate_seed
    from safefilter.eval.closed_loop import state_from_env

    out: list[tuple[sf.State, dict[str, np.ndarray], object]] = []
    families = ("pick_place", "push", "reach", "two_stage")
    episode = 0
    while len(out) < n_states:
        family = families[episode % len(families)]
        env, policy = env_and_policy(family, profile, render_images=False)
        obs, _ = env.reset(seed=2_000_000 + seed + episode)
        done, gripper, q_previous = False, -1.0, env.world.q.copy()
        while not done and len(out) < n_states:
            state = state_from_env(env, obs, False, gripper, q_previous)
            out.append((state, obs, env))
            for action in policy.sample(obs, candidate_seed(seed + episode, env.steps, 0)):
                gripper, q_previous = float(action[6]), env.world.q.copy()
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
                if done:
                    break
        episode += 1
    return out


def _verifier(checkpoint: str) -> tuple[object, str]:
    """The checkpoint's verifier, or (when there is none) an untrained default model of the same architecture."""
    import torch

    from safefilter.learned.batch import StateSpec
    from safefilter.learned.model import VerifierConfig, build_model
    from safefilter.learned.verifier import LearnedVerifier

    torch.set_num_threads(1)
    if (Path(checkpoint) / "verifier.json").is_file():
        return LearnedVerifier.from_checkpoint(checkpoint), f"checkpoint {checkpoint}"
    spec = StateSpec()
    config = VerifierConfig.embedded(state_dim=47, state_keys=spec.keys, state_groups=(9, 7, 28, 3), use_image=False)
    return LearnedVerifier(build_model(config), spec), "untrained default architecture (no checkpoint found)"


def _profile(checkpoint: str) -> str | None:
    """The base-policy profile the checkpoint's verifier was trained on (None without a checkpoint: the default)."""
    from safefilter.eval.closed_loop import checkpoint_profile

    return checkpoint_profile(checkpoint) if (Path(checkpoint) / "verifier.json").is_file() else None


def bench_verifier(checkpoint: str, quick: bool = False, n_calls: int = 2000) -> str:
    """Single-chunk and N=5 forward latency of the learned verifier on CPU (one torch thread)."""
    if quick:
        n_calls = 100
    verifier, source = _verifier(checkpoint)
    recorded = _recorded_states(20, profile=_profile(checkpoint))
    rng = np.random.default_rng(0)
    chunks = rng.normal(0.0, 0.01, (n_calls, 5, 5, 7))
    for state, _, _ in recorded[:5]:
        verifier.score(chunks[0], state)  # type: ignore[attr-defined]  # warm-up: allocator, caches
    lines = [f"# safefilter bench verifier ({time.strftime('%Y-%m-%d')}, {machine_description()})", "", f"- {source}"]
    for n in (1, 5):
        times = []
        for i in range(n_calls):
            state = recorded[i % len(recorded)][0]
            start = time.perf_counter()
            verifier.score(chunks[i, :n], state)  # type: ignore[attr-defined]
            times.append(time.perf_counter() - start)
        array = np.array(times)
        lines.append(
            f"- N={n} candidates in one pass, {n_calls} calls, 1 torch thread: {_ms(array)};"
            f" throughput {n / np.median(array):.0f} chunks/s"
        )
    _close(recorded)
    return "\n".join(lines)


def _close(recorded: list[tuple[sf.State, dict[str, np.ndarray], object]]) -> None:
    for env in dict.fromkeys(e for _, _, e in recorded):
        env.close()  # type: ignore[attr-defined]


def bench_scheduler(checkpoint: str, quick: bool = False, n_states: int = 200) -> str:
    """Sequential against batched candidate scoring in the layered filter's scheduler, on recorded states."""
    from safefilter.data.policy import ScriptedPolicy
    from safefilter.data.rollout import candidate_seed
    from safefilter.filter import SafetyFilter
    from safefilter.kinematic.checker import KinematicChecker
    from safefilter.kinematic.repair import Repair
    from safefilter.scheduler.scheduler import Scheduler, bench_scheduler_batching

    if quick:
        n_states = 20
    verifier, source = _verifier(checkpoint)
    profile = _profile(checkpoint)
    recorded = _recorded_states(n_states, profile=profile)
    lines = [f"# safefilter bench scheduler ({time.strftime('%Y-%m-%d')}, {machine_description()})", "", f"- {source}"]
    results = []
    for env in dict.fromkeys(e for _, _, e in recorded):
        states = [(s, o) for s, o, e in recorded if e is env]
        obs_of = {id(s): o for s, o in states}
        policy = ScriptedPolicy(env.family.name, profile=profile)  # type: ignore[attr-defined]
        checker = KinematicChecker(env.robot, env.checker.scene, env.world.action_space, margin=0.01)  # type: ignore[attr-defined]

        def sample(state: sf.State, i: int, obs_of: dict = obs_of, policy: ScriptedPolicy = policy) -> np.ndarray:
            return policy.sample(obs_of[id(state)], candidate_seed(0, state.t, i))

        def sample_batch(state: sf.State, n: int, sample: object = sample) -> np.ndarray:
            return np.stack([sample(state, i) for i in range(n)])  # type: ignore[operator]

        def factory(batched: bool, checker: KinematicChecker = checker) -> Scheduler:
            layered = SafetyFilter(checker, verifier=verifier, repair=Repair(checker))
            return Scheduler(layered, n_max=5, warmup=0, batched=batched)

        results.append(bench_scheduler_batching(factory, sample, sample_batch, [s for s, _ in states]))
    for mode in ("sequential", "batched"):
        p50 = np.median([r[mode]["decision_ms_p50"] for r in results])
        calls = np.mean([r[mode]["verifier_calls_mean"] for r in results])
        attempts = np.mean([r[mode]["attempts_mean"] for r in results])
        lines.append(
            f"- {mode:10s}: decision p50 {p50:.2f} ms (sampling excluded), verifier calls / step {calls:.2f},"
            f" attempts / step {attempts:.2f}"
        )
    _close(recorded)
    same = np.mean([r["same_decisions"] for r in results])
    lines.append(f"- same decisions in both modes: {100 * same:.1f} % of {len(recorded)} states (T_w = 0, N = 5)")
    return "\n".join(lines)
