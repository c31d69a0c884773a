"""``safefilter train``: train, calibrate and evaluate the learned verifier on labelled rollouts."""

from __future__ import annotations

import argparse
from pathlib import Path

from safefilter.cli.names import add_suite_option, check_counts


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``train`` parser to ``commands``."""
    parser = commands.add_parser(
        "train", help="train, calibrate and evaluate the learned verifier on labelled rollouts"
    )
    parser.add_argument("rollouts", nargs="+", help="labelled HDF5 rollout files")
    add_suite_option(parser)
    parser.add_argument("--out", required=True, help="run folder (train_full/, train_raw_bce/, verifier/, eval/)")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--images", action="store_true", help="the embedded backbone also reads the camera image")
    parser.add_argument("--rank", type=float, default=None, help="also train with the ranking term (this λ_rank)")
    parser.add_argument(
        "--negative-share",
        type=float,
        default=0.3,
        help="share of negatives in every batch of the full objective (the paper: 0.3)",
    )
    parser.add_argument("--no-ablation", action="store_true", help="skip the raw-BCE ablation model")
    parser.add_argument("--max-episodes", type=int, default=None, help="use only the first episodes (quick runs)")
    parser.add_argument(
        "--train-rows",
        choices=("all", "precheck"),
        default="precheck",
        help="fit and calibrate only on the chunks that pass the kinematic precheck (default: what the verifier sees "
        "when deployed; +11 points in closed loop, docs/verifier.md), or on all chunks (the paper; the v1 verifier)",
    )
    parser.add_argument(
        "--state-keys",
        default="joint_pos,ee_pose,object_poses,goal",
        help="observations of the state tokens, comma-separated (joint_vel adds the joint velocities)",
    )
    parser.add_argument(
        "--tau-criterion",
        default="f1_at_false_pass",
        choices=("f1_at_false_pass", "f1", "youden", "recall_at_false_reject"),
        help="how the run's own τ_p is chosen on the validation split",
    )
    parser.add_argument(
        "--ship", default=None, help="also write a pretrained filter folder at the run's τ_p (see `safefilter ship`)"
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the training pipeline for the simulator's Panda (and ship its verifier with ``--ship``)."""
    check_counts(args, 1, "epochs", "batch_size", "threads")
    import torch

    import safefilter as sf
    from safefilter.cli.ship import ship
    from safefilter.data.sim.world import CONTROL_HZ
    from safefilter.eval.training_run import run_training_pipeline
    from safefilter.learned.batch import StateSpec
    from safefilter.learned.train import TrainConfig

    torch.set_num_threads(args.threads)
    # The robot and the controller of the suite that made the rollouts: a verifier records the chunks it was
    # trained on, and SafetyFilter refuses to pair it with a checker of another robot or action space.
    if args.suite == "libero_spatial":
        if args.images or args.ship:
            raise sf.InputError(
                "--suite libero_spatial: the LIBERO rollouts hold no camera images, and no filter "
                "folder is shipped for them (--images and --ship do not apply)"
            )
        from safefilter.integrations.libero.osc import calibrated_osc_delta
        from safefilter.integrations.libero.robot import libero_panda

        robot, space = libero_panda(), calibrated_osc_delta()
    else:
        robot, space = sf.Robot.from_preset("panda"), sf.EEDelta(dt=1.0 / CONTROL_HZ, ik_iterations=2)
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        seed=args.seed,
        num_threads=args.threads,
        negative_share=args.negative_share,
    )
    keys = tuple(key for key in args.state_keys.split(",") if key)
    table_spec = StateSpec(keys)  # validated before any data is read
    run_training_pipeline(
        args.rollouts,
        args.out,
        train_config=config,
        use_image=args.images,
        state_keys=table_spec.keys,
        train_rows=args.train_rows,
        tau_criterion=args.tau_criterion,
        robot_hash=robot.model_hash(),
        robot_kinematic_hash=robot.kinematic_hash(),
        action_space=space.to_config(),
        lambda_rank_compare=args.rank,
        train_ablation=not args.no_ablation,
        max_episodes=args.max_episodes,
    )
    if args.ship:
        ship(Path(args.out) / "verifier", Path(args.ship), criterion=args.tau_criterion)
    return 0
