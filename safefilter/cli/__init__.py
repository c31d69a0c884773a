"""``safefilter <subcommand>``: demo, benchmarks, rollouts, labels, training and evaluation."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from safefilter.paths import DEFAULT_DYNAMICS, DEFAULT_FILTER

# The suite's families, by name (kept here so that `safefilter --help` does not start PyBullet).
FAMILY_NAMES = ("pick_place", "push", "reach", "two_stage")
# The base policy's profiles (safefilter.data.policy.PROFILES) and the default one, likewise.
PROFILE_NAMES = ("fast", "slow")
DEFAULT_PROFILE = "slow"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="safefilter", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="kinematic examples, then base vs the layered filter in closed loop")
    demo.add_argument("--episodes", type=int, default=5, help="closed-loop episodes per family")
    demo.add_argument("--checkpoint", default=str(DEFAULT_FILTER), help="pretrained filter folder")
    demo.add_argument("--out", default="demo_out", help="folder of the PNG strip")
    demo.add_argument("--workers", type=int, default=2)
    bench = commands.add_parser("bench", help="benchmarks (speed targets are checked here)")
    bench.add_argument("target", choices=["kinematic", "repair", "data", "verifier", "scheduler"])
    bench.add_argument("--chunks", type=int, default=1000, help="chunks (kinematic) or near-miss cases (repair)")
    bench.add_argument("--reference-chunks", type=int, default=200, help="chunks run through the PyBullet route")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--quick", action="store_true", help="a small run, for smoke tests")
    bench.add_argument("--profile", default=DEFAULT_PROFILE, choices=PROFILE_NAMES, help="base-policy pace (data)")
    bench.add_argument("--out", help="also write the Markdown report to this file")
    bench.add_argument(
        "--checkpoint", default=str(DEFAULT_FILTER), help="verifier / filter folder (verifier, scheduler)"
    )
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
    rollout.add_argument(
        "--profile",
        default=DEFAULT_PROFILE,
        choices=PROFILE_NAMES,
        help="the base policy's pace (slow: 0.13 m/s; fast: 0.4 m/s, the v1 dataset the shipped verifier saw)",
    )
    rollout.add_argument("--workers", type=int, default=1, help="worker processes on this machine")
    rollout.add_argument("--ray", default=None, metavar="auto|ADDRESS|local", help="run the shards on Ray")
    label = commands.add_parser("label", help="fit a critic (or load one) and label a rollouts file in place")
    label.add_argument("rollouts", help="an HDF5 rollouts file (safefilter or robomimic/LIBERO layout)")
    label.add_argument("--critic", help="a saved critic folder; default: train one and save it beside the file")
    label.add_argument("--stride", type=int, default=1, help="label a chunk every STRIDE steps (K: planning steps)")
    label.add_argument("--seed", type=int, default=0)
    label.add_argument("--tau-a", type=float, default=-0.21, help="τ_A, the label threshold on Ã (paper: -0.21)")
    label.add_argument("--critic-rounds", type=int, default=10, help="PPO value rounds (returns recomputed)")
    label.add_argument("--critic-epochs", type=int, default=20, help="passes over the data per round")
    label.add_argument("--critic-hidden", default="256,256", help="hidden layer widths of the critic MLP")
    label.add_argument("--critic-activation", default="relu", choices=("relu", "tanh"))
    label.add_argument(
        "--critic-velocity", action="store_true", help="feed the joint velocities to the critic (v1 labels did)"
    )
    train = commands.add_parser("train", help="train, calibrate and evaluate the learned verifier on labelled rollouts")
    train.add_argument("rollouts", nargs="+", help="labelled HDF5 rollout files")
    train.add_argument("--out", required=True, help="run folder (train_full/, train_raw_bce/, verifier/, eval/)")
    train.add_argument("--epochs", type=int, default=10)
    train.add_argument("--batch-size", type=int, default=512)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--threads", type=int, default=2, help="torch threads")
    train.add_argument("--images", action="store_true", help="the embedded backbone also reads the camera image")
    train.add_argument("--rank", type=float, default=None, help="also train with the ranking term (this λ_rank)")
    train.add_argument("--no-ablation", action="store_true", help="skip the raw-BCE ablation model")
    train.add_argument("--max-episodes", type=int, default=None, help="use only the first episodes (quick runs)")
    train.add_argument("--ship", default=None, help="also write a pretrained filter folder (see `safefilter ship`)")
    ship = commands.add_parser("ship", help="a pretrained filter folder (verifier + filter.json) from a training run")
    ship.add_argument("run_dir", help="a `safefilter train` run folder")
    ship.add_argument("--out", default=str(DEFAULT_FILTER))
    ship.add_argument(
        "--criterion",
        default="youden",
        choices=["youden", "f1", "f1_at_false_pass", "checkpoint"],
        help="the deployed τ_p, chosen on the run's validation split ('checkpoint': the run's own τ_p)",
    )
    evaluate = commands.add_parser("evaluate", help="the ablation table of a finished training run on its test split")
    evaluate.add_argument("run_dir", help="a `safefilter train` run folder")
    evaluate.add_argument("--rollouts", nargs="*", default=None, help="rollout files (default: the recorded ones)")
    evaluate.add_argument("--out", default=None, help="output folder (default RUN_DIR/eval)")
    closed = commands.add_parser("evaluate-closed-loop", help="closed-loop comparison of the filter and baselines")
    closed.add_argument("--checkpoint", default=str(DEFAULT_FILTER), help="pretrained filter folder")
    closed.add_argument("--out", default="closed_loop_out", help="output folder (Markdown, JSON, PNG)")
    closed.add_argument("--episodes", type=int, default=200, help="episodes per family (same seeds for every method)")
    closed.add_argument("--families", default=",".join(sorted(FAMILY_NAMES)))
    closed.add_argument("--methods", default="base,random,best_of_n,verifier,layered,kinematic")
    closed.add_argument("--n-max", type=int, default=5, help="N, candidates per planning step")
    closed.add_argument("--warmup", type=int, default=20, help="T_w [control steps]")
    closed.add_argument("--workers", type=int, default=2)
    closed.add_argument("--batched", action="store_true", help="score the N candidates in one verifier pass")
    closed.add_argument("--budgets", default="1,3,5,10", help="N values of the decision-time sweep ('' to skip)")
    closed.add_argument("--budget-episodes", type=int, default=25, help="episodes per family in the sweep")
    closed.add_argument(
        "--merge", nargs="*", default=[], help="closed_loop.json files of earlier runs (same seeds) to report together"
    )
    imagine = commands.add_parser("evaluate-world-model", help="imagined rollouts with and without the filter's gate")
    imagine.add_argument("--checkpoint", default=str(DEFAULT_FILTER), help="pretrained filter folder")
    imagine.add_argument("--dynamics", default=str(DEFAULT_DYNAMICS), help="learned dynamics folder")
    imagine.add_argument("--episodes", type=int, default=25, help="rollouts per family")
    imagine.add_argument("--horizon", type=int, default=10, help="imagined chunks per rollout")
    imagine.add_argument("--tau-trunc", type=float, default=-1.0, help="truncate when the best Â is below it")
    imagine.add_argument("--out", default="world_model_out", help="output folder (world_model.json)")
    args = parser.parse_args(argv)

    if args.command == "train":
        return _train(args)
    if args.command == "ship":
        ship_filter(Path(args.run_dir) / "verifier", Path(args.out), args.criterion)
        return 0
    if args.command == "evaluate":
        from safefilter.learned.pipeline import evaluate_run

        evaluate_run(args.run_dir, paths=args.rollouts or None, out_dir=args.out)
        return 0
    if args.command == "evaluate-closed-loop":
        return _closed_loop(args, argv)
    if args.command == "evaluate-world-model":
        from safefilter.eval.closed_loop import checkpoint_profile, load_verifier, write_json
        from safefilter.eval.imagine import world_model_gate_report
        from safefilter.learned.dynamics.model import LearnedDynamics

        report = world_model_gate_report(
            load_verifier(args.checkpoint),
            LearnedDynamics.load(args.dynamics),
            profile=checkpoint_profile(args.checkpoint),
            episodes=args.episodes,
            horizon_chunks=args.horizon,
            tau_trunc=args.tau_trunc,
        )
        Path(args.out).mkdir(parents=True, exist_ok=True)
        write_json(Path(args.out) / "world_model.json", report)
        print(json.dumps(report, indent=2))
        return 0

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
                profile=args.profile,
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
        from safefilter.data import dataset
        from safefilter.data.critic import Critic, CriticConfig, train_critic

        path = Path(args.rollouts)
        if args.critic:
            critic = Critic.load(args.critic)
        else:
            episodes = list(dataset.iter_episodes(path))
            critic_config = CriticConfig(
                seed=args.seed,
                rounds=args.critic_rounds,
                epochs=args.critic_epochs,
                joint_velocity=args.critic_velocity,
                hidden=_widths(args.critic_hidden, "--critic-hidden"),
                activation=args.critic_activation,
            )
            critic = train_critic(episodes, n_tasks=len(FAMILY_NAMES), config=critic_config)
            critic.save(path.parent / "critic")
        from safefilter.data.labels import LabelConfig

        config = LabelConfig(tau_A=args.tau_a)
        summary = dataset.label_file(path, critic, config=config, task_count=len(FAMILY_NAMES), stride=args.stride)
        print(json.dumps(summary, indent=2, default=float))
        return 0

    if args.command == "demo":
        from safefilter.eval.demo import run_closed_loop_demo, run_demo

        run_demo()
        run_closed_loop_demo(Path(args.checkpoint), args.episodes, Path(args.out), args.workers)
        return 0
    if args.command == "bench":
        from safefilter.eval.bench.data import bench_data
        from safefilter.eval.bench.kinematic import bench_kinematic
        from safefilter.eval.bench.repair import bench_repair
        from safefilter.eval.bench.scheduler import bench_scheduler
        from safefilter.eval.bench.verifier import bench_verifier

        if args.target == "verifier":
            report = bench_verifier(args.checkpoint, quick=args.quick)
        elif args.target == "scheduler":
            report = bench_scheduler(args.checkpoint, quick=args.quick)
        elif args.target == "kinematic":
            report = bench_kinematic(args.chunks, args.reference_chunks, args.seed, quick=args.quick)
        elif args.target == "data":
            report = bench_data(seed=args.seed, quick=args.quick, profile=args.profile)
        else:
            report = bench_repair(args.chunks, None, args.seed, quick=args.quick)
        print(report)
        if args.out:
            with open(args.out, "w") as stream:
                stream.write(report + "\n")
        return 0
    parser.print_help(sys.stderr)
    return 2


def _train(args: argparse.Namespace) -> int:
    import torch

    import safefilter as sf
    from safefilter.learned.pipeline import run_training_pipeline
    from safefilter.learned.train import TrainConfig

    torch.set_num_threads(args.threads)
    robot = sf.Robot.from_preset("panda")
    config = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, seed=args.seed, num_threads=args.threads)
    run_training_pipeline(
        args.rollouts,
        args.out,
        train_config=config,
        use_image=args.images,
        robot_hash=robot.model_hash(),
        action_space={"kind": "ee_delta"},
        lambda_rank_compare=args.rank,
        train_ablation=not args.no_ablation,
        max_episodes=args.max_episodes,
    )
    if args.ship:
        ship_filter(Path(args.out) / "verifier", Path(args.ship))
    return 0


def deployed_tau_p(verifier_dir: Path, criterion: str) -> float:
    """τ_p by ``criterion`` on the validation split recorded in a pipeline checkpoint."""
    import numpy as np
    import torch

    from safefilter.learned.calibrate import calibration_from_dict, choose_tau_p
    from safefilter.learned.checkpoint import load_checkpoint
    from safefilter.learned.evaluate import predict
    from safefilter.learned.sampler import ChunkTable

    torch.set_num_threads(2)
    model, meta = load_checkpoint(verifier_dir)
    if criterion == "checkpoint":
        return float(meta["thresholds"]["tau_p"])
    with_images = bool(model.config.backbone.get("use_image", False))
    table = ChunkTable.from_files(meta["data"]["paths"], state_spec=model.config.state_spec, with_images=with_images)
    rows = np.flatnonzero(np.isin(table.context_episode[table.context], meta["split"]["val_episodes"]))
    logits, _ = predict(model, table, rows, with_images=with_images)
    p = calibration_from_dict(meta["calibration"]).apply(logits)
    return float(choose_tau_p(p, table.binary[rows], criterion=criterion).tau_p)


def ship_filter(verifier_dir: Path, out: Path, criterion: str = "youden") -> None:
    """A pretrained filter folder: the verifier checkpoint, and ``filter.json`` for the simulator's Panda.

    The deployed τ_p (in ``filter.json``) follows ``criterion`` on the validation split; the checkpoint keeps the
    offline table's own τ_p.
    """
    import shutil

    from safefilter.data.sim.world import CONTROL_HZ
    from safefilter.filter import write_filter_config
    from safefilter.kinematic.action_space import EEDelta

    tau_p = deployed_tau_p(verifier_dir, criterion)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("verifier.json", "verifier.safetensors"):
        shutil.copyfile(verifier_dir / name, out / f".{name}.tmp")
        os.replace(out / f".{name}.tmp", out / name)
    write_filter_config(out, "panda", EEDelta(dt=1.0 / CONTROL_HZ, ik_iterations=2), margin=0.01, tau_p=tau_p)
    print(f"pretrained filter: {out} (deployed tau_p {tau_p:.4f}, criterion {criterion})")


def _widths(text: str, option: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(",") if w.strip())
    except ValueError:
        widths = ()
    if not widths or min(widths) < 1:
        from safefilter.core import InputError

        raise InputError(f"{option}: expected comma-separated positive layer widths, got {text!r}")
    return widths


def _closed_loop(args: argparse.Namespace, argv: list[str] | None) -> int:
    from safefilter.eval.closed_loop import ClosedLoopConfig, budget_sweep, run_closed_loop, write_report

    config = ClosedLoopConfig(
        families=tuple(f for f in args.families.split(",") if f),
        methods=tuple(m for m in args.methods.split(",") if m),
        episodes=args.episodes,
        n_max=args.n_max,
        warmup=args.warmup,
        checkpoint=args.checkpoint,
        workers=args.workers,
        batched=args.batched,
    )
    records = run_closed_loop(config)
    for earlier in args.merge:
        previous = json.loads(Path(earlier).read_text())["episodes"]
        records += [r for r in previous if r["method"] not in config.methods]
    budgets = [int(n) for n in args.budgets.split(",") if n]
    sweep = budget_sweep(config, budgets, episodes=args.budget_episodes) if budgets else None
    command = "safefilter " + " ".join(argv if argv is not None else sys.argv[1:])
    print(write_report(records, Path(args.out), config, sweep, command=command))
    return 0
