"""What one pass over N candidates of one state could save in ``check_many``: the batched broadphase, measured.

``KinematicChecker.check_many`` checks the candidates one after the other; the start state's broadphase bounds and
exact distances are computed once and cached for the others (``_StartState``). What else the N candidates could
share is one compiled broadphase over all their waypoints instead of N. This script times both against the whole
``check_many`` call on policy-like candidates (the chunks of ``safefilter bench kinematic``)::

    .venv/bin/python docs/examples/check_many_sharing.py --candidates 5 --states 200
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from safefilter.eval.bench.kinematic import _checker, policy_like_cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=5, help="N, candidates per state")
    parser.add_argument("--states", type=int, default=200)
    args = parser.parse_args()
    checker = _checker("panda", 10, 0)
    collision = checker.collision
    states = policy_like_cases(checker, args.states, K=5, seed=0)
    whole, separate, shared = [], [], []
    for i, case in enumerate(states):
        # N candidates from one state: the state's own chunk and N - 1 perturbations of it.
        rng = np.random.default_rng(i)
        chunks = [case.chunk] + [
            case.chunk + rng.normal(0.0, 0.01, case.chunk.shape) for _ in range(args.candidates - 1)
        ]
        start = time.perf_counter()
        checker.check_many(chunks, case.state)
        whole.append(time.perf_counter() - start)
        start = time.perf_counter()
        for chunk in chunks:
            collision.broadphase(chunk)
        separate.append(time.perf_counter() - start)
        stacked = np.vstack(chunks)
        start = time.perf_counter()
        collision.broadphase(stacked)
        shared.append(time.perf_counter() - start)
    whole_ms, separate_ms, shared_ms = (1e3 * np.median(x) for x in (whole, separate, shared))
    print(f"check_many of N = {args.candidates} from one state, {args.states} states (median):")
    print(f"  whole check_many call:          {whole_ms:.3f} ms")
    print(f"  N broadphase calls inside it:   {separate_ms:.3f} ms")
    print(f"  one broadphase over all N:      {shared_ms:.3f} ms")
    print(
        f"  saving: {separate_ms - shared_ms:.3f} ms = {100 * (separate_ms - shared_ms) / whole_ms:.1f} % of the call"
    )


if __name__ == "__main__":
    main()
