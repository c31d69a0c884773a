"""Writing rollouts files (layout in :mod:`safefilter.data.rollouts.format`): episodes and their labels, atomically.

Every function here replaces the whole file through :func:`safefilter.io.atomic_path`: a reader sees the old file
or the new one, and a failure leaves the old one untouched.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable, Mapping
from typing import Any

import h5py
import numpy as np

from safefilter.core import DatasetError, InputError
from safefilter.data.episode import OPTIONAL_OUTCOME_FIELDS, OUTCOME_FIELDS, Episode
from safefilter.data.labels import LabelConfig
from safefilter.data.rollouts.format import (
    FORMAT,
    FORMAT_VERSION,
    PathLike,
    check_episode,
    check_labels,
    demo_name,
    env_args_json,
)
from safefilter.data.rollouts.read import candidate_shape, demo_group, episode_length, open_rollouts
from safefilter.io import atomic_path

__all__ = ["write_demo", "write_episodes", "write_header", "write_labels", "write_labels_all"]


def _create(group: h5py.Group, name: str, data: np.ndarray, compression: str | None) -> None:
    if compression is not None and data.ndim >= 3 and data.size > 0:
        group.create_dataset(name, data=data, compression=compression, chunks=True)
    else:
        group.create_dataset(name, data=data)


def _write_candidates(demo: h5py.Group, episode: Episode, compression: str | None) -> None:
    groups = episode.candidates
    cand = demo.create_group("candidates")
    cand.create_dataset("t", data=np.array([g.t for g in groups], dtype=np.int64))
    for field in ("chunks", "rewards", "collisions", "failed"):
        cand.create_dataset(field, data=np.stack([np.asarray(getattr(g, field)) for g in groups]))
    cand.create_dataset("executed", data=np.array([g.executed for g in groups], dtype=np.int64))
    end_obs = cand.create_group("end_obs")
    for key in episode.obs:
        _create(end_obs, key, np.stack([np.asarray(g.end_obs[key]) for g in groups]), compression)
    if groups[0].outcomes is not None:
        outcomes = cand.create_group("outcomes")
        for field in OUTCOME_FIELDS:
            outcomes.create_dataset(field, data=np.stack([np.asarray(getattr(g.outcomes, field)) for g in groups]))
        for field in OPTIONAL_OUTCOME_FIELDS:
            if getattr(groups[0].outcomes, field) is not None:  # check_episode: all groups or none
                outcomes.create_dataset(field, data=np.stack([np.asarray(getattr(g.outcomes, field)) for g in groups]))


def write_demo(data: h5py.Group, name: str, episode: Episode, compression: str | None = "gzip") -> int:
    """Write one validated episode (:func:`~.format.check_episode`) as the group ``data/<name>``.

    Args:
        data: The file's ``data`` group.
        name: The demo's name, ``demo_<i>``.
        episode: The episode.
        compression: h5py filter for ``obs`` / ``end_obs`` datasets of ndim >= 3 (None: uncompressed).

    Returns:
        T, its number of executed steps.
    """
    T = len(episode.actions)
    demo = data.create_group(name)
    obs = demo.create_group("obs")
    for key, value in episode.obs.items():
        _create(obs, key, np.asarray(value), compression)
    demo.create_dataset("actions", data=np.asarray(episode.actions))
    demo.create_dataset("rewards", data=np.asarray(episode.rewards))
    demo.create_dataset("dones", data=np.asarray(episode.dones))
    demo.create_dataset("collisions", data=np.asarray(episode.collisions))
    demo.attrs["num_samples"] = T
    demo.attrs["instruction"] = episode.instruction
    demo.attrs["task"] = episode.task
    demo.attrs["task_id"] = int(episode.task_id)
    demo.attrs["seed"] = int(episode.seed)
    demo.attrs["success"] = bool(episode.success)
    demo.attrs["failed"] = bool(episode.failed)
    demo.attrs["t_fail"] = int(episode.t_fail)
    demo.attrs["failure"] = episode.failure
    if episode.candidates:
        _write_candidates(demo, episode, compression)
    return T


def write_header(handle: h5py.File, env_args: str) -> h5py.Group:
    """Stamp a new file with the format, its version and ``env_args``; returns its (empty) ``data`` group.

    The caller sets ``data.attrs["total"]`` once the episodes are written.
    """
    handle.attrs["format"] = FORMAT
    handle.attrs["format_version"] = FORMAT_VERSION
    handle.attrs["env_args"] = env_args
    data = handle.create_group("data")
    data.attrs["env_args"] = env_args
    data.attrs["total"] = 0
    return data


def write_episodes(
    path: PathLike,
    episodes: Iterable[Episode],
    env_args: Mapping[str, Any] | str | None = None,
    compression: str | None = "gzip",
) -> int:
    """Write ``episodes`` as ``data/demo_0..`` of a new file at ``path``, atomically (replaces any old file).

    Args:
        path: Target file.
        episodes: The episodes, in order; each is validated before anything is written.
        env_args: Environment description, a JSON string or JSON-serialisable dict (``"{}"`` when None).
        compression: h5py filter for ``obs`` / ``end_obs`` datasets of ndim >= 3 (None: uncompressed).

    Returns:
        The number of episodes written.

    Raises:
        InputError: On a malformed episode (nothing is written).
    """
    episodes = list(episodes)
    for i, episode in enumerate(episodes):
        check_episode(episode, f"episodes[{i}]")
    env_json = env_args_json(env_args)
    with atomic_path(path) as temporary, h5py.File(temporary, "w") as handle:
        data = write_header(handle, env_json)
        total = 0
        for i, episode in enumerate(episodes):
            total += write_demo(data, demo_name(i), episode, compression)
        data.attrs["total"] = total
    return len(episodes)


def _put_labels(demo: h5py.Group, labels: dict[str, np.ndarray], config: LabelConfig) -> None:
    if "labels" in demo:
        del demo["labels"]
    group = demo.create_group("labels")
    for key, value in labels.items():
        group.create_dataset(key, data=value)
    for key, value in config.to_dict().items():
        group.attrs[key] = value


def write_labels_all(path: PathLike, labels_per_episode: Mapping[int, Mapping[str, Any]], config: LabelConfig) -> None:
    """Write / replace the ``labels`` groups of several episodes in one atomic file replacement.

    Episodes not in ``labels_per_episode`` keep their labels (if any).

    Args:
        path: An existing file in this layout or the robomimic one.
        labels_per_episode: episode index -> {name: array (M,)} with exactly the keys of :data:`~.format.LABEL_KEYS`.
        config: The LabelConfig the labels were computed with (stored as attributes).

    Raises:
        InputError: On a malformed label set (the file is left untouched).
        DatasetError: When ``path`` is missing or not HDF5.
    """
    if not isinstance(config, LabelConfig):
        raise InputError(f"config: expected a LabelConfig, got {type(config).__name__}")
    if not isinstance(labels_per_episode, Mapping):
        raise InputError(f"labels_per_episode: expected a dict index -> labels, got {type(labels_per_episode)}")
    if not h5py.is_hdf5(path):
        raise DatasetError(f"{path}: no such HDF5 rollouts file")
    with atomic_path(path) as temporary:
        shutil.copy2(path, temporary)
        with open_rollouts(temporary, "r+") as handle:
            checked = {}
            for index, labels in labels_per_episode.items():
                demo = demo_group(handle, index)
                where = f"labels_per_episode[{index}]"
                columns = check_labels(labels, episode_length(demo), config.K, candidate_shape(demo), where)
                checked[index] = (demo, columns)
            for demo, labels in checked.values():
                _put_labels(demo, labels, config)


def write_labels(path: PathLike, index: int, labels: Mapping[str, Any], config: LabelConfig) -> None:
    """Write / replace the ``labels`` group of one episode (atomically; one file copy per call)."""
    write_labels_all(path, {index: labels}, config)
