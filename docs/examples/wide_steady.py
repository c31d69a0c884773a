"""``check()`` alone on the wide-motion chunks of ``safefilter bench wide``: latency, stage times and coal work.

A steady loop over 100 chunks per obstacle count (1, 2, 3), after one warm-up pass, without the PyBullet peer, so
that two versions of the kinematic code can be compared by running it on each (the A/B in docs/performance.md).
``--origin-reach`` measures revolute reach from the joint origins instead of their axes (the motion bounds
before issue 17), to count what the axis buys. It also times the single calls the check is made of::

    .venv/bin/python docs/examples/wide_steady.py --robot panda
    .venv/bin/python docs/examples/wide_steady.py --robot panda --origin-reach
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import safefilter as sf
from safefilter.eval.bench.wide import _place, wide_cases, wide_robot, wide_scene
from safefilter.kinematic.collision import CollisionModel

STAGES = ("validate", "waypoints", "limits", "collision", "sweep", "total")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="panda", choices=["panda", "ur10"])
    parser.add_argument("--chunks", type=int, default=100, help="chunks per obstacle count")
    parser.add_argument("--origin-reach", action="store_true", help="reach from joint origins, not axes")
    args = parser.parse_args()
    robot = wide_robot(args.robot)
    rng = np.random.default_rng(0)
    sets = []
    for n_obstacles in (1, 2, 3):
        scene = wide_scene(rng, n_obstacles)
        checker = sf.KinematicChecker(robot, scene, sf.JointPosition(dt=0.05), margin=0.01)
        if args.origin_reach:
            collision = checker.collision  # zero axes read as unknown: the motion bounds measure from the origins
            collision._local_axes = np.zeros_like(collision._local_axes)
        sets.append((checker, wide_cases(checker, args.chunks, seed=n_obstacles)))

    work = {"placements": 0, "pairs": 0}
    place, placed_distances = CollisionModel.place, CollisionModel._placed_distances

    def counted_place(model: CollisionModel, q: np.ndarray) -> None:
        work["placements"] += 1
        place(model, q)

    def counted_distances(model: CollisionModel, pairs: list[int]) -> list[float]:
        work["pairs"] += len(pairs)
        return placed_distances(model, pairs)

    def run() -> tuple[np.ndarray, list[sf.Verdict]]:
        times, verdicts = [], []
        for checker, cases in sets:
            for case in cases:
                _place(checker.scene, case.poses)
                start = time.perf_counter()
                verdicts.append(checker.check(case.chunk, case.state))
                times.append(time.perf_counter() - start)
        return np.array(times), verdicts

    run()  # warm-up: kernels, caches
    times, verdicts = run()
    # Every coal evaluation of the check goes through these two: one placement per configuration, then its pairs.
    CollisionModel.place, CollisionModel._placed_distances = counted_place, counted_distances  # type: ignore[method-assign]
    run()
    CollisionModel.place, CollisionModel._placed_distances = place, placed_distances  # type: ignore[method-assign]
    n = len(times)
    print(f"{args.robot}: {n} wide chunks, {sum(v.passed for v in verdicts)} pass")
    print(f"  check() p50 {1e3 * np.median(times):.3f} ms   p90 {1e3 * np.percentile(times, 90):.3f} ms")
    for stage in STAGES:
        print(f"  {stage:10s} median {1e6 * np.median([v.timings.get(stage, 0.0) for v in verdicts]):7.1f} us")
    print(f"  coal per chunk: {work['placements'] / n:.1f} placements, {work['pairs'] / n:.1f} pair distances")
    _single_calls(*sets[-1])


def _single_calls(checker: sf.KinematicChecker, cases: list) -> None:
    """Median time of the calls a check is made of, on the three-obstacle scene [us]."""
    collision = checker.collision
    q = cases[0].state.q
    pose = checker.scene["obstacle0"].pose.copy()

    def moved() -> None:  # one obstacle moves, then the model picks it up
        pose[0, 3] += 1e-6
        checker.scene.set_pose("obstacle0", pose)

    calls = {
        "placement (forward kinematics + geometry placements)": lambda: collision.place(q),
        "distances() of 1 pair": lambda: collision.distances(q, np.arange(1)),
        "distances() of 10 pairs": lambda: collision.distances(q, np.arange(10)),
        "set_pose of one obstacle": moved,
    }
    out = {}
    for name, call in calls.items():
        times = []
        for _ in range(2000):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
        out[name] = 1e6 * float(np.median(times))
    sync = []
    for _ in range(2000):
        moved()
        start = time.perf_counter()
        collision.sync_poses()
        sync.append(time.perf_counter() - start)
    out["sync_poses after one obstacle moved"] = 1e6 * float(np.median(sync))
    print("  single calls (median of 2000):")
    for name, value in out.items():
        print(f"    {name}: {value:.1f} us")


if __name__ == "__main__":
    main()
