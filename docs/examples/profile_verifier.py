"""Where ``LearnedVerifier.score`` spends its time, stage by stage, on the eager path (the nn.Module) and the fused
one, as docs/performance.md reports it.

Each stage is timed alone, repeatedly, on the same input (median of ``--calls`` calls, one torch thread), so the
stages do not add up exactly to the whole; the count of tensor operations per call comes from the torch profiler
(the operations called from Python, not those they call in turn).

Run::

    .venv/bin/python docs/examples/profile_verifier.py --checkpoint data/defaults/filter
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from safefilter.core import State
from safefilter.eval.bench.verifier import bench_profile, bench_verifier_model, close_envs, recorded_states
from safefilter.learned.pooling import modality_pool
from safefilter.learned.verifier import LearnedVerifier


def median_ms(function: Callable[[], object], calls: int) -> float:
    for _ in range(50):
        function()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e3


def operator_count(function: Callable[[], object], calls: int = 20) -> float:
    """Tensor operations called from Python per call (views included: each one goes through the dispatcher), not
    counting the operations they call in turn."""
    with profile(activities=[ProfilerActivity.CPU]) as trace:
        for _ in range(calls):
            function()

    def top_level(event: Any) -> bool:
        parent = event.cpu_parent
        return event.name.startswith("aten::") and (parent is None or not parent.name.startswith("aten::"))

    return sum(1 for event in trace.events() if top_level(event)) / calls


def stages(fast: LearnedVerifier, eager: LearnedVerifier, state: State, n: int) -> dict[str, Callable[[], object]]:
    """name -> one call of that stage, for N candidates of the state."""
    model, fused = fast.model, fast.fast_path
    assert fused is not None
    config, backbone = model.config, model.backbone
    chunks = np.random.default_rng(0).normal(0.0, 0.01, (n, 5, 7))
    batch = eager.make_batch(chunks, state)
    with torch.inference_mode():
        normalized = dataclasses.replace(
            batch,
            states=(batch.states - model.state_mean) / model.state_std,
            chunks=(batch.chunks - model.action_mean) / model.action_std,
        )
        hidden, masks = backbone(normalized)
    z = modality_pool(hidden, masks, eps=config.pool_eps)
    tokens = torch.zeros(n, hidden.shape[1], hidden.shape[2])
    timed: dict[str, Callable[[], object]] = {
        "eager `score` (whole call)": lambda: eager.score(chunks, state),
        "`make_batch` (checks, state vector, image copy)": lambda: eager.make_batch(chunks, state),
        "eager forward (`model(batch)`)": lambda: model(batch),
        "  `batch.validate`": lambda: batch.validate(config.chunk_len, config.action_dim, config.state_dim),
        "  backbone (tokens, 2 encoder layers, final norm)": lambda: backbone(normalized),
        "    of which: the image stem on N copies of the image": lambda: backbone._image_tokens(normalized.images, n),
        "    of which: one encoder layer": lambda: backbone.encoder[0](tokens),
        "  `modality_pool`": lambda: modality_pool(hidden, masks, eps=config.pool_eps),
        "  head": lambda: model.head(z),
        "`probabilities` + fail-closed Â (numpy)": lambda: (
            eager.probabilities(np.zeros(n)),
            np.where(np.isfinite(np.zeros(n)), 0.0, -np.inf),
        ),
        "fused forward (`FusedForward(batch)`)": lambda: fused(batch),
        "fused `score` (whole call)": lambda: fast.score(chunks, state),
    }
    if not backbone.use_image:
        del timed["    of which: the image stem on N copies of the image"]
    return timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="data/defaults/filter", help="a pretrained filter folder")
    parser.add_argument("--calls", type=int, default=2000, help="timed calls per stage")
    args = parser.parse_args()
    fast, source = bench_verifier_model(args.checkpoint)  # sets one torch thread
    eager = LearnedVerifier(fast.model, fast.state_spec, fast.calibration, fast.tau_p, fast=False)
    recorded = recorded_states(1, profile=bench_profile(args.checkpoint), with_image=fast.uses_image)
    state = recorded[0][0]
    close_envs(recorded)
    rows: dict[str, list[str]] = {}
    for n in (1, 5):
        timed = stages(fast, eager, state, n)
        with torch.inference_mode():
            for name, function in timed.items():
                rows.setdefault(name, []).append(f"{median_ms(function, args.calls):.3f} ms")
            for name in ("eager forward (`model(batch)`)", "fused forward (`FusedForward(batch)`)"):
                count = operator_count(timed[name])
                rows.setdefault(f"tensor operations per call, {name.split(' (')[0]}", []).append(f"{count:.0f}")
    print(f"{source}, median of {args.calls} calls per stage, 1 torch thread")
    print("| stage | N = 1 | N = 5 |")
    print("|---|---|---|")
    for name, cells in rows.items():
        print(f"| {name} | {' | '.join(cells)} |")


if __name__ == "__main__":
    main()
