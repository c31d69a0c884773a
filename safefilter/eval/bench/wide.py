"""``safefilter bench wide``: ``check()`` on wide motions among thin obstacles, against dense PyBullet sampling.

The case of issue 17: K = 5 joint-position chunks at 20 Hz (0.25 s) whose steps reach 0.9 of the velocity limits,
among 1-3 obstacles of which 60 % are thin plates (4-15 mm), on the Panda and on the UR10 (an example-robot-data arm
that no test names). Each obstacle is re-placed before each chunk next to a link at a random point of that chunk's
path (a pose change: neither engine rebuilds), so that a fair share of the chunks touch one. The peer is PyBullet's
``getClosestPoints`` over the same pairs at 16 evenly spaced samples per segment, the dense sampling a user would
write without a certified sweep; it is not certified itself (a plate thinner than the motion between two samples
can slip through), so the disagreements are counted both ways: a safefilter pass that a PyBullet sample finds
deeper than PyBullet's own padding inside its pair's margin is a false pass, a shallower one a graze.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
from tqdm import tqdm

import safefilter as sf
from safefilter.eval.bench.kinematic import Case, limits_pass, policy_like_cases
from safefilter.eval.bench.report import percentiles_ms, report_title

if TYPE_CHECKING:  # the PyBullet engine loads only when the bench runs
    from safefilter.kinematic.reference.pybullet_route import PyBulletReference, ReferenceResult

#: The two arms of the bench: the Panda preset, and the UR10 of example-robot-data (its UR5 sibling is a preset).
WIDE_ROBOTS = ("panda", "ur10")
#: Samples per segment of the PyBullet peer.
DENSE_SAMPLES = 16
#: Fraction of the obstacles that are thin plates.
THIN_FRACTION = 0.6


def wide_robot(name: str) -> sf.Robot:
    """The bench's robot: a preset, or ``ur10`` from example-robot-data's URDF (limits from it, accelerations as
    the UR5 preset's)."""
    if name != "ur10":
        return sf.Robot.from_preset(name)
    from safefilter.kinematic.robot import example_robot_data_share

    folder = example_robot_data_share() / "example-robot-data" / "robots" / "ur_description"
    return sf.Robot.from_urdf(
        folder / "urdf" / "ur10_robot.urdf",
        srdf=folder / "srdf" / "ur5.srdf",
        name="ur10",
        ee_frame="tool0",
        acceleration_limit=(15.0, 15.0, 15.0, 25.0, 25.0, 25.0),
        home=(0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0),
    )


@dataclass
class WideCase(Case):
    """A wide-motion chunk and the obstacle poses it is checked among (name -> 4x4 world pose)."""

    poses: dict[str, np.ndarray]


def _parked(index: int) -> np.ndarray:
    """Where obstacle ``index`` waits, far from any arm, while no chunk needs it."""
    pose = np.eye(4)
    pose[:3, 3] = (10.0 + index, 10.0, 10.0)
    return pose


def wide_scene(rng: np.random.Generator, n_obstacles: int) -> sf.Scene:
    """The table and ``n_obstacles`` obstacles, parked far away until a chunk places them."""
    scene = sf.Scene().add_box("table", (1.6, 1.6, 0.05), ((0.3, 0.0, -0.025), (0, 0, 0, 1)))
    for i in range(n_obstacles):
        if rng.uniform() < THIN_FRACTION:
            size = rng.uniform(0.05, 0.30, size=3)
            size[rng.integers(3)] = rng.uniform(0.004, 0.015)
        else:
            size = rng.uniform(0.03, 0.15, size=3)
        scene.add_box(f"obstacle{i}", size, _parked(i))
    return scene


def _obstacle_poses(rng: np.random.Generator, robot: sf.Robot, path: np.ndarray, names: list[str]) -> dict:
    """A pose per obstacle next to a link origin at a random point of ``path`` (0.05-0.3 m away, any rotation)."""
    frames = sorted({g.parentFrame for g in robot.collision_model.geometryObjects if g.parentJoint != 0})
    poses = {}
    for name in names:
        k = int(rng.integers(0, path.shape[0] - 1))
        pin.framesForwardKinematics(robot.model, robot.data, path[k] + rng.uniform() * (path[k + 1] - path[k]))
        centre = robot.data.oMf[int(rng.choice(frames))].translation
        direction = rng.standard_normal(3)
        axis = rng.standard_normal(3)
        pose = np.eye(4)
        pose[:3, :3] = pin.exp3(axis / np.linalg.norm(axis) * rng.uniform(0.0, math.pi))
        pose[:3, 3] = centre + direction / np.linalg.norm(direction) * rng.uniform(0.05, 0.3)
        poses[name] = pose
    return poses


def wide_cases(checker: sf.KinematicChecker, n: int, seed: int) -> list[WideCase]:
    """``n`` wide-motion chunks from collision-free starts, each with its obstacle poses.

    The chunks are :func:`~safefilter.eval.bench.kinematic.policy_like_cases` at ``speed_fraction`` 0.9 (steps up
    to 0.9 of the velocity limits) with starts spread twice as wide; a start that collides once the obstacles are
    placed is drawn again.
    """
    rng = np.random.default_rng(seed)
    names = [o.name for o in checker.scene if o.name.startswith("obstacle")]
    parked = {name: _parked(i) for i, name in enumerate(names)}
    cases: list[WideCase] = []
    for _ in range(100 * n):
        if len(cases) == n:
            break
        _place(checker.scene, parked)  # the start is drawn free of the table, then the obstacles come in
        base = policy_like_cases(checker, 1, K=5, seed=int(rng.integers(2**31)), speed_fraction=0.9, spread=0.7)[0]
        path = np.vstack([base.state.q, base.chunk])
        poses = _obstacle_poses(rng, checker.robot, path, names)
        _place(checker.scene, poses)
        if checker.check(base.state.q[None], sf.State(base.state.q)).passed:
            cases.append(WideCase(base.state, base.chunk, poses))
    if len(cases) < n:
        raise RuntimeError(f"wide_cases: {len(cases)} collision-free starts in {100 * n} draws, {n} wanted")
    return cases


def _place(scene: sf.Scene, poses: dict[str, np.ndarray]) -> None:
    for name, pose in poses.items():
        scene.set_pose(name, pose)


#: PyBullet pads every convex hull by its 1 mm collision margin, both bodies of a pair, so its distances read up to
#: 2 mm short: a PyBullet sample this far inside a pair's margin is a graze, deeper is a false pass.
PYBULLET_PADDING_M = 0.002


@dataclass
class WideRun:
    """Both routes on one robot's chunks.

    Attributes:
        robot: Robot name.
        pairs: Collision pairs of the largest scene.
        ours: ``check()`` latency per chunk [s].
        theirs: PyBullet dense latency per chunk (limits + samples) [s].
        passed: Chunks that ``check()`` passes.
        false_passes: Chunks that ``check()`` passes and a PyBullet sample finds deeper than
            :data:`PYBULLET_PADDING_M` inside the margin of its pair.
        grazes: Chunks that ``check()`` passes and a PyBullet sample finds inside the margin by less than that.
        extra_rejects: Chunks that ``check()`` rejects for a collision that no PyBullet sample shows (between the
            samples, or within the padding).
    """

    robot: str
    pairs: int = 0
    ours: list[float] = field(default_factory=list)
    theirs: list[float] = field(default_factory=list)
    passed: int = 0
    false_passes: int = 0
    grazes: int = 0
    extra_rejects: int = 0


def run_wide(robot_name: str, n_chunks: int, seed: int) -> WideRun:
    """Cases on 1, 2 and 3 obstacles in turn; per scene, every chunk through ``check()``, then through PyBullet.

    Each route runs its chunks back to back (its caches warm, as in a control loop); the obstacles are re-placed
    before each chunk outside the timing.
    """
    from safefilter.kinematic.reference.pybullet_route import PyBulletReference

    robot = wide_robot(robot_name)
    rng = np.random.default_rng(seed)
    run = WideRun(robot_name)
    for n_obstacles in (1, 2, 3):
        scene = wide_scene(rng, n_obstacles)
        checker = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
        run.pairs = max(run.pairs, checker.collision.n_pairs)
        share = n_chunks // 3 + (1 if n_obstacles <= n_chunks % 3 else 0)
        cases = wide_cases(checker, share, seed=int(rng.integers(2**31)))
        verdicts = []
        for case in tqdm(cases, desc=f"{robot_name}, {n_obstacles} obstacles: safefilter", leave=False):
            _place(scene, case.poses)
            start = time.perf_counter()
            verdicts.append(checker.check(case.chunk, case.state))
            run.ours.append(time.perf_counter() - start)
        with PyBulletReference(robot, scene, margin=checker.margin) as reference:
            for case, verdict in tqdm(list(zip(cases, verdicts)), desc="PyBullet dense", leave=False):
                _place(scene, case.poses)
                path = np.vstack([case.state.q, case.chunk])
                start = time.perf_counter()
                limits_ok = limits_pass(checker, path, case.state.dq)
                dense = reference.check_path(path, samples_per_segment=DENSE_SAMPLES) if limits_ok else None
                run.theirs.append(time.perf_counter() - start)
                _tally(run, verdict, dense, reference, path)
    return run


def _tally(
    run: WideRun, verdict: sf.Verdict, dense: ReferenceResult | None, reference: PyBulletReference, path: np.ndarray
) -> None:
    run.passed += verdict.passed
    if dense is None:  # a limit fails: both routes reject without a collision query
        return
    if verdict.passed and dense.collides:
        if _deepest_sample(reference, path) > PYBULLET_PADDING_M:
            run.false_passes += 1
        else:
            run.grazes += 1
    elif not verdict.passed and not dense.collides:
        run.extra_rejects += 1


def _deepest_sample(reference: PyBulletReference, path: np.ndarray) -> float:
    """How far [m] the deepest PyBullet sample of ``path`` lies inside its own pair's margin (self pairs keep 0)."""
    deepest = -np.inf
    for k in range(path.shape[0] - 1):
        for i in range(1, DENSE_SAMPLES + 1):
            q = path[k] + (i / DENSE_SAMPLES) * (path[k + 1] - path[k])
            inside = reference.pair_threshold - reference.pair_distances(q, max_distance=0.05)
            deepest = max(deepest, float(inside.max()))
    return deepest


def bench_wide(n_chunks: int = 1000, seed: int = 0, quick: bool = False) -> str:
    """``check()`` and dense PyBullet sampling on wide-motion chunks, per robot, chunk by chunk in one run.

    Args:
        n_chunks: Chunks per robot (a third each on 1, 2 and 3 obstacles).
        seed: Seed of the scenes, chunks and obstacle poses.
        quick: 30 chunks per robot, for smoke tests.

    Returns:
        A Markdown report (also printed by the CLI).
    """
    if quick:
        n_chunks = 30
    lines = [
        report_title("wide"),
        "",
        f"K=5 JointPosition at 20 Hz, steps up to 0.9 of the velocity limits, 1-3 obstacles "
        f"({100 * THIN_FRACTION:.0f} % thin plates of 4-15 mm) re-placed along each chunk, margin 10 mm, certified "
        f"sweep on; peer: the same limit checks and PyBullet getClosestPoints at {DENSE_SAMPLES} samples per segment;"
        " each route runs a scene's chunks back to back",
        "",
        "| robot | pairs | chunks (pass) | safefilter check() | PyBullet dense | ratio p50 | false passes: safefilter"
        " passes, a PyBullet sample is inside the margin (grazes) | safefilter rejects, no PyBullet sample inside |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in WIDE_ROBOTS:
        run = run_wide(name, n_chunks, seed)
        ours, theirs = np.array(run.ours), np.array(run.theirs)
        lines.append(
            f"| {name} | {run.pairs} | {len(ours)} ({run.passed}) | {percentiles_ms(ours)} | {percentiles_ms(theirs)}"
            f" | {np.median(theirs) / np.median(ours):.1f}x | {run.false_passes} ({run.grazes} within PyBullet's"
            f" {1e3 * PYBULLET_PADDING_M:.0f} mm padding) | {run.extra_rejects} |"
        )
    return "\n".join(lines)
