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
and the episode; a bad argument (an episode index out of range) raises :class:`~safefilter.core.InputError`. That
covers a damaged file too: whatever h5py raises while reading one (``OSError``, ``KeyError``, ``RuntimeError``, ...
from a bad signature, a heap or B-tree past the end, a filter that fails) leaves every function here as a
DatasetError naming the episode, and every episode read is validated as the writer validates it (dtypes, shapes,
finite values, labels that name chunks of the episode), so a tampered file never reaches a learner.
"""

from __future__ import annotations

import contextlib
import functools
import json
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import h5py
import numpy as np

from safefilter.core import DatasetError, InputError, check_int
from safefilter.data.episode import OPTIONAL_OUTCOME_FIELDS, OUTCOME_FIELDS, BranchOutcomes, CandidateGroup, Episode
from safefilter.data.labels import LabelConfig
from safefilter.data.rollouts.format import (
    DEMO_NAME,
    LABEL_KEYS,
    CandidateShape,
    PathLike,
    check_episode,
    check_header,
    check_labels,
    check_numeric_array,
)

__all__ = [
    "CANDIDATE_FIELDS",
    "Demo",
    "as_dataset_error",
    "candidate_arrays",
    "candidate_outcomes",
    "candidate_shape",
    "demo_group",
    "demo_groups",
    "env_args_text",
    "episode_actions",
    "episode_attr",
    "episode_count",
    "episode_labels",
    "episode_length",
    "episode_meta",
    "has_outcomes",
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
def as_dataset_error() -> Iterator[None]:
    """Re-raise an :class:`InputError` of the block as a :class:`DatasetError` (the same message).

    For validators shared with the writer: what is a bad argument there is a bad file when it was read from one.
    """
    try:
        yield
    except DatasetError:
        raise
    except InputError as error:
        raise DatasetError(str(error)) from None


#: What h5py raises on a damaged file (a bad signature, a heap or B-tree past the end, a failing filter).
_H5PY_FAULTS = (OSError, KeyError, RuntimeError, ValueError, TypeError)

_Function = TypeVar("_Function", bound=Callable[..., Any])


def _raised_by_h5py(error: BaseException) -> bool:
    """Whether ``error`` comes from inside h5py (its innermost frame), not from a bug of the caller's code."""
    frames = traceback.extract_tb(error.__traceback__)
    return bool(frames) and "h5py" in Path(frames[-1].filename).parts


def _where(source: Any) -> str:
    try:
        return location(source) if isinstance(source, h5py.Group) else str(source)
    except Exception:  # a handle too damaged even for its name: the file is still known to the caller
        return "rollouts file"


def _reads_hdf5(function: _Function) -> _Function:
    """Turn an error h5py raises inside ``function`` (first argument: a path, file or episode) into a DatasetError."""

    @functools.wraps(function)
    def reader(source: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return function(source, *args, **kwargs)
        except InputError:
            raise
        except _H5PY_FAULTS as error:
            if not _raised_by_h5py(error):
                raise
            raise DatasetError(f"{_where(source)}: damaged HDF5 data ({type(error).__name__}: {error})") from None

    return reader  # type: ignore[return-value]


def _group(parent: h5py.Group, name: str, where: str) -> h5py.Group:
    """The member ``name`` of ``parent``, which must be an HDF5 group (not a dataset)."""
    member = parent[name]
    if not isinstance(member, h5py.Group):
        raise DatasetError(f"{where}/{name}: expected an HDF5 group, got a {type(member).__name__}")
    return member


def _dataset(parent: h5py.Group, name: str, where: str) -> h5py.Dataset:
    """The member ``name`` of ``parent``, which must be an HDF5 dataset (not a group)."""
    if name not in parent:
        raise DatasetError(f"{where}: no {name!r} dataset")
    member = parent[name]
    if not isinstance(member, h5py.Dataset):
        raise DatasetError(f"{where}/{name}: expected an HDF5 dataset, got a {type(member).__name__}")
    return member


def _header(handle: h5py.File) -> None:
    """Refuse another format or an unknown ``format_version`` (robomimic / LIBERO files carry neither)."""
    with as_dataset_error():
        check_header(_plain(handle.attrs.get("format")), _plain(handle.attrs.get("format_version")), handle.filename)


def _plain(value: Any) -> Any:
    """An HDF5 attribute as a Python value: bytes decoded, numpy scalars unwrapped."""
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    return value.item() if isinstance(value, np.generic) else value


@contextlib.contextmanager
def open_rollouts(source: PathLike | h5py.File, mode: str = "r") -> Iterator[h5py.File]:
    """The rollouts file ``source`` opened (an already open file is passed through and left open).

    Args:
        source: A path or an open ``h5py.File``.
        mode: h5py's mode for a path (``"r"`` or ``"r+"``).

    Yields:
        The open file.

    Raises:
        DatasetError: when the file is missing or not HDF5, of another ``format`` or an unknown
            ``format_version``.
    """
    if isinstance(source, h5py.File):
        _reads_hdf5(_header)(source)
        yield source
        return
    path = Path(source)
    if not path.is_file():
        raise DatasetError(f"{path}: no such rollouts file")
    try:
        handle = h5py.File(path, mode)
    except _H5PY_FAULTS as error:
        raise DatasetError(f"{path}: not a readable HDF5 file ({error})") from None
    with handle:
        _reads_hdf5(_header)(handle)
        yield handle


@_reads_hdf5
def demo_groups(handle: h5py.File) -> dict[str, h5py.Group]:
    """The episodes of an open file: demo name -> its group, in numeric ``demo_<n>`` order (the episode index).

    Raises:
        DatasetError: when the file has no ``data`` group.
    """
    if "data" not in handle:
        raise DatasetError(f"{handle.filename}: no 'data' group (not a robomimic / safefilter-rollouts file)")
    data = _group(handle, "data", handle.filename)
    names = sorted((name for name in data if DEMO_NAME.match(name)), key=lambda name: int(name[5:]))
    return {name: _group(data, name, f"{handle.filename}:/data") for name in names}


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


@_reads_hdf5
def episode_attr(demo: h5py.Group, key: str, default: Any) -> Any:
    """The scalar attribute ``key`` of an episode as a Python value (bytes decoded), or ``default`` when absent."""
    return _plain(demo.attrs.get(key, default))


@_reads_hdf5
def episode_meta(demo: h5py.Group) -> dict[str, Any]:
    """``instruction``, ``task``, ``task_id`` and ``seed`` of an episode, with the robomimic / LIBERO fallbacks.

    A missing instruction or task comes from the file's ``problem_info`` (``language_instruction``,
    ``problem_name``), else "" and the file name's stem; task_id defaults to 0 and seed to -1.

    Raises:
        DatasetError: for an attribute of the wrong type (a task_id that is no int, ...).
    """
    handle = demo.file
    info = _problem_info(handle) if any(k not in demo.attrs for k in ("instruction", "task")) else {}
    meta = {
        "instruction": episode_attr(demo, "instruction", info.get("language_instruction", "")),
        "task": episode_attr(demo, "task", info.get("problem_name", Path(handle.filename).stem)),
        "task_id": episode_attr(demo, "task_id", 0),
        "seed": episode_attr(demo, "seed", -1),
    }
    for key in ("instruction", "task"):
        if not isinstance(meta[key], str):
            raise DatasetError(f"{location(demo)}: attribute {key}: expected a str, got {meta[key]!r}")
    with as_dataset_error():
        for key in ("task_id", "seed"):
            check_int(meta[key], f"{location(demo)}: attribute {key}")
    return meta


@_reads_hdf5
def episode_length(demo: h5py.Group) -> int:
    """T, the number of executed steps (rows of ``actions``).

    Raises:
        DatasetError: when the episode has no ``actions`` of shape (T, 7).
    """
    actions = _dataset(demo, "actions", location(demo))
    if actions.ndim != 2 or actions.shape[1] != 7:
        raise DatasetError(f"{location(demo)}/actions: expected shape (T, 7), got {actions.shape}")
    return int(actions.shape[0])


@_reads_hdf5
def episode_actions(demo: h5py.Group) -> np.ndarray:
    """The actions a_0..a_{T-1}, shape (T, 7), in their on-disk dtype.

    Raises:
        DatasetError: when they are missing, of another shape, not real numbers, NaN or inf.
    """
    episode_length(demo)
    with as_dataset_error():
        return check_numeric_array(demo["actions"][()], f"{location(demo)}/actions", (None, 7))


@_reads_hdf5
def obs_keys(demo: h5py.Group) -> tuple[str, ...]:
    """The observation keys of an episode.

    Raises:
        DatasetError: when the episode has no ``obs`` group.
    """
    if "obs" not in demo:
        raise DatasetError(f"{location(demo)}: no 'obs' group")
    return tuple(_group(demo, "obs", location(demo)))


@_reads_hdf5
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
    dataset = _dataset(demo["obs"], key, f"{location(demo)}/obs")
    if dataset.ndim == 0:
        raise DatasetError(f"{location(demo)}/obs/{key}: expected an array of states (T+1, ...), got a scalar")
    n = dataset.shape[0]
    if rows.size == 0:
        return np.empty((0, *dataset.shape[1:]), dtype=dataset.dtype)
    if rows.min() < 0:
        raise DatasetError(f"{location(demo)}/obs/{key}: row {rows.min()} asked, rows start at 0")
    if rows.max() < n:
        return _finite(dataset[()][rows], f"{location(demo)}/obs/{key}")
    after = rows >= n
    if "next_obs" not in demo or key not in demo["next_obs"] or rows.max() > n:
        raise DatasetError(f"{location(demo)}/obs/{key}: rows up to {rows.max()} asked, {n} stored and no next_obs")
    out = np.empty((rows.size, *dataset.shape[1:]), dtype=dataset.dtype)
    out[~after] = dataset[()][rows[~after]]
    out[after] = demo["next_obs"][key][n - 1]  # robomimic: x_T = next_obs[T-1]
    return _finite(out, f"{location(demo)}/obs/{key}")


def _finite(array: np.ndarray, where: str) -> np.ndarray:
    """``array`` when it holds real numbers (bool or int, or finite floats)."""
    with as_dataset_error():
        return check_numeric_array(array, where, (None,) * array.ndim)


def _all_obs(demo: h5py.Group, T: int) -> dict[str, np.ndarray]:
    """States x_0..x_T of every obs key, from either layout."""
    obs: dict[str, np.ndarray] = {}
    next_obs = _group(demo, "next_obs", location(demo)) if "next_obs" in demo else None
    for key in obs_keys(demo):
        dataset = _dataset(demo["obs"], key, f"{location(demo)}/obs")
        rows = dataset.shape[0] if dataset.ndim else -1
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


@_reads_hdf5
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
    where = f"{location(demo)}/candidates"
    group = _group(demo, "candidates", location(demo))
    if "end_obs" not in group:
        raise DatasetError(f"{where}: missing ['end_obs']")
    stored = _group(group, "end_obs", where)
    keys = tuple(stored) if end_obs is None else tuple(end_obs)
    missing = [f for f in fields if f not in group] + [f"end_obs/{k}" for k in keys if k not in stored]
    if missing:
        raise DatasetError(f"{where}: missing {missing}")
    return (
        {f: _dataset(group, f, where)[()] for f in fields},
        {k: _dataset(stored, k, f"{where}/end_obs")[()] for k in keys},
    )


@_reads_hdf5
def candidate_shape(demo: h5py.Group) -> CandidateShape | None:
    """The planning steps t (G,), N and K of an episode's counterfactual groups, or None when it drew none.

    Raises:
        DatasetError: when ``candidates/t`` or ``candidates/chunks`` is missing or of the wrong shape.
    """
    if "candidates" not in demo:
        return None
    where = f"{location(demo)}/candidates"
    group = _group(demo, "candidates", location(demo))
    chunks = _dataset(group, "chunks", where)
    if chunks.ndim != 4 or chunks.shape[3] != 7:
        raise DatasetError(f"{where}/chunks: expected shape (G, N, K, 7), got {chunks.shape}")
    with as_dataset_error():
        t = check_numeric_array(_dataset(group, "t", where)[()], f"{where}/t", (chunks.shape[0],))
    return CandidateShape(t=t, N=int(chunks.shape[1]), K=int(chunks.shape[2]))


@_reads_hdf5
def candidate_outcomes(demo: h5py.Group) -> dict[str, np.ndarray] | None:
    """The groups' :class:`~safefilter.data.episode.BranchOutcomes` as whole arrays (G, N, M), precheck (G, N)
    and, when recorded, precheck_features (G, N, F).

    Returns:
        field -> array, or None when the rollout did not score its candidates.

    Raises:
        DatasetError: when a field is missing or its shape does not match ``candidates/chunks``.
    """
    if "candidates" not in demo or "outcomes" not in demo["candidates"]:
        return None
    where = f"{location(demo)}/candidates/outcomes"
    group = _group(demo["candidates"], "outcomes", f"{location(demo)}/candidates")
    missing = [f for f in OUTCOME_FIELDS if f not in group]
    if missing:
        raise DatasetError(f"{where}: missing {missing}")
    shape = candidate_shape(demo)
    assert shape is not None
    G, N = len(shape.t), shape.N
    arrays = {}
    with as_dataset_error():
        failed = check_numeric_array(_dataset(group, "failed", where)[()], f"{where}/failed", (G, N, None))
        for field in OUTCOME_FIELDS:
            expected = (G, N) if field == "precheck" else (G, N, failed.shape[2])
            arrays[field] = check_numeric_array(_dataset(group, field, where)[()], f"{where}/{field}", expected)
        if "precheck_features" in group:
            arrays["precheck_features"] = check_numeric_array(
                _dataset(group, "precheck_features", where)[()], f"{where}/precheck_features", (G, N, None)
            )
    return arrays


def _candidates(demo: h5py.Group) -> list[CandidateGroup]:
    arrays, end_obs = candidate_arrays(demo)
    if not arrays:
        return []
    outcomes = candidate_outcomes(demo)
    return [
        CandidateGroup(
            t=int(arrays["t"][g]),
            chunks=arrays["chunks"][g],
            rewards=arrays["rewards"][g],
            collisions=arrays["collisions"][g],
            end_obs={key: value[g] for key, value in end_obs.items()},
            failed=arrays["failed"][g],
            executed=int(arrays["executed"][g]),
            outcomes=None
            if outcomes is None
            else BranchOutcomes(
                **{f: outcomes[f][g] for f in (*OUTCOME_FIELDS, *OPTIONAL_OUTCOME_FIELDS) if f in outcomes}
            ),
        )
        for g in range(len(arrays["t"]))
    ]


@_reads_hdf5
def read_demo(demo: h5py.Group) -> Episode:
    """The whole :class:`Episode` of one demo group (either layout, with the defaults of the format docs).

    The episode is validated as :func:`~safefilter.data.rollouts.format.check_episode` validates one to write.

    Raises:
        DatasetError: on a missing dataset, a shape that disagrees with T, a dtype that is no real number (actions
            stored as byte strings, ...), NaN or inf, or an attribute of the wrong type.
    """
    T = episode_length(demo)
    actions = demo["actions"][()]
    rewards = _dataset(demo, "rewards", location(demo))[()]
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
    episode = Episode(
        **episode_meta(demo),
        obs=_all_obs(demo, T),
        actions=actions,
        rewards=rewards,
        dones=dones,
        collisions=collisions,
        success=episode_attr(demo, "success", success_default),
        failed=episode_attr(demo, "failed", False),
        t_fail=episode_attr(demo, "t_fail", -1),
        failure=episode_attr(demo, "failure", ""),
        candidates=_candidates(demo),
    )
    with as_dataset_error():
        check_episode(episode, location(demo))
    # HDF5 gives numpy bools back for flags; the Episode holds plain ones, as a fresh rollout does.
    episode.success, episode.failed = bool(episode.success), bool(episode.failed)
    return episode


@_reads_hdf5
def episode_labels(demo: h5py.Group) -> tuple[dict[str, np.ndarray], LabelConfig] | None:
    """The ``labels`` group of an episode (every :data:`~.format.LABEL_KEYS` column) and its LabelConfig.

    The columns are validated as the writer validates them (:func:`~.format.check_labels`).

    Returns:
        ``(columns, config)``, or None when the episode is not labelled.

    Raises:
        DatasetError: when a column is missing, malformed (NaN Ã, a label that is not 0/1, ...) or names no chunk
            of the episode (a chunk_start outside [0, T-K], a candidate that was not drawn), or the LabelConfig
            attributes are malformed.
    """
    if "labels" not in demo:
        return None
    where = f"{location(demo)}/labels"
    group = _group(demo, "labels", location(demo))
    missing = [key for key in LABEL_KEYS if key not in group]
    if missing:
        raise DatasetError(f"{where}: missing {missing}")
    columns = {key: _dataset(group, key, where)[()] for key in LABEL_KEYS}
    with as_dataset_error():
        try:
            config = LabelConfig.from_dict({key: _plain(value) for key, value in group.attrs.items()})
        except InputError as error:
            raise InputError(f"{where}: attribute {error}") from None
        return check_labels(columns, episode_length(demo), config.K, candidate_shape(demo), where), config


@_reads_hdf5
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


def file_contents(path: PathLike | h5py.File) -> tuple[list[tuple[str, int]], Any]:
    """What a file holds, without its arrays: (task, seed) of every episode in order, and its parsed ``env_args``.

    Raises:
        DatasetError: for a file that is not a readable rollouts file, or ``env_args`` that is not JSON.
    """
    with open_rollouts(path) as handle:
        episodes = [(str(m["task"]), int(m["seed"])) for m in map(episode_meta, demo_groups(handle).values())]
        text = env_args_text(handle)
    try:
        return episodes, json.loads(text or "{}")
    except json.JSONDecodeError as error:
        raise DatasetError(f"{_where(path)}: env_args is not JSON ({error})") from None


def episode_count(path: PathLike | h5py.File) -> int:
    """Number of ``data/demo_<n>`` groups."""
    with open_rollouts(path) as handle:
        return len(demo_groups(handle))


def has_outcomes(path: PathLike | h5py.File) -> bool:
    """True when some episode of the file scored its candidates by their own outcomes (``--outcomes``)."""
    with open_rollouts(path) as handle:
        return any("candidates" in demo and "outcomes" in demo["candidates"] for demo in demo_groups(handle).values())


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
