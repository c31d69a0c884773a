"""Rollouts as a LeRobotDataset v3.0, and a v3.0 dataset back as rollouts: the same episodes for both libraries.

A frame is one control step t of an episode: the observation at x_t and the action a_t, as LeRobot stores them.

- ``observation.state``: ``joint_pos`` [rad, m]; ``observation.environment_state``: ``ee_pose``, ``object_poses``
  and ``goal`` side by side (ACT needs an environment state or an image; the feature's ``names`` say which column
  is which); ``observation.joint_vel`` [rad/s]; ``safefilter.collision``: the d flag of x_t (outside
  ``observation.``: lerobot-train makes every ``observation.*`` column a normalised input, and a bool one fails);
  ``observation.images.agentview``: the camera image (PNG), unless ``images=False``;
- ``action``: the 7-D EEDelta action (unit-free, ±1 is the action space's scale);
- ``next.reward``, ``next.done``, and the five index columns LeRobot requires.

The episodes table (``meta/episodes/...``) has LeRobot's columns and ``safefilter/...`` columns with what frames
cannot hold: the episode's outcome (success, failure, its step and kind), its seed, task name and id, and the
final state x_T (``safefilter/final/<key>``), so that :func:`read_lerobot` returns the episodes that were written.
Counterfactual candidates are not exported: a LeRobotDataset holds the executed trajectory only. Values are stored
in LeRobot's float32, so a round trip is exact to float32. The folder is written beside its target and renamed
into place once complete: never half-written.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.core import DatasetError, InputError, check_int
from safefilter.data.episode import Episode

CODEBASE_VERSION = "v3.0"
IMAGE_KEY = "agentview_rgb"
IMAGE_FEATURE = "observation.images.agentview"
#: The observation keys that make up ``observation.environment_state``, in order.
ENVIRONMENT_KEYS = ("ee_pose", "object_poses", "goal")
#: Observation key -> its own feature.
OWN_FEATURES = {"joint_pos": "observation.state", "joint_vel": "observation.joint_vel"}
ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
INDEX_FEATURES = ("frame_index", "episode_index", "index", "task_index")


def _arrow() -> tuple[Any, Any]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as error:  # the lerobot extra
        raise InputError('pyarrow: not installed; pip install -e ".[lerobot]"') from error
    return pa, pq


def _vector(spec_names: list[str] | None, width: int, dtype: str = "float32") -> dict[str, Any]:
    return {"dtype": dtype, "shape": [width], "names": spec_names}


def _frames(episode: Episode, where: str, images: bool) -> dict[str, np.ndarray]:
    """The frame columns of one episode: x_0..x_{T-1} with a_0..a_{T-1}, one row each."""
    needed = [*OWN_FEATURES, *ENVIRONMENT_KEYS, *([IMAGE_KEY] if images else [])]
    missing = [key for key in needed if key not in episode.obs]
    if missing:
        raise InputError(f"{where}.obs: missing {', '.join(missing)} (images=False exports without the camera)")
    T = len(episode.actions)
    flat = {key: np.asarray(episode.obs[key])[:T].reshape(T, -1) for key in (*OWN_FEATURES, *ENVIRONMENT_KEYS)}
    columns = {feature: flat[key] for key, feature in OWN_FEATURES.items()}
    columns["observation.environment_state"] = np.concatenate([flat[key] for key in ENVIRONMENT_KEYS], axis=1)
    columns["safefilter.collision"] = np.asarray(episode.collisions[:T], dtype=bool)
    columns["action"] = np.asarray(episode.actions)
    columns["next.reward"] = np.asarray(episode.rewards, dtype=np.float32)
    columns["next.done"] = np.asarray(episode.dones, dtype=bool)
    if images:
        columns[IMAGE_FEATURE] = np.asarray(episode.obs[IMAGE_KEY])[:T]
    return columns


def _features(episode: Episode, images: bool) -> dict[str, Any]:
    """``info.json``'s features, from the first episode's shapes."""
    widths = {key: int(np.prod(np.shape(episode.obs[key])[1:])) for key in (*OWN_FEATURES, *ENVIRONMENT_KEYS)}
    env_names = [f"{key}.{i}" for key in ENVIRONMENT_KEYS for i in range(widths[key])]
    features = {
        "observation.state": _vector([f"joint_pos.{i}" for i in range(widths["joint_pos"])], widths["joint_pos"]),
        "observation.environment_state": _vector(env_names, len(env_names)),
        "observation.joint_vel": _vector(None, widths["joint_vel"]),
        "safefilter.collision": _vector(None, 1, "bool"),
        "action": _vector(list(ACTION_NAMES), 7),
        "next.reward": _vector(None, 1),
        "next.done": _vector(None, 1, "bool"),
    }
    if images:
        shape = list(np.shape(episode.obs[IMAGE_KEY])[1:])
        features[IMAGE_FEATURE] = {"dtype": "image", "shape": shape, "names": ["height", "width", "channels"]}
    features["timestamp"] = _vector(None, 1)
    features.update({name: _vector(None, 1, "int64") for name in INDEX_FEATURES})
    return features


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def _arrow_column(pa: Any, spec: dict[str, Any], values: np.ndarray) -> Any:
    if spec["dtype"] == "image":
        struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        return pa.array([{"bytes": _png(frame), "path": None} for frame in values], type=struct)
    if spec["shape"] == [1]:
        return pa.array(np.asarray(values).reshape(-1).astype(spec["dtype"]))
    rows = np.ascontiguousarray(np.asarray(values, dtype=np.float32).reshape(len(values), -1))
    return pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), rows.shape[1])


def _stats(columns: dict[str, np.ndarray], features: dict[str, Any]) -> dict[str, Any]:
    """``meta/stats.json``: LeRobot's min, max, mean, std, count and quantiles of every feature (images in [0, 1],
    per channel, shape (3, 1, 1))."""
    stats: dict[str, Any] = {}
    for name, spec in features.items():
        values = np.asarray(columns[name], dtype=np.float64)
        if spec["dtype"] == "image":
            values = values.reshape(-1, values.shape[-1]) / 255.0
        else:
            values = values.reshape(len(values), -1)
        entry = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0)}
        entry.update({key: np.quantile(values, q, axis=0) for key, q in QUANTILES.items()})
        shape = (-1, 1, 1) if spec["dtype"] == "image" else (-1,)
        stats[name] = {key: value.reshape(shape).tolist() for key, value in entry.items()}
        stats[name]["count"] = [len(columns[name])]
    return stats


def _tasks_table(pa: Any, tasks: list[str]) -> Any:
    """``meta/tasks.parquet`` as pandas writes it: indexed by the task string, one ``task_index`` column."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _episodes_table(pa: Any, episodes: list[Episode], starts: list[int]) -> Any:
    """One row per episode: LeRobot's columns, then the ``safefilter/...`` outcome and final-state columns."""
    lengths = [len(episode.actions) for episode in episodes]
    zeros = [0] * len(episodes)
    columns: dict[str, Any] = {
        "episode_index": pa.array(range(len(episodes)), pa.int64()),
        "tasks": pa.array([[episode.instruction] for episode in episodes], pa.list_(pa.string())),
        "length": pa.array(lengths, pa.int64()),
        "dataset_from_index": pa.array(starts, pa.int64()),
        "dataset_to_index": pa.array([s + n for s, n in zip(starts, lengths)], pa.int64()),
        "data/chunk_index": pa.array(zeros, pa.int64()),
        "data/file_index": pa.array(zeros, pa.int64()),
        "meta/episodes/chunk_index": pa.array(zeros, pa.int64()),
        "meta/episodes/file_index": pa.array(zeros, pa.int64()),
        "safefilter/task": pa.array([episode.task for episode in episodes], pa.string()),
        "safefilter/task_id": pa.array([int(episode.task_id) for episode in episodes], pa.int64()),
        "safefilter/seed": pa.array([int(episode.seed) for episode in episodes], pa.int64()),
        "safefilter/success": pa.array([bool(episode.success) for episode in episodes], pa.bool_()),
        "safefilter/failed": pa.array([bool(episode.failed) for episode in episodes], pa.bool_()),
        "safefilter/t_fail": pa.array([int(episode.t_fail) for episode in episodes], pa.int64()),
        "safefilter/failure": pa.array([episode.failure for episode in episodes], pa.string()),
        "safefilter/final/collision": pa.array([bool(episode.collisions[-1]) for episode in episodes], pa.bool_()),
    }
    for key in (*OWN_FEATURES, *ENVIRONMENT_KEYS):
        finals = [np.asarray(episode.obs[key][-1], dtype=np.float32).reshape(-1).tolist() for episode in episodes]
        columns[f"safefilter/final/{key}"] = pa.array(finals, pa.list_(pa.float32()))
    return pa.table(columns)


def export_lerobot(
    episodes: Iterable[Episode],
    root: str | Path,
    fps: int = 20,
    robot_type: str = "panda",
    images: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write ``episodes`` as a LeRobotDataset v3.0 in the folder ``root``.

    Args:
        episodes: The episodes (all with the same observation shapes).
        root: The dataset folder; it must not exist unless ``overwrite``.
        fps: Control rate [Hz] (20 for both suites: dt = 0.05 s).
        robot_type: ``info.json``'s robot type.
        images: Export the camera image as ``observation.images.agentview`` (PNG in the frame table).
        overwrite: Replace an existing folder (only once the new one is complete).

    Returns:
        The dataset folder.

    Raises:
        InputError: for no episodes, an episode without a needed observation or of other shapes, an existing
            ``root`` without ``overwrite``.
    """
    pa, pq = _arrow()
    episodes = list(episodes)
    fps = check_int(fps, "fps", 1)
    root = Path(root)
    if not episodes:
        raise InputError("episodes: none to export")
    if root.exists() and not overwrite:
        raise InputError(f"root: {root} exists (overwrite=True replaces it)")
    features = _features(episodes[0], images)
    parts = [_frames(episode, f"episodes[{i}]", images) for i, episode in enumerate(episodes)]
    for i, part in enumerate(parts):
        for name, values in part.items():
            if np.shape(values)[1:] != np.shape(parts[0][name])[1:]:
                raise InputError(
                    f"episodes[{i}].{name}: shape {np.shape(values)[1:]}, episode 0 has {np.shape(parts[0][name])[1:]}"
                )
    tasks = list(dict.fromkeys(episode.instruction for episode in episodes))
    lengths = [len(episode.actions) for episode in episodes]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int).tolist()
    columns = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}
    frame_index = np.concatenate([np.arange(n) for n in lengths])
    columns["timestamp"] = (frame_index / fps).astype(np.float32)
    columns["frame_index"] = frame_index
    columns["episode_index"] = np.repeat(np.arange(len(episodes)), lengths)
    columns["index"] = np.arange(sum(lengths))
    columns["task_index"] = np.repeat([tasks.index(episode.instruction) for episode in episodes], lengths)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(episodes),
        "total_frames": int(sum(lengths)),
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": features,
    }
    temporary = root.with_name(f".{root.name}.{uuid.uuid4().hex}.tmp")
    try:
        for folder in ("data/chunk-000", "meta/episodes/chunk-000"):
            (temporary / folder).mkdir(parents=True)
        frames = pa.table({name: _arrow_column(pa, spec, columns[name]) for name, spec in features.items()})
        pq.write_table(frames, temporary / DATA_FILE)
        pq.write_table(_episodes_table(pa, episodes, starts), temporary / EPISODES_FILE)
        pq.write_table(_tasks_table(pa, tasks), temporary / "meta/tasks.parquet")
        (temporary / "meta/info.json").write_text(json.dumps(info, indent=2))
        (temporary / "meta/stats.json").write_text(json.dumps(_stats(columns, features), indent=2))
        _replace_folder(temporary, root)
    finally:
        shutil.rmtree(temporary, ignore_errors=True)
    return root


def _replace_folder(new: Path, target: Path) -> None:
    """Rename ``new`` to ``target``; an old ``target`` is moved aside first and removed after."""
    old = target.with_name(f".{target.name}.{uuid.uuid4().hex}.old")
    if target.exists():
        os.replace(target, old)
    os.replace(new, target)
    shutil.rmtree(old, ignore_errors=True)


def _read_tables(pq: Any, pa: Any, root: Path, pattern: str, what: str) -> Any:
    files = sorted(root.glob(pattern))
    if not files:
        raise DatasetError(f"{root}: {what}: no {pattern} files")
    try:
        return pa.concat_tables([pq.read_table(file) for file in files])
    except (OSError, pa.ArrowInvalid) as error:
        raise DatasetError(f"{root}: {what}: {error}") from error


def _info(root: Path) -> dict[str, Any]:
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: not a LeRobotDataset's info.json ({error})") from error
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise DatasetError(f"{path}: codebase_version: expected v3.x, got {version or 'none'}")
    if not isinstance(info.get("features"), dict):
        raise DatasetError(f"{path}: features: expected a dict")
    return info


def _column(pa: Any, table: Any, name: str, root: Path) -> np.ndarray:
    """A frame column as an array: (rows,) for scalars, (rows, n) for vectors; NaN or inf refused."""
    if name not in table.column_names:
        raise DatasetError(f"{root}: data: column {name!r} missing")
    column = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        flat = np.asarray(column.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
        if len(column) and flat.size % len(column):
            raise DatasetError(f"{root}: data: column {name!r} holds rows of different lengths")
        values = flat.reshape(len(column), -1)
    else:
        values = np.asarray(column.to_numpy(zero_copy_only=False))
    if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
        raise DatasetError(f"{root}: data: column {name!r} holds NaN or inf")
    return values


def _split_environment(info: dict[str, Any], values: np.ndarray) -> dict[str, np.ndarray]:
    """``observation.environment_state`` back into its observation keys, by the feature's names (``key.i``)."""
    names = info["features"].get("observation.environment_state", {}).get("names") or []
    keys = [str(name).rsplit(".", 1)[0] for name in names]
    if len(keys) != values.shape[1] or not keys:
        return {"environment_state": values}
    out: dict[str, np.ndarray] = {}
    for key in dict.fromkeys(keys):
        out[key] = values[:, [i for i, k in enumerate(keys) if k == key]]
    return out


def _decode(frames: Any) -> np.ndarray:
    from PIL import Image

    return np.stack([np.asarray(Image.open(io.BytesIO(frame["bytes"])).convert("RGB")) for frame in frames])


def _episode_bounds(episode_index: np.ndarray, frame_index: np.ndarray, root: Path) -> list[tuple[int, int]]:
    """The [start, end) rows of each episode; episodes 0..E-1 in order, frames 0..n-1 within each."""
    if len(episode_index) == 0:
        raise DatasetError(f"{root}: data: no frames")
    changes = np.flatnonzero(np.diff(episode_index)) + 1
    starts = np.concatenate([[0], changes]).astype(int)
    ends = np.concatenate([changes, [len(episode_index)]]).astype(int)
    if not np.array_equal(episode_index[starts], np.arange(len(starts))):
        raise DatasetError(f"{root}: data: episode_index: expected episodes 0, 1, ... in order")
    for start, end in zip(starts, ends):
        if not np.array_equal(frame_index[start:end], np.arange(end - start)):
            episode = episode_index[start]
            raise DatasetError(f"{root}: data: frame_index of episode {episode}: expected 0..{end - start - 1}")
    return list(zip(starts.tolist(), ends.tolist()))


def _task_names(pa: Any, pq: Any, root: Path) -> list[str]:
    path = root / "meta" / "tasks.parquet"
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as error:
        raise DatasetError(f"{path}: {error}") from error
    name = "task" if "task" in table.column_names else "__index_level_0__"
    if name not in table.column_names or "task_index" not in table.column_names:
        raise DatasetError(f"{path}: expected the columns task and task_index")
    order = np.argsort(table.column("task_index").to_numpy())
    return [str(table.column(name)[int(i)]) for i in order]


def _episode_meta(pa: Any, pq: Any, root: Path) -> dict[int, dict[str, Any]]:
    """``safefilter/...`` columns of the episodes table, by episode index ({} for a dataset from elsewhere)."""
    if not (root / "meta" / "episodes").is_dir():
        return {}
    table = _read_tables(pq, pa, root, "meta/episodes/*/*.parquet", "meta/episodes").to_pylist()
    return {int(row["episode_index"]): row for row in table if "safefilter/success" in row}


def read_lerobot(root: str | Path) -> list[Episode]:
    """The episodes of a LeRobotDataset v3.0 (:func:`export_lerobot`'s layout, or any v3.0 dataset with
    ``observation.state`` and a 7-D ``action``).

    A dataset written elsewhere has no ``safefilter/...`` episode columns: its final state repeats the last frame's,
    its episodes count as neither succeeded nor failed, its task id is the task index, and its observation holds
    ``joint_pos`` (``observation.state``) and whichever of this layout's other features it has.

    Raises:
        DatasetError: for a missing or malformed ``info.json``, frame table or task table; frames out of order;
            missing columns; NaN or inf.
    """
    pa, pq = _arrow()
    root = Path(root)
    info = _info(root)
    data = _read_tables(pq, pa, root, "data/*/*.parquet", "data")
    if info.get("total_frames", data.num_rows) != data.num_rows:
        raise DatasetError(f"{root}: info.json: total_frames {info['total_frames']}, the data has {data.num_rows}")
    if not np.array_equal(_column(pa, data, "index", root), np.arange(data.num_rows)):
        raise DatasetError(f"{root}: data: index: expected 0..{data.num_rows - 1} in row order")
    bounds = _episode_bounds(_column(pa, data, "episode_index", root), _column(pa, data, "frame_index", root), root)
    actions = _column(pa, data, "action", root)
    if actions.ndim != 2 or actions.shape[1] != 7:
        raise DatasetError(f"{root}: data: action: expected 7-D actions, got shape {actions.shape[1:]}")
    frames = {"joint_pos": _column(pa, data, "observation.state", root)}
    names = set(data.column_names)
    if "observation.joint_vel" in names:
        frames["joint_vel"] = _column(pa, data, "observation.joint_vel", root)
    if "observation.environment_state" in names:
        frames.update(_split_environment(info, _column(pa, data, "observation.environment_state", root)))
    if IMAGE_FEATURE in names:
        frames[IMAGE_KEY] = _decode(data.column(IMAGE_FEATURE).to_pylist())
    optional = {
        name: _column(pa, data, name, root)
        for name in ("safefilter.collision", "next.reward", "next.done", "task_index")
        if name in names
    }
    tasks = _task_names(pa, pq, root)
    meta = _episode_meta(pa, pq, root)
    return [
        _episode(e, start, end, frames, actions, optional, tasks, meta.get(e), root)
        for e, (start, end) in enumerate(bounds)
    ]


def _episode(
    e: int,
    start: int,
    end: int,
    frames: dict[str, np.ndarray],
    actions: np.ndarray,
    optional: dict[str, np.ndarray],
    tasks: list[str],
    meta: dict[str, Any] | None,
    root: Path,
) -> Episode:
    T = end - start
    obs = {}
    for key, values in frames.items():
        final = meta.get(f"safefilter/final/{key}") if meta is not None and key != IMAGE_KEY else None
        last = values[end - 1] if final is None else np.asarray(final, dtype=np.float64).reshape(values.shape[1:])
        obs[key] = np.concatenate([values[start:end], last[None]])
    collisions = optional.get("safefilter.collision", np.zeros(len(actions)))[start:end].astype(np.float64)
    final_collision = float(meta["safefilter/final/collision"]) if meta is not None else 0.0
    dones = optional.get("next.done", None)
    task_index = int(optional["task_index"][start]) if "task_index" in optional else 0
    if not 0 <= task_index < len(tasks):
        raise DatasetError(f"{root}: data: task_index {task_index} of episode {e}: the task table has {len(tasks)}")
    outcome = meta or {}
    return Episode(
        task=str(outcome.get("safefilter/task", tasks[task_index])),
        task_id=int(outcome.get("safefilter/task_id", task_index)),
        instruction=tasks[task_index],
        seed=int(outcome.get("safefilter/seed", e)),
        obs=obs,
        actions=actions[start:end].astype(np.float64),
        rewards=optional.get("next.reward", np.zeros(len(actions)))[start:end].astype(np.float64),
        dones=(np.eye(1, T, T - 1)[0] if dones is None else dones[start:end]).astype(np.float64),
        collisions=np.concatenate([collisions, [final_collision]]),
        success=bool(outcome.get("safefilter/success", False)),
        failed=bool(outcome.get("safefilter/failed", False)),
        t_fail=int(outcome.get("safefilter/t_fail", -1)),
        failure=str(outcome.get("safefilter/failure", "")),
    )
