"""The closed-loop report: success with Wilson intervals, per-family tables, the budget sweep's table and charts.

:func:`write_report` writes ``closed_loop.md``, ``closed_loop.json`` and the PNG charts of one
:func:`~safefilter.eval.closed_loop.run_closed_loop` run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from safefilter.data.parallel import PYBULLET_SUITE
from safefilter.eval.closed_loop import (
    METHODS,
    ClosedLoopConfig,
    resolved_profile,
    run_closed_loop,
)
from safefilter.io import atomic_path, write_json, write_text


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % for z = 1.96).

    .. math::

        \\frac{\\hat p + \\frac{z^2}{2n} \\pm z \\sqrt{\\frac{\\hat p (1 - \\hat p)}{n} + \\frac{z^2}{4n^2}}}
        {1 + \\frac{z^2}{n}}
    """
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per method, per family (and ``all``): success with its 95 % interval, steps, time, attempts, events."""
    summary: dict[str, dict[str, dict[str, float]]] = {}
    methods = sorted({r["method"] for r in records}, key=lambda m: METHODS.index(m) if m in METHODS else 99)
    families = sorted({r["family"] for r in records})
    for method in methods:
        summary[method] = {}
        for family in [*families, "all"]:
            rows = [r for r in records if r["method"] == method and (family == "all" or r["family"] == family)]
            if not rows:
                continue
            n, wins = len(rows), sum(r["success"] for r in rows)
            low, high = wilson_interval(wins, n)
            decision = np.concatenate([r["decision_time_s"] for r in rows])
            sampling = np.concatenate([r["sampling_time_s"] for r in rows])
            attempts = np.concatenate([r["attempts"] for r in rows])
            steps_total = sum(r["steps"] for r in rows)
            summary[method][family] = {
                "episodes": n,
                "success": wins / n,
                "success_low": low,
                "success_high": high,
                "steps": float(np.mean([r["steps"] for r in rows])),
                "decision_ms_p50": float(np.median(decision) * 1e3),
                "decision_ms_mean": float(np.mean(decision) * 1e3),
                "decision_with_sampling_ms_p50": float(np.median(decision + sampling) * 1e3),
                "decision_ms_per_step": float((decision.sum()) / max(steps_total, 1) * 1e3),
                "attempts": float(np.mean(attempts)),
                "failure_events": float(np.mean([bool(r["failure"]) for r in rows])),
                # The simulator's own collision events (LIBERO: MuJoCo contacts; PyBullet: the margin-0 check).
                "collisions_per_episode": float(np.mean([r["failure"] == "collision" for r in rows])),
                "violating_chunks": float(sum(r["violations"] for r in rows)),
                # Records of runs before the limit modes carry no reflex count: none could happen.
                "reflexes_per_episode": float(np.mean([r.get("reflexes", 0) for r in rows])),
                "retimed_chunks": float(sum(r.get("retimed", 0) for r in rows)),
                "holds_per_episode": float(np.mean([r["holds"] for r in rows])),
                "fallbacks_per_episode": float(np.mean([r["fallbacks"] for r in rows])),
            }
    return summary


def markdown_table(summary: dict[str, dict[str, dict[str, float]]], family: str = "all") -> str:
    """The headline table for one family (or ``all``)."""
    header = (
        "| method | success [95 % CI] | steps | decision p50 [ms] | with sampling p50 [ms] | attempts / step |"
        " failures / episode | collisions / episode | reflexes / episode | violating chunks |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [header]
    for method, per_family in summary.items():
        row = per_family.get(family)
        if row is None:
            continue
        lines.append(
            f"| {method} | {100 * row['success']:.1f} % [{100 * row['success_low']:.1f}, "
            f"{100 * row['success_high']:.1f}] | {row['steps']:.1f} | {row['decision_ms_p50']:.2f} | "
            f"{row['decision_with_sampling_ms_p50']:.2f} | {row['attempts']:.2f} | {row['failure_events']:.3f} | "
            f"{row['collisions_per_episode']:.3f} | {row['reflexes_per_episode']:.3f} | "
            f"{int(row['violating_chunks'])} |"
        )
    return "\n".join(lines)


def plot_success(summary: dict[str, dict[str, dict[str, float]]], path: Path) -> None:
    """Bar chart of success per family and method, with 95 % intervals (the paper's Figure style)."""
    methods = list(summary)
    families = [f for f in next(iter(summary.values())) if f != "all"] + ["all"]
    width = 0.8 / max(len(methods), 1)
    figure, axis = plt.subplots(figsize=(2.2 * len(families) + 2, 3.6))
    for i, method in enumerate(methods):
        values = [100 * summary[method].get(f, {}).get("success", 0.0) for f in families]
        low = [100 * summary[method].get(f, {}).get("success_low", 0.0) for f in families]
        high = [100 * summary[method].get(f, {}).get("success_high", 0.0) for f in families]
        x = np.arange(len(families)) + (i - (len(methods) - 1) / 2) * width
        axis.bar(x, values, width, label=method, yerr=[np.subtract(values, low), np.subtract(high, values)], capsize=2)
    axis.set_xticks(np.arange(len(families)), families)
    axis.set_ylabel("success rate [%]")
    axis.set_ylim(0, 100)
    axis.legend(ncol=3, fontsize=7)
    axis.set_title("closed-loop success per task family (95 % Wilson intervals)")
    figure.tight_layout()
    _atomic_save(figure, path)
    plt.close(figure)


def _atomic_save(figure: Any, path: Path) -> None:
    with atomic_path(path) as temporary:
        figure.savefig(temporary, dpi=120, format="png")


def case_study(summary: dict[str, dict[str, dict[str, float]]], top: int = 2) -> str:
    """Base against the layered filter on the families where base already does best (the paper's case study)."""
    if "base" not in summary or "layered" not in summary:
        return ""
    families = sorted((f for f in summary["base"] if f != "all"), key=lambda f: -summary["base"][f]["success"])
    lines = [
        "| family | base success | layered success | gain [points] | base steps | layered steps |",
        "|---|---|---|---|---|---|",
    ]
    for family in families[:top]:
        base, layered = summary["base"][family], summary["layered"].get(family)
        if layered is None:
            continue
        lines.append(
            f"| {family} | {100 * base['success']:.1f} % | {100 * layered['success']:.1f} % | "
            f"{100 * (layered['success'] - base['success']):+.1f} | {base['steps']:.1f} | {layered['steps']:.1f} |"
        )
    return "\n".join(lines)


def budget_sweep(
    config: ClosedLoopConfig, budgets: Sequence[int] = (1, 3, 5, 10), episodes: int = 25, progress: bool = True
) -> list[dict[str, float]]:
    """The layered filter's decision time and success against the budget N (fewer episodes per family)."""
    rows = []
    for n_max in budgets:
        sweep = replace(config, methods=("layered",), n_max=int(n_max), episodes=episodes)
        summary = summarize(run_closed_loop(sweep, progress=progress))["layered"]["all"]
        rows.append(
            {
                "n_max": int(n_max),
                "success": summary["success"],
                "decision_ms_p50": summary["decision_ms_p50"],
                "decision_ms_mean": summary["decision_ms_mean"],
                "attempts": summary["attempts"],
                "episodes": summary["episodes"],
            }
        )
    return rows


def budget_table(rows: Sequence[dict[str, float]]) -> str:
    lines = ["| N | success | decision p50 [ms] | decision mean [ms] | attempts / step |", "|---|---|---|---|---|"]
    for row in rows:
        lines.append(
            f"| {row['n_max']} | {100 * row['success']:.1f} % | {row['decision_ms_p50']:.2f} | "
            f"{row['decision_ms_mean']:.2f} | {row['attempts']:.2f} |"
        )
    return "\n".join(lines)


def plot_bars(summary: dict[str, dict[str, dict[str, float]]], key: str, label: str, path: Path) -> None:
    """One bar per method (all families together) of ``key``."""
    methods = [m for m in summary if "all" in summary[m]]
    values = [summary[m]["all"][key] for m in methods]
    figure, axis = plt.subplots(figsize=(6, 3))
    axis.bar(methods, values, color="tab:gray")
    axis.set_ylabel(label)
    axis.tick_params(axis="x", labelrotation=20)
    figure.tight_layout()
    _atomic_save(figure, path)
    plt.close(figure)


def _setting(config: ClosedLoopConfig) -> str:
    """The suite's part of the report's settings line."""
    policy = (
        f"base policy: the LeRobot policy `{config.base_policy}` (its own chunk, then perturbations of std "
        f"{config.perturbation_std}); "
        if config.base_policy
        else ""
    )
    if config.suite != PYBULLET_SUITE:
        return f"{policy}suite: `{config.suite}` (MuJoCo, OSC_POSE controller); first init state: {config.seed_offset}"
    return (
        f"{policy}base-policy profile: {resolved_profile(config)}; simulated controller: `{config.limits}`, blend"
        f" time T_b = {config.blend_s} s; first layout seed: {config.seed_offset}"
    )


def write_report(
    records: Sequence[dict[str, Any]],
    out_dir: Path,
    config: ClosedLoopConfig,
    budgets: Sequence[dict[str, float]] | None = None,
    command: str = "",
) -> str:
    """The Markdown report, ``closed_loop.json`` and the PNG charts under ``out_dir``; returns the Markdown."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    parts = [
        f"# Closed-loop comparison ({time.strftime('%Y-%m-%d')})",
        "",
        f"Command: `{command}`" if command else "",
        f"Episodes per family and method: {config.episodes}; N = {config.n_max}; T_w = {config.warmup} steps;"
        f" families: {', '.join(config.families)}; "
        + _setting(config)
        + ("" if config.tau_p is None else f"; τ_p = {config.tau_p:g} (not the checkpoint's)")
        + ("." if config.retime else "; the layered repair without time-scaling."),
        "",
        "## All families",
        markdown_table(summary, "all"),
    ]
    for family in config.families:
        parts += ["", f"## {family}", markdown_table(summary, family)]
    study = case_study(summary)
    if study:
        parts += ["", "## Case study: the families where base does best", study]
    if budgets:
        parts += ["", "## Decision time against the budget N (layered filter)", budget_table(budgets)]
    markdown = "\n".join(parts) + "\n"
    write_text(out_dir / "closed_loop.md", markdown)
    write_json(
        out_dir / "closed_loop.json",
        {
            "config": {**asdict(config), "profile": resolved_profile(config) if config.suite == PYBULLET_SUITE else ""},
            "summary": summary,
            "budgets": list(budgets or []),
            "episodes": list(records),
        },
        finite=False,  # a method that never reached a step measures NaN there: "not measured", kept as such
    )
    plot_success(summary, out_dir / "success.png")
    plot_bars(summary, "failure_events", "failure events / episode", out_dir / "failures.png")
    plot_bars(summary, "decision_ms_p50", "decision p50 [ms] (no sampling)", out_dir / "decision_time.png")
    return markdown
