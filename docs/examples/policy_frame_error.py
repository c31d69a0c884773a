"""How far a LeRobot base policy's chunks are from the demonstrations it was trained on, as docs/results.md reports
it for ACT: the mean absolute translation error per step [m] of the policy's own chunk (``sample(obs, None)``)
against the recorded actions, every ``--every``-th frame of the successful episodes, per family.

Run (Python >= 3.12 with the lerobot extra)::

    HF_HUB_OFFLINE=1 .venv/bin/python docs/examples/policy_frame_error.py runs/pb_demos/rollouts.h5 \\
        runs/act_pb/checkpoints/last/pretrained_model
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import numpy as np

from safefilter.data.rollouts.read import iter_episodes
from safefilter.eval.closed_loop import base_policy_folder
from safefilter.integrations.lerobot.base_policy import LeRobotBasePolicy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rollouts", help="the rollouts file the demonstrations were exported from")
    parser.add_argument("policy", help="a LeRobot pretrained_model folder, or one folder per family")
    parser.add_argument("--every", type=int, default=10, help="every n-th frame")
    args = parser.parse_args()
    K = 5
    policies: dict[str, LeRobotBasePolicy] = {}
    errors, steps = defaultdict(list), defaultdict(list)
    for episode in iter_episodes(args.rollouts):
        if not episode.success or episode.failed:
            continue
        family = episode.task
        if family not in policies:
            policies[family] = LeRobotBasePolicy.from_pretrained(base_policy_folder(args.policy, family), K=K)
        for t in range(0, len(episode.actions) - K, args.every):
            chunk = policies[family].sample({key: value[t] for key, value in episode.obs.items()}, None)
            recorded = episode.actions[t : t + K, :3]
            errors[family].append(float(np.abs(chunk[:, :3] - recorded).mean()))
            steps[family].append(float(np.abs(recorded).mean()))
    report = {
        family: {"mean_error_m": np.mean(errors[family]), "mean_step_m": np.mean(steps[family]), "frames": len(v)}
        for family, v in errors.items()
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
