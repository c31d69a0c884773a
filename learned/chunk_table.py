r"""Training data of the learned verifier: the labelled chunks of rollout files, held in memory.

:class:`ChunkTable` reads every labelled chunk of one or more rollout files (layout in
:mod:`safefilter.data.rollouts.format`, read through :mod:`safefilter.data.rollouts.read`) into numpy arrays: whole
datasets are read and indexed in memory, one episode at a time. Chunks that share a context x_t (the executed chunk
at t and the counterfactual candidates drawn at t) share one *context row*: its state vector and image are stored
once, and the context index doubles as the candidate-group id used by the ranking term.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from safefilter.core import DatasetError, InputError, check_int
from safefilter.data.rollouts.read import (
    Demo,
    candidate_arrays,
    candidate_outcomes,
    demo_groups,
    episode_actions,
    episode_attr,
    episode_labels,
    episode_meta,
    location,
    obs_keys,
    obs_rows,
    open_rollouts,
)
from safefilter.kinematic.features import FEATURE_NAMES
from safefilter.learned.batch import PRECHECK_FEATURES, ContextBatch, StateSpec

PathLike = str | os.PathLike
#: Image observation keys tried in order (ours, then robomimic's).
IMAGE_KEYS = ("agentview_rgb", "agentview_image")


@dataclass
class ChunkTable:
    """Every labelled chunk of some rollout files, in memory. M chunks, C contexts, E episodes.

    Per chunk (length M):
        chunks: (M, K, A) float32 action chunks (the executed a_t..a_{t+K-1}, or candidate n's chunk).
        context: (M,) int64 context row of the chunk (= candidate-group id: chunks of one x_t share it).
        binary: (M,) int8 label, 1 = valid (pass), 0 = invalid.
        soft: (M,) float32 soft label σ((Ã − τ_A)/τ_temp).
        advantage_tilde: (M,) float32 Ã.
        collision: (M,) int8, 1 when a collision flag d_{t+1}..d_{t+K} is set on the chunk's branch.
        candidate_index: (M,) int64, -1 for the executed chunk, n >= 0 for candidate n.
        precheck: (M,) int8, the deployed kinematic precheck's verdict on the chunk at its state when the rollout
            recorded one (scored candidates): 1 pass, 0 reject; -1 unknown.
        precheck_features: (M, F) float32, that check's margins of the chunk, when the state keys end with
            :data:`~safefilter.learned.batch.PRECHECK_FEATURES`; else None.
    Per context (length C):
        context_states: (C, S_c) float32 state vectors (``state_keys``, as :class:`StateSpec` builds them; without
            the per-chunk precheck features, which :meth:`row_states` appends).
        context_images: (C, H, W, 3) uint8 images, or None when loaded without images.
        context_episode: (C,) int64 episode id.
        context_t: (C,) int64 planning step t.
        context_instruction: (C,) int64 index into ``instructions``.
    Per episode (length E; ids number every demo of the files in order, unlabelled ones included):
        episode_success, episode_failed: (E,) bool attributes of the episode.
        episode_task_id: (E,) int64.
    Other:
        instructions: Distinct instruction strings.
        tasks: task id -> task name.
        state_keys: Observation keys of the state vector, in order.
        state_sizes: Flattened size of each key's piece of the state vector (e.g. (9, 7, 28, 3)), when known.
        sources: The files read.
    """

    chunks: np.ndarray
    context: np.ndarray
    binary: np.ndarray
    soft: np.ndarray
    advantage_tilde: np.ndarray
    collision: np.ndarray
    candidate_index: np.ndarray
    context_states: np.ndarray
    context_episode: np.ndarray
    context_t: np.ndarray
    context_instruction: np.ndarray
    episode_success: np.ndarray
    episode_failed: np.ndarray
    episode_task_id: np.ndarray
    instructions: list[str]
    tasks: dict[int, str]
    state_keys: tuple[str, ...]
    context_images: np.ndarray | None = None
    state_sizes: tuple[int, ...] = ()
    sources: list[str] = field(default_factory=list)
    precheck: np.ndarray | None = None
    precheck_features: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.precheck is None:
            self.precheck = np.full(np.shape(self.binary), -1, dtype=np.int8)
        self.check()

    @property
    def passes_precheck(self) -> np.ndarray:
        """(M,) bool: the chunks the verifier sees when deployed, those that pass the kinematic precheck.

        The recorded verdict where there is one; otherwise no collision step on the chunk's branch (the part of the
        precheck that the rollout's own flags record).
        """
        assert self.precheck is not None
        return np.where(self.precheck >= 0, self.precheck == 1, self.collision == 0)

    def check(self) -> None:
        """Validate the columns: shapes that agree, finite real numbers, 0/1 labels, soft labels in [0, 1].

        The table is a plain dataclass whose arrays a caller can still edit, so the evaluation helpers call this
        again before they use one.

        Raises:
            InputError: naming the column.
        """
        for name in _FINITE:
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.dtype.kind not in "biuf":
                raise InputError(f"{name}: expected a real numeric array, got {getattr(value, 'dtype', type(value))}")
            if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                raise InputError(f"{name}: expected finite values, got NaN or inf")
        m = self.chunks.shape[0]
        if self.chunks.ndim != 3:
            raise InputError(f"chunks: expected (M, K, A), got shape {self.chunks.shape}")
        for name in ("context", "binary", "soft", "advantage_tilde", "collision", "candidate_index", "precheck"):
            if getattr(self, name).shape != (m,):
                raise InputError(f"{name}: expected shape ({m},), got {getattr(self, name).shape}")
        c = self.context_states.shape[0]
        for name in ("context_episode", "context_t", "context_instruction"):
            if getattr(self, name).shape != (c,):
                raise InputError(f"{name}: expected shape ({c},), got {getattr(self, name).shape}")
        if m and (self.context.min() < 0 or self.context.max() >= c):
            raise InputError(f"context: expected indices in [0, {c}), got [{self.context.min()}, {self.context.max()}]")
        if self.context_images is not None and self.context_images.shape[0] != c:
            raise InputError(f"context_images: expected {c} rows, got {self.context_images.shape[0]}")
        for name in ("binary", "collision"):
            if not np.all(np.isin(getattr(self, name), (0, 1))):
                raise InputError(f"{name}: expected 0/1 labels")
        if not np.all((self.soft >= 0) & (self.soft <= 1)):
            raise InputError("soft: expected soft labels in [0, 1]")
        if not np.all(np.isin(self.precheck, (-1, 0, 1))):
            raise InputError("precheck: expected -1 (unknown), 0 or 1")
        self._check_precheck_features(m)
        self.state_sizes = tuple(int(size) for size in self.state_sizes)
        if self.state_sizes and sum(self.state_sizes) != self.state_dim:
            raise InputError(f"state_sizes: {self.state_sizes} do not sum to S = {self.state_dim}")

    def _check_precheck_features(self, m: int) -> None:
        reads = StateSpec(self.state_keys).reads_precheck_features
        features = self.precheck_features
        if reads != (features is not None):
            raise InputError(
                f"precheck_features: the state keys {self.state_keys} "
                + ("need them, the table has none" if reads else "do not name them, the table has them")
            )
        if features is not None and (
            not isinstance(features, np.ndarray) or features.ndim != 2 or features.shape[0] != m
        ):
            raise InputError(f"precheck_features: expected shape ({m}, F), got {np.shape(features)}")
        if features is not None and not np.all(np.isfinite(features)):
            raise InputError("precheck_features: expected finite values, got NaN or inf")

    # ----------------------------------------------------------------------------------------------- per chunk

    def __len__(self) -> int:
        return int(self.chunks.shape[0])

    @property
    def episode(self) -> np.ndarray:
        """(M,) episode id of each chunk."""
        return self.context_episode[self.context]

    @property
    def chunk_start(self) -> np.ndarray:
        """(M,) planning step t of each chunk."""
        return self.context_t[self.context]

    @property
    def task_id(self) -> np.ndarray:
        """(M,) task id of each chunk."""
        return self.episode_task_id[self.episode]

    @property
    def chunk_len(self) -> int:
        return int(self.chunks.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.chunks.shape[2])

    @property
    def state_dim(self) -> int:
        """S, the width of the state vector the model reads (the per-chunk precheck features included)."""
        extra = 0 if self.precheck_features is None else int(self.precheck_features.shape[1])
        return int(self.context_states.shape[1]) + extra

    def row_states(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), S) float32: each chunk row's state vector, its precheck features appended when read."""
        rows = np.asarray(rows, dtype=np.int64)
        states = self.context_states[self.context[rows]]
        if self.precheck_features is None:
            return states
        return np.concatenate([states, self.precheck_features[rows]], axis=1)

    def batch(self, rows: np.ndarray, with_images: bool = True) -> ContextBatch:
        """The :class:`ContextBatch` of chunk rows ``rows`` (images only when loaded and ``with_images``)."""
        rows = np.asarray(rows, dtype=np.int64)
        ctx = self.context[rows]
        images = None
        if with_images:
            if self.context_images is None:
                raise InputError("with_images: the table was loaded without images (with_images=False)")
            images = torch.from_numpy(self.context_images[ctx])
        return ContextBatch(
            instructions=[self.instructions[i] for i in self.context_instruction[ctx].tolist()],
            states=torch.from_numpy(self.row_states(rows)),
            chunks=torch.from_numpy(self.chunks[rows]),
            images=images,
        )

    def summary(self) -> dict[str, Any]:
        """Counts for logs: chunks, contexts, episodes, negative share, collision share, tasks."""
        m = len(self)
        return {
            "chunks": m,
            "contexts": int(self.context_states.shape[0]),
            "episodes": int(np.unique(self.context_episode).size),
            "negative_share": float(np.mean(self.binary == 0)) if m else float("nan"),
            "collision_share": float(np.mean(self.collision == 1)) if m else float("nan"),
            "candidate_share": float(np.mean(self.candidate_index >= 0)) if m else float("nan"),
            "tasks": {str(k): v for k, v in sorted(self.tasks.items())},
            "state_keys": list(self.state_keys),
            "chunk_shape": [self.chunk_len, self.action_dim],
            "state_dim": self.state_dim,
            "images": self.context_images is not None,
        }

    # ----------------------------------------------------------------------------------------------- loading

    @classmethod
    def from_files(
        cls,
        paths: PathLike | Sequence[PathLike],
        state_spec: StateSpec | None = None,
        with_images: bool = True,
        progress: bool = True,
        max_episodes: int | None = None,
    ) -> ChunkTable:
        """Load every labelled chunk of ``paths`` (unlabelled demos are skipped but keep their episode id).

        Args:
            paths: One rollout file or several; their episodes are numbered in order.
            state_spec: How to build the state vector (default :class:`StateSpec`'s keys).
            with_images: Also load the camera image of every context (``agentview_rgb`` / ``agentview_image``).
            progress: Show a tqdm bar over episodes (on stderr).
            max_episodes: Read only the first this many episodes of all files (for quick runs).

        Raises:
            InputError: On no path or a missing obs key of the state.
            DatasetError: On a missing, damaged or malformed file, no labelled chunk at all, K / A / state pieces
                that differ between episodes, or values that are not finite as float32.
        """
        spec = state_spec if state_spec is not None else StateSpec()
        files = [Path(paths)] if isinstance(paths, (str, os.PathLike)) else [Path(p) for p in paths]
        if not files:
            raise InputError("paths: expected at least one rollout file")
        for path in files:
            if not path.is_file():
                raise DatasetError(f"paths: no such file {str(path)!r}")
        builder = _TableBuilder(spec, with_images)
        with contextlib.ExitStack() as stack:
            handles = [stack.enter_context(open_rollouts(path)) for path in files]
            demos = [demo for handle in handles for demo in demo_groups(handle).values()]
            if max_episodes is not None:
                demos = demos[: check_int(max_episodes, "max_episodes", minimum=0)]
            for demo in tqdm(demos, desc="loading chunks", unit="episode", disable=not progress):
                builder.add(demo)
        if not builder.parts["chunks"]:
            raise DatasetError(f"paths: no labelled chunk in {[str(p) for p in files]} (run the labeller first)")
        try:
            return builder.table([str(p) for p in files])
        except DatasetError:
            raise
        except InputError as error:  # e.g. a value finite in the file that overflows float32
            raise DatasetError(f"{[str(p) for p in files]}: {error}") from None


_COLUMNS = (
    "chunks",
    "context",
    "binary",
    "soft",
    "advantage_tilde",
    "collision",
    "candidate_index",
    "context_states",
    "context_images",
    "context_episode",
    "context_t",
    "context_instruction",
)
#: The numeric columns :meth:`ChunkTable.check` requires to hold finite real numbers (images are uint8 already).
_FINITE = tuple(name for name in _COLUMNS if name != "context_images")


class _TableBuilder:
    """The columns of a :class:`ChunkTable`, gathered episode by episode (through the rollouts reader)."""

    def __init__(self, spec: StateSpec, with_images: bool) -> None:
        self.spec = spec
        self.with_images = with_images
        self.parts: dict[str, list[np.ndarray]] = {key: [] for key in _COLUMNS}
        self.instructions: dict[str, int] = {}
        self.tasks: dict[int, str] = {}
        self.success: list[bool] = []
        self.failed: list[bool] = []
        self.task_ids: list[int] = []
        self.shape: tuple[int, int] | None = None
        self.precheck: list[np.ndarray] = []
        self.features: list[np.ndarray] = []
        self.state_sizes: tuple[int, ...] = ()
        self.n_contexts = 0

    def add(self, demo: Demo) -> None:
        """Record one episode (``demo``: its group from :func:`demo_groups`) and its labelled chunks, if any."""
        episode_id = len(self.success)
        meta = episode_meta(demo)
        self.success.append(bool(episode_attr(demo, "success", False)))
        self.failed.append(bool(episode_attr(demo, "failed", False)))
        self.task_ids.append(meta["task_id"])
        if self.tasks.setdefault(meta["task_id"], meta["task"]) != meta["task"]:
            raise DatasetError(
                f"{location(demo)}: task id {meta['task_id']} is {meta['task']!r} here and "
                f"{self.tasks[meta['task_id']]!r} elsewhere"
            )
        labelled = episode_labels(demo)
        if labelled is None or labelled[0]["chunk_start"].shape[0] == 0:
            return
        labels, config = labelled
        starts = labels["chunk_start"].astype(np.int64)
        cands = labels["candidate_index"].astype(np.int64)
        rows, context = np.unique(starts, return_inverse=True)
        self._add_contexts(demo, rows, episode_id, meta["instruction"])
        self.parts["chunks"].append(self._chunks(demo, starts, cands, config.K))
        self.parts["context"].append(context.astype(np.int64) + self.n_contexts)
        self.parts["binary"].append(labels["binary"].astype(np.int8))
        self.parts["soft"].append(labels["soft"].astype(np.float32))
        self.parts["advantage_tilde"].append(labels["advantage_tilde"].astype(np.float32))
        self.parts["collision"].append(labels["collision"].astype(np.int8))
        self.parts["candidate_index"].append(cands)
        self.precheck.append(self._precheck(demo, starts, cands))
        if self.spec.reads_precheck_features:
            self.features.append(self._features(demo, starts, cands))
        self.n_contexts += rows.size

    @staticmethod
    def _precheck(demo: Demo, starts: np.ndarray, cands: np.ndarray) -> np.ndarray:
        """The recorded precheck verdict of every label row (-1 where the rollout recorded none)."""
        out = np.full(starts.size, -1, dtype=np.int8)
        outcomes = candidate_outcomes(demo)
        if outcomes is None:
            return out
        arrays, _ = candidate_arrays(demo, ("t",), end_obs=())
        groups = {int(t): g for g, t in enumerate(arrays["t"].tolist())}
        for j, (t, n) in enumerate(zip(starts.tolist(), cands.tolist())):
            if n >= 0 and t in groups:
                out[j] = int(bool(outcomes["precheck"][groups[t], n]))
        return out

    @staticmethod
    def _features(demo: Demo, starts: np.ndarray, cands: np.ndarray) -> np.ndarray:
        """The recorded precheck features (M, F) of every label row; every row needs them."""
        outcomes = candidate_outcomes(demo)
        if outcomes is None or "precheck_features" not in outcomes:
            raise DatasetError(
                f"{location(demo)}: no candidates/outcomes/precheck_features (the state keys name"
                f" {PRECHECK_FEATURES!r}; files written before they were recorded lack them: roll out again)"
            )
        if np.any(cands < 0):
            raise DatasetError(f"{location(demo)}/labels: executed-chunk rows have no recorded precheck features")
        arrays, _ = candidate_arrays(demo, ("t",), end_obs=())
        groups = {int(t): g for g, t in enumerate(arrays["t"].tolist())}
        features = outcomes["precheck_features"]
        if features.shape[-1] != len(FEATURE_NAMES):
            raise DatasetError(
                f"{location(demo)}/candidates/outcomes/precheck_features: {features.shape[-1]} features per chunk,"
                f" this version computes {len(FEATURE_NAMES)} ({', '.join(FEATURE_NAMES)})"
            )
        return np.stack([features[groups[t], n] for t, n in zip(starts.tolist(), cands.tolist())]).astype(np.float32)

    def _add_contexts(self, demo: Demo, rows: np.ndarray, episode_id: int, instruction: str) -> None:
        """The state vector (and image) of every distinct chunk start ``rows`` of one episode."""
        keys = obs_keys(demo)
        obs = {key: obs_rows(demo, key, rows) for key in self.spec.keys if key in keys}
        states = self.spec.vector_from_obs(obs, np.arange(rows.size))  # raises on a missing key
        sizes = self.spec.sizes_from_obs(obs)
        if self.spec.reads_precheck_features:
            sizes = (*sizes, len(FEATURE_NAMES))
        if self.state_sizes and sizes != self.state_sizes:
            raise DatasetError(f"{location(demo)}/obs: state pieces of sizes {sizes}, earlier ones {self.state_sizes}")
        self.state_sizes = sizes
        if self.with_images:
            key = next((k for k in IMAGE_KEYS if k in keys), None)
            if key is None:
                raise DatasetError(f"{location(demo)}/obs: no image key among {list(IMAGE_KEYS)}")
            self.parts["context_images"].append(np.asarray(obs_rows(demo, key, rows), dtype=np.uint8))
        number = self.instructions.setdefault(instruction, len(self.instructions))
        self.parts["context_states"].append(states)
        self.parts["context_episode"].append(np.full(rows.size, episode_id, dtype=np.int64))
        self.parts["context_t"].append(rows.astype(np.int64))
        self.parts["context_instruction"].append(np.full(rows.size, number, dtype=np.int64))

    def _chunks(self, demo: Demo, starts: np.ndarray, cands: np.ndarray, K: int) -> np.ndarray:
        """The action chunk of every label row: a_t..a_{t+K-1} of the episode, or candidate n of the group at t."""
        actions = episode_actions(demo)
        if self.shape is None:
            self.shape = (K, actions.shape[1])
        elif self.shape != (K, actions.shape[1]):
            raise DatasetError(f"{location(demo)}: chunks of shape {(K, actions.shape[1])}, earlier ones {self.shape}")
        groups: dict[int, int] = {}
        cand_chunks: np.ndarray | None = None
        if np.any(cands >= 0):
            arrays, _ = candidate_arrays(demo, ("t", "chunks"), end_obs=())
            if not arrays:
                raise DatasetError(f"{location(demo)}/labels: candidate rows but no candidate groups")
            cand_chunks = arrays["chunks"]
            groups = {int(t): g for g, t in enumerate(arrays["t"].tolist())}
        chunks = np.empty((starts.size, K, actions.shape[1]), dtype=np.float32)
        for j, (t, n) in enumerate(zip(starts.tolist(), cands.tolist())):
            chunks[j] = actions[t : t + K] if n < 0 else cand_chunks[groups[t], n]
        return chunks

    def table(self, sources: list[str]) -> ChunkTable:
        """The :class:`ChunkTable` of everything added (at least one labelled chunk)."""
        # every column holds rows once a chunk was added; context_images stays None when loaded without images
        joined = {key: np.concatenate(value) if value else None for key, value in self.parts.items()}
        return ChunkTable(
            **joined,
            episode_success=np.asarray(self.success, dtype=bool),
            episode_failed=np.asarray(self.failed, dtype=bool),
            episode_task_id=np.asarray(self.task_ids, dtype=np.int64),
            instructions=list(self.instructions),
            tasks=self.tasks,
            state_keys=tuple(self.spec.keys),
            state_sizes=self.state_sizes,
            sources=sources,
            precheck=np.concatenate(self.precheck),
            precheck_features=np.concatenate(self.features) if self.spec.reads_precheck_features else None,
        )
