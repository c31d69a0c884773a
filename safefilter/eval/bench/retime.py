"""``safefilter bench retime``: the base policy's too-fast chunks, slowed by time-scaling, against two peers.

The cases are the chunks a base policy really proposes: the ``fast`` scripted policy runs its episodes under the
``ideal`` controller (so that its too-fast chunks keep coming), and at every planning step its N candidates are
checked by the layered filter's checker (10 mm margin, certified sweep). Each candidate that breaks a velocity or
acceleration limit and nothing that a retiming cannot fix (:meth:`Retimer.applies`) is a case. Three repairs run
on each, from the same state and scene:

- **retime**: :class:`~safefilter.kinematic.retime.Retimer` (the TOPP-style pass the repair runs first);
- **QP**: the OSQP projection repair with the time-scaling off and no radius on velocity or acceleration (the
  alternative "inside the QP"): it keeps the pace and moves the waypoints off the path;
- **toppra** (reference, if installed: ``pip install -e ".[reference]"``): the time-optimal parametrisation of a
  cubic spline through the same waypoints, with the same velocity limits and the acceleration the discrete model allows
  (:math:`\\ddot q_{max} T_b / dt`), started at the current path velocity; its progress is the path share
  covered after K periods. Its result is not certified (toppra's path is a spline, not the chunk's polyline).

Reported: certified share, path deviation from the original polyline (joint space [rad], end-effector [mm]),
progress :math:`s_K / K`, and latency.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

import safefilter as sf
from safefilter.data.policy import env_and_policy
from safefilter.data.rollout import candidate_seed
from safefilter.eval.bench.report import report_title
from safefilter.kinematic.retime import Retimer, path_points, retime_path

FAMILIES = ("pick_place", "push", "reach", "two_stage")


@dataclass
class MethodRun:
    """One repair's results over the cases."""

    certified: int = 0
    progress: list[float] = field(default_factory=list)
    deviation_rad: list[float] = field(default_factory=list)
    deviation_mm: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)


@dataclass
class RetimeRun:
    """All the cases' results."""

    cases: int = 0
    base_cases: int = 0  # candidate 0: the base policy's own chunk
    base_velocity_cases: int = 0
    base_velocity_retimed: int = 0
    methods: dict[str, MethodRun] = field(default_factory=lambda: {m: MethodRun() for m in ("retime", "qp", "toppra")})
    pass_seconds: list[float] = field(default_factory=list)  # retime_path alone, without the certifying check


def _distance_to_path(path: np.ndarray, points: np.ndarray) -> float:
    """Largest distance of ``points`` (M, n) from the polyline through ``path`` (K+1, n)."""
    a, b = path[:-1], path[1:]
    segment = b - a
    length2 = np.maximum((segment**2).sum(axis=1), 1e-300)
    worst = 0.0
    for point in points:
        t = np.clip(((point - a) * segment).sum(axis=1) / length2, 0.0, 1.0)
        worst = max(worst, float(np.min(np.linalg.norm(a + t[:, None] * segment - point, axis=1))))
    return worst


def _ee_points(robot: sf.Robot, joints: np.ndarray) -> np.ndarray:
    return np.array([robot.frame_pose(q)[:3, 3] for q in joints])


def _toppra_progress(path: np.ndarray, dq0: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray, dt: float):
    """toppra's path share after K periods, or None when it finds no parametrisation (or is not installed)."""
    try:
        import toppra
        import toppra.algorithm
        import toppra.constraint
    except ImportError:
        return None
    logging.getLogger("toppra").setLevel(logging.ERROR)  # an uncontrollable start is a result here, not news
    n_steps = path.shape[0] - 1
    ss = np.arange(n_steps + 1, dtype=float)
    spline = toppra.SplineInterpolator(ss, path)
    tangent = spline(0.0, 1)
    sd_start = max(0.0, float(dq0 @ tangent / max(tangent @ tangent, 1e-12)))
    constraints = [
        toppra.constraint.JointVelocityConstraint(np.stack([-velocity, velocity], axis=1)),
        toppra.constraint.JointAccelerationConstraint(np.stack([-acceleration, acceleration], axis=1)),
    ]
    problem = toppra.algorithm.TOPPRA(constraints, spline, parametrizer="ParametrizeConstAccel")
    try:
        trajectory = problem.compute_trajectory(sd_start, 0.0)
    except Exception:  # toppra raises on an infeasible start velocity
        return None
    if trajectory is None:
        return None
    horizon = n_steps * dt
    if trajectory.duration <= horizon:
        return 1.0
    # The path parameter at t = K dt: toppra's trajectory is in joint space; find s by the nearest grid point.
    q_end = trajectory(horizon)
    grid = np.linspace(0.0, n_steps, 20 * n_steps + 1)
    s_end = grid[int(np.argmin(np.linalg.norm(spline(grid) - q_end, axis=1)))]
    return float(s_end / n_steps)


def _has_toppra() -> bool:
    try:
        import toppra  # noqa: F401
    except ImportError:
        return False
    return True


def _path_share(path: np.ndarray, point: np.ndarray) -> float:
    """The path parameter of the polyline point nearest to ``point``, as a share of the path."""
    a, b = path[:-1], path[1:]
    segment = b - a
    t = np.clip(((point - a) * segment).sum(axis=1) / np.maximum((segment**2).sum(axis=1), 1e-300), 0.0, 1.0)
    k = int(np.argmin(np.linalg.norm(a + t[:, None] * segment - point, axis=1)))
    return float((k + t[k]) / len(segment))


def _record(method: MethodRun, robot: sf.Robot, path: np.ndarray, verdict: sf.Verdict, arm: np.ndarray, seconds: float):
    method.seconds.append(seconds)
    if verdict.status != sf.Status.REPAIRED or verdict.waypoints is None:
        return
    method.certified += 1
    waypoints = verdict.waypoints
    method.deviation_rad.append(_distance_to_path(path[:, arm], waypoints[:, arm]))
    # The end effector's path is the image of the joint polyline (curved): sampled densely.
    dense = path_points(path, np.linspace(0.0, len(path) - 1, 20 * (len(path) - 1) + 1))
    method.deviation_mm.append(1e3 * _distance_to_path(_ee_points(robot, dense), _ee_points(robot, waypoints)))
    progress = verdict.info.get("progress")
    method.progress.append(float(progress) if progress is not None else _path_share(path[:, arm], waypoints[-1, arm]))


def _run_step(run: RetimeRun, checker: sf.KinematicChecker, chunks: list[np.ndarray], state: sf.State) -> None:
    """The three repairs on every rate-only candidate of one planning step."""
    from safefilter.kinematic.repair import Repair

    robot, retimer = checker.robot, Retimer(checker)
    qp = Repair(checker, retime=False, velocity_fraction=1e9, acceleration_fraction=1e9)
    arm = retimer.joints
    dt, blend = checker.action_space.dt, checker.acceleration_limit.blend
    for index, chunk in enumerate(chunks):
        verdict = checker.check(chunk, state, complete=True)
        if verdict.passed or not retimer.applies(verdict, qp.joint_radius):
            continue
        run.cases += 1
        velocity_case = any(v.kind == sf.ViolationKind.VELOCITY_LIMIT for v in verdict.reasons)
        run.base_cases += index == 0
        run.base_velocity_cases += index == 0 and velocity_case
        path = np.vstack([state.q, verdict.waypoints])
        assert state.dq is not None
        start = time.perf_counter()
        retime_path(path[:, arm], state.dq[arm], retimer.limits)
        run.pass_seconds.append(time.perf_counter() - start)
        start = time.perf_counter()
        timed = retimer.retime(verdict, state)
        _record(run.methods["retime"], robot, path, timed or verdict, arm, time.perf_counter() - start)
        run.base_velocity_retimed += index == 0 and velocity_case and timed is not None
        start = time.perf_counter()
        projected = qp.repair(chunk, state, verdict)
        _record(run.methods["qp"], robot, path, projected, arm, time.perf_counter() - start)
        start = time.perf_counter()
        progress = _toppra_progress(
            path[:, arm], state.dq[arm], robot.velocity_limit[arm], robot.acceleration_limit[arm] * blend / dt, dt
        )
        toppra_run = run.methods["toppra"]
        toppra_run.seconds.append(time.perf_counter() - start)
        if progress is not None:
            toppra_run.certified += 1  # "found a parametrisation": toppra's result is not checked here
            toppra_run.progress.append(progress)


def collect(episodes: int, seed: int, n_candidates: int = 5) -> RetimeRun:
    """Run the ``fast`` base policy's episodes (ideal controller) and the three repairs on their rate-only chunks."""
    from safefilter.eval.closed_loop import EVAL_SEED_OFFSET

    run = RetimeRun()
    bar = tqdm(total=episodes * len(FAMILIES), desc="retime bench")
    for family in FAMILIES:
        env, policy = env_and_policy(family, "fast", render_images=False, limits="ideal")
        try:
            for episode in range(episodes):
                episode_seed = EVAL_SEED_OFFSET + seed + episode
                obs, _ = env.reset(seed=episode_seed)
                checker = sf.KinematicChecker(
                    env.robot, env.checker.scene, env.chunk_space, margin=0.01, attached_margin=0.0
                )
                done, gripper, q_previous = False, -1.0, env.q
                while not done:
                    t = int(env.steps)
                    state = env.filter_state(obs, False, gripper, q_previous)
                    chunks = [policy.sample(obs, candidate_seed(episode_seed, t, i)) for i in range(n_candidates)]
                    _run_step(run, checker, chunks, state)
                    for action in chunks[0]:
                        gripper, q_previous = float(action[6]), env.q
                        obs, _, terminated, truncated, _ = env.step(action)
                        done = terminated or truncated
                        if done:
                            break
                bar.update(1)
        finally:
            env.close()
    bar.close()
    return run


def _line(name: str, method: MethodRun, cases: int) -> str:
    def stat(values: list[float], scale: float = 1.0, digits: int = 3) -> str:
        if not values:
            return "–"
        v = np.asarray(values) * scale
        return f"{np.median(v):.{digits}f} / {np.max(v):.{digits}f}"

    return (
        f"| {name} | {method.certified} / {cases} ({method.certified / max(cases, 1):.1%}) | "
        f"{stat(method.deviation_rad, digits=4)} | {stat(method.deviation_mm, digits=2)} | "
        f"{np.mean(method.progress) if method.progress else float('nan'):.3f} | "
        f"{np.median(method.seconds) * 1e3 if method.seconds else float('nan'):.2f} / "
        f"{np.percentile(method.seconds, 99) * 1e3 if method.seconds else float('nan'):.2f} |"
    )


def bench_retime(episodes: int = 10, seed: int = 0, quick: bool = False) -> str:
    """The Markdown report: the three repairs on the base policy's rate-only chunks."""
    run = collect(1 if quick else episodes, seed)
    m = run.methods
    lines = [
        report_title("retime"),
        "",
        f"{run.cases} candidate chunks that break a velocity or acceleration limit and nothing a retiming cannot fix"
        f" ({episodes if not quick else 1} episodes per family of the `fast` base policy, ideal controller, 5"
        " candidates per planning step, checker margin 10 mm).",
        "",
        "| repair | certified (toppra: found) | path deviation [rad] p50 / max | end effector [mm] p50 / max |"
        " mean progress s_K/K | latency p50 / p99 [ms] |",
        "|---|---|---|---|---|---|",
        _line("retime (TOPP-style pass + certifying check)", m["retime"], run.cases),
        _line("QP projection, no rate radii (+ its check)", m["qp"], run.cases),
        _line("toppra 0.6 (reference, spline path, not certified)", m["toppra"], run.cases)
        if _has_toppra()
        else '| toppra | not installed: `pip install -e ".[reference]"` | | | | |',
        "",
        f"The time-scaling pass alone (`retime_path`, without the certifying check): p50"
        f" {np.median(run.pass_seconds) * 1e3:.3f} ms, p99 {np.percentile(run.pass_seconds, 99) * 1e3:.3f} ms."
        " toppra's latency is its own parametrisation, uncertified.",
        "",
        f"The base policy's own chunks (candidate 0) among them: {run.base_cases}; {run.base_velocity_cases} break a"
        f" velocity limit, of which {run.base_velocity_retimed} are retimed and certified"
        f" ({run.base_velocity_retimed / max(run.base_velocity_cases, 1):.1%}).",
    ]
    return "\n".join(lines)
