"""``safefilter <subcommand>``: demo and benchmarks."""

from __future__ import annotations

import argparse
import json
import sys

# The suite's families, by name (kept here so that `safefilter --help` does not start PyBullet).
FAMILY_NAMES = ("pick_place", "push", "reach", "two_stage")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="safefilter", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("demo", help="check hand-made and random chunks on a Panda at a table with boxes")
    bench = commands.add_parser("bench", help="benchmarks (speed targets are checked here)")
    bench.add_argument("target", choices=["kinematic", "repair", "data"])
    bench.add_argument("--chunks", type=int, default=1000, help="chunks (kinematic) or near-miss cases (repair)")
    bench.add_argument("--reference-chunks", type=int, default=200, help="chunks run through the PyBullet route")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--quick", action="store_true", help="a small run, for smoke tests")
    bench.add_argument("--out", help="also write the Markdown report to this file")
    rollout = commands.add_parser("rollout", help="roll out the base policy in the PyBullet task suite (resumable)")
    rollout.add_argument("out_dir", help="output folder: run.json, shards/, rollouts.h5")
    rollout.add_argument("--families", default=",".join(sorted(FAMILY_NAMES)), help="comma-separated task families")
    rollout.add_argument("--episodes-per-family", type=int, default=10)
    rollout.add_argument("--shard-size", type=int, default=10, help="episodes per shard (unit of resumption)")
    rollout.add_argument("--seed", type=int, default=0)
    rollout.add_argument("--candidates", type=int, default=5, help="N candidates per planning step")
    rollout.add_argument("--no-counterfactual", action="store_true", help="label only the executed chunks")
    rollout.add_argument("--no-images", action="store_true", help="skip camera rendering (zeros)")
    rollout.add_argument("--image-size", type=int, default=64)
    rollout.add_argument("--workers", type=int, default=1, help="worker processes on this machine")
    rollout.add_argument("--ray", default=None, metavar="auto|ADDRESS|local", help="run the shards on Ray")
    label = commands.add_parser("label", help="fit a critic (or load one) and label a rollouts file in place")
    label.add_argument("rollouts", help="an HDF5 rollouts file (safefilter or robomimic/LIBERO layout)")
    label.add_argument("--critic", help="a saved critic folder; default: train one and save it beside the file")
    label.add_argument("--stride", type=int, default=1, help="label a chunk every STRIDE steps (K: planning steps)")
    label.add_argument("--seed", type=int, default=0)
    label.add_argument("--tau-a", type=float, default=-0.21, help="τ_A, the label threshold on Ã (paper: -0.21)")
    label.add_argument("--critic-rounds", type=int, default=8, help="PPO value rounds (returns recomputed)")
    label.add_argument("--critic-epochs", type=int, default=4, help="passes over the data per round")
    args = parser.parse_args(argv)

    if args.command == "rollout":
        from safefilter.data.parallel import RunSpec, flag_agreement, generate, summarize_rollouts
        from safefilter.data.rollout import RolloutConfig

        spec = RunSpec(
            families=tuple(f for f in args.families.split(",") if f),
            episodes_per_family=args.episodes_per_family,
            seed=args.seed,
            shard_size=args.shard_size,
            rollout=RolloutConfig(
                n_candidates=args.candidates,
                counterfactual=not args.no_counterfactual,
                render_images=not args.no_images,
                image_size=args.image_size,
            ),
        )
        merged = generate(spec, args.out_dir, workers=args.workers, ray_address=args.ray)
        agreement = flag_agreement(args.out_dir)
        summary = {
            "rollouts": str(merged),
            "flag_agreement": {"rate": agreement.rate, **vars(agreement)},
            **summarize_rollouts(merged),
        }
        print(json.dumps(summary, indent=2))
        return 0
    if args.command == "label":
        from pathlib import Path

        from safefilter.data import dataset
        from safefilter.data.critic import Critic, CriticConfig, train_critic

        path = Path(args.rollouts)
        if args.critic:
            critic = Critic.load(args.critic)
        else:
            episodes = list(dataset.iter_episodes(path))
            critic_config = CriticConfig(seed=args.seed, rounds=args.critic_rounds, epochs=args.critic_epochs)
            critic = train_critic(episodes, n_tasks=len(FAMILY_NAMES), config=critic_config)
            critic.save(path.parent / "critic")
        from safefilter.data.labels import LabelConfig

        config = LabelConfig(tau_A=args.tau_a)
        summary = dataset.label_file(path, critic, config=config, task_count=len(FAMILY_NAMES), stride=args.stride)
        print(json.dumps(summary, indent=2, default=float))
        return 0

    if args.command == "demo":
        from safefilter.demo import run_demo, run_episode_demo

        run_demo()
        run_episode_demo()
        return 0
    if args.command == "bench":
        from safefilter.bench import bench_data, bench_kinematic, bench_repair

        if args.target == "kinematic":
            report = bench_kinematic(args.chunks, args.reference_chunks, args.seed, quick=args.quick)
        elif args.target == "data":
            report = bench_data(seed=args.seed, quick=args.quick)
        else:
            report = bench_repair(args.chunks, None, args.seed, quick=args.quick)
        print(report)
        if args.out:
            with open(args.out, "w") as stream:
                stream.write(report + "\n")
        return 0
    parser.print_help(sys.stderr)
    return 2
