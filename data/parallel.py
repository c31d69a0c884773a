"""Dataset generation at scale: shards of episodes, in parallel processes or on a Ray cluster, resumable.

A run is a list of episode specs (family, seed) cut into fixed shards. Each shard is rolled out by one worker and
written atomically (:func:`safefilter.io.atomic_path`) as ``shards/shard_XXXXX.h5``. A restarted run — even after
SIGKILL — skips the shards that exist, removes stray temp files, and redoes the rest with the same seeds, so it
produces the same dataset as an uninterrupted run: no corrupt and no duplicated episodes. The shards are finally
merged.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from safefilter.core import DatasetError, InputError, check_int
from safefilter.data.rollout import FlagAgreement, RolloutConfig, rollout_episode
from safefilter.data.rollouts.merge import merge_shards
from safefilter.data.rollouts.read import file_contents, iter_episodes
from safefilter.data.rollouts.write import write_episodes
from safefilter.data.sim.tasks import FAMILIES
from safefilter.io import write_json

#: The PyBullet task suite (:mod:`safefilter.data.sim`), the suite a :class:`RunSpec` rolls out by default.
PYBULLET_SUITE = "pybullet"
#: Builds one family's environment and base policy in a worker: ``make_pair(family, rollout) -> (env, policy)``.
#: It must pickle (a module-level function): spawned workers receive it. Other suites than PyBullet's bring their
#: own (LIBERO's lives in ``safefilter.integrations.libero``, above this layer).
MakePair = Callable[[str, RolloutConfig], tuple[Any, Any]]


@dataclass(frozen=True)
class RunSpec:
    """What to generate.

    Attributes:
        families: Task families, in order (of :attr:`suite`).
        episodes_per_family: Episodes of each family.
        seed: Base seed. PyBullet: episode j of family f uses seed ``seed * 1_000_003 + f * 100_003 + j``. Other
            suites reset to shipped init states: episode j uses seed ``seed + j``, the index of its init state.
        shard_size: Episodes per shard (the unit of work and of resumption).
        rollout: How each episode is rolled out.
        suite: :data:`PYBULLET_SUITE`, or the name of a suite whose ``make_pair`` :func:`generate` is given (its
            families are checked there).
    """

    families: tuple[str, ...] = tuple(sorted(FAMILIES))
    episodes_per_family: int = 10
    seed: int = 0
    shard_size: int = 10
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    suite: str = PYBULLET_SUITE

    def __post_init__(self) -> None:
        unknown = [f for f in self.families if f not in FAMILIES]
        if self.suite == PYBULLET_SUITE and unknown:
            raise InputError(f"families: unknown {unknown}; expected some of {sorted(FAMILIES)}")
        if not self.families:
            raise InputError("families: expected at least one")
        check_int(self.episodes_per_family, "episodes_per_family", minimum=1)
        check_int(self.shard_size, "shard_size", minimum=1)
        check_int(self.seed, "seed", minimum=0)

    def episodes(self) -> list[tuple[str, int]]:
        """Every (family, seed), family by family."""
        if self.suite != PYBULLET_SUITE:
            return [(family, self.seed + j) for family in self.families for j in range(self.episodes_per_family)]
        return [
            (family, self.seed * 1_000_003 + f * 100_003 + j)
            for f, family in enumerate(self.families)
            for j in range(self.episodes_per_family)
        ]

    def shards(self) -> list[list[tuple[str, int]]]:
        episodes = self.episodes()
        return [episodes[i : i + self.shard_size] for i in range(0, len(episodes), self.shard_size)]

    def to_dict(self) -> dict[str, object]:
        """The spec as JSON-able values (the content of ``run.json``)."""
        content = asdict(self)
        content["families"] = list(self.families)
        if self.suite == PYBULLET_SUITE:
            del content["suite"]  # as the run folders written before other suites recorded it
        return content


@dataclass
class ShardResult:
    """What a worker reports for one shard."""

    index: int
    episodes: int
    steps: int
    successes: dict[str, int]
    counts: dict[str, int]
    agreement: FlagAgreement


def shard_path(out_dir: Path, index: int) -> Path:
    return out_dir / "shards" / f"shard_{index:05d}.h5"


def pybullet_pair(family: str, rollout: RolloutConfig) -> tuple[Any, Any]:
    """The :data:`MakePair` of the PyBullet suite: a :class:`~safefilter.data.sim.env.TaskEnv` and its policy."""
    from safefilter.data.policy import env_and_policy

    return env_and_policy(
        family,
        rollout.profile,
        K=rollout.K,
        image_size=rollout.image_size,
        render_images=rollout.render_images,
        image_every=rollout.K,
        limits=rollout.limits,
    )


def run_shard(
    index: int,
    episodes: list[tuple[str, int]],
    rollout: RolloutConfig,
    out_dir: str,
    make_pair: MakePair = pybullet_pair,
) -> ShardResult:
    """Roll out one shard and write it atomically. Runs in a worker process (or a Ray task)."""
    pairs: dict[str, tuple[Any, Any]] = {}
    agreement = FlagAgreement()
    records = []
    successes: dict[str, int] = {}
    counts: dict[str, int] = {}
    for family, seed in episodes:
        if family not in pairs:
            pairs[family] = make_pair(family, rollout)
        env, policy = pairs[family]
        episode = rollout_episode(env, policy, seed, rollout, agreement)
        records.append(episode)
        counts[family] = counts.get(family, 0) + 1
        successes[family] = successes.get(family, 0) + int(episode.success)
    for env, _ in pairs.values():
        env.close()
    path = shard_path(Path(out_dir), index)
    # The sidecar first: a shard counts as done only once its HDF5 file exists, and that is renamed in last.
    write_json(path.with_suffix(".json"), {"flag_agreement": asdict(agreement), "counts": counts})
    write_episodes(path, records, env_args={"rollout": asdict(rollout)})
    steps = int(sum(e.length for e in records))
    return ShardResult(index, len(records), steps, successes, counts, agreement)


def flag_agreement(out_dir: str | Path) -> FlagAgreement:
    """The d^collision flags against PyBullet's contact reports, summed over a run's shards."""
    total = FlagAgreement()
    for sidecar in sorted((Path(out_dir) / "shards").glob("shard_*.json")):
        counts = json.loads(sidecar.read_text())["flag_agreement"]
        for key in ("both", "neither", "checker_only", "pybullet_only"):
            setattr(total, key, getattr(total, key) + int(counts[key]))
    return total


def _recorded_spec(manifest: Path) -> object:
    """The spec a run folder's ``run.json`` records (None when it is not JSON: then it is no run of ours)."""
    try:
        return json.loads(manifest.read_text())
    except json.JSONDecodeError:
        return None


def _clean(out_dir: Path) -> None:
    """Remove temp files a killed run left behind (completed files are always renamed into place)."""
    for stray in [*(out_dir / "shards").glob("*.tmp*"), *out_dir.glob(".*.tmp")]:
        stray.unlink()


def pending_shards(spec: RunSpec, out_dir: Path) -> list[int]:
    """The shards still to roll out. A shard file that holds other episodes or another rollout configuration
    than this spec's (a worker of an earlier, different run wrote it) or cannot be read is removed and redone."""
    pending = []
    for i, episodes in enumerate(spec.shards()):
        path = shard_path(out_dir, i)
        if path.exists() and not _holds(path, episodes, spec.rollout):
            path.unlink()
            path.with_suffix(".json").unlink(missing_ok=True)
        if not path.exists():
            pending.append(i)
    return pending


def _holds(path: Path, episodes: list[tuple[str, int]], rollout: RolloutConfig) -> bool:
    try:
        held, env_args = file_contents(path)
    except DatasetError:
        return False
    recorded = env_args.get("rollout") if isinstance(env_args, dict) else None
    return held == [(family, int(seed)) for family, seed in episodes] and recorded == _json_roundtrip(asdict(rollout))


def _json_roundtrip(value: object) -> object:
    """``value`` as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(value))


def generate(
    spec: RunSpec,
    out_dir: str | Path,
    workers: int = 1,
    ray_address: str | None = None,
    progress: bool = True,
    on_shard: Callable[[ShardResult], None] | None = None,
    make_pair: MakePair | None = None,
) -> Path:
    """Generate (or resume) the dataset of ``spec`` under ``out_dir``; returns the merged ``rollouts.h5``.

    Args:
        spec: What to generate.
        out_dir: Output folder (created); holds ``run.json``, ``shards/`` and ``rollouts.h5``.
        workers: Worker processes on this machine (1: in this process).
        ray_address: ``auto`` or a Ray cluster address: run the shards as Ray tasks instead.
        progress: Show a progress bar over shards.
        on_shard: Called with each finished shard's result.
        make_pair: Builds each family's environment and policy; None: :func:`pybullet_pair`, which only the PyBullet
            suite may use.
    """
    if make_pair is None:
        if spec.suite != PYBULLET_SUITE:
            raise InputError(f"make_pair: the suite {spec.suite!r} needs its own environment builder")
        make_pair = pybullet_pair
    out_dir = Path(out_dir)
    (out_dir / "shards").mkdir(parents=True, exist_ok=True)
    manifest = out_dir / "run.json"
    if manifest.exists() and _recorded_spec(manifest) != spec.to_dict():
        raise InputError(f"out_dir: {out_dir} holds a different run ({manifest}); use another folder")
    write_json(manifest, spec.to_dict(), sort_keys=True)
    _clean(out_dir)
    shards = spec.shards()
    todo = pending_shards(spec, out_dir)
    bar = tqdm(total=len(shards), initial=len(shards) - len(todo), desc="shards", disable=not progress)
    for result in _execute(todo, shards, spec.rollout, out_dir, workers, ray_address, make_pair):
        bar.update(1)
        if on_shard is not None:
            on_shard(result)
    bar.close()
    merged = out_dir / "rollouts.h5"
    merge_shards([shard_path(out_dir, i) for i in range(len(shards))], merged)
    return merged


def _execute(
    todo: list[int],
    shards: list[list[tuple[str, int]]],
    rollout: RolloutConfig,
    out_dir: Path,
    workers: int,
    ray_address: str | None,
    make_pair: MakePair,
) -> Iterator[ShardResult]:
    if ray_address is not None:
        import ray

        started_here = not ray.is_initialized()
        if started_here:
            ray.init(
                address=None if ray_address == "local" else ray_address, include_dashboard=False, log_to_driver=False
            )
        try:
            remote = ray.remote(run_shard)
            pending = [remote.remote(i, shards[i], rollout, str(out_dir), make_pair) for i in todo]
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                yield ray.get(done[0])
        finally:
            if started_here:
                ray.shutdown()  # leave no local cluster behind
        return
    if workers <= 1:
        for i in todo:
            yield run_shard(i, shards[i], rollout, str(out_dir), make_pair)
        return
    # Spawned workers: PyBullet clients and Pinocchio models are per process, never forked mid-state.
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, maxtasksperchild=20, initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        jobs = [pool.apply_async(run_shard, (i, shards[i], rollout, str(out_dir), make_pair)) for i in todo]
        for job in jobs:
            yield job.get()


def exit_with_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """Worker initializer: end this process when ``parent_pid`` is gone.

    A pool's workers outlive a parent that was killed (SIGTERM, SIGKILL): they would go on writing shards into a
    run folder that a later run now owns, and hold the CPU. A daemon thread polls the parent's id every ``poll_s``.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def summarize_rollouts(path: str | Path) -> dict[str, object]:
    """Per-family episodes, base success rate and failure kinds of a rollouts file."""
    per_family: dict[str, dict[str, float]] = {}
    for episode in iter_episodes(path):
        entry = per_family.setdefault(episode.task, {"episodes": 0, "successes": 0, "steps": 0})
        entry["episodes"] += 1
        entry["successes"] += int(episode.success)
        entry["steps"] += episode.length
        if episode.failure:
            entry[f"failure_{episode.failure}"] = entry.get(f"failure_{episode.failure}", 0) + 1
    for entry in per_family.values():
        entry["success_rate"] = entry["successes"] / max(entry["episodes"], 1)
    return {"families": per_family, "cpu_count": os.cpu_count(), "numpy": np.__version__}
