"""The labeller: critic values -> the paper's safety-aware labels for every chunk of a rollouts file.

:func:`label_file` reads each episode (:mod:`safefilter.data.rollouts.read`), computes the label equations of
:mod:`safefilter.data.labels` for its main-trajectory chunks and its counterfactual groups, standardizes per task
over the whole file and writes every ``labels`` group in one atomic replacement
(:func:`~safefilter.data.rollouts.write.write_labels_all`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from safefilter.core import DatasetError, InputError, check_int
from safefilter.data.episode import Episode
from safefilter.data.labels import (
    LabelConfig,
    binary_and_soft_labels,
    candidate_advantage,
    causal_advantage,
    chunk_advantage,
    failure_penalty,
    failure_penalty_at,
    safety_aware_advantage,
    standardize_by_task,
    task_statistics,
)
from safefilter.data.rollouts.format import DEFAULT_CONFIG, PathLike
from safefilter.data.rollouts.read import demo_groups, open_rollouts, read_demo
from safefilter.data.rollouts.write import write_labels_all

__all__ = ["CriticFn", "label_file"]

#: What the labeller needs of a critic: ``critic(obs_batch) -> values`` (B,) or (B, 1).
CriticFn = Callable[[dict[str, np.ndarray]], Any]


def _values(critic: CriticFn, obs: Mapping[str, np.ndarray], rows: int, batch_size: int, name: str) -> np.ndarray:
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


def _group_rows(
    episode: Episode, g: int, values: np.ndarray, critic: CriticFn, config: LabelConfig, batch_size: int, name: str
) -> tuple[np.ndarray, ...]:
    """(chunk_start, Ā, collision, candidate_index) of the N branches of counterfactual group ``g``."""
    group = episode.candidates[g]
    N, K_group = np.asarray(group.chunks).shape[:2]
    if K_group != config.K:
        raise DatasetError(f"{name}.candidates[{g}]: chunks have K = {K_group}, config.K = {config.K}")
    t = int(group.t)
    where = f"{name}.candidates[{g}] end states"
    v_end = _values(critic, _with_task(group.end_obs, N, episode.task_id), N, batch_size, where)
    v_end[_terminal_branches(episode, group, config.K)] = 0.0
    d = np.asarray(group.collisions).astype(np.float64)
    a = candidate_advantage(group.rewards, values[t], v_end, d, config.gamma)
    # Executed branch: the episode's own F at t. Other branches: F = 1 (= exp(0), a failure right at the end of
    # the chunk) when their own branch failed within its K steps, else 0.
    f = np.asarray(group.failed).astype(bool).astype(np.float64)
    f[int(group.executed)] = failure_penalty_at(
        [t + config.K], bool(episode.failed), int(episode.t_fail), config.W, config.kappa
    )[0]
    return (
        np.full(N, t, dtype=np.int64),
        safety_aware_advantage(a, f, config.lambda_fail),
        d[:, 1:].any(axis=1).astype(np.int8),
        np.arange(N, dtype=np.int64),
        f,
    )


def _terminal_branches(episode: Episode, group: Any, K: int) -> np.ndarray:
    """Which branches of a group end in a terminal state, whose value is zero, not the critic's.

    A failed branch ended in its failure. The executed branch ends terminal when its end x_{t+K} is the episode's
    last state and the episode terminated (success or failure, not the time limit). A non-executed branch that
    succeeded is not marked in the files: its end state is bootstrapped.
    """
    terminal = np.asarray(group.failed).astype(bool).copy()
    executed = int(group.executed)
    ended = int(group.t) + K >= episode.length and (bool(episode.success) or bool(episode.failed))
    terminal[executed] = terminal[executed] or ended
    return terminal


def _main_values(values: np.ndarray, episode: Episode) -> np.ndarray:
    """V(x_0)..V(x_T) for the bootstrap: V(x_T) = 0 when the episode terminated (success or failure).

    The critic is trained with a zero value after terminal states and never on x_T itself, so its output there is
    meaningless (about 0.83 at success terminals, measured); only a time-limit end keeps the critic's V(x_T).
    """
    if bool(episode.success) or bool(episode.failed):
        values = values.copy()
        values[-1] = 0.0
    return values


def _causal_rows(episode: Episode, config: LabelConfig, name: str) -> list[tuple[np.ndarray, ...]]:
    """(chunk_start, Ā, collision, candidate_index) of every scored candidate: Ā = A_n − λ_fail F_n."""
    parts = []
    for g, group in enumerate(episode.candidates):
        if group.outcomes is None:
            raise DatasetError(
                f"{name}.candidates[{g}]: causal labels need rollouts whose candidates were scored by their own "
                "outcome (safefilter rollout --outcomes expert|policy)"
            )
        N, K_group = np.asarray(group.chunks).shape[:2]
        if K_group != config.K:
            raise DatasetError(f"{name}.candidates[{g}]: chunks have K = {K_group}, config.K = {config.K}")
        a, f = causal_advantage(group.outcomes.returns, np.asarray(group.outcomes.failed).astype(bool))
        d = np.asarray(group.collisions).astype(np.float64)
        parts.append(
            (
                np.full(N, int(group.t), dtype=np.int64),
                safety_aware_advantage(a, f, config.lambda_fail),
                d[:, 1:].any(axis=1).astype(np.int8),
                np.arange(N, dtype=np.int64),
                f,
            )
        )
    return parts


def _episode_rows(
    episode: Episode, critic: CriticFn | None, config: LabelConfig, batch_size: int, name: str, stride: int
) -> dict[str, np.ndarray]:
    """Ā and the bookkeeping columns of one episode (chunk starts every ``stride`` steps, then the groups)."""
    if config.mode == "causal":
        return _columns(_causal_rows(episode, config, name))
    assert critic is not None
    K, T = config.K, episode.length
    collisions = np.asarray(episode.collisions).astype(np.float64)
    values = _values(critic, _with_task(episode.obs, T + 1, episode.task_id), T + 1, batch_size, f"{name} x_0..x_T")
    parts: list[tuple[np.ndarray, ...]] = []
    if T >= K:
        a = chunk_advantage(episode.rewards, _main_values(values, episode), collisions, K, config.gamma)[::stride]
        f = failure_penalty(T, K, bool(episode.failed), int(episode.t_fail), config.W, config.kappa)[::stride]
        t = np.arange(0, T - K + 1, stride)
        parts.append(
            (
                t,
                safety_aware_advantage(a, f, config.lambda_fail),
                np.array([collisions[s + 1 : s + K + 1].any() for s in t], dtype=np.int8),
                np.full(t.shape, -1, dtype=np.int64),
                f,
            )
        )
    for g in range(len(episode.candidates)):
        parts.append(_group_rows(episode, g, values, critic, config, batch_size, name))
    return _columns(parts)


def _columns(parts: list[tuple[np.ndarray, ...]]) -> dict[str, np.ndarray]:
    # "failure" (F of each row) is the labeller's own: it sets the pass label under pass_label="failure".
    columns = {
        "chunk_start": np.int64,
        "advantage": np.float64,
        "collision": np.int8,
        "candidate_index": np.int64,
        "failure": np.float64,
    }
    return {
        key: np.concatenate([part[i] for part in parts]).astype(dtype) if parts else np.zeros(0, dtype=dtype)
        for i, (key, dtype) in enumerate(columns.items())
    }


def _summary(
    per_episode: list[dict[str, np.ndarray]],
    ids: np.ndarray,
    binary: np.ndarray,
    stats: dict[int, tuple[float, float, int]],
    tasks: list[int],
    task_names: dict[int, str],
) -> dict[str, Any]:
    """The label statistics :func:`label_file` returns (without ``path``); ``ids`` is the task id of each row."""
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
    collision = np.concatenate([rows["collision"] for rows in per_episode]) if per_episode else np.zeros(0)
    main = np.concatenate([rows["candidate_index"] for rows in per_episode]) == -1 if per_episode else np.zeros(0)
    total = int(binary.size)
    negatives = int(np.sum(binary == 0))
    return {
        "episodes": len(per_episode),
        "rows": total,
        "main_rows": int(np.sum(main)),
        "candidate_rows": total - int(np.sum(main)),
        "negatives": negatives,
        "negative_share": negatives / total if total else 0.0,
        "collision_share": float(np.mean(collision)) if total else 0.0,
        "per_task": per_task,
    }


def label_file(
    path: PathLike,
    critic: CriticFn | None,
    config: LabelConfig = DEFAULT_CONFIG,
    task_count: int | None = None,
    batch_size: int = 256,
    stride: int | None = None,
) -> dict[str, Any]:
    """Label every episode of a file (this layout or robomimic's) and write the labels atomically.

    Per episode: critic values V(x_0)..V(x_T); chunk advantage A_t^K (:func:`chunk_advantage`) and failure penalty
    F_{t,K} (:func:`failure_penalty`) at the planning steps t = 0, K, 2K, ... <= T−K (every K-th entry); Ā = A −
    λ_fail F. A terminal state (the last state of an episode that succeeded or failed, the end of a failed branch)
    is bootstrapped with a zero value, as the critic is trained. For every counterfactual group at t:
    :func:`candidate_advantage` of its N branches, with F = the episode's F_{t,K} for the executed branch, and for
    the others F = 1 (exp(0), as if the failure came at the chunk's last step) when their own branch failed within K
    steps, else 0. Rows of the executed branch therefore duplicate the main-trajectory row at t up to the critic's
    value of x_{t+K}. Then, over the whole file: Ã = :func:`standardize_by_task` of all rows grouped by task id, and
    :func:`binary_and_soft_labels`.
    In the ``causal`` mode (``config.mode``) only the scored candidates of the groups are labelled, each by its own
    branch outcome: Ā = A_n − λ_fail F_n with the group-relative Monte-Carlo advantage A_n and the failure
    probability F_n of :func:`~safefilter.data.labels.causal_advantage`; no critic enters. The standardization and
    the thresholds are the same.
    Every episode gets a ``labels`` group (empty when T < K and no groups), replacing old labels.

    Args:
        path: The HDF5 file.
        critic: ``critic(obs_batch) -> values``: obs_batch has the episode's obs keys with a leading batch axis,
            the result one value per row (shape (B,) or (B, 1)); or an out-of-fold critic with
            ``for_episode(index)`` (:class:`~safefilter.data.critic.folds.FoldedCritic`), which labels each episode
            with the critic of its own fold. Ignored (None is fine) in the ``causal`` mode.
        config: Label hyper-parameters.
        task_count: When given, every task id must lie in [0, task_count) and the summary lists all of them
            (tasks without rows with zero counts).
        batch_size: Maximum rows per critic call.
        stride: Label a main-trajectory chunk every ``stride`` steps: K (the default) labels the planning steps,
            1 every executed window of K actions (the paper's A_t^K exists for every t).

    Returns:
        Summary: ``path``, ``episodes``, ``rows``, ``main_rows``, ``candidate_rows``, ``negatives``,
        ``negative_share``, ``collision_share`` and ``per_task``: task id -> {``task``, ``rows``, ``negatives``,
        ``negative_share``, ``mu``, ``sigma``} (μ, σ of Ā used by the standardization).

    Raises:
        InputError: for a bad argument or a critic that returns malformed values.
        DatasetError: for a missing or malformed file, or a task id outside [0, task_count).
    """
    if not isinstance(config, LabelConfig):
        raise InputError(f"config: expected a LabelConfig, got {type(config).__name__}")
    if config.mode == "causal":
        critic = None  # causal labels are Monte-Carlo outcomes; no critic enters them
    elif not callable(critic) and not hasattr(critic, "for_episode"):
        raise InputError(f"critic: expected a callable obs_batch -> values, got {type(critic).__name__}")
    check_int(batch_size, "batch_size", minimum=1)
    if task_count is not None:
        check_int(task_count, "task_count", minimum=1)
    stride = check_int(config.K if stride is None else stride, "stride", 1, config.K)
    per_episode: list[dict[str, np.ndarray]] = []
    task_ids: list[int] = []
    task_names: dict[int, str] = {}
    with open_rollouts(path) as handle:
        demos = demo_groups(handle)
        if critic is not None and hasattr(critic, "check_episodes"):
            critic.check_episodes(len(demos), str(path))
        for index, (name, demo) in enumerate(demos.items()):
            episode = read_demo(demo)
            where = f"episode {index} ({name})"
            if task_count is not None and not 0 <= episode.task_id < task_count:
                raise DatasetError(f"{path}: {where}: task_id {episode.task_id} outside [0, task_count = {task_count})")
            # An out-of-fold critic labels each episode with the critic that never saw it.
            fn = critic.for_episode(index) if hasattr(critic, "for_episode") else critic
            per_episode.append(_episode_rows(episode, fn, config, batch_size, where, stride))
            task_ids.append(int(episode.task_id))
            task_names.setdefault(int(episode.task_id), episode.task)

    sizes = [len(rows["advantage"]) for rows in per_episode]
    advantage = np.concatenate([rows["advantage"] for rows in per_episode]) if per_episode else np.zeros(0)
    ids = np.repeat(np.array(task_ids, dtype=np.int64), sizes)
    a_tilde = standardize_by_task(advantage, ids, config.eps) if advantage.size else np.zeros(0)
    binary, soft = binary_and_soft_labels(a_tilde, config.tau_A, config.tau_temp)
    if config.pass_label == "failure":
        failure = np.concatenate([rows["failure"] for rows in per_episode]) if per_episode else np.zeros(0)
        binary, soft = (failure < 0.5).astype(np.int8), 1.0 - failure
    stats = task_statistics(advantage, ids) if advantage.size else {}

    labels: dict[int, dict[str, np.ndarray]] = {}
    offset = 0
    for index, (rows, size) in enumerate(zip(per_episode, sizes)):
        part = slice(offset, offset + size)
        columns = {key: value for key, value in rows.items() if key != "failure"}
        labels[index] = {**columns, "advantage_tilde": a_tilde[part], "binary": binary[part], "soft": soft[part]}
        offset += size
    write_labels_all(path, labels, config)

    tasks = sorted(set(task_ids) | (set(range(task_count)) if task_count is not None else set()))
    return {"path": str(path), **_summary(per_episode, ids, binary, stats, tasks, task_names)}
