"""``safefilter dynamics train|evaluate``: the bundled world model, trained and measured against the simulator."""

from __future__ import annotations

import argparse
from pathlib import Path

from safefilter.cli.names import check_counts, options


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("dynamics", help="train the learned dynamics world model, or measure a saved one")
    actions = parser.add_subparsers(dest="action", required=True)
    train = actions.add_parser("train", help="train a dynamics model and measure its rollout error")
    train.add_argument("--data", required=True, nargs="+", help="rollout files")
    train.add_argument("--out", required=True, help="output folder")
    train.add_argument("--epochs", type=int, default=40)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--hidden", type=int, default=256)
    train.add_argument("--layers", type=int, default=3)
    train.add_argument("--batch-size", type=int, default=256)
    train.add_argument("--lr", type=float, default=2e-3)
    train.add_argument("--rotation-weight", type=float, default=0.1)
    train.add_argument("--max-episodes", type=int, default=None)
    train.add_argument("--horizon", type=int, default=10, help="imagined chunks H of the rollout-error measurement")
    train.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    evaluate = actions.add_parser("evaluate", help="measure a saved model's rollout error")
    evaluate.add_argument("--model", required=True, help="folder written by train")
    evaluate.add_argument("--data", required=True, nargs="+", help="rollout files")
    evaluate.add_argument("--horizon", type=int, default=10)
    evaluate.add_argument("--all-episodes", action="store_true", help="not only the model's validation episodes")
    evaluate.add_argument("--threads", type=int, default=1)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Train (and measure) a dynamics model, or measure a saved one; write ``rollout_error.json``."""
    check_counts(args, 1, "threads", "horizon")
    import torch

    from safefilter.eval.rollout_error import rollout_error
    from safefilter.io import write_json
    from safefilter.learned.dynamics.model import LearnedDynamics
    from safefilter.learned.dynamics.train import train_dynamics
    from safefilter.scheduler.world_model import StaticWorldModel

    torch.set_num_threads(args.threads)
    if args.action == "train":
        hyperparameters = ("epochs", "seed", "hidden", "layers", "batch_size", "lr", "rotation_weight", "max_episodes")
        model = train_dynamics(args.data, args.out, **options(args, *hyperparameters))
        out = Path(args.out)
        print(f"trained in {model.meta['seconds']:.0f} s, best epoch {model.meta['best_epoch']}; saved to {out}")
    else:
        model = LearnedDynamics.load(args.model)
        out = Path(args.model)
    episodes = None if getattr(args, "all_episodes", False) else (model.meta.get("val_episodes") or None)
    K = model.config.K
    report = rollout_error(model, args.data, args.horizon, episodes=episodes, K=K, progress=True)
    static = rollout_error(StaticWorldModel(K), args.data, args.horizon, episodes=episodes, K=K)
    print(f"learned dynamics, {report.windows} imagined rollouts of {args.horizon} chunks:")
    print(report.table())
    print("static reference (nothing moves):")
    print(static.table())
    document = {"episodes": "val" if episodes else "all", "learned": report.to_dict(), "static": static.to_dict()}
    write_json(out / "rollout_error.json", document)
    return 0
