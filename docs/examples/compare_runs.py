"""One row per `safefilter train` run: the calibrated verifier on its test split, as a Markdown table.

Reads each run's ``eval/ablation.json`` (the full method's row, "Ours (full method)", at the run's own τ_p) and
prints the label / training change named for the run beside its AUC on all and on precheck-passing test chunks, F1,
false-pass and false-reject rates on precheck-passing chunks, the trajectory pass rates of successful and failed
test episodes, and those of the labels themselves (the ceiling of that separation). Runs on different labels are
scored against their own labels.

Run::

    .venv/bin/python docs/examples/compare_runs.py "paper labels=runs/v_paper" "causal=runs/v_main"
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

FULL = "Ours (full method)"
COLUMNS = (
    "AUC all",
    "AUC precheck-passing",
    "F1",
    "false pass",
    "false reject",
    "τ_p",
    "pass rate success / failed episodes",
    "labels' own pass rate success / failed",
    "test negatives (precheck-passing)",
)


def row(name: str, run: Path, entry: str) -> str:
    document = json.loads((run / "eval" / "ablation.json").read_text())
    found = [r for r in document["rows"] if r["name"].startswith(entry)]
    if not found:
        raise SystemExit(f"{run}: no row {entry!r} in eval/ablation.json")
    r = found[0]
    m, t, labels = r["precheck_passed"], r["trajectory"], document.get("labels_trajectory") or {}
    cells = (
        f"{r['auc']:.3f}",
        f"{r['auc_precheck_passed']:.3f}",
        f"{m['f1_invalid']:.3f}",
        f"{m['false_pass_rate']:.3f}",
        f"{m['false_reject_rate']:.3f}",
        f"{r['tau_p']:.3f}",
        f"{t['pass_rate_success_episodes']:.2f} / {t['pass_rate_failed_episodes']:.2f}",
        f"{labels['pass_rate_success_episodes']:.2f} / {labels['pass_rate_failed_episodes']:.2f}" if labels else "–",
        f"{m['n_invalid']} of {m['n']}",
    )
    return f"| {name} | " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=RUN_DIR, one per row")
    parser.add_argument("--row", default=FULL, help="which ablation row of each run (prefix of its name)")
    args = parser.parse_args()
    print("| run | " + " | ".join(COLUMNS) + " |")
    print("|---|" + "---:|" * len(COLUMNS))
    for item in args.runs:
        name, _, run = item.rpartition("=")
        print(row(name or run, Path(run), args.row))


if __name__ == "__main__":
    main()
