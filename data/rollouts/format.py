"""The rollouts file format: one documented HDF5 layout (robomimic / LIBERO style), its constants and validation.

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
            outcomes/                   only when the rollout scored the candidates (causal labels; M continuations)
                failed                  (G, N, M)       failure within the chunk and the horizon
                t_fail                  (G, N, M)       its step after t (1..K+H), -1 when none
                success                 (G, N, M)
                returns                 (G, N, M)       discounted return of the K + H steps
                precheck                (G, N)          the deployed precheck passed the candidate at x_t
                precheck_features       (G, N, F)       its margins (kinematic/features.py; newer files only)
        labels/                         written by :func:`~safefilter.data.label_file.label_file` or
                                        :func:`~safefilter.data.rollouts.write.write_labels_all` (M rows)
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

``index`` in :func:`~safefilter.data.rollouts.read.read_episode`, :func:`~safefilter.data.rollouts.write.write_labels`
etc. is the position of the demo in the numeric order of the ``demo_<n>`` names (equal to ``n`` for files written
here; robomimic files that start at ``demo_1`` still have index 0 for their first demo).

Atomicity
---------

Every function that writes replaces the whole file atomically through :func:`safefilter.io.atomic_path` (for
labels: it copies the file and modifies the copy). A failure at any point leaves the previous file untouched.
Labels are therefore best written for a whole file at once with
:func:`~safefilter.data.rollouts.write.write_labels_all` (``write_labels`` for one episode costs one file copy).

Errors: a bad argument raises :class:`~safefilter.core.InputError`; a missing, malformed or inconsistent file
raises its subclass :class:`~safefilter.core.DatasetError`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from safefilter.core import InputError, check_int
from safefilter.data.episode import BranchOutcomes, CandidateGroup, Episode
from safefilter.data.labels import LabelConfig

__all__ = [
    "DEFAULT_CONFIG",
    "DEMO_NAME",
    "FORMAT",
    "FORMAT_VERSION",
    "LABEL_KEYS",
    "CandidateShape",
    "check_episode",
    "check_header",
    "check_labels",
    "check_numeric_array",
    "demo_name",
    "env_args_json",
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

#: The paper's label hyper-parameters (the default of the labeller).
DEFAULT_CONFIG = LabelConfig()

#: The name of an episode's group under ``/data``.
DEMO_NAME = re.compile(r"^demo_(\d+)$")

PathLike = str | os.PathLike


def demo_name(index: int) -> str:
    """The group name of episode ``index`` in a file written here (``demo_<index>``)."""
    return f"demo_{index}"


def check_numeric_array(value: Any, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a real numeric (or bool) array of ``shape`` (None: any size), finite when floating.

    Unlike :func:`safefilter.core.as_float_array` the dtype is kept: the file stores what the episode holds.

    Raises:
        InputError: naming ``name`` and the expected shape.
    """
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


def _check_flag(value: Any, name: str) -> bool:
    """A bool, or the int 0 / 1 (HDF5 attributes come back as numpy bools or ints)."""
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
        return bool(value)
    raise InputError(f"{name}: expected a bool, got {value!r}")


def _check_str(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise InputError(f"{name}: expected a str, got {type(value).__name__}")
    return value


def env_args_json(env_args: Any) -> str:
    """The ``env_args`` attribute text: a JSON string as given, a dict as sorted JSON, ``"{}"`` for None.

    Raises:
        InputError: for a string that is not JSON or a dict that JSON cannot hold.
    """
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


def _check_candidates(episode: Episode, T: int, where: str) -> None:
    """The counterfactual groups of a (T-step) episode: one (N, K) for all, end_obs with the episode's keys."""
    shape: tuple[int, int] | None = None
    for g, group in enumerate(episode.candidates):
        name = f"{where}.candidates[{g}]"
        if not isinstance(group, CandidateGroup):
            raise InputError(f"{name}: expected a CandidateGroup, got {type(group).__name__}")
        check_int(group.t, f"{name}.t", 0, T)
        chunks = check_numeric_array(group.chunks, f"{name}.chunks", (None, None, 7))
        N, K = chunks.shape[:2]
        if N < 1 or K < 1:
            raise InputError(f"{name}.chunks: expected shape (N, K, 7) with N, K >= 1, got {chunks.shape}")
        if shape is not None and (N, K) != shape:
            raise InputError(f"{name}.chunks: every group of an episode needs the same (N, K) = {shape}, got {(N, K)}")
        shape = (N, K)
        check_numeric_array(group.rewards, f"{name}.rewards", (N, K))
        check_numeric_array(group.collisions, f"{name}.collisions", (N, K + 1))
        check_numeric_array(group.failed, f"{name}.failed", (N,))
        check_int(group.executed, f"{name}.executed", 0, N - 1)
        if not isinstance(group.end_obs, Mapping) or set(group.end_obs) != set(episode.obs):
            got = sorted(group.end_obs) if isinstance(group.end_obs, Mapping) else type(group.end_obs).__name__
            raise InputError(f"{name}.end_obs: expected the episode's obs keys {sorted(episode.obs)}, got {got}")
        for key, value in group.end_obs.items():
            tail = np.asarray(episode.obs[key]).shape[1:]
            check_numeric_array(value, f"{name}.end_obs[{key!r}]", (N, *tail))
        scored = group.outcomes is not None
        if g > 0 and scored != (episode.candidates[0].outcomes is not None):
            raise InputError(f"{name}.outcomes: either every group of an episode has outcomes or none")
        if scored:
            M = _check_outcomes(group.outcomes, N, f"{name}.outcomes")
            first = np.shape(episode.candidates[0].outcomes.failed)[1]  # type: ignore[union-attr]
            features = episode.candidates[0].outcomes.precheck_features is not None  # type: ignore[union-attr]
            if (group.outcomes.precheck_features is not None) != features:  # type: ignore[union-attr]
                raise InputError(f"{name}.outcomes.precheck_features: every group of an episode has them or none")
            if M != first:
                raise InputError(f"{name}.outcomes: every group of an episode needs the same M = {first}, got {M}")


def _check_outcomes(outcomes: object, N: int, name: str) -> int:
    """Shapes of one group's outcomes; returns M."""
    if not isinstance(outcomes, BranchOutcomes):
        raise InputError(f"{name}: expected BranchOutcomes, got {type(outcomes).__name__}")
    failed = check_numeric_array(outcomes.failed, f"{name}.failed", (N, None))
    M = failed.shape[1]
    if M < 1:
        raise InputError(f"{name}.failed: expected shape (N, M) with M >= 1, got {failed.shape}")
    for field in ("t_fail", "success", "returns"):
        check_numeric_array(getattr(outcomes, field), f"{name}.{field}", (N, M))
    check_numeric_array(outcomes.precheck, f"{name}.precheck", (N,))
    if outcomes.precheck_features is not None:
        check_numeric_array(outcomes.precheck_features, f"{name}.precheck_features", (N, None))
    return M


def check_episode(episode: Episode, where: str) -> int:
    """Validate one Episode for writing.

    Args:
        episode: The episode.
        where: Its name in messages, e.g. ``"episodes[3]"``.

    Returns:
        T, its number of executed steps.

    Raises:
        InputError: naming ``where`` and the field.
    """
    if not isinstance(episode, Episode):
        raise InputError(f"{where}: expected an Episode, got {type(episode).__name__}")
    actions = check_numeric_array(episode.actions, f"{where}.actions", (None, 7))
    T = actions.shape[0]
    check_numeric_array(episode.rewards, f"{where}.rewards", (T,))
    check_numeric_array(episode.dones, f"{where}.dones", (T,))
    check_numeric_array(episode.collisions, f"{where}.collisions", (T + 1,))
    if not isinstance(episode.obs, Mapping) or not episode.obs:
        raise InputError(f"{where}.obs: expected a non-empty dict key -> array (T+1, ...)")
    for key, value in episode.obs.items():
        if not isinstance(key, str) or not key or "/" in key:
            raise InputError(f"{where}.obs: keys must be non-empty str without '/', got {key!r}")
        array = np.asarray(value)
        tail = (None,) * (array.ndim - 1) if array.ndim else ()
        check_numeric_array(array, f"{where}.obs[{key!r}]", (T + 1, *tail))
    _check_str(episode.task, f"{where}.task")
    check_int(episode.task_id, f"{where}.task_id")
    _check_str(episode.instruction, f"{where}.instruction")
    check_int(episode.seed, f"{where}.seed")
    _check_flag(episode.success, f"{where}.success")
    failed = _check_flag(episode.failed, f"{where}.failed")
    t_fail = check_int(episode.t_fail, f"{where}.t_fail")
    if failed and not 0 <= t_fail <= T:
        raise InputError(f"{where}.t_fail: expected 0 <= t_fail <= T = {T} for a failed episode, got {t_fail}")
    _check_str(episode.failure, f"{where}.failure")
    _check_candidates(episode, T, where)
    return T


def check_header(format_name: Any, format_version: Any, where: str) -> None:
    """The root attributes ``format`` and ``format_version`` of a file (None: absent, as in robomimic / LIBERO).

    Raises:
        InputError: naming ``where`` and the attribute, for another format or a version this reader does not know.
    """
    if format_name is not None and format_name != FORMAT:
        raise InputError(f"{where}: format: expected {FORMAT!r} (or none, robomimic), got {format_name!r}")
    if format_version is not None and (not isinstance(format_version, int) or format_version != FORMAT_VERSION):
        raise InputError(f"{where}: format_version: this version reads {FORMAT_VERSION}, got {format_version!r}")


class CandidateShape(NamedTuple):
    """What label rows of candidates are checked against: the groups' planning steps, N and K."""

    t: np.ndarray
    N: int
    K: int


def _check_candidate_rows(
    starts: np.ndarray, cands: np.ndarray, groups: CandidateShape | None, K: int, where: str
) -> None:
    """Label rows of candidates (index >= 0) must name a drawn group and branch of the same K."""
    if groups is None:
        raise InputError(f"{where}['candidate_index']: rows >= 0 but the episode has no candidate groups")
    if groups.K != K:
        raise InputError(f"{where}: config K = {K} but the candidate groups have K = {groups.K}")
    if np.any(~np.isin(starts, groups.t)):
        raise InputError(
            f"{where}['chunk_start']: candidate rows need chunk_start in the groups' t {groups.t.tolist()}"
        )
    if np.any(cands >= groups.N):
        raise InputError(f"{where}['candidate_index']: expected -1 or 0 <= candidate_index < N = {groups.N}")


def check_labels(
    labels: Mapping[str, Any], T: int, K: int, groups: CandidateShape | None, where: str
) -> dict[str, np.ndarray]:
    """The label columns of one T-step episode, validated and cast to their on-disk dtypes (:data:`LABEL_KEYS`).

    Args:
        labels: name -> array (M,), exactly the keys of :data:`LABEL_KEYS`.
        T: The episode's executed steps.
        K: The chunk length the labels were computed with.
        groups: The episode's counterfactual groups, or None when it drew none.
        where: The labels' name in messages.

    Raises:
        InputError: naming ``where`` and the column: a missing or unknown key, a wrong shape or dtype, NaN or inf,
            a label outside 0/1 or [0, 1], or a chunk_start / candidate_index that names no chunk of the episode.
    """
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
        array = check_numeric_array(labels[key], f"{where}[{key!r}]", (M,))
        if np.issubdtype(dtype, np.integer) and array.size and array.dtype.kind == "f":
            if not np.all(array == np.round(array)):
                raise InputError(f"{where}[{key!r}]: expected integer values")
        out[key] = array.astype(dtype)
    for key in ("binary", "collision"):
        if not np.all((out[key] == 0) | (out[key] == 1)):
            raise InputError(f"{where}[{key!r}]: expected 0/1 values")
    if not np.all((out["soft"] >= 0) & (out["soft"] <= 1)):
        raise InputError(f"{where}['soft']: expected values in [0, 1]")
    starts, cands = out["chunk_start"], out["candidate_index"]
    main = cands == -1
    if np.any(cands < -1):
        raise InputError(f"{where}['candidate_index']: expected -1 or a candidate index >= 0")
    bad = main & ((starts < 0) | (starts > T - K))
    if np.any(bad):
        raise InputError(
            f"{where}['chunk_start']: main-trajectory chunks need 0 <= chunk_start <= T-K = {T - K} "
            f"(T = {T}, K = {K}), got {int(starts[bad][0])}"
        )
    if np.any(~main):
        _check_candidate_rows(starts[~main], cands[~main], groups, K, where)
    return out
