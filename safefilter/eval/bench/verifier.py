"""``safefilter bench verifier``: the learned verifier's forward latency on CPU, on recorded states.

The recorded states and the verifier (the checkpoint's, or an untrained one of the same architecture) serve the
scheduler bench too.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import safefilter as sf
from safefilter.data.policy import env_and_policy
from safefilter.data.rollout import candidate_seed
from safefilter.eval.bench.report import percentiles_ms, report_title
from safefilter.eval.closed_loop import checkpoint_profile
from safefilter.learned.batch import StateSpec
from safefilter.learned.model import VerifierConfig, build_model
from safefilter.learned.verifier import LearnedVerifier

#: Consecutive timed calls of one path before the bench switches to the other.
INTERLEAVE = 50

#: (state, obs, env) at one planning step of a base-policy episode.
Recorded = tuple[sf.State, dict[str, np.ndarray], Any]


def recorded_states(
    n_states: int, seed: int = 0, profile: str | None = None, with_image: bool = False
) -> list[Recorded]:
    """(state, obs, env) at the planning steps of base-policy episodes: the verifier's and scheduler's real input.

    The episodes' environments stay open (the scheduler bench reads their robots and scenes); close them with
    :func:`close_envs`. ``with_image``: render the camera into each state, for a verifier that reads it.
    """
    out: list[Recorded] = []
    families = ("pick_place", "push", "reach", "two_stage")
    episode = 0
    while len(out) < n_states:
        family = families[episode % len(families)]
        env, policy = env_and_policy(family, profile, render_images=with_image)
        obs, _ = env.reset(seed=2_000_000 + seed + episode)
        done, gripper, q_previous = False, -1.0, env.q
        while not done and len(out) < n_states:
            state = env.filter_state(obs, with_image, gripper, q_previous)
            out.append((state, obs, env))
            for action in policy.sample(obs, candidate_seed(seed + episode, env.steps, 0)):
                gripper, q_previous = float(action[6]), env.q
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
                if done:
                    break
        episode += 1
    return out


def close_envs(recorded: list[Recorded]) -> None:
    """Close the environments of :func:`recorded_states`."""
    for env in dict.fromkeys(e for _, _, e in recorded):
        env.close()


def bench_verifier_model(checkpoint: str) -> tuple[Any, str]:
    """The checkpoint's verifier, or (when there is none) an untrained default model of the same architecture.

    Returns:
        ``(verifier, source)``: the verifier and, for the report, where it came from.
    """
    torch.set_num_threads(1)
    if (Path(checkpoint) / "verifier.json").is_file():
        return LearnedVerifier.from_checkpoint(checkpoint), f"checkpoint {checkpoint}"
    spec = StateSpec()
    config = VerifierConfig.embedded(state_dim=47, state_keys=spec.keys, state_groups=(9, 7, 28, 3), use_image=False)
    return LearnedVerifier(build_model(config), spec), "untrained default architecture (no checkpoint found)"


def bench_profile(checkpoint: str) -> str | None:
    """The base-policy profile the checkpoint's verifier was trained on (None without a checkpoint: the default)."""

    return checkpoint_profile(checkpoint) if (Path(checkpoint) / "verifier.json").is_file() else None


def bench_verifier(checkpoint: str, quick: bool = False, n_calls: int = 2000) -> str:
    """Single-chunk and N=5 latency of ``LearnedVerifier.score`` on CPU (one torch thread): the fused fast path
    beside the eager ``nn.Module`` (``fast=False``) on the same model, their calls interleaved so that both see the
    same machine load, and the largest difference of their logits and Â over the timed inputs.

    Args:
        checkpoint: A pretrained filter folder (without a verifier in it, an untrained model is timed).
        quick: 100 calls, for smoke tests.
        n_calls: Timed calls per candidate count and path.

    Returns:
        A Markdown report (also printed by the CLI).
    """
    if quick:
        n_calls = 100
    fast, source = bench_verifier_model(checkpoint)
    eager = LearnedVerifier(fast.model, fast.state_spec, fast.calibration, fast.tau_p, fast=False)
    recorded = recorded_states(20, profile=bench_profile(checkpoint), with_image=fast.uses_image)
    rng = np.random.default_rng(0)
    chunks = rng.normal(0.0, 0.01, (n_calls, 5, 5, 7))
    for state, _, _ in recorded[:5]:
        for verifier in (fast, eager):
            verifier.score(chunks[0], state)  # warm-up: allocator, caches
    fused = "FusedForward, learned/fused.py" if fast.fast_path is not None else "none for this model: eager twice"
    lines = [
        report_title("verifier"),
        "",
        f"- {source}",
        f"- fast path ({fused}) against eager (the nn.Module, fast=False), in alternating blocks of {INTERLEAVE}"
        " calls, 1 torch thread",
    ]
    for n in (1, 5):
        times = np.zeros((2, n_calls))
        # Blocks of calls alternate between the paths: both see the same machine load, and neither has its
        # weights evicted from the cache by the other's at every call (as in use, where one path runs).
        for block in range(0, n_calls, INTERLEAVE):
            for row, verifier in enumerate((fast, eager)):
                for i in range(block, min(block + INTERLEAVE, n_calls)):
                    state = recorded[i % len(recorded)][0]
                    start = time.perf_counter()
                    verifier.score(chunks[i, :n], state)
                    times[row, i] = time.perf_counter() - start
        logit_gap = a_hat_gap = 0.0
        for i in range(n_calls):  # untimed: the raw outputs of both paths on each timed input
            state = recorded[i % len(recorded)][0]
            (fast_logit, fast_a), (eager_logit, eager_a) = (
                verifier.score_logits(verifier.make_batch(chunks[i, :n], state)) for verifier in (fast, eager)
            )
            logit_gap = max(logit_gap, float(np.max(np.abs(fast_logit - eager_logit))))
            a_hat_gap = max(a_hat_gap, float(np.max(np.abs(fast_a - eager_a))))
        ratio = np.median(times[1]) / np.median(times[0])
        lines += [
            f"- N={n} candidates in one pass, {n_calls} calls each:",
            f"  - fast:  {percentiles_ms(times[0])}; throughput {n / np.median(times[0]):.0f} chunks/s",
            f"  - eager: {percentiles_ms(times[1])}; throughput {n / np.median(times[1]):.0f} chunks/s",
            f"  - eager / fast (p50): {ratio:.2f}x; max |Δ logit| {logit_gap:.1e}, max |Δ a_hat| {a_hat_gap:.1e}",
        ]
    close_envs(recorded)
    return "\n".join(lines)
