"""The input of the default critic: low-dimensional state features of observation batches.

:func:`state_features` turns an observation batch (the keys of :data:`FEATURE_KEYS`, leading batch axis B) and the
task id into the (B, D) float32 matrix the value network reads; :func:`feature_dim` gives D. Images are not used.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from safefilter.core import InputError, check_int

__all__ = ["FEATURE_KEYS", "GOAL_DIM", "MAX_OBJECTS", "POSE_DIM", "feature_dim", "state_features"]

#: Observation keys the default critic reads, in feature order. ``"agentview_rgb"`` is deliberately absent.
FEATURE_KEYS = ("joint_pos", "joint_vel", "ee_pose", "object_poses", "goal")
#: Object poses are padded with zeros / truncated to this many objects, so that every task family has the same D.
MAX_OBJECTS = 4
#: Width of one pose: position (3) + quaternion (4).
POSE_DIM = 7
#: Width of the goal feature.
GOAL_DIM = 3


# ----------------------------------------------------------------------------------------------------------------
# Features
# ----------------------------------------------------------------------------------------------------------------


def feature_dim(n_joints: int, n_tasks: int, max_objects: int = MAX_OBJECTS) -> int:
    """Width D of :func:`state_features`.

    .. math::

        D = 2 n_{joints} + 7 + 7 \\, n_{max\\,objects} + 3 + n_{tasks}

    Args:
        n_joints: Width of ``joint_pos`` (and ``joint_vel``).
        n_tasks: Number of task families (width of the one-hot task id).
        max_objects: Number of object poses kept.

    Returns:
        D; 52 + n_tasks for a 7-joint arm and the default 4 objects.
    """
    return 2 * int(n_joints) + POSE_DIM + POSE_DIM * int(max_objects) + GOAL_DIM + int(n_tasks)


def _as_2d(obs: Mapping[str, Any], key: str, batch: int | None) -> np.ndarray:
    if key not in obs:
        raise InputError(f"obs[{key!r}]: missing (the critic needs keys {FEATURE_KEYS})")
    try:
        arr = np.asarray(obs[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"obs[{key!r}]: expected a numeric array, got {type(obs[key]).__name__}") from exc
    if arr.ndim < 2:
        raise InputError(f"obs[{key!r}]: expected a leading batch axis, shape (B, ...), got shape {arr.shape}")
    if batch is not None and arr.shape[0] != batch:
        raise InputError(f"obs[{key!r}]: batch size {arr.shape[0]} differs from obs['joint_pos'] ({batch})")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"obs[{key!r}]: contains NaN or inf")
    return arr


def _task_ids(task_id: np.ndarray | int, batch: int, n_tasks: int) -> np.ndarray:
    check_int(n_tasks, "n_tasks", minimum=1)
    ids = np.asarray(task_id)
    if ids.dtype == bool or not (np.issubdtype(ids.dtype, np.integer) or np.issubdtype(ids.dtype, np.floating)):
        raise InputError(f"task_id: expected an int or an integer array of shape ({batch},), got dtype {ids.dtype}")
    if ids.ndim == 0:
        ids = np.full(batch, ids)
    if ids.shape != (batch,):
        raise InputError(f"task_id: expected an int or shape ({batch},), got shape {ids.shape}")
    if not np.all(np.isfinite(ids)) or not np.all(ids == np.round(ids)):
        raise InputError("task_id: expected integer values")
    ids = ids.astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= n_tasks):
        raise InputError(f"task_id: values must lie in [0, {n_tasks}), got [{ids.min()}, {ids.max()}]")
    return ids


def state_features(
    obs: Mapping[str, np.ndarray],
    task_id: np.ndarray | int,
    n_tasks: int,
    *,
    max_objects: int = MAX_OBJECTS,
    joint_velocity: bool = True,
) -> np.ndarray:
    """Low-dimensional state features of a batch of observations, the input of the default critic.

    The features are, in order: ``joint_pos`` (J), ``joint_vel`` (J), ``ee_pose`` (7: position + quaternion),
    ``object_poses`` flattened and zero-padded or truncated to ``max_objects`` × 7 entries (so that every task
    family, whatever its object count, gives the same D), ``goal`` (3) and the one-hot task id (``n_tasks``):
    D = :func:`feature_dim` (J, n_tasks, max_objects).

    The ``"agentview_rgb"`` images are *not* used (and need not be present): a convolutional encoder would make
    offline training and labelling orders of magnitude slower on CPU, and the low-dimensional simulator state
    already determines the value. A user critic may use them (see :mod:`safefilter.data.critic`).

    Args:
        obs: key -> array with a leading batch axis B: ``joint_pos`` (B, J), ``joint_vel`` (B, J), ``ee_pose``
            (B, 7), ``object_poses`` (B, M, 7) or (B, 7 M) (M >= 0), ``goal`` (B, 3). An episode's ``obs`` (B = T+1)
            can be passed as it is.
        task_id: Task family index, an int for the whole batch or an integer array of shape (B,).
        n_tasks: Number of task families.
        max_objects: Number of object poses kept.
        joint_velocity: Keep the ``joint_vel`` block; False writes zeros there (same D). The executed chunk's last
            step sets the velocity at x_{t+K}, so velocities add noise to V(x_{t+K}) − V(x_t) (docs/data.md).

    Returns:
        Float32 array of shape (B, D).

    Raises:
        InputError: A key is missing, has the wrong shape or non-finite entries (the message names the key), or
            ``task_id`` is out of range.
    """
    if not isinstance(obs, Mapping):
        raise InputError(f"obs: expected a dict key -> array, got {type(obs).__name__}")
    check_int(max_objects, "max_objects", minimum=0)
    q = _as_2d(obs, "joint_pos", None)
    batch = q.shape[0]
    if q.ndim != 2:
        raise InputError(f"obs['joint_pos']: expected shape (B, J), got {q.shape}")
    dq = _as_2d(obs, "joint_vel", batch)
    if dq.shape != q.shape:
        raise InputError(f"obs['joint_vel']: expected shape {q.shape} like obs['joint_pos'], got {dq.shape}")
    ee = _as_2d(obs, "ee_pose", batch)
    if ee.shape != (batch, POSE_DIM):
        raise InputError(f"obs['ee_pose']: expected shape ({batch}, {POSE_DIM}), got {ee.shape}")
    objs = _as_2d(obs, "object_poses", batch)
    if objs.ndim == 3 and objs.shape[2] == POSE_DIM:
        objs = objs.reshape(batch, -1)
    elif objs.ndim != 2 or objs.shape[1] % POSE_DIM != 0:
        raise InputError(
            f"obs['object_poses']: expected shape ({batch}, M, {POSE_DIM}) or ({batch}, {POSE_DIM}*M), got {objs.shape}"
        )
    goal = _as_2d(obs, "goal", batch)
    if goal.shape != (batch, GOAL_DIM):
        raise InputError(f"obs['goal']: expected shape ({batch}, {GOAL_DIM}), got {goal.shape}")
    ids = _task_ids(task_id, batch, n_tasks)

    width = POSE_DIM * int(max_objects)
    obj_feat = np.zeros((batch, width))
    keep = min(width, objs.shape[1])
    obj_feat[:, :keep] = objs[:, :keep]
    one_hot = np.zeros((batch, int(n_tasks)))
    one_hot[np.arange(batch), ids] = 1.0
    if not joint_velocity:
        dq = np.zeros_like(dq)
    return np.concatenate([q, dq, ee, obj_feat, goal, one_hot], axis=1).astype(np.float32)
