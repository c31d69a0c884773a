"""Training data of the learned dynamics model: recorded episodes as tracks, and the K-step transitions in them.

Every window of every episode (executed actions a_t..a_{t+K-1} → recorded x_{t+K}, for every t with t + K ≤ T),
plus every counterfactual branch (``candidates/chunks`` → ``candidates/end_obs``) that ran for its full K steps.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safefilter.core import DatasetError, InputError
from safefilter.data.rollouts.read import (
    candidate_arrays,
    demo_groups,
    episode_actions,
    episode_attr,
    episode_length,
    location,
    obs_keys,
    obs_rows,
    open_rollouts,
)

PathLike = str | os.PathLike


@dataclass
class Transitions:
    """Windows (x_t, a_t..a_{t+K-1}) → x_{t+K}, one row each.

    Attributes:
        joint_pos, ee_pose, object_poses, goal: x_t, shapes (n, nq), (n, 7), (n, 7 S), (n, 3).
        chunks: The chunks, shape (n, K, 7).
        next_joint_pos, next_ee_pose, next_object_poses: x_{t+K}.
        episode: Global episode index of each row (episodes numbered across ``paths`` in order).
        counterfactual: True for a counterfactual branch, False for a window of the executed trajectory.
    """

    joint_pos: np.ndarray
    ee_pose: np.ndarray
    object_poses: np.ndarray
    goal: np.ndarray
    chunks: np.ndarray
    next_joint_pos: np.ndarray
    next_ee_pose: np.ndarray
    next_object_poses: np.ndarray
    episode: np.ndarray
    counterfactual: np.ndarray

    def __len__(self) -> int:
        return len(self.joint_pos)

    def subset(self, rows: np.ndarray) -> Transitions:
        return Transitions(**{name: getattr(self, name)[rows] for name in self.__dataclass_fields__})


@dataclass
class Track:
    """The recorded states and actions of one episode (no images)."""

    episode: int
    task: str
    instruction: str
    joint_pos: np.ndarray
    ee_pose: np.ndarray
    object_poses: np.ndarray
    goal: np.ndarray
    actions: np.ndarray
    candidates: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def T(self) -> int:
        return len(self.actions)


STATE_KEYS = ("joint_pos", "ee_pose", "object_poses", "goal")


def rollout_paths(paths: PathLike | Sequence[PathLike]) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if not paths:
        raise InputError("paths: expected at least one rollout file")
    out = [Path(p) for p in paths]
    for p in out:
        if not p.is_file():
            raise InputError(f"paths: no rollout file at {p}")
    return out


def read_tracks(
    paths: PathLike | Sequence[PathLike], episodes: Sequence[int] | None = None, candidates: bool = False
) -> Iterator[Track]:
    """The episodes of ``paths`` (global index order), reading only the state keys (images are skipped: fast)."""
    wanted = None if episodes is None else {int(e) for e in episodes}
    offset = 0
    for path in rollout_paths(paths):
        with open_rollouts(path) as handle:
            demos = demo_groups(handle)
            for local, demo in enumerate(demos.values()):
                index = offset + local
                if wanted is not None and index not in wanted:
                    continue
                rows = np.arange(episode_length(demo) + 1)
                missing = [key for key in STATE_KEYS if key not in obs_keys(demo)]
                if missing:
                    raise DatasetError(f"{location(demo)}/obs: missing {missing}; the world model needs {STATE_KEYS}")
                obs = {key: obs_rows(demo, key, rows).astype(np.float64) for key in STATE_KEYS}
                cand: dict[str, np.ndarray] = {}
                if candidates:
                    arrays, end = candidate_arrays(demo, ("t", "chunks", "rewards", "failed", "executed"), STATE_KEYS)
                    cand = {**arrays, **{f"end_{key}": value.astype(np.float64) for key, value in end.items()}}
                yield Track(
                    episode=index,
                    task=str(episode_attr(demo, "task", "")),
                    instruction=str(episode_attr(demo, "instruction", "")),
                    actions=episode_actions(demo).astype(np.float64),
                    candidates=cand,
                    **obs,
                )
            offset += len(demos)


def load_transitions(
    paths: PathLike | Sequence[PathLike], K: int = 5, episodes: Sequence[int] | None = None, candidates: bool = True
) -> Transitions:
    """Every window of every episode, plus the counterfactual branches that ran for their full K steps.

    A branch that ended early has an ``end_obs`` that is not x_{t+K}: branches that failed, that succeeded before
    their last step (reward 1 ends the episode) or whose group starts less than K steps before the episode's end (the
    step limit may have cut them) are left out. The executed branch duplicates a trajectory window and is skipped.

    Args:
        paths: Rollout files (the layout of :mod:`safefilter.data.rollouts.format`).
        K: Chunk length.
        episodes: Global episode indices to read (all when None).
        candidates: Include the counterfactual branches.

    Returns:
        The transitions, in episode order.

    Raises:
        InputError: On a missing file, missing obs keys, or chunks whose length is not K.
    """
    parts: dict[str, list[np.ndarray]] = {name: [] for name in Transitions.__dataclass_fields__}

    def add(track: Track, starts: np.ndarray, chunks: np.ndarray, end: dict[str, np.ndarray], cf: bool) -> None:
        for key in STATE_KEYS:
            parts[key].append(getattr(track, key)[starts])
        parts["chunks"].append(chunks)
        for key in ("joint_pos", "ee_pose", "object_poses"):
            parts[f"next_{key}"].append(end[key])
        parts["episode"].append(np.full(len(starts), track.episode, dtype=np.int64))
        parts["counterfactual"].append(np.full(len(starts), cf))

    for track in read_tracks(paths, episodes, candidates=candidates):
        starts = np.arange(track.T - K + 1)
        if len(starts):
            windows = np.stack([track.actions[t : t + K] for t in starts])
            add(track, starts, windows, {key: getattr(track, key)[starts + K] for key in STATE_KEYS}, False)
        cand = track.candidates
        if not cand:
            continue
        if cand["chunks"].shape[2] != K:
            raise InputError(f"candidates/chunks: expected chunks of K = {K} steps, got {cand['chunks'].shape[2]}")
        n_branches = cand["chunks"].shape[1]
        full = (
            ~cand["failed"].astype(bool)
            & (cand["rewards"][:, :, : K - 1].sum(axis=2) == 0)
            & (cand["t"][:, None] + K <= track.T)
            & (np.arange(n_branches)[None, :] != cand["executed"][:, None])
        )
        groups, branches = np.nonzero(full)
        if len(groups):
            end = {key: cand[f"end_{key}"][groups, branches] for key in STATE_KEYS}
            add(track, cand["t"][groups].astype(np.int64), cand["chunks"][groups, branches], end, True)
    if not parts["episode"]:
        raise InputError(f"paths: no window of K = {K} steps in the rollout files")
    return Transitions(**{name: np.concatenate(values) for name, values in parts.items()})
