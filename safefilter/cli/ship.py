"""``safefilter ship``: a pretrained filter folder (verifier + ``filter.json``) from a training run."""

from __future__ import annotations

import argparse
from pathlib import Path

from safefilter.paths import DEFAULT_FILTER


def register(commands: argparse._SubParsersAction) -> None:
    """Add the ``ship`` parser to ``commands``."""
    parser = commands.add_parser("ship", help="a pretrained filter folder (verifier + filter.json) from a training run")
    parser.add_argument("run_dir", help="a `safefilter train` run folder")
    parser.add_argument("--out", default=str(DEFAULT_FILTER))
    parser.add_argument(
        "--criterion",
        default="youden",
        choices=["youden", "f1", "f1_at_false_pass", "recall_at_false_reject", "checkpoint"],
        help="the deployed τ_p, chosen on the run's validation split ('checkpoint': the run's own τ_p)",
    )
    parser.add_argument(
        "--tau-p",
        type=float,
        default=None,
        help="the deployed τ_p as a number (e.g. from a closed-loop sweep on validation layouts), not --criterion",
    )
    parser.add_argument(
        "--data",
        nargs="+",
        default=None,
        help="the run's training files, when they are no longer at their recorded relative names (checked by hash)",
    )
    parser.set_defaults(run=run)


def ship(
    verifier_dir: Path,
    out: Path,
    criterion: str = "youden",
    data: list[str] | None = None,
    tau_p: float | None = None,
) -> None:
    """Write the filter folder (:func:`safefilter.pretrained.ship_filter`) and say where, with its deployed τ_p."""
    import torch

    from safefilter.pretrained import ship_filter

    # The validation split is scored on two torch threads whichever command ships (`train --threads N --ship`
    # included), so that one run always ships one threshold.
    torch.set_num_threads(2)
    deployed = ship_filter(verifier_dir, out, criterion, data, tau_p=tau_p)
    chosen = f"criterion {criterion}" if tau_p is None else "given by --tau-p"
    print(f"pretrained filter: {out} (deployed tau_p {deployed:.4f}, {chosen})")


def run(args: argparse.Namespace) -> int:
    """Ship the run's ``verifier/`` to ``--out``."""
    ship(Path(args.run_dir) / "verifier", Path(args.out), args.criterion, args.data, tau_p=args.tau_p)
    return 0
