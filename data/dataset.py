"""Rollout files: one documented HDF5 layout (robomimic / LIBERO style), its reader, writer and labeller.

Layout (``format="safefilter-rollouts"``, ``format_version=1``)
------------------------------------------------------------------

::

    /                                   attrs: format="safefilter-rollouts", format_version=1,
                                               env_args=<JSON string, "{}" when none>
    /data                               attrs: total=<sum of T over episodes>, env_args=<same JSON> (robomimic)
    /data/demo_{i}                      i = 0, 1, 2, ...; attrs: num_samples=T, instruction, task, task_id, seed,
                                        success, failed, t_fail (-1 when none), failure ("" when none)
        obs/<key>                       (T+1, ...) states x_0..x_T, one dataset per key of Episode.obs
        actions                         (T, 7)     a_0..a_{T-1}
        rewards                         (T,)       r_0..r_{T-1}
        dones                           (T,)
        collisions                      (T+1,)     d_0..d_T
        candidates/                     only when the rollout drew counterfactual groups (G groups of N branches)
            t                           (G,)            planning step of each group
            chunks                      (G, N, K, 7)    candidate chunks
            rewards                     (G, N, K)
            collisions                  (G, N, K+1)     d_t..d_{t+K} of each branch
            failed                      (G, N)
            executed                    (G,)            candidate the episode went on with
            end_obs/<key>               (G, N, ...)     x_{t+K} of each branch
        labels/                         written by :func:`label_file` / :func:`write_labels_all` (M rows)
                                        attrs: the LabelConfig fields (K, gamma, W, kappa, lambda_fail, eps, tau_A,
                                               tau_temp)
            chunk_start                 (M,) int64      t of the labelled chunk
            advantage                   (M,) float64    Ā (safety-aware advantage, before standardization)
            advantage_tilde             (M,) float64    Ã (standardized per task over the whole file)
            binary                      (M,) int8       1[Ã >= τ_A] (1 = pass)
            soft                        (M,) float64    σ((Ã − τ_A) / τ_temp)
            collision                   (M,) int8       whether any of d_{t+1}..d_{t+K} is 1
            candidate_index             (M,) int64      -1: executed chunk a_t..a_{t+K-1} of the main trajectory;
                                                        n >= 0: candidate n of the group at t

Datasets keep the dtype of the Episode arrays (images are typically uint8; ``obs`` / ``end_obs`` datasets of
ndim >= 3 are gzip-compressed by default). All groups of one episode must share N and K.

Difference from robomimic: robomimic stores T rows in ``obs`` (x_0..x_{T-1}) plus T rows in ``next_obs``
(x_1..x_T). This layout stores the T+1 states x_0..x_T in ``obs`` and no ``next_obs``. The reader also accepts the
plain robomimic / LIBERO layout written by other tools: ``obs/<key>`` and ``next_obs/<key>`` with T rows each are
joined into T+1 states (obs + the last next_obs row); a missing ``collisions`` dataset reads as zeros; missing
attributes default to: instruction from ``data.attrs["problem_info"]["language_instruction"]`` (LIBERO) or "",
task from ``problem_info["problem_name"]`` or the file name's stem, task_id 0, seed -1, success ``dones[-1]``,
failed False, t_fail -1, failure "". Labels are added to such files in place of ours, beside ``obs``.

Episode index
-------------

``index`` in :func:`read_episode`, :func:`write_labels` etc. is the position of the demo in the numeric order of
the ``demo_<n>`` names (equal to ``n`` for files written here; robomimic files that start at ``demo_1`` still
have index 0 for their first demo).

Atomicity
---------

Every function that writes replaces the whole file atomically: it writes (or, for labels, copies the file and
modifies the copy) in a temporary file ``.<name>.<random>.tmp`` in the same folder, fsyncs it and
``os.replace``-s it over the target. A failure at any point leaves the previous file untouched and removes the
temporary file. Labels are therefore best written for a whole file at once with :func:`write_labels_all`
(:func:`write_labels` for one episode costs one file copy).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from safefilter.core import InputError
from safefilter.data.episode import CandidateGroup, Episode
from safefilter.data.labels import (
    LabelConfig,
    _penalty,
    binary_and_soft_labels,
    candidate_advantage,
    chunk_advantage,
    failure_penalty,
    safety_aware_advantage,
    standardize_by_task,
    task_statistics,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "LABEL_KEYS",
    "ChunkSampleReader",
    "episode_count",
    "iter_episodes",
    "label_file",
    "merge_shards",
    "read_episode",
    "read_labels",
    "write_episodes",
    "write_labels",
    "write_labels_all",
]

FORMAT = "safefilter-rollouts"
FORMAT_VERSION = 1

#: Datasets of a ``labels`` group and their on-disk dtypes.
LABEL_KEYS: dict[str, type] = {
    "chunk_start": np.int64,
    "advantage": np.float64,
    "advantage_tilde": np.float64,
    "binary": np.int8,
    "soft": np.float64,
    "collision": np.int8,
    "candidate_index": np.int64,
}

#: Sample field -> observation keys tried in order by :class:`ChunkSampleReader`.
DEFAULT_SAMPLE_KEYS: dict[str, tuple[str, ...]] = {
    "image": ("agentview_rgb", "agentview_image"),
    "state": ("joint_pos", "joint_states", "robot0_joint_pos"),
}

#: The paper's hyper-parameters (the default of :func:`label_file`).
DEFAULT_CONFIG = LabelConfig()

PathLike = str | os.PathLike
_DEMO = re.compile(r"^demo_(\d+)$")


# ------------------------------------------------------------------------------------------------------ atomicity


def _fsync_path(path: PathLike, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        if directory:  # some platforms cannot open folders; the data itself is already synced
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not directory:
            raise
    finally:
        os.close(fd)


@contextlib.contextmanager
def _atomic_h5(path: PathLike, copy_from: PathLike | None = None) -> Iterator[h5py.File]:
    """Yield an HDF5 file open on a temporary path beside ``path``; on success fsync it and replace ``path``.

    With ``copy_from`` the temporary file starts as a copy of that file (opened ``r+``), else empty.
    """
    target = Path(path)
    folder = target.parent
    tmp = folder / f".{target.name}.{uuid.uuid4().hex}.tmp"
    try:
        if copy_from is not None:
            shutil.copy2(copy_from, tmp)
            handle = h5py.File(tmp, "r+")
        else:
            handle = h5py.File(tmp, "w-")
        with handle:
            yield handle
        _fsync_path(tmp)
        os.replace(tmp, target)
        _fsync_path(folder, directory=True)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------------------------------- validation


def _numeric(value: Any, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """A real numeric (or bool) array of ``shape`` (None: any size), finite when floating; dtype kept."""
    expected = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    if value is None or isinstance(value, (str, bytes)):
        raise InputError(f"{name}: expected a numeric array of shape {expected}, got {type(value).__name__}")
    array = np.asarray(value)
    if array.dtype.kind not in "biuf":
        raise InputError(f"{name}: expected a real numeric or bool dtype, got {array.dtype}")
    if array.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, array.shape)):
        raise InputError(f"{name}: expected shape {expected}, got {array.shape}")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise InputError(f"{name}: expected finite values, got NaN or inf")
    return array


def _int(value: Any, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name}: expected an int, got {type(value).__name__}")
    return int(value)


def _bool(value: Any, name: str) -> bool:
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
        return bool(value)
    raise InputError(f"{name}: expected a bool, got {value!r}")


def _str(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise InputError(f"{name}: expected a str, got {type(value).__name__}")
    return value


def _env_args_json(env_args: Any) -> str:
    if env_args is None:
        return "{}"
    if isinstance(env_args, str):
        try:
            json.loads(env_args)
        except json.JSONDecodeError as error:
            raise InputError(f"env_args: expected a JSON string or a JSON-serialisable dict: {error}") from None
        return env_args
    try:
        return json.dumps(env_args, sort_keys=True)
    except (TypeError, ValueError) as error:
        raise InputError(f"env_args: expected a JSON string or a JSON-serialisable dict: {error}") from None


def _check_episode(episode: Episode, where: str) -> int:
    """Validate one Episode for writing; returns T."""
    if not isinstance(episode, Episode):
        raise InputError(f"{where}: expected an Episode, got {type(episode).__name__}")
    actions = _numeric(episode.actions, f"{where}.actions", (None, 7))
    T = actions.shape[0]
    _numeric(episode.rewards, f"{where}.rewards", (T,))
    _numeric(episode.dones, f"{where}.dones", (T,))
    _numeric(episode.collisions, f"{where}.collisions", (T + 1,))
    if not isinstance(episode.obs, Mapping) or not episode.obs:
        raise InputError(f"{where}.obs: expected a non-empty dict key -> array (T+1, ...)")
    for key, value in episode.obs.items():
        if not isinstance(key, str) or not key or "/" in key:
            raise InputError(f"{where}.obs: keys must be non-empty str without '/', got {key!r}")
        array = np.asarray(value)
        _numeric(array, f"{where}.obs[{key!r}]", (T + 1,) + (None,) * (array.ndim - 1) if array.ndim else (T + 1,))
    _str(episode.task, f"{where}.task")
    _int(episode.task_id, f"{where}.task_id")
    _str(episode.instruction, f"{where}.instruction")
    _int(episode.seed, f"{where}.seed")
    _bool(episode.success, f"{where}.success")
    failed = _bool(episode.failed, f"{where}.failed")
    t_fail = _int(episode.t_fail, f"{where}.t_fail")
    if failed and not 0 <= t_fail <= T:
        raise InputError(f"{where}.t_fail: expected 0 <= t_fail <= T = {T} for a failed episode, got {t_fail}")
    _str(episode.failure, f"{where}.failure")
    shape: tuple[int, int] | None = None
    for g, group in enumerate(episode.candidates):
        name = f"{where}.candidates[{g}]"
        if not isinstance(group, CandidateGroup):
            raise InputError(f"{name}: expected a CandidateGroup, got {type(group).__name__}")
        t = _int(group.t, f"{name}.t")
        if not 0 <= t <= T:
            raise InputError(f"{name}.t: expected 0 <= t <= T = {T}, got {t}")
        chunks = _numeric(group.chunks, f"{name}.chunks", (None, None, 7))
        N, K = chunks.shape[:2]
        if N < 1 or K < 1:
            raise InputError(f"{name}.chunks: expected shape (N, K, 7) with N, K >= 1, got {chunks.shape}")
        if shape is not None and (N, K) != shape:
            raise InputError(f"{name}.chunks: every group of an episode needs the same (N, K) = {shape}, got {(N, K)}")
        shape = (N, K)
        _numeric(group.rewards, f"{name}.rewards", (N, K))
        _numeric(group.collisions, f"{name}.collisions", (N, K + 1))
        _numeric(group.failed, f"{name}.failed", (N,))
        executed = _int(group.executed, f"{name}.executed")
        if not 0 <= executed < N:
            raise InputError(f"{name}.executed: expected 0 <= executed < N = {N}, got {executed}")
        if not isinstance(group.end_obs, Mapping) or set(group.end_obs) != set(episode.obs):
            got = sorted(group.end_obs) if isinstance(group.end_obs, Mapping) else type(group.end_obs).__name__
            raise InputError(f"{name}.end_obs: expected the episode's obs keys {sorted(episode.obs)}, got {got}")
        for key, value in group.end_obs.items():
            tail = np.asarray(episode.obs[key]).shape[1:]
            _numeric(value, f"{name}.end_obs[{key!r}]", (N, *tail))
    return T


# ---------------------------------------------------------------------------------------------------------- write


def _create(group: h5py.Group, name: str, data: np.ndarray, compression: str | None) -> None:
    if compression is not None and data.ndim >= 3 and data.size > 0:
        group.create_dataset(name, data=data, compression=compression, chunks=True)
    else:
        group.create_dataset(name, data=data)


def _write_episode(data: h5py.Group, name: str, episode: Episode, compression: str | None = "gzip") -> int:
    """Write one (validated) episode as ``data/<name>``; returns T."""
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
        groups = episode.candidates
        cand = demo.create_group("candidates")
        cand.create_dataset("t", data=np.array([g.t for g in groups], dtype=np.int64))
        for field in ("chunks", "rewards", "collisions", "failed"):
            cand.create_dataset(field, data=np.stack([np.asarray(getattr(g, field)) for g in groups]))
        cand.create_dataset("executed", data=np.array([g.executed for g in groups], dtype=np.int64))
        end_obs = cand.create_group("end_obs")
        for key in episode.obs:
            _create(end_obs, key, np.stack([np.asarray(g.end_obs[key]) for g in groups]), compression)
    return T


def _write_header(handle: h5py.File, env_args_json: str) -> h5py.Group:
    handle.attrs["format"] = FORMAT
    handle.attrs["format_version"] = FORMAT_VERSION
    handle.attrs["env_args"] = env_args_json
    data = handle.create_group("data")
    data.attrs["env_args"] = env_args_json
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
        _check_episode(episode, f"episodes[{i}]")
    env_json = _env_args_json(env_args)
    with _atomic_h5(path) as handle:
        data = _write_header(handle, env_json)
        total = 0
        for i, episode in enumerate(episodes):
            total += _write_episode(data, f"demo_{i}", episode, compression)
        data.attrs["total"] = total
    return len(episodes)


# ----------------------------------------------------------------------------------------------------------- read


def _demo_names(handle: h5py.File) -> list[str]:
    if "data" not in handle:
        raise InputError(f"{handle.filename}: no 'data' group (not a robomimic / safefilter-rollouts file)")
    names = [name for name in handle["data"] if _DEMO.match(name)]
    return sorted(names, key=lambda name: int(name[5:]))


@contextlib.contextmanager
def _opened(source: PathLike | h5py.File, mode: str = "r") -> Iterator[h5py.File]:
    if isinstance(source, h5py.File):
        yield source
        return
    with h5py.File(source, mode) as handle:
        yield handle


def _demo(handle: h5py.File, index: int) -> h5py.Group:
    names = _demo_names(handle)
    index = _int(index, "index")
    if not 0 <= index < len(names):
        raise InputError(f"index: expected 0 <= index < {len(names)} episodes, got {index}")
    return handle["data"][names[index]]


def _problem_info(handle: h5py.File) -> dict[str, Any]:
    raw = handle["data"].attrs.get("problem_info")
    if raw is None:
        return {}
    try:
        info = json.loads(raw if isinstance(raw, str) else bytes(raw).decode())
    except (ValueError, TypeError):
        return {}
    return info if isinstance(info, dict) else {}


def _attr(demo: h5py.Group, key: str, default: Any) -> Any:
    value = demo.attrs.get(key, default)
    if isinstance(value, bytes):
        return value.decode()
    return value.item() if isinstance(value, np.generic) else value


def _meta(handle: h5py.File, demo: h5py.Group) -> dict[str, Any]:
    """Episode attributes, with the robomimic / LIBERO fallbacks of the module docstring."""
    info = _problem_info(handle) if any(k not in demo.attrs for k in ("instruction", "task")) else {}
    return {
        "instruction": str(_attr(demo, "instruction", info.get("language_instruction", ""))),
        "task": str(_attr(demo, "task", info.get("problem_name", Path(handle.filename).stem))),
        "task_id": int(_attr(demo, "task_id", 0)),
        "seed": int(_attr(demo, "seed", -1)),
    }


def _length(demo: h5py.Group) -> int:
    if "actions" not in demo:
        raise InputError(f"{demo.name}: no 'actions' dataset")
    return int(demo["actions"].shape[0])


def _obs(demo: h5py.Group, T: int) -> dict[str, np.ndarray]:
    """States x_0..x_T of every obs key, from either layout."""
    if "obs" not in demo:
        raise InputError(f"{demo.name}: no 'obs' group")
    obs: dict[str, np.ndarray] = {}
    next_obs = demo["next_obs"] if "next_obs" in demo else None
    for key, dataset in demo["obs"].items():
        rows = dataset.shape[0]
        if rows == T + 1:
            obs[key] = dataset[()]
        elif rows == T and next_obs is not None and key in next_obs and next_obs[key].shape[0] == T and T > 0:
            obs[key] = np.concatenate([dataset[()], next_obs[key][T - 1 : T]], axis=0)
        else:
            raise InputError(
                f"{demo.name}/obs/{key}: expected T+1 = {T + 1} rows, or T = {T} rows with next_obs/{key}, got {rows}"
            )
    return obs


def _obs_rows(demo: h5py.Group, key: str, rows: np.ndarray) -> np.ndarray:
    """Rows ``rows`` (sorted, unique) of states x of one obs key, from either layout."""
    dataset = demo["obs"][key]
    n = dataset.shape[0]
    if rows.size == 0:
        return np.empty((0, *dataset.shape[1:]), dtype=dataset.dtype)
    if rows[-1] < n:
        return dataset[rows.tolist()]
    inside = rows[rows < n]
    head = dataset[inside.tolist()] if inside.size else np.empty((0, *dataset.shape[1:]), dtype=dataset.dtype)
    tail = demo["next_obs"][key][(rows[rows >= n] - 1).tolist()]  # robomimic: x_T = next_obs[T-1]
    return np.concatenate([head, tail], axis=0)


def _candidates(demo: h5py.Group) -> list[CandidateGroup]:
    if "candidates" not in demo:
        return []
    cand = demo["candidates"]
    ts = cand["t"][()]
    arrays = {field: cand[field][()] for field in ("chunks", "rewards", "collisions", "failed")}
    executed = cand["executed"][()]
    end_obs = {key: dataset[()] for key, dataset in cand["end_obs"].items()}
    return [
        CandidateGroup(
            t=int(ts[g]),
            chunks=arrays["chunks"][g],
            rewards=arrays["rewards"][g],
            collisions=arrays["collisions"][g],
            end_obs={key: value[g] for key, value in end_obs.items()},
            failed=arrays["failed"][g],
            executed=int(executed[g]),
        )
        for g in range(len(ts))
    ]


def _read_demo(handle: h5py.File, demo: h5py.Group) -> Episode:
    T = _length(demo)
    actions = demo["actions"][()]
    if "rewards" not in demo:
        raise InputError(f"{demo.name}: no 'rewards' dataset")
    rewards = demo["rewards"][()]
    if rewards.shape != (T,):
        raise InputError(f"{demo.name}/rewards: expected shape (T,) = ({T},), got {rewards.shape}")
    if "dones" in demo:
        dones = demo["dones"][()]
    else:
        dones = np.zeros(T, dtype=np.uint8)
        dones[-1:] = 1
    collisions = demo["collisions"][()] if "collisions" in demo else np.zeros(T + 1, dtype=np.uint8)
    if collisions.shape != (T + 1,):
        raise InputError(f"{demo.name}/collisions: expected shape (T+1,) = ({T + 1},), got {collisions.shape}")
    success_default = bool(dones[-1]) if T > 0 else False
    return Episode(
        **_meta(handle, demo),
        obs=_obs(demo, T),
        actions=actions,
        rewards=rewards,
        dones=dones,
        collisions=collisions,
        success=bool(_attr(demo, "success", success_default)),
        failed=bool(_attr(demo, "failed", False)),
        t_fail=int(_attr(demo, "t_fail", -1)),
        failure=str(_attr(demo, "failure", "")),
        candidates=_candidates(demo),
    )


def _env_args_text(handle: h5py.File) -> str:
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

    with _opened(path) as handle:
        text = _env_args_text(handle)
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
    with _opened(path) as handle:
        return len(_demo_names(handle))


def read_episode(path_or_h5file: PathLike | h5py.File, index: int) -> Episode:
    """Read episode ``index`` (see "Episode index") from a file in this layout or the plain robomimic one."""
    with _opened(path_or_h5file) as handle:
        return _read_demo(handle, _demo(handle, index))


def iter_episodes(path: PathLike | h5py.File) -> Iterator[Episode]:
    """Yield the episodes of a file one at a time, in index order (the file stays open while iterating)."""
    with _opened(path) as handle:
        for name in _demo_names(handle):
            yield _read_demo(handle, handle["data"][name])


def read_labels(path_or_h5file: PathLike | h5py.File, index: int) -> tuple[dict[str, np.ndarray], LabelConfig] | None:
    """The ``labels`` group of episode ``index`` and its LabelConfig, or None when it has none."""
    with _opened(path_or_h5file) as handle:
        demo = _demo(handle, index)
        if "labels" not in demo:
            return None
        group = demo["labels"]
        return {key: group[key][()] for key in LABEL_KEYS}, LabelConfig.from_dict(dict(group.attrs))


# --------------------------------------------------------------------------------------------------------- labels


def _check_labels(labels: Mapping[str, Any], demo: h5py.Group, K: int, where: str) -> dict[str, np.ndarray]:
    if not isinstance(labels, Mapping):
        raise InputError(f"{where}: expected a dict name -> array, got {type(labels).__name__}")
    missing, unknown = set(LABEL_KEYS) - set(labels), set(labels) - set(LABEL_KEYS)
    if missing or unknown:
        raise InputError(
            f"{where}: expected exactly the keys {list(LABEL_KEYS)}; missing {sorted(missing)}, "
            f"unknown {sorted(unknown)}"
        )
    M = np.shape(labels["chunk_start"])[0] if np.ndim(labels["chunk_start"]) == 1 else -1
    if M < 0:
        raise InputError(f"{where}['chunk_start']: expected shape (M,), got {np.shape(labels['chunk_start'])}")
    out: dict[str, np.ndarray] = {}
    for key, dtype in LABEL_KEYS.items():
        array = _numeric(labels[key], f"{where}[{key!r}]", (M,))
        if np.issubdtype(dtype, np.integer) and array.size and array.dtype.kind == "f":
            if not np.all(array == np.round(array)):
                raise InputError(f"{where}[{key!r}]: expected integer values")
        out[key] = array.astype(dtype)
    for key in ("binary", "collision"):
        if not np.all((out[key] == 0) | (out[key] == 1)):
            raise InputError(f"{where}[{key!r}]: expected 0/1 values")
    if not np.all((out["soft"] >= 0) & (out["soft"] <= 1)):
        raise InputError(f"{where}['soft']: expected values in [0, 1]")
    T = _length(demo)
    starts, cands = out["chunk_start"], out["candidate_index"]
    main = cands == -1
    if np.any(cands < -1):
        raise InputError(f"{where}['candidate_index']: expected -1 or a candidate index >= 0")
    if np.any(main & ((starts < 0) | (starts > T - K))):
        raise InputError(f"{where}['chunk_start']: main-trajectory chunks need 0 <= t <= T-K = {T - K}")
    if np.any(~main):
        if "candidates" not in demo:
            raise InputError(f"{where}['candidate_index']: rows >= 0 but the episode has no candidate groups")
        group_t = demo["candidates"]["t"][()]
        N, K_group = demo["candidates"]["chunks"].shape[1:3]
        if K_group != K:
            raise InputError(f"{where}: config K = {K} but the candidate groups have K = {K_group}")
        if np.any(~np.isin(starts[~main], group_t)) or np.any(cands[~main] >= N):
            raise InputError(
                f"{where}: candidate rows need chunk_start in the groups' t {group_t.tolist()} and "
                f"candidate_index < N = {N}"
            )
    return out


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
        labels_per_episode: episode index -> {name: array (M,)} with exactly the keys of :data:`LABEL_KEYS`.
        config: The LabelConfig the labels were computed with (stored as attributes).

    Raises:
        InputError: On a malformed label set (the file is left untouched).
    """
    if not isinstance(config, LabelConfig):
        raise InputError(f"config: expected a LabelConfig, got {type(config).__name__}")
    if not isinstance(labels_per_episode, Mapping):
        raise InputError(f"labels_per_episode: expected a dict index -> labels, got {type(labels_per_episode)}")
    with _atomic_h5(path, copy_from=path) as handle:
        checked = {}
        for index, labels in labels_per_episode.items():
            demo = _demo(handle, index)
            checked[index] = (demo, _check_labels(labels, demo, config.K, f"labels_per_episode[{index}]"))
        for demo, labels in checked.values():
            _put_labels(demo, labels, config)


def write_labels(path: PathLike, index: int, labels: Mapping[str, Any], config: LabelConfig) -> None:
    """Write / replace the ``labels`` group of one episode (atomically; one file copy per call)."""
    write_labels_all(path, {index: labels}, config)


# ---------------------------------------------------------------------------------------------------------- merge


def merge_shards(
    shard_paths: Sequence[PathLike], out_path: PathLike, keep_labels: bool = False, compression: str | None = "gzip"
) -> int:
    """Concatenate the episodes of several files into one file in this layout, renumbering ``demo_i``, atomically.

    Episodes are read one at a time (either layout) and rewritten in this layout. Labels are dropped by default:
    Ã is standardized per task over one file, so the merged file should be relabelled with :func:`label_file`;
    ``keep_labels=True`` copies each episode's ``labels`` group unchanged. ``env_args`` is kept when all shards
    agree, else stored as ``{"merged": [<each shard's env_args>]}``.

    Returns:
        The number of episodes written.
    """
    paths = [Path(p) for p in shard_paths]
    if not paths:
        raise InputError("shard_paths: expected at least one file")
    env: list[str] = []
    for p in paths:
        with h5py.File(p, "r") as handle:
            env.append(_env_args_text(handle))
    env_json = env[0] if len(set(env)) == 1 else json.dumps({"merged": [json.loads(e or "{}") for e in env]})
    count = total = 0
    with _atomic_h5(out_path) as out:
        data = _write_header(out, env_json)
        for p in paths:
            with h5py.File(p, "r") as handle:
                for name in _demo_names(handle):
                    demo = handle["data"][name]
                    episode = _read_demo(handle, demo)
                    _check_episode(episode, f"{p}:{name}")
                    new = f"demo_{count}"
                    total += _write_episode(data, new, episode, compression)
                    if keep_labels and "labels" in demo:
                        handle.copy(demo["labels"], data[new], name="labels")
                    count += 1
        data.attrs["total"] = total
    return count


# ------------------------------------------------------------------------------------------------------- labeller

Critic = Callable[[dict[str, np.ndarray]], Any]


def _values(critic: Critic, obs: Mapping[str, np.ndarray], rows: int, batch_size: int, name: str) -> np.ndarray:
    """Critic values of ``rows`` states, in batches; validated to shape (rows,)."""
    parts = []
    for start in range(0, rows, batch_size):
        batch = {key: np.asarray(value[start : start + batch_size]) for key, value in obs.items()}
        n = min(batch_size, rows - start)
        out = np.asarray(critic(batch))
        if out.ndim == 2 and out.shape[1] == 1:
            out = out[:, 0]
        if out.shape != (n,) or out.dtype.kind not in "biuf":
            raise InputError(f"critic: expected {n} values (shape ({n},)) for {name}, got {out.dtype} {out.shape}")
        parts.append(out.astype(np.float64))
    values = np.concatenate(parts) if parts else np.zeros(0)
    if not np.all(np.isfinite(values)):
        raise InputError(f"critic: returned NaN or inf for {name}")
    return values


def _with_task(obs: Mapping[str, np.ndarray], rows: int, task_id: int) -> dict[str, np.ndarray]:
    """The batch a critic sees: the observation keys plus ``task_id`` (B,), which a critic may use or ignore."""
    return {**obs, "task_id": np.full(rows, task_id, dtype=np.int64)}


def _episode_rows(
    episode: Episode, critic: Critic, config: LabelConfig, batch_size: int, name: str, stride: int
) -> dict[str, np.ndarray]:
    """Ā and the bookkeeping columns of one episode (chunk starts every ``stride`` steps, then the groups)."""
    K, T = config.K, episode.length
    collisions = np.asarray(episode.collisions).astype(np.float64)
    values = _values(critic, _with_task(episode.obs, T + 1, episode.task_id), T + 1, batch_size, f"{name} x_0..x_T")
    starts, advantage, collision, cand = [], [], [], []
    if T >= K:
        a = chunk_advantage(episode.rewards, values, collisions, K, config.gamma)[::stride]
        f = failure_penalty(T, K, bool(episode.failed), int(episode.t_fail), config.W, config.kappa)[::stride]
        t = np.arange(0, T - K + 1, stride)
        starts.append(t)
        advantage.append(safety_aware_advantage(a, f, config.lambda_fail))
        collision.append(np.array([collisions[s + 1 : s + K + 1].any() for s in t], dtype=np.int8))
        cand.append(np.full(t.shape, -1, dtype=np.int64))
    for g, group in enumerate(episode.candidates):
        chunks = np.asarray(group.chunks)
        N, K_group = chunks.shape[:2]
        if K_group != K:
            raise InputError(f"{name}.candidates[{g}]: chunks have K = {K_group}, config.K = {K}")
        t = int(group.t)
        v_end = _values(
            critic, _with_task(group.end_obs, N, episode.task_id), N, batch_size, f"{name}.candidates[{g}] end states"
        )
        d = np.asarray(group.collisions).astype(np.float64)
        a = candidate_advantage(group.rewards, values[t], v_end, d, config.gamma)
        # Executed branch: the episode's own F at t. Other branches: F = 1 (= exp(0), a failure right at the end
        # of the chunk) when their own branch failed within its K steps, else 0.
        f = np.asarray(group.failed).astype(bool).astype(np.float64)
        f[int(group.executed)] = _penalty(
            np.array([t + K]), bool(episode.failed), int(episode.t_fail), config.W, config.kappa
        )[0]
        starts.append(np.full(N, t, dtype=np.int64))
        advantage.append(safety_aware_advantage(a, f, config.lambda_fail))
        collision.append(d[:, 1:].any(axis=1).astype(np.int8))
        cand.append(np.arange(N, dtype=np.int64))

    def cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype)

    return {
        "chunk_start": cat(starts, np.int64),
        "advantage": cat(advantage, np.float64),
        "collision": cat(collision, np.int8),
        "candidate_index": cat(cand, np.int64),
    }


def label_file(
    path: PathLike,
    critic: Critic,
    config: LabelConfig = DEFAULT_CONFIG,
    task_count: int | None = None,
    batch_size: int = 256,
    stride: int | None = None,
) -> dict[str, Any]:
    """Label every episode of a file (this layout or robomimic's) and write the labels atomically.

    Per episode: critic values V(x_0)..V(x_T); chunk advantage A_t^K (:func:`chunk_advantage`) and failure
    penalty F_{t,K} (:func:`failure_penalty`) at the planning steps t = 0, K, 2K, ... <= T−K (every K-th entry);
    Ā = A − λ_fail F. For every counterfactual group at t: :func:`candidate_advantage` of its N branches, with
    F = the episode's F_{t,K} for the executed branch, and for the others F = 1 (exp(0), as if the failure came at
    the chunk's last step) when their own branch failed within K steps, else 0. Rows of the executed branch
    therefore duplicate the main-trajectory row at t up to the critic's value of x_{t+K}. Then, over the whole
    file: Ã = :func:`standardize_by_task` of all rows grouped by task id, and :func:`binary_and_soft_labels`.
    Every episode gets a ``labels`` group (empty when T < K and no groups), replacing old labels.

    Args:
        path: The HDF5 file.
        critic: ``critic(obs_batch) -> values``: obs_batch has the episode's obs keys with a leading batch axis,
            the result one value per row (shape (B,) or (B, 1)).
        config: Label hyper-parameters.
        task_count: When given, every task id must lie in [0, task_count) and the summary lists all of them
            (tasks without rows with zero counts).
        batch_size: Maximum rows per critic call.
        stride: Label a main-trajectory chunk every ``stride`` steps: K (the default) labels the planning steps,
            1 every executed window of K actions (the paper's A_t^K exists for every t).

    Returns:
        Summary: ``episodes``, ``rows``, ``main_rows``, ``candidate_rows``, ``negatives``, ``negative_share``,
        ``collision_share`` and ``per_task``: task id -> {``task``, ``rows``, ``negatives``, ``negative_share``,
        ``mu``, ``sigma``} (μ, σ of Ā used by the standardization).
    """
    if not isinstance(config, LabelConfig):
        raise InputError(f"config: expected a LabelConfig, got {type(config).__name__}")
    if not callable(critic):
        raise InputError(f"critic: expected a callable obs_batch -> values, got {type(critic).__name__}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise InputError(f"batch_size: expected an int >= 1, got {batch_size!r}")
    if task_count is not None and (isinstance(task_count, bool) or not isinstance(task_count, int) or task_count < 1):
        raise InputError(f"task_count: expected an int >= 1 or None, got {task_count!r}")
    stride = config.K if stride is None else stride
    if isinstance(stride, bool) or not isinstance(stride, int) or not 1 <= stride <= config.K:
        raise InputError(f"stride: expected an int in [1, K = {config.K}], got {stride!r}")
    per_episode: list[dict[str, np.ndarray]] = []
    task_ids: list[int] = []
    task_names: dict[int, str] = {}
    with h5py.File(path, "r") as handle:
        for index, name in enumerate(_demo_names(handle)):
            episode = _read_demo(handle, handle["data"][name])
            where = f"episode {index} ({name})"
            if task_count is not None and not 0 <= episode.task_id < task_count:
                raise InputError(f"{where}: task_id {episode.task_id} outside [0, task_count = {task_count})")
            per_episode.append(_episode_rows(episode, critic, config, batch_size, where, stride))
            task_ids.append(int(episode.task_id))
            task_names.setdefault(int(episode.task_id), episode.task)

    sizes = [len(rows["advantage"]) for rows in per_episode]
    advantage = np.concatenate([rows["advantage"] for rows in per_episode]) if per_episode else np.zeros(0)
    ids = np.repeat(np.array(task_ids, dtype=np.int64), sizes)
    a_tilde = standardize_by_task(advantage, ids, config.eps) if advantage.size else np.zeros(0)
    binary, soft = binary_and_soft_labels(a_tilde, config.tau_A, config.tau_temp)
    stats = task_statistics(advantage, ids) if advantage.size else {}

    labels: dict[int, dict[str, np.ndarray]] = {}
    offset = 0
    for index, (rows, size) in enumerate(zip(per_episode, sizes)):
        part = slice(offset, offset + size)
        labels[index] = {**rows, "advantage_tilde": a_tilde[part], "binary": binary[part], "soft": soft[part]}
        offset += size
    write_labels_all(path, labels, config)

    collision = np.concatenate([rows["collision"] for rows in per_episode]) if per_episode else np.zeros(0)
    main = np.concatenate([rows["candidate_index"] for rows in per_episode]) == -1 if per_episode else np.zeros(0)
    tasks = sorted(set(task_ids) | (set(range(task_count)) if task_count is not None else set()))
    per_task: dict[int, dict[str, Any]] = {}
    for task in tasks:
        rows = ids == task
        negatives = int(np.sum(binary[rows] == 0))
        mu, sigma, _ = stats.get(task, (float("nan"), float("nan"), 0))
        per_task[task] = {
            "task": task_names.get(task, ""),
            "rows": int(rows.sum()),
            "negatives": negatives,
            "negative_share": negatives / int(rows.sum()) if rows.any() else 0.0,
            "mu": mu,
            "sigma": sigma,
        }
    total = int(advantage.size)
    negatives = int(np.sum(binary == 0))
    return {
        "path": str(path),
        "episodes": len(per_episode),
        "rows": total,
        "main_rows": int(np.sum(main)),
        "candidate_rows": total - int(np.sum(main)),
        "negatives": negatives,
        "negative_share": negatives / total if total else 0.0,
        "collision_share": float(np.mean(collision)) if total else 0.0,
        "per_task": per_task,
    }


# --------------------------------------------------------------------------------------------------------- reader


class ChunkSampleReader:
    """Streaming, torch-free iterable over the labelled chunks of one or more files.

    Yields one dict per labelled chunk (row of a ``labels`` group)::

        instruction (str), task_id (int), image (the image key's x_t; absent when with_images=False),
        state (the state key's x_t), chunk (K, 7) (the executed actions a_t..a_{t+K-1}, or candidate n's chunk),
        advantage_tilde (float), binary (int), soft (float), episode (int), t (int), candidate_index (int),
        index (int, the sample's position in the unshuffled order; see :meth:`group_index`)

    Arrays keep their on-disk dtype. ``episode`` numbers every demo of ``paths`` in order (file 0's demos first,
    unlabelled ones included). Files are read one episode at a time: only the rows x_t of the labelled chunks are
    read from ``obs``. At construction the reader opens each file once to read the (small) ``labels`` columns
    ``chunk_start`` and ``candidate_index``.

    Shuffling: with ``shuffle_buffer > 1`` the episode order is permuted and samples pass through a buffer of
    that many entries (each step yields a random entry of the buffer and refills it). The order is a function of
    ``seed`` and of :meth:`set_epoch` (``numpy.random.default_rng([seed, epoch])``); with ``seed=None`` it is
    random. ``shuffle_buffer <= 1`` streams in file / episode / row order.

    Args:
        paths: One file or a sequence of files.
        keys: Sample field -> obs key or tuple of obs keys tried in order, for ``"image"`` and ``"state"``;
            defaults :data:`DEFAULT_SAMPLE_KEYS` (``agentview_rgb``; ``joint_pos`` / ``joint_states``).
        with_images: Read and yield ``image``.
        shuffle_buffer: Shuffle buffer size (0 or 1: no shuffling).
        seed: Seed of the shuffling.
    """

    def __init__(
        self,
        paths: PathLike | Sequence[PathLike],
        keys: Mapping[str, str | Sequence[str]] | None = None,
        with_images: bool = True,
        shuffle_buffer: int = 0,
        seed: int | None = None,
    ) -> None:
        self.paths = [Path(paths)] if isinstance(paths, (str, os.PathLike)) else [Path(p) for p in paths]
        if not self.paths:
            raise InputError("paths: expected at least one file")
        merged: dict[str, tuple[str, ...]] = dict(DEFAULT_SAMPLE_KEYS)
        for field, names in (keys or {}).items():
            if field not in DEFAULT_SAMPLE_KEYS:
                raise InputError(f"keys: unknown sample field {field!r}, expected one of {list(DEFAULT_SAMPLE_KEYS)}")
            merged[field] = (names,) if isinstance(names, str) else tuple(names)
        self.keys = merged
        self.with_images = bool(with_images)
        if isinstance(shuffle_buffer, bool) or not isinstance(shuffle_buffer, int) or shuffle_buffer < 0:
            raise InputError(f"shuffle_buffer: expected an int >= 0, got {shuffle_buffer!r}")
        self.shuffle_buffer = shuffle_buffer
        self.seed = seed
        self.epoch = 0
        # (file index, demo name, episode id, first sample index, chunk_start, candidate_index) per labelled demo
        self._episodes: list[tuple[int, str, int, int, np.ndarray, np.ndarray]] = []
        episode_id = offset = 0
        for file_index, path in enumerate(self.paths):
            with h5py.File(path, "r") as handle:
                for name in _demo_names(handle):
                    demo = handle["data"][name]
                    if "labels" in demo and demo["labels"]["chunk_start"].shape[0] > 0:
                        starts = demo["labels"]["chunk_start"][()].astype(np.int64)
                        cands = demo["labels"]["candidate_index"][()].astype(np.int64)
                        self._episodes.append((file_index, name, episode_id, offset, starts, cands))
                        offset += len(starts)
                    episode_id += 1
        self._length = offset

    def __len__(self) -> int:
        """Number of labelled chunks in all files."""
        return self._length

    def set_epoch(self, epoch: int) -> None:
        """Change the shuffling order (deterministically for a given seed)."""
        self.epoch = int(epoch)

    def group_index(self) -> dict[tuple[int, int], list[int]]:
        """(episode, t) -> the sample indices (``sample["index"]``) that share that context x_t.

        The main-trajectory chunk at t and the candidates of the group drawn at t share a context.
        """
        groups: dict[tuple[int, int], list[int]] = {}
        for _, _, episode_id, offset, starts, _ in self._episodes:
            for j, t in enumerate(starts.tolist()):
                groups.setdefault((episode_id, t), []).append(offset + j)
        return groups

    def _rng(self) -> np.random.Generator:
        return np.random.default_rng(None if self.seed is None else [int(self.seed), self.epoch])

    @staticmethod
    def _resolve(demo: h5py.Group, names: tuple[str, ...], field: str) -> str:
        for name in names:
            if name in demo["obs"]:
                return name
        raise InputError(f"{demo.name}/obs: none of the {field} keys {list(names)} (pass keys={{{field!r}: ...}})")

    def _episode_samples(
        self, handle: h5py.File, entry: tuple[int, str, int, int, np.ndarray, np.ndarray]
    ) -> Iterator[dict[str, Any]]:
        _, name, episode_id, offset, _, _ = entry
        demo = handle["data"][name]
        meta = _meta(handle, demo)
        group = demo["labels"]
        labels = {key: group[key][()] for key in LABEL_KEYS}
        K = int(group.attrs["K"])
        starts, cands = labels["chunk_start"].astype(np.int64), labels["candidate_index"].astype(np.int64)
        rows = np.unique(starts)
        position = {int(t): i for i, t in enumerate(rows)}
        state = _obs_rows(demo, self._resolve(demo, self.keys["state"], "state"), rows)
        image = _obs_rows(demo, self._resolve(demo, self.keys["image"], "image"), rows) if self.with_images else None
        actions = demo["actions"][()]
        cand_chunks = cand_t = None
        if np.any(cands >= 0):
            cand_chunks = demo["candidates"]["chunks"][()]
            cand_t = {int(t): g for g, t in enumerate(demo["candidates"]["t"][()])}
        for j in range(len(starts)):
            t, n = int(starts[j]), int(cands[j])
            chunk = actions[t : t + K] if n < 0 else cand_chunks[cand_t[t], n]
            sample: dict[str, Any] = {
                "instruction": meta["instruction"],
                "task_id": meta["task_id"],
                "state": state[position[t]],
                "chunk": chunk,
                "advantage_tilde": float(labels["advantage_tilde"][j]),
                "binary": int(labels["binary"][j]),
                "soft": float(labels["soft"][j]),
                "episode": episode_id,
                "t": t,
                "candidate_index": n,
                "index": offset + j,
            }
            if image is not None:
                sample["image"] = image[position[t]]
            yield sample

    def _stream(self, order: list[int]) -> Iterator[dict[str, Any]]:
        handles: dict[int, h5py.File] = {}
        try:
            for k in order:
                entry = self._episodes[k]
                if entry[0] not in handles:
                    handles[entry[0]] = h5py.File(self.paths[entry[0]], "r")
                yield from self._episode_samples(handles[entry[0]], entry)
        finally:
            for handle in handles.values():
                handle.close()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        order = list(range(len(self._episodes)))
        if self.shuffle_buffer <= 1:
            yield from self._stream(order)
            return
        rng = self._rng()
        rng.shuffle(order)
        buffer: list[dict[str, Any]] = []
        for sample in self._stream(order):
            if len(buffer) < self.shuffle_buffer:
                buffer.append(sample)
                continue
            j = int(rng.integers(len(buffer)))
            buffer[j], sample = sample, buffer[j]
            yield sample
        rng.shuffle(buffer)
        yield from buffer
