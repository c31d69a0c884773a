"""``safefilter bench repair``: repair success, deviation and latency on generated near-misses, against IPOPT and
against the same repair solving every QP cold.

The near-miss generator (:func:`near_miss_scene`, :func:`near_miss_cases`, :func:`place_obstacle`) also feeds the
repair's tests.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

import safefilter as sf
from safefilter.eval.bench.kinematic import Case, policy_like_cases
from safefilter.eval.bench.report import report_title

if TYPE_CHECKING:
    from safefilter.kinematic.reference.ipopt_repair import IpoptReference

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
    """Move the near-miss obstacle to ``pose``, or park it far below the table (None)."""
    scene.set_pose(OBSTACLE, pose if pose is not None else _PARKED)


def near_miss_cases(repair: sf.Repair, n: int, K: int = 5, seed: int = 0) -> list[NearMiss]:
    """Chunks that fail the check by a little, every violation within the repair's radii.

    Four kinds, in turn: a joint creeping past a position limit, a chunk sped up past a velocity limit, a sharper
    turn past an acceleration limit, and an obstacle placed so that the arm comes within the margin (or touches).
    Each candidate is kept only if the checker rejects it and the repair calls it a near-miss.
    """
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
        verdict = checker.check(chunk, state, complete=True)  # a near-miss in every reason, collisions too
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


@dataclass
class _RepairRun:
    """What the three passes of the repair bench measured."""

    latency: list[float] = field(default_factory=list)  # [s], given the rejecting verdict
    with_check: list[float] = field(default_factory=list)  # [s], check + repair
    deviation_max: list[float] = field(default_factory=list)  # [rad], per repaired chunk
    deviation_rms: list[float] = field(default_factory=list)  # [rad], per repaired chunk
    gaps: list[float] = field(default_factory=list)  # relative objective gap to IPOPT
    ipopt_solve: list[float] = field(default_factory=list)  # [s]
    ipopt_total: list[float] = field(default_factory=list)  # [s], build + solve
    solver_iterations: list[int] = field(default_factory=list)  # OSQP ADMM iterations per repaired chunk
    qp_solves: int = 0  # over the repaired chunks
    second_passes: int = 0  # QP solves whose loose, polished first pass failed the KKT check
    warm: list[float] = field(default_factory=list)  # [s], pass 3
    cold: list[float] = field(default_factory=list)  # [s], pass 3
    cold_repaired: int = 0
    warm_repaired: int = 0
    cold_warm_difference: list[float] = field(default_factory=list)  # [rad], max |q_warm - q_cold| per chunk
    outcome: Counter[str] = field(default_factory=Counter)
    by_kind: Counter[tuple[str, bool]] = field(default_factory=Counter)
    repaired: list[tuple[NearMiss, sf.Verdict, sf.Verdict]] = field(default_factory=list)


def _osqp_pass(run: _RepairRun, repair: sf.Repair, cases: list[NearMiss]) -> None:
    """The OSQP repair on every case: latency, outcome and deviation from the original chunk."""
    checker = repair.checker
    for case in tqdm(cases, desc="OSQP repair", leave=False):
        place_obstacle(checker.scene, case.obstacle_pose)
        start = time.perf_counter()
        original = checker.check(case.chunk, case.state)
        middle = time.perf_counter()
        verdict = repair.repair(case.chunk, case.state, verdict=original)
        end = time.perf_counter()
        run.latency.append(end - middle)
        run.with_check.append(end - start)
        repaired = verdict.status == sf.Status.REPAIRED
        run.by_kind[(case.kind, repaired)] += 1
        run.outcome["repaired" if repaired else str(verdict.info.get("repair_failure"))] += 1
        if repaired:
            deviation = np.abs(verdict.waypoints - original.waypoints)
            run.deviation_max.append(deviation.max())
            run.deviation_rms.append(np.sqrt((deviation**2).mean()))
            run.repaired.append((case, original, verdict))
            report = verdict.info["repair"]
            run.solver_iterations.append(report.solver_iterations)
            run.qp_solves += report.iterations
            run.second_passes += report.second_passes


def _cold_warm_pass(run: _RepairRun, warm: sf.Repair, cold: sf.Repair, cases: list[NearMiss]) -> None:
    """The warm repair and a cold one (every QP set up afresh, from OSQP's default start) on every case, in turn.

    The two alternate which goes first on each case, so that neither always finds the other's caches.
    """
    checker = warm.checker
    for i, case in enumerate(tqdm(cases, desc="cold vs warm", leave=False)):
        place_obstacle(checker.scene, case.obstacle_pose)
        original = checker.check(case.chunk, case.state)
        verdicts = {}
        for name in ("warm", "cold") if i % 2 == 0 else ("cold", "warm"):
            start = time.perf_counter()
            verdicts[name] = (warm if name == "warm" else cold).repair(case.chunk, case.state, verdict=original)
            getattr(run, name).append(time.perf_counter() - start)
        repaired = [verdicts[name].status == sf.Status.REPAIRED for name in ("warm", "cold")]
        run.warm_repaired += repaired[0]
        run.cold_repaired += repaired[1]
        if all(repaired):
            run.cold_warm_difference.append(
                float(np.abs(verdicts["warm"].waypoints - verdicts["cold"].waypoints).max())
            )


def _ipopt_pass(run: _RepairRun, repair: sf.Repair, reference: IpoptReference, n_reference: int) -> None:
    """IPOPT on the problems the OSQP repair solved: its time, and the objective gap where both solve."""
    scene = repair.checker.scene
    for case, original, verdict in tqdm(run.repaired[:n_reference], desc="IPOPT reference", leave=False):
        place_obstacle(scene, case.obstacle_pose)
        solution = reference.solve(case.state, original.waypoints, verdict.info["repair"].rows)
        run.ipopt_solve.append(solution.solve_s)
        run.ipopt_total.append(solution.total_s)
        if solution.solved:
            objective = repair.objective(verdict.waypoints, original.waypoints)
            run.gaps.append((objective - solution.objective) / max(solution.objective, 1e-12))


def _report(run: _RepairRun, repair: sf.Repair, n_cases: int) -> str:
    lat, full = np.array(run.latency), np.array(run.with_check)
    solve, total = np.array(run.ipopt_solve), np.array(run.ipopt_total)
    gap = np.array(run.gaps)
    warm, cold = np.array(run.warm), np.array(run.cold)
    apart = np.array(run.cold_warm_difference or [np.nan])  # nan: no chunk that both repaired
    outcome, by_kind = run.outcome, run.by_kind
    kinds = sorted({kind for kind, _ in by_kind})
    per_kind = ", ".join(f"{k} {by_kind[(k, True)]}/{by_kind[(k, True)] + by_kind[(k, False)]}" for k in kinds)
    lines = [
        report_title("repair"),
        "",
        "Panda, table + 10 boxes + one 5 cm obstacle, K=5 JointPosition at 20 Hz, margin 10 mm; radii:"
        f" joint {repair.joint_radius} rad, velocity {repair.velocity_fraction:.0%}, acceleration"
        f" {repair.acceleration_fraction:.0%}, clearance {repair.distance_radius * 1e3:.0f} mm.",
        "",
        f"- near-miss chunks: {n_cases} ({per_kind})",
        f"- repaired (passed the full check, sweep included): {outcome['repaired']}/{n_cases}"
        f" = {outcome['repaired'] / n_cases:.1%}; failures: "
        + (", ".join(f"{k} {v}" for k, v in outcome.items() if k != "repaired") or "none"),
        f"- deviation from the original, max |dq| per chunk: mean {np.mean(run.deviation_max):.4f} rad,"
        f" p95 {np.percentile(run.deviation_max, 95):.4f} rad; RMS per chunk: mean {np.mean(run.deviation_rms):.4f}"
        f" rad, p95 {np.percentile(run.deviation_rms, 95):.4f} rad",
        f"- OSQP repair latency (given the rejecting verdict): p50 {np.median(lat) * 1e3:.3f} ms,"
        f" p99 {np.percentile(lat, 99) * 1e3:.3f} ms",
        f"- check + repair: p50 {np.median(full) * 1e3:.3f} ms, p99 {np.percentile(full, 99) * 1e3:.3f} ms",
        f"- OSQP ADMM iterations per repaired chunk: mean {np.mean(run.solver_iterations):.1f}, p50"
        f" {np.median(run.solver_iterations):.0f}; QP solves that took the second pass: {run.second_passes}/"
        f"{run.qp_solves}",
        f"- IPOPT reference ({len(solve)} cases): solve p50 {np.median(solve) * 1e3:.2f} ms,"
        f" p99 {np.percentile(solve, 99) * 1e3:.2f} ms; build + solve p50 {np.median(total) * 1e3:.2f} ms",
        f"- speed-up, IPOPT solve p50 / OSQP repair p50: {np.median(solve) / np.median(lat):.1f}x;"
        f" IPOPT build + solve p50 / OSQP repair p50: {np.median(total) / np.median(lat):.1f}x",
        f"- objective gap (OSQP - IPOPT) / IPOPT on the {len(gap)} cases both solve: median {np.median(gap):+.2%},"
        f" p95 |gap| {np.percentile(np.abs(gap), 95):.2%}, share within 5%: {np.mean(np.abs(gap) <= 0.05):.1%}",
        f"- cold vs warm, alternating per case: warm p50 {np.median(warm) * 1e3:.3f} ms, p99"
        f" {np.percentile(warm, 99) * 1e3:.3f} ms; cold (set up per QP, default start) p50"
        f" {np.median(cold) * 1e3:.3f} ms, p99 {np.percentile(cold, 99) * 1e3:.3f} ms; repaired warm"
        f" {run.warm_repaired}, cold {run.cold_repaired}; max |q_warm - q_cold| per chunk: p99"
        f" {np.percentile(apart, 99):.1e} rad, max {apart.max():.1e} rad",
    ]
    return "\n".join(lines)


def bench_repair(n_cases: int = 1000, n_reference: int | None = None, seed: int = 0, quick: bool = False) -> str:
    """Repair success, deviation and latency on generated near-misses, against the IPOPT reference and a cold OSQP.

    Args:
        n_cases: Near-miss chunks to generate.
        n_reference: Repaired chunks also solved by IPOPT (None: all of them).
        seed: Seed of the scene and the near-misses.
        quick: A small run (40 near-misses), for smoke tests.

    Returns:
        A Markdown report (also printed by the CLI).
    """
    from safefilter.kinematic.reference.ipopt_repair import IpoptReference

    if quick:
        n_cases = 40
    robot = sf.Robot.from_preset("panda")
    scene = near_miss_scene(10, seed)
    checker = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
    # The QP alone, against IPOPT: the time-scaling pass (bench retime) would take the rate-only near-misses.
    repair = sf.Repair(checker, retime=False)
    reference = IpoptReference(repair)
    cases = near_miss_cases(repair, n_cases, K=5, seed=seed)
    n_reference = len(cases) if n_reference is None else min(n_reference, len(cases))
    # Warm the OSQP workspaces once, outside the timing, as a long-running filter would have them.
    for case in cases[:8]:
        place_obstacle(scene, case.obstacle_pose)
        repair.repair(case.chunk, case.state)
    run = _RepairRun()
    # Pass 1: the OSQP repair on every case. Pass 2: IPOPT on the same problems. Same run, not interleaved, so
    # that neither solver runs on caches the other has just evicted.
    _osqp_pass(run, repair, cases)
    _ipopt_pass(run, repair, reference, n_reference)
    # Pass 3: the same repair beside a cold one, which sets every QP up afresh (repair_qp.QPWorkspace, warm=False).
    _cold_warm_pass(run, repair, sf.Repair(checker, retime=False, warm_start=False), cases)
    place_obstacle(scene, None)
    return _report(run, repair, len(cases))
