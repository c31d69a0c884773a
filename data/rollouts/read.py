"""The one reader of rollouts files (layout in :mod:`safefilter.data.rollouts.format`, or plain robomimic / LIBERO).

Two levels:

- whole records: :func:`episode_count`, :func:`read_episode`, :func:`iter_episodes` (:class:`Episode`),
  :func:`read_labels` and :func:`rollout_profile`;
- the pieces, for readers that need only part of an episode (the verifier's chunk table reads the labelled rows,
  the world model the state keys without images): open a file with :func:`open_rollouts`, list its episodes with
  :func:`demo_groups`, then read one episode's :func:`episode_meta`, :func:`episode_attr`, :func:`episode_length`,
  :func:`episode_actions`, :func:`obs_keys`, :func:`obs_rows`, :func:`episode_labels` or
  :func:`candidate_arrays`. A *demo* is the episode's group in the open file; it is valid while the file is open.

A missing, unreadable, malformed or inconsistent file raises :class:`~safefilter.core.DatasetError` naming the file
and the episode; a bad argument (an episode index out of range) raises :class:`~safefilter.core.InputError`.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from safefilter.core import DatasetError, InputError, check_int
from safefilter.data.episode import CandidateGroup, Episode
from safefilter.data.labels import LabelConfig
from safefilter.data.rollouts.format import DEMO_NAME, LABEL_KEYS, PathLike

__all__ = [
    "CANDIDATE_FIELDS",
    "Demo",
    "candidate_arrays",
    "demo_group",
    "demo_groups",
    "env_args_text",
    "episode_actions",
    "episode_attr",
    "episode_count",
    "episode_labels",
    "episode_length",
    "episode_meta",
    "iter_episodes",
    "location",
    "obs_keys",
    "obs_rows",
    "open_rollouts",
    "read_demo",
    "read_episode",
    "read_labels",
    "rollout_profile",
]

#: One episode's group in an open rollouts file (what :func:`demo_groups` lists), for annotations.
Demo = h5py.Group

#: The per-group datasets of ``candidates/`` (besides ``end_obs/<key>``).
CANDIDATE_FIELDS = ("t", "chunks", "rewards", "collisions", "failed", "executed")


def location(demo: h5py.Group) -> str:
    """``<file>:<group>`` of an episode, the place an error message names."""
    return f"{demo.file.filename}:{demo.name}"


@contextlib.contextmanager
def open_rollouts(source: PathLike | h5py.File, mode: str = "r") -> Iterator[h5py.File]:
    """The rollouts file ``source`` opened (an already open file is passed through and left open).

    Args:
        source: A path or an open ``h5py.File``.
        mode: h5py's mode for a path (``"r"`` or ``"r+"``).

    Yields:
        The open file.

    Raises:
        DatasetError: when the file is missing or not HDF5.
    """
    if isinstance(source, h5py.File):
        yield source
        return
    path = Path(source)
    if not path.is_file():
        raise DatasetError(f"{path}: no such rollouts file")
    try:
        handle = h5py.File(path, mode)
    except OSError as error:
        raise DatasetError(f"{path}: not a readable HDF5 file ({error})") from None
    with handle:
        yield handle


def demo_groups(handle: h5py.File) -> dict[str, h5py.Group]:
    """The episodes of an open file: demo name -> its group, in numeric ``demo_<n>`` order (the episode index).

    Raises:
        DatasetError: when the file has no ``data`` group.
    """
    if "data" not in handle:
        raise DatasetError(f"{handle.filename}: no 'data' group (not a robomimic / safefilter-rollouts file)")
    data = handle["data"]
    names = sorted((name for name in data if DEMO_NAME.match(name)), key=lambda name: int(name[5:]))
    return {name: data[name] for name in names}


def demo_group(handle: h5py.File, index: int) -> h5py.Group:
    """The group of episode ``index`` (position in numeric order).

    Raises:
        InputError: when ``index`` is not an episode of the file.
    """
    groups = list(demo_groups(handle).values())
    index = check_int(index, "index")
    if not 0 <= index < len(groups):
        raise InputError(f"index: expected 0 <= index < {len(groups)} episodes, got {index}")
    return groups[index]


def _problem_info(handle: h5py.File) -> dict[str, Any]:
    raw = handle["data"].attrs.get("problem_info")
    if raw is None:
        return {}
    try:
        info = json.loads(raw if isinstance(raw, str) else bytes(raw).decode())
    except (ValueError, TypeError):
        return {}
    return info if isinstance(info, dict) else {}


def episode_attr(demo: h5py.Group, key: str, default: Any) -> Any:
    """The scalar attribute ``key`` of an episode as a Python value (bytes decoded), or ``default`` when absent."""
    value = demo.attrs.get(key, default)
    if isinstance(value, bytes):
        return value.decode()
    return value.item() if isinstance(value, np.generic) else value


def episode_meta(demo: h5py.Group) -> dict[str, Any]:
    """``instruction``, ``task``, ``task_id`` and ``seed`` of an episode, with the robomimic / LIBERO fallbacks.

    A missing instruction or task comes from the file's ``problem_info`` (``language_instruction``,
    ``problem_name``), else "" and the file name's stem; task_id defaults to 0 and seed to -1.
    """
    handle = demo.file
    info = _problem_info(handle) if any(k not in demo.attrs for k in ("instruction", "task")) else {}
    return {
        "instruction": str(episode_attr(demo, "instruction", info.get("language_instruction", ""))),
        "task": str(episode_attr(demo, "task", info.get("problem_name", Path(handle.filename).stem))),
        "task_id": int(episode_attr(demo, "task_id", 0)),
        "seed": int(episode_attr(demo, "seed", -1)),
    }


def episode_length(demo: h5py.Group) -> int:
    """T, the number of executed steps (rows of ``actions``).

    Raises:
        DatasetError: when the episode has no ``actions``.
    """
    if "actions" not in demo:
        raise DatasetError(f"{location(demo)}: no 'actions' dataset")
    return int(demo["actions"].shape[0])


def episode_actions(demo: h5py.Group) -> np.ndarray:
    """The actions a_0..a_{T-1}, shape (T, A), in their on-disk dtype."""
    episode_length(demo)
    return demo["actions"][()]


def obs_keys(demo: h5py.Group) -> tuple[str, ...]:
    """The observation keys of an episode.

    Raises:
        DatasetError: when the episode has no ``obs`` group.
    """
    if "obs" not in demo:
        raise DatasetError(f"{location(demo)}: no 'obs' group")
    return tuple(demo["obs"])


def obs_rows(demo: h5py.Group, key: str, rows: Sequence[int] | np.ndarray) -> np.ndarray:
    """The states x_t, t in ``rows``, of one observation key, from either layout.

    The whole dataset is read and indexed in memory: h5py's fancy indexing decompresses the chunks row by row,
    which is much slower for the compressed image datasets. In the robomimic layout (T rows of ``obs`` plus
    ``next_obs``) x_T is ``next_obs[T-1]``.

    Args:
        demo: The episode.
        key: The observation key.
        rows: Time steps in [0, T].

    Returns:
        Shape (len(rows), ...), in the on-disk dtype.

    Raises:
        DatasetError: when the key is missing or a row lies beyond the episode's states.
    """
    if key not in obs_keys(demo):
        raise DatasetError(f"{location(demo)}/obs: no key {key!r}")
    rows = np.asarray(rows, dtype=np.int64)
    dataset = demo["obs"][key]
    n = dataset.shape[0]
    if rows.size == 0:
        return np.empty((0, *dataset.shape[1:]), dtype=dataset.dtype)
    if rows.max() < n:
        return dataset[()][rows]
    after = rows >= n
    if "next_obs" not in demo or key not in demo["next_obs"] or rows.max() > n:
        raise DatasetError(f"{location(demo)}/obs/{key}: rows up to {rows.max()} asked, {n} stored and no next_obs")
    out = np.empty((rows.size, *dataset.shape[1:]), dtype=dataset.dtype)
    out[~after] = dataset[()][rows[~after]]
    out[after] = demo["next_obs"][key][n - 1]  # robomimic: x_T = next_obs[T-1]
    return out


def _all_obs(demo: h5py.Group, T: int) -> dict[str, np.ndarray]:
    """States x_0..x_T of every obs key, from either layout."""
    obs: dict[str, np.ndarray] = {}
    next_obs = demo["next_obs"] if "next_obs" in demo else None
    for key in obs_keys(demo):
        dataset = demo["obs"][key]
        rows = dataset.shape[0]
        if rows == T + 1:
            obs[key] = dataset[()]
        elif rows == T and next_obs is not None and key in next_obs and next_obs[key].shape[0] == T and T > 0:
            obs[key] = np.concatenate([dataset[()], next_obs[key][T - 1 : T]], axis=0)
        else:
            raise DatasetError(
                f"{location(demo)}/obs/{key}: expected T+1 = {T + 1} rows, or T = {T} rows with next_obs/{key}, "
                f"got {rows}"
            )
    return obs


def candidate_arrays(
    demo: h5py.Group, fields: Sequence[str] = CANDIDATE_FIELDS, end_obs: Sequence[str] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The counterfactual groups of an episode, as whole arrays with a leading group axis G.

    Args:
        demo: The episode.
        fields: Which of :data:`CANDIDATE_FIELDS` to read.
        end_obs: Which ``end_obs`` keys to read (None: all; ``()``: none, e.g. to skip the images).

    Returns:
        ``(arrays, end_obs)``: field -> array (G, ...) and key -> x_{t+K} of each branch (G, N, ...); both empty
        when the episode drew no groups.

    Raises:
        DatasetError: when a requested dataset is missing.
    """
    if "candidates" not in demo:
        return {}, {}
    group = demo["candidates"]
    keys = tuple(group["end_obs"]) if end_obs is None else tuple(end_obs)
    missing = [f for f in fields if f not in group] + [f"end_obs/{k}" for k in keys if k not in group["end_obs"]]
    if missing:
        raise DatasetError(f"{location(demo)}/candidates: missing {missing}")
    return {f: group[f][()] for f in fields}, {k: group["end_obs"][k][()] for k in keys}


def _candidates(demo: h5py.Group) -> list[CandidateGroup]:
    arrays, end_obs = candidate_arrays(demo)
    if not arrays:
        return []
    return [
        CandidateGroup(
            t=int(arrays["t"][g]),
            chunks=arrays["chunks"][g],
            rewards=arrays["rewards"][g],
            collisions=arrays["collisions"][g],
            end_obs={key: value[g] for key, value in end_obs.items()},
            failed=arrays["failed"][g],
            executed=int(arrays["executed"][g]),
        )
        for g in range(len(arrays["t"]))
    ]


def read_demo(demo: h5py.Group) -> Episode:
    """The whole :class:`Episode` of one demo group (either layout, with the defaults of the format docs).

    Raises:
        DatasetError: on a missing dataset or a shape that disagrees with T.
    """
    T = episode_length(demo)
    actions = demo["actions"][()]
    if "rewards" not in demo:
        raise DatasetError(f"{location(demo)}: no 'rewards' dataset")
    rewards = demo["rewards"][()]
    if rewards.shape != (T,):
        raise DatasetError(f"{location(demo)}/rewards: expected shape (T,) = ({T},), got {rewards.shape}")
    if "dones" in demo:
        dones = demo["dones"][()]
    else:
        dones = np.zeros(T, dtype=np.uint8)
        dones[-1:] = 1
    collisions = demo["collisions"][()] if "collisions" in demo else np.zeros(T + 1, dtype=np.uint8)
    if collisions.shape != (T + 1,):
        raise DatasetError(f"{location(demo)}/collisions: expected shape (T+1,) = ({T + 1},), got {collisions.shape}")
    success_default = bool(dones[-1]) if T > 0 else False
    return Episode(
        **episode_meta(demo),
        obs=_all_obs(demo, T),
        actions=actions,
        rewards=rewards,
        dones=dones,
        collisions=collisions,
        success=bool(episode_attr(demo, "success", success_default)),
        failed=bool(episode_attr(demo, "failed", False)),
        t_fail=int(episode_attr(demo, "t_fail", -1)),
        failure=str(episode_attr(demo, "failure", "")),
        candidates=_candidates(demo),
    )


def episode_labels(demo: h5py.Group) -> tuple[dict[str, np.ndarray], LabelConfig] | None:
    """The ``labels`` group of an episode (every :data:`~.format.LABEL_KEYS` column) and its LabelConfig.

    Returns:
        ``(columns, config)``, or None when the episode is not labelled.

    Raises:
        DatasetError: when a column is missing.
    """
    if "labels" not in demo:
        return None
    group = demo["labels"]
    missing = [key for key in LABEL_KEYS if key not in group]
    if missing:
        raise DatasetError(f"{location(demo)}/labels: missing {missing}")
    return {key: group[key][()] for key in LABEL_KEYS}, LabelConfig.from_dict(dict(group.attrs))


def env_args_text(handle: h5py.File) -> str:
    """The file's ``env_args`` JSON text (root attribute, or robomimic's on ``data``; ``"{}"`` when absent)."""
    raw = handle.attrs.get("env_args", handle["data"].attrs.get("env_args", "{}") if "data" in handle else "{}")
    return raw.decode() if isinstance(raw, bytes) else str(raw)


def rollout_profile(path: PathLike | h5py.File) -> str | None:
    """The base-policy profile a file's rollouts were made with (:data:`~safefilter.data.policy.PROFILES`).

    Read from ``env_args``: ``rollout.profile``; ``"fast"`` (:data:`~safefilter.data.policy.LEGACY_PROFILE`) for
    ``safefilter rollout`` files that predate profiles; None for files that ``safefilter rollout`` did not make
    (robomimic, LIBERO) or that merge several profiles.
    """
    from safefilter.data.policy import LEGACY_PROFILE

    with open_rollouts(path) as handle:
        text = env_args_text(handle)
    try:
        env_args = json.loads(text or "{}")
    except json.JSONDecodeError:
        return None
    parts = env_args.get("merged", [env_args]) if isinstance(env_args, dict) else []
    rollouts = [part.get("rollout") if isinstance(part, dict) else None for part in parts]
    if not rollouts or not all(isinstance(r, dict) for r in rollouts):
        return None
    profiles = {str(r.get("profile", LEGACY_PROFILE)) for r in rollouts}
    return profiles.pop() if len(profiles) == 1 else None


def episode_count(path: PathLike | h5py.File) -> int:
    """Number of ``data/demo_<n>`` groups."""
    with open_rollouts(path) as handle:
        return len(demo_groups(handle))


def read_episode(path_or_h5file: PathLike | h5py.File, index: int) -> Episode:
    """Read episode ``index`` (see "Episode index") from a file in this layout or the plain robomimic one."""
    with open_rollouts(path_or_h5file) as handle:
        return read_demo(demo_group(handle, index))


def iter_episodes(path: PathLike | h5py.File) -> Iterator[Episode]:
    """Yield the episodes of a file one at a time, in index order (the file stays open while iterating)."""
    with open_rollouts(path) as handle:
        for demo in demo_groups(handle).values():
            yield read_demo(demo)


def read_labels(path_or_h5file: PathLike | h5py.File, index: int) -> tuple[dict[str, np.ndarray], LabelConfig] | None:
    """The ``labels`` group of episode ``index`` and its LabelConfig, or None when it has none."""
    with open_rollouts(path_or_h5file) as handle:
        return episode_labels(demo_group(handle, index))
