"""The bundled world model: a small learned dynamics MLP that imagines x_{t+K} from x_t and an action chunk.

Given the proprioceptive state and the object poses at x_t (``joint_pos`` (nq,), ``ee_pose`` (7,), ``object_poses``
(7 S,), ``goal`` (3,), poses as xyz [m] + quaternion xyzw) and a chunk a_t..a_{t+K-1} (K, 7), the model predicts
the change to x_{t+K} (a residual), in units normalised by the training set's statistics:

.. math::

    \\Delta = f_\\theta(\\phi(x_t, a_{t:t+K})), \\qquad
    q_{t+K} = q_t + \\Delta_q, \\quad p_{t+K} = p_t + \\Delta_p, \\quad
    R_{t+K} = \\exp([\\Delta_\\omega]_\\times) \\, R_t

for the joints q, every position p and every orientation R (end effector and each object slot). Rotations are
predicted as a world-frame rotation vector Δ_ω, so the predicted quaternion is a unit quaternion by construction
(it is renormalised anyway and its sign is kept on the side of the input's, so a chained rollout stays continuous).
The inputs φ describe orientations by the first two columns of the rotation matrix (continuous, free of the q/−q
ambiguity), and carry each object's position relative to the end effector (what grasping and pushing depend on).
Object slots whose quaternion is zero are padding (the rollout files carry up to four tracked objects): they are
neither learned nor changed. The goal is constant.

Training data (:func:`load_transitions`): every window of every episode (executed actions a_t..a_{t+K-1} → recorded
x_{t+K}, for every t with t + K ≤ T), plus every counterfactual branch (``candidates/chunks`` →
``candidates/end_obs``) that ran for its full K steps. Episodes are split into training and validation sets, never
single windows, so that validation windows are not near-copies of training ones.

:func:`rollout_error` measures the open-loop error against the simulator over an imagined horizon of H chunks:
from each planning step t of a recorded episode, the model's predictions are chained over the H executed chunks and
compared with the recorded states x_{t+K}, .., x_{t+HK}. :func:`gated_rollout_error` does the same with the
safety filter's per-chunk verdicts as a gate: a rejected chunk is never imagined, and it ends its imagined rollout.

Any object with the :class:`~safefilter.scheduler.world_model.WorldModel` shape (``predict(state, chunk) -> State``)
can be measured; :class:`StaticWorldModel` (nothing moves) is the reference a learned model has to beat.

Files: ``dynamics.safetensors`` (weights and normalisation statistics) and ``dynamics.json`` (architecture, training
record), both written atomically. Command line::

    python -m safefilter.learned.dynamics.model train --data rollouts.h5 --out DIR [--epochs N] [--seed S]
    python -m safefilter.learned.dynamics.model evaluate --model DIR --data rollouts.h5 [--horizon 10] [--all-episodes]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from safefilter.core import InputError, State, as_float_array
from safefilter.data.dataset import _demo_names, _obs_rows

__all__ = [
    "DynamicsConfig",
    "GatedRolloutReport",
    "LearnedDynamics",
    "RolloutErrorReport",
    "StaticWorldModel",
    "Transitions",
    "gated_rollout_error",
    "load_transitions",
    "rollout_error",
    "train_dynamics",
]

PathLike = str | os.PathLike
FORMAT = "safefilter-dynamics"
FORMAT_VERSION = 1
WEIGHTS_FILE = "dynamics.safetensors"
CONFIG_FILE = "dynamics.json"
ACTION_DIM = 7
#: A slot whose quaternion norm is below this is padding (padded slots are all zeros).
_VALID_QUAT_NORM = 0.5
#: The revolute arm joints the joint error is measured on (the Panda's two finger joints are prismatic, in [m]).
ARM_JOINTS = 7
METRICS = ("ee_position_m", "object_position_m", "joint_rad")


# ------------------------------------------------------------------------------------------------ geometry helpers


def _valid_quaternions(quat: np.ndarray) -> np.ndarray:
    """Which rows of ``quat`` (..., 4) are real (non-padding) quaternions."""
    return np.linalg.norm(quat, axis=-1) > _VALID_QUAT_NORM


def _rotation_6d(quat: np.ndarray) -> np.ndarray:
    """First two columns of the rotation matrices of unit quaternions (n, 4) xyzw, flattened to (n, 6)."""
    if len(quat) == 0:
        return np.zeros((0, 6))
    return Rotation.from_quat(quat).as_matrix()[:, :, :2].reshape(len(quat), 6)


def _rotation_delta(quat_from: np.ndarray, quat_to: np.ndarray) -> np.ndarray:
    """World-frame rotation vectors ω (n, 3) [rad] with R_to = exp([ω]×) R_from (the shortest such rotation)."""
    if len(quat_from) == 0:
        return np.zeros((0, 3))
    return (Rotation.from_quat(quat_to) * Rotation.from_quat(quat_from).inv()).as_rotvec()


def _apply_rotation(quat: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions exp([ω]×) R (n, 4) xyzw, on the same side of the sphere as the input ``quat``."""
    if len(quat) == 0:
        return np.zeros((0, 4))
    out = (Rotation.from_rotvec(rotvec) * Rotation.from_quat(quat)).as_quat()
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    # q and -q are the same rotation: keep the sign of the input so that chained predictions do not flip.
    flip = np.sum(out * quat, axis=1) < 0.0
    out[flip] *= -1.0
    return out


# ------------------------------------------------------------------------------------------------------ config


@dataclass(frozen=True)
class DynamicsConfig:
    """Shapes and architecture of a :class:`LearnedDynamics`.

    Attributes:
        nq: Joint count of ``joint_pos``.
        n_slots: Object slots S of ``object_poses`` (7 S values: xyz [m] + quaternion xyzw each).
        K: Chunk length.
        hidden: Width of each hidden layer.
        layers: Number of hidden layers.
    """

    nq: int = 9
    n_slots: int = 4
    K: int = 5
    hidden: int = 256
    layers: int = 3

    @property
    def feature_dim(self) -> int:
        # joints, ee xyz + 6D rotation, per slot xyz + 6D + xyz relative to the ee + valid flag, goal, goal - ee, chunk.
        return self.nq + 9 + 13 * self.n_slots + 6 + self.K * ACTION_DIM

    @property
    def target_dim(self) -> int:
        # Δ joints, Δ ee xyz, ee rotation vector, per slot Δ xyz, then per slot rotation vector.
        return self.nq + 6 + 6 * self.n_slots

    def slices(self) -> dict[str, slice]:
        """Where each part of the target vector lies."""
        nq, s = self.nq, self.n_slots
        return {
            "joint": slice(0, nq),
            "ee_pos": slice(nq, nq + 3),
            "ee_rot": slice(nq + 3, nq + 6),
            "slot_pos": slice(nq + 6, nq + 6 + 3 * s),
            "slot_rot": slice(nq + 6 + 3 * s, nq + 6 + 6 * s),
        }


def _features(
    config: DynamicsConfig,
    joint_pos: np.ndarray,
    ee_pose: np.ndarray,
    object_poses: np.ndarray,
    goal: np.ndarray,
    chunks: np.ndarray,
) -> np.ndarray:
    """The model's input φ (n, feature_dim) for a batch of states and chunks (n, K, 7)."""
    n = len(joint_pos)
    ee_pos = ee_pose[:, :3]
    slots = object_poses.reshape(n, config.n_slots, 7)
    valid = _valid_quaternions(slots[..., 3:])
    slot_rot = np.zeros((n, config.n_slots, 6))
    slot_rot[valid] = _rotation_6d(slots[valid][:, 3:])
    relative = (slots[..., :3] - ee_pos[:, None, :]) * valid[..., None]
    return np.concatenate(
        [
            joint_pos,
            ee_pos,
            _rotation_6d(ee_pose[:, 3:]),
            slots[..., :3].reshape(n, -1),
            slot_rot.reshape(n, -1),
            relative.reshape(n, -1),
            valid.astype(np.float64),
            goal,
            goal - ee_pos,
            chunks.reshape(n, -1),
        ],
        axis=1,
    )


def _targets(
    config: DynamicsConfig,
    joint_pos: np.ndarray,
    ee_pose: np.ndarray,
    object_poses: np.ndarray,
    next_joint_pos: np.ndarray,
    next_ee_pose: np.ndarray,
    next_object_poses: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Residual targets Δ (n, target_dim) and their mask (1 where learned; padded object slots are 0)."""
    n, s = len(joint_pos), config.n_slots
    cut = config.slices()
    target = np.zeros((n, config.target_dim))
    mask = np.ones((n, config.target_dim))
    target[:, cut["joint"]] = next_joint_pos - joint_pos
    target[:, cut["ee_pos"]] = next_ee_pose[:, :3] - ee_pose[:, :3]
    target[:, cut["ee_rot"]] = _rotation_delta(ee_pose[:, 3:], next_ee_pose[:, 3:])
    slots, next_slots = object_poses.reshape(n, s, 7), next_object_poses.reshape(n, s, 7)
    valid = _valid_quaternions(slots[..., 3:]) & _valid_quaternions(next_slots[..., 3:])
    slot_pos = np.where(valid[..., None], next_slots[..., :3] - slots[..., :3], 0.0)
    slot_rot = np.zeros((n, s, 3))
    slot_rot[valid] = _rotation_delta(slots[valid][:, 3:], next_slots[valid][:, 3:])
    target[:, cut["slot_pos"]] = slot_pos.reshape(n, -1)
    target[:, cut["slot_rot"]] = slot_rot.reshape(n, -1)
    slot_mask = np.repeat(valid.astype(np.float64), 3, axis=1)
    mask[:, cut["slot_pos"]] = slot_mask
    mask[:, cut["slot_rot"]] = slot_mask
    return target, mask


def _apply_delta(
    config: DynamicsConfig, joint_pos: np.ndarray, ee_pose: np.ndarray, object_poses: np.ndarray, delta: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x_{t+K} = x_t ⊕ Δ: add positions, compose rotations; padded object slots stay as they are."""
    n, s = len(joint_pos), config.n_slots
    cut = config.slices()
    next_joint = joint_pos + delta[:, cut["joint"]]
    next_ee = np.concatenate(
        [ee_pose[:, :3] + delta[:, cut["ee_pos"]], _apply_rotation(ee_pose[:, 3:], delta[:, cut["ee_rot"]])], axis=1
    )
    slots = object_poses.reshape(n, s, 7).copy()
    valid = _valid_quaternions(slots[..., 3:])
    slot_pos = delta[:, cut["slot_pos"]].reshape(n, s, 3)
    slot_rot = delta[:, cut["slot_rot"]].reshape(n, s, 3)
    slots[..., :3] += slot_pos * valid[..., None]
    slots[valid, 3:] = _apply_rotation(slots[valid][:, 3:], slot_rot[valid])
    return next_joint, next_ee, slots.reshape(n, 7 * s)


# ------------------------------------------------------------------------------------------------------ data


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
class _Track:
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


_STATE_KEYS = ("joint_pos", "ee_pose", "object_poses", "goal")


def _paths(paths: PathLike | Sequence[PathLike]) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if not paths:
        raise InputError("paths: expected at least one rollout file")
    out = [Path(p) for p in paths]
    for p in out:
        if not p.is_file():
            raise InputError(f"paths: no rollout file at {p}")
    return out


def _tracks(
    paths: PathLike | Sequence[PathLike], episodes: Sequence[int] | None = None, candidates: bool = False
) -> Iterator[_Track]:
    """The episodes of ``paths`` (global index order), reading only the state keys (images are skipped: fast)."""
    wanted = None if episodes is None else {int(e) for e in episodes}
    offset = 0
    for path in _paths(paths):
        with h5py.File(path, "r") as handle:
            names = _demo_names(handle)
            for local, name in enumerate(names):
                index = offset + local
                if wanted is not None and index not in wanted:
                    continue
                demo = handle["data"][name]
                T = int(demo["actions"].shape[0])
                rows = np.arange(T + 1)
                missing = [key for key in _STATE_KEYS if key not in demo["obs"]]
                if missing:
                    raise InputError(f"{path}:{demo.name}/obs: missing {missing}; the world model needs {_STATE_KEYS}")
                obs = {key: _obs_rows(demo, key, rows).astype(np.float64) for key in _STATE_KEYS}
                cand: dict[str, np.ndarray] = {}
                if candidates and "candidates" in demo:
                    group = demo["candidates"]
                    cand = {key: group[key][()] for key in ("t", "chunks", "rewards", "failed", "executed")}
                    cand.update({f"end_{key}": group["end_obs"][key][()].astype(np.float64) for key in _STATE_KEYS})
                yield _Track(
                    episode=index,
                    task=str(demo.attrs.get("task", "")),
                    instruction=str(demo.attrs.get("instruction", "")),
                    actions=demo["actions"][()].astype(np.float64),
                    candidates=cand,
                    **obs,
                )
            offset += len(names)


def load_transitions(
    paths: PathLike | Sequence[PathLike], K: int = 5, episodes: Sequence[int] | None = None, candidates: bool = True
) -> Transitions:
    """Every window of every episode, plus the counterfactual branches that ran for their full K steps.

    A branch that ended early has an ``end_obs`` that is not x_{t+K}: branches that failed, that succeeded before
    their last step (reward 1 ends the episode) or whose group starts less than K steps before the episode's end (the
    step limit may have cut them) are left out. The executed branch duplicates a trajectory window and is skipped.

    Args:
        paths: Rollout files (the layout of :mod:`safefilter.data.dataset`).
        K: Chunk length.
        episodes: Global episode indices to read (all when None).
        candidates: Include the counterfactual branches.

    Returns:
        The transitions, in episode order.

    Raises:
        InputError: On a missing file, missing obs keys, or chunks whose length is not K.
    """
    parts: dict[str, list[np.ndarray]] = {name: [] for name in Transitions.__dataclass_fields__}

    def add(track: _Track, starts: np.ndarray, chunks: np.ndarray, end: dict[str, np.ndarray], cf: bool) -> None:
        for key in _STATE_KEYS:
            parts[key].append(getattr(track, key)[starts])
        parts["chunks"].append(chunks)
        for key in ("joint_pos", "ee_pose", "object_poses"):
            parts[f"next_{key}"].append(end[key])
        parts["episode"].append(np.full(len(starts), track.episode, dtype=np.int64))
        parts["counterfactual"].append(np.full(len(starts), cf))

    for track in _tracks(paths, episodes, candidates=candidates):
        starts = np.arange(track.T - K + 1)
        if len(starts):
            windows = np.stack([track.actions[t : t + K] for t in starts])
            add(track, starts, windows, {key: getattr(track, key)[starts + K] for key in _STATE_KEYS}, False)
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
            end = {key: cand[f"end_{key}"][groups, branches] for key in _STATE_KEYS}
            add(track, cand["t"][groups].astype(np.int64), cand["chunks"][groups, branches], end, True)
    if not parts["episode"]:
        raise InputError(f"paths: no window of K = {K} steps in the rollout files")
    return Transitions(**{name: np.concatenate(values) for name, values in parts.items()})


# ------------------------------------------------------------------------------------------------------ model


def _network(config: DynamicsConfig) -> torch.nn.Sequential:
    layers: list[torch.nn.Module] = []
    width = config.feature_dim
    for _ in range(config.layers):
        layers += [torch.nn.Linear(width, config.hidden), torch.nn.SiLU()]
        width = config.hidden
    head = torch.nn.Linear(width, config.target_dim)
    # A zero head starts at Δ = the mean residual: a sane model before the first step, which training refines.
    torch.nn.init.zeros_(head.weight)
    torch.nn.init.zeros_(head.bias)
    layers.append(head)
    return torch.nn.Sequential(*layers)


def _std(values: np.ndarray, mask: np.ndarray | None, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-column mean and standard deviation (over the masked entries), the deviation floored at ``floor``."""
    weights = np.ones_like(values) if mask is None else mask
    count = np.maximum(weights.sum(axis=0), 1.0)
    mean = (values * weights).sum(axis=0) / count
    std = np.sqrt((((values - mean) ** 2) * weights).sum(axis=0) / count)
    return mean, np.maximum(std, floor)


class LearnedDynamics:
    """A trained residual dynamics MLP; implements the ``WorldModel`` protocol.

    Args:
        config: Shapes and architecture.
        network: The MLP (feature_dim → target_dim), float32.
        stats: ``feature_mean``, ``feature_std`` (feature_dim,), ``target_mean``, ``target_std`` (target_dim,).
        meta: Training record (stored in the JSON file).
    """

    def __init__(
        self,
        config: DynamicsConfig,
        network: torch.nn.Module,
        stats: Mapping[str, np.ndarray],
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        self.config = config
        self.network = network.eval()
        expected = {
            "feature_mean": config.feature_dim,
            "feature_std": config.feature_dim,
            "target_mean": config.target_dim,
            "target_std": config.target_dim,
        }
        self.stats: dict[str, np.ndarray] = {}
        for name, size in expected.items():
            if name not in stats:
                raise InputError(f"stats: missing {name!r}")
            self.stats[name] = as_float_array(stats[name], f"stats[{name!r}]", (size,))
        if np.any(self.stats["feature_std"] <= 0) or np.any(self.stats["target_std"] <= 0):
            raise InputError("stats: expected standard deviations > 0")
        self.meta: dict[str, Any] = dict(meta or {})

    # -------------------------------------------------------------------------------------------- prediction
    def predict_arrays(
        self,
        joint_pos: np.ndarray,
        ee_pose: np.ndarray,
        object_poses: np.ndarray,
        goal: np.ndarray,
        chunks: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched prediction of x_{t+K}'s ``joint_pos``, ``ee_pose`` and ``object_poses`` (arrays, validated).

        Args:
            joint_pos: (n, nq). ee_pose: (n, 7). object_poses: (n, 7 S). goal: (n, 3). chunks: (n, K, 7).

        Returns:
            ``(joint_pos, ee_pose, object_poses)`` at t+K, unit quaternions.

        Raises:
            InputError: On a wrong shape or a non-finite value.
            FloatingPointError: When the network produces a non-finite value (never passed on as a state).
        """
        c = self.config
        joint_pos = as_float_array(joint_pos, "joint_pos", (None, c.nq))
        n = len(joint_pos)
        ee_pose = as_float_array(ee_pose, "ee_pose", (n, 7))
        object_poses = as_float_array(object_poses, "object_poses", (n, 7 * c.n_slots))
        goal = as_float_array(goal, "goal", (n, 3))
        chunks = as_float_array(chunks, "chunk", (n, c.K, ACTION_DIM))
        if not np.all(_valid_quaternions(ee_pose[:, 3:])):
            raise InputError("ee_pose: expected a unit quaternion xyzw in entries 3..6, got a (near) zero one")
        features = _features(c, joint_pos, ee_pose, object_poses, goal, chunks)
        normalised = (features - self.stats["feature_mean"]) / self.stats["feature_std"]
        with torch.no_grad():
            out = self.network(torch.from_numpy(normalised.astype(np.float32))).numpy().astype(np.float64)
        delta = out * self.stats["target_std"] + self.stats["target_mean"]
        if not np.all(np.isfinite(delta)):
            raise FloatingPointError("world model: the network produced a non-finite prediction")
        return _apply_delta(c, joint_pos, ee_pose, object_poses, delta)

    def predict(self, state: State, chunk: np.ndarray) -> State:
        """Imagine the state K steps after executing ``chunk`` from ``state``.

        Args:
            state: ``q`` = joint_pos (nq,); ``obs`` with ``ee_pose`` (7,), ``object_poses`` (7 S,), ``goal`` (3,).
            chunk: Actions a_t..a_{t+K-1}, shape (K, 7).

        Returns:
            The predicted State at t+K: q, ``obs`` ``ee_pose``, ``object_poses`` and ``goal`` (unchanged); image and
            instruction copied; ``dq`` None and any other obs key dropped (the model does not predict them, and a
            stale value would pass for a prediction).

        Raises:
            InputError: On a malformed state or chunk.
        """
        c = self.config
        if not isinstance(state, State):
            raise InputError(f"state: expected a safefilter.State, got {type(state).__name__}")
        chunk = as_float_array(chunk, "chunk", (c.K, ACTION_DIM))
        q = as_float_array(state.q, "state.q", (c.nq,))
        sizes = {"ee_pose": 7, "object_poses": 7 * c.n_slots, "goal": 3}
        obs = {}
        for key, size in sizes.items():
            if key not in state.obs:
                raise InputError(f"state.obs: missing {key!r}; the world model needs {sorted(sizes)}")
            obs[key] = as_float_array(state.obs[key], f"state.obs[{key!r}]", (size,))
        joint_pos, ee_pose, object_poses = self.predict_arrays(
            q[None], obs["ee_pose"][None], obs["object_poses"][None], obs["goal"][None], chunk[None]
        )
        return State(
            q=joint_pos[0],
            image=None if state.image is None else state.image.copy(),
            instruction=state.instruction,
            t=state.t + c.K,
            obs={"ee_pose": ee_pose[0], "object_poses": object_poses[0], "goal": obs["goal"].copy()},
        )

    # -------------------------------------------------------------------------------------------- files
    def save(self, directory: PathLike) -> Path:
        """Write ``dynamics.safetensors`` and ``dynamics.json`` into ``directory`` atomically; returns it."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {f"network.{name}": value.detach().contiguous() for name, value in self.network.state_dict().items()}
        tensors.update({f"stats.{name}": torch.from_numpy(value.copy()) for name, value in self.stats.items()})
        document = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": _config_dict(self.config)}
        document["meta"] = self.meta
        # Weights first, JSON last: a directory whose JSON is present and parses has matching weights.
        with _atomic_path(directory / WEIGHTS_FILE) as tmp:
            save_file(tensors, str(tmp))
        with _atomic_path(directory / CONFIG_FILE) as tmp:
            tmp.write_text(json.dumps(document, indent=1, sort_keys=True) + "\n")
        return directory

    @classmethod
    def load(cls, directory: PathLike) -> LearnedDynamics:
        """Read a model written by :meth:`save`.

        Raises:
            InputError: On a missing file, a foreign format or version, or weights that do not fit the config.
        """
        directory = Path(directory)
        config_path, weights_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
        if not config_path.is_file() or not weights_path.is_file():
            raise InputError(f"directory: expected {CONFIG_FILE} and {WEIGHTS_FILE} in {directory}")
        try:
            document = json.loads(config_path.read_text())
        except ValueError as error:
            raise InputError(f"{config_path}: not valid JSON: {error}") from None
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            raise InputError(f"{config_path}: expected format {FORMAT!r}")
        if document.get("format_version") != FORMAT_VERSION:
            raise InputError(
                f"{config_path}: expected format_version {FORMAT_VERSION}, got {document.get('format_version')}"
            )
        try:
            config = DynamicsConfig(**{key: int(value) for key, value in document["config"].items()})
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"{config_path}: bad config: {error}") from None
        tensors = load_file(str(weights_path))
        network = _network(config)
        weights = {name[len("network.") :]: value for name, value in tensors.items() if name.startswith("network.")}
        try:
            network.load_state_dict(weights, strict=True)
        except RuntimeError as error:
            raise InputError(f"{weights_path}: weights do not fit the config: {error}") from None
        stats = {name[len("stats.") :]: value.numpy() for name, value in tensors.items() if name.startswith("stats.")}
        return cls(config, network, stats, document.get("meta", {}))


def _config_dict(config: DynamicsConfig) -> dict[str, int]:
    return {name: getattr(config, name) for name in config.__dataclass_fields__}


@contextlib.contextmanager
def _atomic_path(target: Path) -> Iterator[Path]:
    """A temporary path beside ``target`` that is fsynced and moved over it on success, removed on failure."""
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        yield tmp
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        # safetensors creates private (0600) files; a model file is meant to be readable like any other.
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


class StaticWorldModel:
    """The reference world model: nothing moves (x_{t+K} = x_t). A learned model must beat it.

    Args:
        K: Chunk length (t advances by K).
    """

    def __init__(self, K: int = 5) -> None:
        self.K = int(K)

    def predict(self, state: State, chunk: np.ndarray) -> State:
        as_float_array(chunk, "chunk", (self.K, ACTION_DIM))
        return State(
            q=state.q.copy(), image=state.image, instruction=state.instruction, t=state.t + self.K, obs=dict(state.obs)
        )


# ------------------------------------------------------------------------------------------------------ training


def _split_episodes(episodes: np.ndarray, val_fraction: float, rng: np.random.Generator) -> tuple[set[int], set[int]]:
    unique = np.unique(episodes)
    order = rng.permutation(unique)
    # At least one validation episode when asked for any, and always at least one training episode.
    n_val = max(round(val_fraction * len(unique)), 1) if val_fraction > 0 else 0
    n_val = min(n_val, len(unique) - 1)
    return {int(e) for e in order[n_val:]}, {int(e) for e in order[:n_val]}


def _masked_mse(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return ((prediction - target) ** 2 * mask).sum() / mask.sum().clamp(min=1.0)


def train_dynamics(
    paths: PathLike | Sequence[PathLike],
    out_dir: PathLike | None,
    epochs: int = 40,
    seed: int = 0,
    hidden: int = 256,
    layers: int = 3,
    batch_size: int = 256,
    lr: float = 2e-3,
    weight_decay: float = 1e-5,
    rotation_weight: float = 0.1,
    val_fraction: float = 0.1,
    K: int = 5,
    max_episodes: int | None = None,
    progress: bool = True,
) -> LearnedDynamics:
    """Train a :class:`LearnedDynamics` on rollout files (seeded; split into training and validation by episode).

    The loss is the weighted mean squared error of the normalised residual over the learned entries:

    .. math::

        L = \\frac{\\sum_{i,j} m_{ij} w_j (\\hat\\Delta_{ij} - (\\Delta_{ij} - \\mu_j) / \\sigma_j)^2}
                 {\\sum_{i,j} m_{ij} w_j}

    with μ, σ the training set's per-entry mean and standard deviation (σ floored at 1e-4, in [m] or [rad]), m the
    mask (0 for padded object slots) and w = ``rotation_weight`` on the rotation entries, 1 elsewhere. Rotation
    residuals are mostly simulator jitter (the policies command no rotation; objects turn unpredictably on contact):
    at full weight they dominate the normalised loss and the network overfits them, at the expense of positions
    (on the default rollouts, 0.1 instead of 1 roughly halves the one-chunk end-effector error).
    AdamW with a cosine learning-rate decay to lr/20; the weights of the epoch with the lowest validation loss are
    kept (the last epoch's when there is no validation set).

    Args:
        paths: Rollout files.
        out_dir: Where the model is saved (not saved when None).
        epochs: Passes over the training set (0 keeps the initial network: Δ = the mean residual).
        seed: Seeds the split, the initial weights and the batch order.
        hidden: Hidden-layer width.
        layers: Hidden-layer count.
        batch_size: Windows per step.
        lr: Peak learning rate.
        weight_decay: AdamW weight decay.
        rotation_weight: Loss weight w of the rotation entries (end effector and objects).
        val_fraction: Fraction of the episodes held out for validation.
        K: Chunk length.
        max_episodes: Use only the first this many episodes (for quick runs).
        progress: Show a tqdm progress bar.

    Returns:
        The trained model; ``meta`` records the split (``val_episodes``), the losses per epoch and the timing.

    Raises:
        InputError: On bad arguments or files.
    """
    for name, value, low in (("epochs", epochs, 0), ("hidden", hidden, 1), ("layers", layers, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise InputError(f"{name}: expected an int >= {low}, got {value!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise InputError(f"batch_size: expected an int >= 1, got {batch_size!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise InputError(f"val_fraction: expected 0 <= val_fraction < 1, got {val_fraction}")
    if not (math.isfinite(rotation_weight) and rotation_weight > 0):
        raise InputError(f"rotation_weight: expected a finite value > 0, got {rotation_weight}")
    if not (math.isfinite(lr) and lr > 0):
        raise InputError(f"lr: expected a finite value > 0, got {lr}")
    started = time.perf_counter()
    paths = _paths(paths)
    episodes = None if max_episodes is None else list(range(int(max_episodes)))
    data = load_transitions(paths, K=K, episodes=episodes)
    n_slots = data.object_poses.shape[1] // 7
    if data.object_poses.shape[1] != 7 * n_slots:
        raise InputError(f"object_poses: expected 7 values per slot, got width {data.object_poses.shape[1]}")
    config = DynamicsConfig(nq=data.joint_pos.shape[1], n_slots=n_slots, K=K, hidden=hidden, layers=layers)

    rng = np.random.default_rng(seed)
    train_episodes, val_episodes = _split_episodes(data.episode, val_fraction, rng)
    is_train = np.isin(data.episode, sorted(train_episodes))
    features = _features(config, data.joint_pos, data.ee_pose, data.object_poses, data.goal, data.chunks)
    targets, mask = _targets(
        config,
        data.joint_pos,
        data.ee_pose,
        data.object_poses,
        data.next_joint_pos,
        data.next_ee_pose,
        data.next_object_poses,
    )
    feature_mean, feature_std = _std(features[is_train], None, 1e-8)
    # A feature that never varies (rotation actions of an xyz-only policy, padding) gets σ = 1: centred, not blown up.
    feature_std = np.where(feature_std <= 1e-8, 1.0, feature_std)
    target_mean, target_std = _std(targets[is_train], mask[is_train], 1e-4)
    stats = {
        "feature_mean": feature_mean,
        "feature_std": feature_std,
        "target_mean": target_mean,
        "target_std": target_std,
    }

    weights = np.ones(config.target_dim)
    cut = config.slices()
    weights[cut["ee_rot"]] = rotation_weight
    weights[cut["slot_rot"]] = rotation_weight

    def tensors(rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = torch.from_numpy(((features[rows] - feature_mean) / feature_std).astype(np.float32))
        y = torch.from_numpy(((targets[rows] - target_mean) / target_std).astype(np.float32))
        return x, y, torch.from_numpy((mask[rows] * weights).astype(np.float32))

    x_train, y_train, m_train = tensors(is_train)
    x_val, y_val, m_val = tensors(~is_train)
    torch.manual_seed(seed)
    network = _network(config)
    generator = torch.Generator().manual_seed(seed)
    optimiser = torch.optim.AdamW(network.parameters(), lr=lr, weight_decay=weight_decay)
    steps_per_epoch = max(1, math.ceil(len(x_train) / batch_size))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimiser, T_max=max(1, epochs * steps_per_epoch), eta_min=lr / 20
    )

    def validation_loss() -> float:
        if len(x_val) == 0:
            return math.nan
        network.eval()
        with torch.no_grad():
            return float(_masked_mse(network(x_val), y_val, m_val))

    history: dict[str, list[float]] = {"train_loss": [], "val_loss": []}
    best = (validation_loss(), 0, {k: v.clone() for k, v in network.state_dict().items()})
    bar = tqdm(range(epochs), desc="dynamics", unit="epoch", disable=not progress)
    for epoch in bar:
        network.train()
        order = torch.randperm(len(x_train), generator=generator)
        total = 0.0
        for start in range(0, len(order), batch_size):
            rows = order[start : start + batch_size]
            loss = _masked_mse(network(x_train[rows]), y_train[rows], m_train[rows])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item() * len(rows)
        train_loss, val_loss = total / max(len(x_train), 1), validation_loss()
        history["train_loss"].append(train_loss)
        history["val_loss"].append(val_loss)
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
        # Without a validation set the last epoch is kept; with one, the epoch that generalised best.
        if math.isnan(val_loss) or not val_loss >= best[0]:
            best = (val_loss, epoch + 1, {k: v.clone() for k, v in network.state_dict().items()})
    network.load_state_dict(best[2])
    meta = {
        "paths": [str(p) for p in paths],
        "seed": seed,
        "epochs": epochs,
        "best_epoch": best[1],
        "batch_size": batch_size,
        "lr": lr,
        "weight_decay": weight_decay,
        "rotation_weight": rotation_weight,
        "windows_train": int(is_train.sum()),
        "windows_val": int((~is_train).sum()),
        "counterfactual_windows": int(data.counterfactual.sum()),
        "train_episodes": len(train_episodes),
        "val_episodes": sorted(val_episodes),
        "history": history,
        "seconds": time.perf_counter() - started,
    }
    model = LearnedDynamics(config, network, stats, meta)
    if out_dir is not None:
        model.save(out_dir)
    return model


# ------------------------------------------------------------------------------------------------------ evaluation


@dataclass
class RolloutErrorReport:
    """Open-loop errors of chained predictions, per imagined chunk h = 1..H.

    Attributes:
        K: Chunk length.
        horizon_chunks: H.
        windows: Imagined rollouts started.
        calls: ``predict`` calls made (or, gated, that would be made).
        samples: metric → H arrays of per-rollout errors at step h (rollouts still imagined at h). Metrics:
            ``ee_position_m`` ‖p̂_ee − p_ee‖ [m]; ``object_position_m`` max over the tracked objects of ‖p̂ − p‖ [m]
            (the worst object; rollouts without objects are left out); ``joint_rad`` ‖q̂ − q‖ over the 7 arm joints
            [rad].
    """

    K: int
    horizon_chunks: int
    windows: int
    calls: int
    samples: dict[str, list[np.ndarray]]

    def count(self, metric: str) -> np.ndarray:
        """Samples per step, shape (H,)."""
        return np.array([len(s) for s in self.samples[metric]])

    def mean(self, metric: str) -> np.ndarray:
        """Mean error per step, shape (H,) (NaN where no rollout reached the step)."""
        return np.array([float(np.mean(s)) if len(s) else math.nan for s in self.samples[metric]])

    def p90(self, metric: str) -> np.ndarray:
        """90th percentile of the error per step, shape (H,) (NaN where no rollout reached the step)."""
        return np.array([float(np.percentile(s, 90)) if len(s) else math.nan for s in self.samples[metric]])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: per metric, mean, p90 and count per step (NaN as None)."""

        def clean(values: np.ndarray) -> list[float | None]:
            return [None if math.isnan(v) else float(v) for v in values]

        out: dict[str, Any] = {"K": self.K, "horizon_chunks": self.horizon_chunks, "windows": self.windows}
        out["calls"] = self.calls
        for metric in METRICS:
            out[metric] = {
                "mean": clean(self.mean(metric)),
                "p90": clean(self.p90(metric)),
                "n": self.count(metric).tolist(),
            }
        return out

    def table(self) -> str:
        """Markdown table: one row per imagined chunk."""
        lines = [
            "| chunk h | steps | ee pos mean [mm] | ee pos p90 [mm] | object pos mean [mm] | object pos p90 [mm] "
            "| joints mean [rad] | joints p90 [rad] | n |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        columns = [self.mean("ee_position_m") * 1e3, self.p90("ee_position_m") * 1e3]
        columns += [self.mean("object_position_m") * 1e3, self.p90("object_position_m") * 1e3]
        columns += [self.mean("joint_rad"), self.p90("joint_rad")]
        counts = self.count("ee_position_m")
        for h in range(self.horizon_chunks):
            cells = [f"{columns[0][h]:.1f}", f"{columns[1][h]:.1f}", f"{columns[2][h]:.1f}", f"{columns[3][h]:.1f}"]
            cells += [f"{columns[4][h]:.4f}", f"{columns[5][h]:.4f}"]
            lines.append(f"| {h + 1} | {(h + 1) * self.K} | " + " | ".join(cells) + f" | {counts[h]} |")
        return "\n".join(lines)


def _step_errors(
    predicted: State, joint_pos: np.ndarray, ee_pose: np.ndarray, object_poses: np.ndarray
) -> dict[str, float | None]:
    """Errors of one predicted state against the recorded one (see :class:`RolloutErrorReport`)."""
    if "ee_pose" not in predicted.obs or "object_poses" not in predicted.obs:
        raise InputError("model.predict: expected a State with obs 'ee_pose' and 'object_poses'")
    ee_error = float(np.linalg.norm(predicted.obs["ee_pose"][:3] - ee_pose[:3]))
    joint_error = float(np.linalg.norm(predicted.q[:ARM_JOINTS] - joint_pos[:ARM_JOINTS]))
    slots = object_poses.reshape(-1, 7)
    predicted_slots = predicted.obs["object_poses"].reshape(-1, 7)
    valid = _valid_quaternions(slots[:, 3:])
    object_error = (
        float(np.max(np.linalg.norm(predicted_slots[valid, :3] - slots[valid, :3], axis=1))) if valid.any() else None
    )
    values = [ee_error, joint_error] + ([] if object_error is None else [object_error])
    if not all(math.isfinite(v) for v in values):
        raise FloatingPointError("model.predict: a prediction is not finite")
    return {"ee_position_m": ee_error, "object_position_m": object_error, "joint_rad": joint_error}


def _check_horizon(horizon_chunks: int, K: int) -> None:
    if isinstance(horizon_chunks, bool) or not isinstance(horizon_chunks, int) or horizon_chunks < 1:
        raise InputError(f"horizon_chunks: expected an int >= 1, got {horizon_chunks!r}")
    if isinstance(K, bool) or not isinstance(K, int) or K < 1:
        raise InputError(f"K: expected an int >= 1, got {K!r}")


def _imagined_errors(
    model: Any, track: _Track, start_chunk: int, horizon_chunks: int, K: int
) -> list[dict[str, float | None]]:
    """Chain ``model.predict`` over H executed chunks from planning step start_chunk·K; errors per step."""
    t = start_chunk * K
    state = State(
        q=track.joint_pos[t],
        instruction=track.instruction,
        t=t,
        obs={"ee_pose": track.ee_pose[t], "object_poses": track.object_poses[t], "goal": track.goal[t]},
    )
    errors = []
    for h in range(horizon_chunks):
        begin = t + h * K
        state = model.predict(state, track.actions[begin : begin + K])
        end = begin + K
        errors.append(_step_errors(state, track.joint_pos[end], track.ee_pose[end], track.object_poses[end]))
    return errors


def _report(K: int, horizon_chunks: int, rollouts: list[list[dict[str, float | None]]]) -> RolloutErrorReport:
    samples: dict[str, list[np.ndarray]] = {}
    for metric in METRICS:
        per_step: list[list[float]] = [[] for _ in range(horizon_chunks)]
        for errors in rollouts:
            for h, step in enumerate(errors):
                if step[metric] is not None:
                    per_step[h].append(float(step[metric]))  # type: ignore[arg-type]
        samples[metric] = [np.array(values) for values in per_step]
    calls = sum(len(errors) for errors in rollouts)
    return RolloutErrorReport(K=K, horizon_chunks=horizon_chunks, windows=len(rollouts), calls=calls, samples=samples)


def _all_rollouts(
    model: Any,
    paths: PathLike | Sequence[PathLike],
    horizon_chunks: int,
    episodes: Sequence[int] | None,
    K: int,
    progress: bool,
) -> list[tuple[_Track, int, list[dict[str, float | None]]]]:
    """(track, start chunk, errors) of every full H-chunk window starting at a planning step."""
    out = []
    tracks = _tracks(paths, episodes)
    for track in tqdm(tracks, desc="rollout error", unit="episode", disable=not progress):
        for start_chunk in range(track.T // K - horizon_chunks + 1):
            out.append((track, start_chunk, _imagined_errors(model, track, start_chunk, horizon_chunks, K)))
    return out


def rollout_error(
    model: Any,
    paths: PathLike | Sequence[PathLike],
    horizon_chunks: int = 10,
    episodes: Sequence[int] | None = None,
    K: int = 5,
    progress: bool = False,
) -> RolloutErrorReport:
    """Open-loop prediction error of a world model against the simulator's recorded states.

    From every planning step t = 0, K, 2K, .. of every episode with t + H K ≤ T, the model's predictions are chained
    over the H executed chunks a_{t+hK}..a_{t+(h+1)K-1}, h = 0..H-1 (each prediction feeds the next), and compared
    with the recorded x_{t+(h+1)K}:

    .. math::

        e^{ee}_h = \\lVert \\hat p^{ee}_{t+hK} - p^{ee}_{t+hK} \\rVert, \\quad
        e^{obj}_h = \\max_{j\\ \\mathrm{tracked}} \\lVert \\hat p^{j}_{t+hK} - p^{j}_{t+hK} \\rVert, \\quad
        e^{q}_h = \\lVert \\hat q^{arm}_{t+hK} - q^{arm}_{t+hK} \\rVert

    Args:
        model: Anything with ``predict(state, chunk) -> State`` (the WorldModel protocol).
        paths: Rollout files.
        horizon_chunks: H, imagined chunks per rollout.
        episodes: Global episode indices to use (all when None), e.g. a trained model's ``meta["val_episodes"]``.
        K: Chunk length.
        progress: Show a tqdm progress bar over episodes.

    Returns:
        The errors per step (every rollout reaches every step: the population is the same at each h).

    Raises:
        InputError: On bad arguments, files, or a model whose predictions lack ``ee_pose`` / ``object_poses``.
    """
    _check_horizon(horizon_chunks, K)
    rollouts = _all_rollouts(model, paths, horizon_chunks, episodes, K, progress)
    return _report(K, horizon_chunks, [errors for _, _, errors in rollouts])


@dataclass
class GatedRolloutReport:
    """World-model calls and errors with and without the safety filter's gate.

    Attributes:
        ungated: Every chunk imagined (each rollout has H calls).
        gated: Only admitted chunks imagined; a rollout stops at its first rejected chunk.
        truncated_windows: Rollouts that stopped before H chunks.
    """

    ungated: RolloutErrorReport
    gated: RolloutErrorReport
    truncated_windows: int

    @property
    def calls_saved(self) -> int:
        return self.ungated.calls - self.gated.calls

    @property
    def fraction_saved(self) -> float:
        return self.calls_saved / self.ungated.calls if self.ungated.calls else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "calls_ungated": self.ungated.calls,
            "calls_gated": self.gated.calls,
            "calls_saved": self.calls_saved,
            "fraction_saved": self.fraction_saved,
            "truncated_windows": self.truncated_windows,
            "ungated": self.ungated.to_dict(),
            "gated": self.gated.to_dict(),
        }


def _admitted_flags(admitted: Mapping[int, Any] | Sequence[Any], track: _Track, K: int) -> np.ndarray:
    """The per-chunk admitted flags of one episode, validated."""
    try:
        flags = admitted[track.episode]  # type: ignore[index]
    except (KeyError, IndexError):
        raise InputError(f"admitted: no entry for episode {track.episode}") from None
    flags = np.asarray(flags)
    allowed = {track.T // K, math.ceil(track.T / K)}
    if flags.dtype != bool or flags.ndim != 1 or len(flags) not in allowed:
        raise InputError(
            f"admitted[{track.episode}]: expected a bool array with one entry per chunk ({sorted(allowed)} entries for "
            f"T = {track.T}), got dtype {flags.dtype} shape {flags.shape}"
        )
    return flags


def gated_rollout_error(
    model: Any,
    paths: PathLike | Sequence[PathLike],
    admitted: Mapping[int, Any] | Sequence[Any],
    horizon_chunks: int = 10,
    episodes: Sequence[int] | None = None,
    K: int = 5,
    progress: bool = False,
) -> GatedRolloutReport:
    """:func:`rollout_error` with and without the gate: rejected chunks are never imagined.

    Gated, an imagined rollout from planning step t runs over its leading admitted chunks and stops at the first
    rejected one: the world model is not called on it, and the states after it would follow a chunk the robot never
    executes. Without the gate every one of the H chunks is imagined. The gated errors are those of the ungated chain
    on the admitted prefix (the same calls, so the same predictions for a deterministic model).

    Args:
        model: Anything with ``predict(state, chunk) -> State``.
        paths: Rollout files.
        admitted: Per global episode index, a bool array over its chunks c = 0, 1, .. (chunk c is a_{cK}..
            a_{cK+K-1}; T // K entries, or one more for a last partial chunk): the safety filter's verdict. A
            sequence must cover every episode; a mapping, every evaluated one.
        horizon_chunks: H.
        episodes: Global episode indices to use (all when None).
        K: Chunk length.
        progress: Show a tqdm progress bar.

    Returns:
        Calls and errors with and without the gate.

    Raises:
        InputError: On bad arguments, files or ``admitted`` entries.
    """
    _check_horizon(horizon_chunks, K)
    if not isinstance(admitted, (Mapping, Sequence)) or isinstance(admitted, (str, bytes)):
        raise InputError(
            f"admitted: expected a mapping or sequence episode -> bool array, got {type(admitted).__name__}"
        )
    # Validate every flag array before spending model calls.
    flags = {track.episode: _admitted_flags(admitted, track, K) for track in _tracks(paths, episodes)}
    rollouts = _all_rollouts(model, paths, horizon_chunks, episodes, K, progress)
    gated, truncated = [], 0
    for track, start_chunk, errors in rollouts:
        window = flags[track.episode][start_chunk : start_chunk + horizon_chunks]
        imagined = int(np.argmin(window)) if not window.all() else horizon_chunks
        truncated += imagined < horizon_chunks
        gated.append(errors[:imagined])
    ungated_report = _report(K, horizon_chunks, [errors for _, _, errors in rollouts])
    return GatedRolloutReport(
        ungated=ungated_report, gated=_report(K, horizon_chunks, gated), truncated_windows=truncated
    )


# ------------------------------------------------------------------------------------------------------ command line


def _write_json(path: Path, document: Mapping[str, Any]) -> None:
    with _atomic_path(path) as tmp:
        tmp.write_text(json.dumps(document, indent=1) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """``train``: train, save and measure on the validation episodes; ``evaluate``: measure a saved model."""
    parser = argparse.ArgumentParser(
        prog="python -m safefilter.learned.dynamics.model", description=__doc__.split("\n")[0]
    )
    commands = parser.add_subparsers(dest="command", required=True)
    train = commands.add_parser("train", help="train a dynamics model and measure its rollout error")
    train.add_argument("--data", required=True, nargs="+", help="rollout files")
    train.add_argument("--out", required=True, help="output folder")
    train.add_argument("--epochs", type=int, default=40)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--hidden", type=int, default=256)
    train.add_argument("--layers", type=int, default=3)
    train.add_argument("--batch-size", type=int, default=256)
    train.add_argument("--lr", type=float, default=2e-3)
    train.add_argument("--rotation-weight", type=float, default=0.1)
    train.add_argument("--max-episodes", type=int, default=None)
    train.add_argument("--horizon", type=int, default=10)
    train.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    evaluate = commands.add_parser("evaluate", help="measure a saved model's rollout error")
    evaluate.add_argument("--model", required=True, help="folder written by train")
    evaluate.add_argument("--data", required=True, nargs="+", help="rollout files")
    evaluate.add_argument("--horizon", type=int, default=10)
    evaluate.add_argument("--all-episodes", action="store_true", help="not only the model's validation episodes")
    evaluate.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.command == "train":
        model = train_dynamics(
            args.data,
            args.out,
            epochs=args.epochs,
            seed=args.seed,
            hidden=args.hidden,
            layers=args.layers,
            batch_size=args.batch_size,
            lr=args.lr,
            rotation_weight=args.rotation_weight,
            max_episodes=args.max_episodes,
        )
        out = Path(args.out)
        print(f"trained in {model.meta['seconds']:.0f} s, best epoch {model.meta['best_epoch']}; saved to {out}")
    else:
        model = LearnedDynamics.load(args.model)
        out = Path(args.model)
    episodes = None if getattr(args, "all_episodes", False) else (model.meta.get("val_episodes") or None)
    report = rollout_error(model, args.data, args.horizon, episodes=episodes, K=model.config.K, progress=True)
    static = rollout_error(
        StaticWorldModel(model.config.K), args.data, args.horizon, episodes=episodes, K=model.config.K
    )
    print(f"learned dynamics, {report.windows} imagined rollouts of {args.horizon} chunks:")
    print(report.table())
    print("static reference (nothing moves):")
    print(static.table())
    _write_json(
        out / "rollout_error.json",
        {"episodes": "val" if episodes else "all", "learned": report.to_dict(), "static": static.to_dict()},
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
