"""``safefilter export-lerobot``: a rollouts file as a LeRobotDataset v3.0 (the executed trajectories)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``export-lerobot`` parser to ``commands``."""
    parser = commands.add_parser(
        "export-lerobot", help="write a rollouts file's executed trajectories as a LeRobotDataset v3.0 folder"
    )
    parser.add_argument("rollouts", help="an HDF5 rollouts file")
    parser.add_argument("out", help="the dataset folder (must not exist unless --overwrite)")
    parser.add_argument("--fps", type=int, default=20, help="control rate [Hz] (both suites: 20)")
    parser.add_argument("--robot-type", default="panda", help="info.json's robot_type")
    parser.add_argument("--no-images", action="store_true", help="leave the camera image out")
    parser.add_argument(
        "--successful-only",
        action="store_true",
        help="only the episodes that succeeded without a failure event (demonstrations to train a policy on)",
    )
    parser.add_argument("--families", default="", help="comma-separated task names to export (default: all)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing folder once the new one is done")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Export, then print the dataset's size."""
    from safefilter.data.rollouts.read import iter_episodes
    from safefilter.integrations.lerobot.dataset import export_lerobot

    episodes = iter_episodes(Path(args.rollouts))
    if args.successful_only:
        episodes = (e for e in episodes if e.success and not e.failed)
    if args.families:
        wanted = set(args.families.split(","))
        episodes = (e for e in episodes if e.task in wanted)
    root = export_lerobot(
        episodes,
        args.out,
        fps=args.fps,
        robot_type=args.robot_type,
        images=not args.no_images,
        overwrite=args.overwrite,
    )
    info = json.loads((root / "meta" / "info.json").read_text())
    keys = ("total_episodes", "total_frames", "total_tasks", "fps")
    print(json.dumps({"dataset": str(root), **{key: info[key] for key in keys}}, indent=2))
    return 0
