"""``safefilter label``: fit a critic (or load one) and label a rollouts file in place."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from safefilter.cli.names import FAMILY_NAMES, LIBERO_TASKS
from safefilter.core import InputError


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``label`` parser to ``commands``."""
    parser = commands.add_parser("label", help="fit a critic (or load one) and label a rollouts file in place")
    parser.add_argument(
        "rollouts", help="an HDF5 rollouts file (safefilter or robomimic/LIBERO layout), or a LeRobotDataset v3 folder"
    )
    parser.add_argument(
        "--out",
        help="for a LeRobotDataset folder: the HDF5 rollouts file it becomes, labelled (default: beside it, NAME.h5)",
    )
    parser.add_argument("--critic", help="a saved critic folder; default: train one and save it beside the file")
    parser.add_argument("--stride", type=int, default=1, help="label a chunk every STRIDE steps (K: planning steps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tau-a", type=float, default=-0.21, help="τ_A, the label threshold on Ã (paper: -0.21)")
    parser.add_argument(
        "--pass-label",
        choices=("auto", "advantage", "failure"),
        default="auto",
        help="advantage: y = 1[Ã >= τ_A] (the paper); failure: y = 1[F < 0.5], soft label 1 - F; auto: failure in "
        "the causal mode, advantage in the paper mode (docs/data.md, 'Causal labels')",
    )
    parser.add_argument(
        "--mode",
        choices=("auto", "paper", "causal"),
        default="auto",
        help="paper: the critic advantage and delayed penalty; causal: each scored candidate by its own outcome "
        "(rollouts made with --outcomes, the default; no critic); auto: causal when the file has outcomes",
    )
    parser.add_argument("--critic-rounds", type=int, default=10, help="PPO value rounds (returns recomputed)")
    parser.add_argument("--critic-epochs", type=int, default=20, help="passes over the data per round")
    parser.add_argument("--critic-hidden", default="256,256", help="hidden layer widths of the critic MLP")
    parser.add_argument("--critic-activation", default="relu", choices=("relu", "tanh"))
    parser.add_argument(
        "--critic-folds",
        type=int,
        default=5,
        help="k-fold by episode: each episode is labelled by a critic trained without it (1: one in-sample critic)",
    )
    parser.add_argument(
        "--critic-velocity", action="store_true", help="feed the joint velocities to the critic (v1 labels did)"
    )
    parser.set_defaults(run=run)


def _widths(text: str, option: str) -> tuple[int, ...]:
    """Comma-separated positive layer widths, e.g. ``"256,256"``; raises :class:`InputError` naming ``option``."""
    try:
        widths = tuple(int(w) for w in text.split(",") if w.strip())
    except ValueError:
        widths = ()
    if not widths or min(widths) < 1:
        raise InputError(f"{option}: expected comma-separated positive layer widths, got {text!r}")
    return widths


def _task_count(path: Path) -> int | None:
    """The size of the suite the file's tasks come from (the range task ids are checked against), None if mixed.

    Task ids index the suite's task list: 4 PyBullet families, or LIBERO-Spatial's 10 tasks.
    """
    from safefilter.data.rollouts.read import file_contents

    tasks = {task for task, _ in file_contents(path)[0]}
    for suite in (FAMILY_NAMES, LIBERO_TASKS):
        if tasks <= set(suite):
            return len(suite)
    return None


def _from_lerobot(root: Path, out: str | None) -> Path:
    """A LeRobotDataset folder as an HDF5 rollouts file (its executed trajectories: the paper's labels apply)."""
    from safefilter.data.rollouts.write import write_episodes
    from safefilter.integrations.lerobot.dataset import read_lerobot

    path = Path(out) if out else root.with_name(f"{root.name}.h5")
    write_episodes(path, read_lerobot(root), env_args={"source": {"lerobot_dataset": root.name}})
    return path


def run(args: argparse.Namespace) -> int:
    """Label the file (training and saving a critic beside it unless ``--critic`` names one); print the summary."""
    from safefilter.data.critic.folds import FOLDS_FILE, FoldedCritic, train_folded_critic
    from safefilter.data.critic.model import Critic
    from safefilter.data.critic.network import CriticConfig
    from safefilter.data.critic.train import train_critic
    from safefilter.data.label_file import label_file
    from safefilter.data.labels import LabelConfig
    from safefilter.data.rollouts.read import has_outcomes, iter_episodes

    path = Path(args.rollouts)
    if path.is_dir():
        path = _from_lerobot(path, args.out)
    elif args.out:
        raise InputError("--out: only for a LeRobotDataset folder (an HDF5 file is labelled in place)")
    mode = args.mode if args.mode != "auto" else ("causal" if has_outcomes(path) else "paper")
    pass_label = args.pass_label if args.pass_label != "auto" else {"causal": "failure", "paper": "advantage"}[mode]
    config = LabelConfig(tau_A=args.tau_a, mode=mode, pass_label=pass_label)
    # Which mode "auto" chose goes into the summary: stderr carries nothing but a refusal's one line.
    chosen = {"mode": mode, "pass_label": pass_label}
    task_count = _task_count(path)
    if mode == "causal":
        summary = label_file(path, None, config=config, task_count=task_count)
        print(json.dumps({"labels": chosen, **summary}, indent=2, default=float))
        return 0
    if args.critic_folds < 1:
        raise InputError(f"--critic-folds: expected an integer >= 1, got {args.critic_folds}")
    if args.critic:
        folded = (Path(args.critic) / FOLDS_FILE).is_file()
        critic = FoldedCritic.load(args.critic) if folded else Critic.load(args.critic)
    else:
        episodes = list(iter_episodes(path))
        n_tasks = task_count or 1 + max((e.task_id for e in episodes), default=0)
        critic_config = CriticConfig(
            seed=args.seed,
            rounds=args.critic_rounds,
            epochs=args.critic_epochs,
            joint_velocity=args.critic_velocity,
            hidden=_widths(args.critic_hidden, "--critic-hidden"),
            activation=args.critic_activation,
        )
        if args.critic_folds == 1:
            critic = train_critic(episodes, n_tasks=n_tasks, config=critic_config)
        else:
            critic = train_folded_critic(episodes, n_tasks=n_tasks, config=critic_config, folds=args.critic_folds)
        critic.save(path.parent / "critic")
    summary = label_file(path, critic, config=config, task_count=task_count, stride=args.stride)
    print(json.dumps({"labels": chosen, **summary}, indent=2, default=float))
    return 0
