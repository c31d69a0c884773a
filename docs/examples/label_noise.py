"""Label noise of the causal outcomes: the same (state, chunk) scored again, how often does its failure label agree?

Two sources, measured separately:

- ``rescore``: the noise-free expert continuation is deterministic, so its only noise is the simulator's: PyBullet's
  ``restoreState`` does not restore all of Bullet's contact state, so a branch run after other branches can differ
  from the first run. Each planning step of fresh episodes is scored twice in a row and the labels are compared.
- ``continuations FILE``: a rollout file scored with M >= 2 seeded base-policy continuations; the failure flags of
  continuation pairs (m, m') of the same candidate are compared: the noise of a one-continuation policy label.

Run::

    .venv/bin/python docs/examples/label_noise.py rescore --episodes-per-family 5
    .venv/bin/python docs/examples/label_noise.py continuations runs/causal_policy/rollouts.h5
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np

from safefilter.data.outcomes import BranchScorer, OutcomeConfig
from safefilter.data.policy import env_and_policy
from safefilter.data.rollout import candidate_seed
from safefilter.data.rollouts.read import iter_episodes
from safefilter.data.sim.tasks import FAMILIES


def rescore(episodes_per_family: int, horizon: int, families: list[str]) -> dict[str, object]:
    agree, total, failed_first, both_failed, either_failed = 0, 0, 0, 0, 0
    per_family = {}
    for family in families:
        env, policy = env_and_policy(family, render_images=False)
        fam_agree, fam_total = 0, 0
        for e in range(episodes_per_family):
            seed = 7_000_000 + e
            obs, _ = env.reset(seed=seed)
            scorer = BranchScorer(env, policy, OutcomeConfig(horizon=horizon))
            gripper, q_previous, done = -1.0, env.world.q.copy(), False
            while not done:
                t = int(env.steps)
                chunks = np.stack([policy.sample(obs, candidate_seed(seed, t, i)) for i in range(5)])
                state = env.filter_state(obs, False, gripper, q_previous)
                first = scorer.score(chunks, t, seed, state, 0.0).outcomes
                second = scorer.score(chunks, t, seed, state, 0.0).outcomes
                same = (first.failed == second.failed) & (first.success == second.success)
                fam_agree += int(same.sum())
                fam_total += same.size
                failed_first += int(first.failed.sum())
                both_failed += int(np.sum(first.failed & second.failed))
                either_failed += int(np.sum(first.failed | second.failed))
                for action in chunks[0]:
                    gripper, q_previous = float(action[6]), env.world.q.copy()
                    obs, _, terminated, truncated, _ = env.step(action)
                    done = terminated or truncated
                    if done:
                        break
        env.close()
        per_family[family] = fam_agree / max(fam_total, 1)
        agree, total = agree + fam_agree, total + fam_total
    return {
        "scored_twice": total,
        "agreement": agree / max(total, 1),
        "per_family": per_family,
        "failed_share": failed_first / max(total, 1),
        # Agreement is dominated by the many chunks that pass; of the chunks either scoring calls failed, the share
        # both call failed is the noise on the negatives themselves.
        "failure_jaccard": both_failed / max(either_failed, 1),
    }


def continuations(path: str) -> dict[str, object]:
    pairs, agree, both_failed, either_failed = 0, 0, 0, 0
    majority_flip = []
    for episode in iter_episodes(path):
        for group in episode.candidates:
            failed = np.asarray(group.outcomes.failed, dtype=bool)  # (N, M)
            M = failed.shape[1]
            for m, k in itertools.combinations(range(M), 2):
                pairs += failed.shape[0]
                agree += int(np.sum(failed[:, m] == failed[:, k]))
                both_failed += int(np.sum(failed[:, m] & failed[:, k]))
                either_failed += int(np.sum(failed[:, m] | failed[:, k]))
            if M >= 3:  # leave-one-out: does the label of one continuation match the majority of the others?
                for m in range(M):
                    others = np.delete(failed, m, axis=1).mean(axis=1) > 0.5
                    majority_flip.append(np.mean(failed[:, m] != others))
    return {
        "pairs": pairs,
        "pair_agreement": agree / max(pairs, 1),
        "failure_jaccard": both_failed / max(either_failed, 1),
        "one_vs_majority_disagreement": float(np.mean(majority_flip)) if majority_flip else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    one = commands.add_parser("rescore")
    one.add_argument("--episodes-per-family", type=int, default=5)
    one.add_argument("--horizon", type=int, default=20)
    one.add_argument("--families", default=",".join(sorted(FAMILIES)))
    two = commands.add_parser("continuations")
    two.add_argument("rollouts")
    args = parser.parse_args()
    if args.command == "rescore":
        families = [f for f in args.families.split(",") if f]
        print(json.dumps(rescore(args.episodes_per_family, args.horizon, families), indent=2))
    else:
        print(json.dumps(continuations(args.rollouts), indent=2))


if __name__ == "__main__":
    main()
