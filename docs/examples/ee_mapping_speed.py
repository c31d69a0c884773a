"""How long EEDelta's controller model takes to map one chunk: compiled, and through Pinocchio.

Maps the candidates that ``safefilter bench scheduler`` draws on its recorded states (the shipped profile, K = 5)
with ``EEDelta.waypoints`` (compiled) and ``EEDelta.waypoints_pinocchio``, and prints the median time per chunk and
their largest difference::

    .venv/bin/python docs/examples/ee_mapping_speed.py --states 200

On a tree from before the compiled model (no ``waypoints_pinocchio``, e.g. ``git checkout c8b2414 -- kinematic``)
only ``waypoints`` is timed, which there is the Pinocchio loop.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from safefilter.data.policy import ScriptedPolicy
from safefilter.data.rollout import candidate_seed
from safefilter.eval.bench.verifier import bench_profile, close_envs, recorded_states
from safefilter.paths import DEFAULT_FILTER


def _median_us(mapping: Callable[..., np.ndarray], cases: list[tuple], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        for chunk, state, robot in cases:
            start = time.perf_counter()
            mapping(chunk, state.q, robot, state.dq)
            times.append(time.perf_counter() - start)
    return 1e6 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--candidates", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    profile = bench_profile(str(DEFAULT_FILTER))
    recorded = recorded_states(args.states, profile=profile, with_image=False)
    cases, space = [], recorded[0][2].chunk_space
    for state, obs, env in recorded:
        policy = ScriptedPolicy(env.family.name, profile=profile)
        for i in range(args.candidates):
            cases.append((policy.sample(obs, candidate_seed(0, state.t, i)), state, env.robot))
    print(f"{len(cases)} chunks of {type(space).__name__} (K = {cases[0][0].shape[0]}) from {len(recorded)} states")
    for chunk, state, robot in cases[:1]:
        space.waypoints(chunk, state.q, robot, state.dq)  # loads the compiled kernel outside the timing
    print(f"  waypoints           : {_median_us(space.waypoints, cases, args.repeats):7.1f} us per chunk (median)")
    reference = getattr(space, "waypoints_pinocchio", None)
    if reference is not None:
        print(f"  waypoints_pinocchio : {_median_us(reference, cases, args.repeats):7.1f} us per chunk (median)")
        largest = max(
            float(np.max(np.abs(space.waypoints(c, s.q, r, s.dq) - reference(c, s.q, r, s.dq)))) for c, s, r in cases
        )
        print(f"  largest difference  : {largest:.2e} rad")
    close_envs(recorded)


if __name__ == "__main__":
    main()
