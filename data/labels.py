"""Safety-aware supervision labels from critic values: the paper's equations, one NumPy function each.

Time indices follow the paper and :mod:`safefilter.data.episode`: an episode visits states x_0..x_T, receives
rewards r_0..r_{T-1}, and d_j is the collision flag of time step j (d_0..d_T). A chunk starting at t covers the
actions a_t..a_{t+K-1} and ends in x_{t+K}.

The pipeline, in the paper's order:

1. :func:`chunk_advantage` — the K-step chunk advantage A_t^K with the collision mask H_{t,K};
   :func:`candidate_advantage` is the same formula for the N counterfactual branches drawn at one state.
2. :func:`failure_penalty` — the delayed failure penalty F_{t,K} (:func:`failure_penalty_at` for any chunk end).
3. :func:`safety_aware_advantage` — Ā_t^K = A_t^K − λ_fail F_{t,K}.
4. :func:`standardize_by_task` — Ã_t^K, standardized within each task.
5. :func:`binary_and_soft_labels` — y^binary = 1[Ã ≥ τ_A] and the soft label σ((Ã − τ_A)/τ_temp).

Every function validates its inputs and raises :class:`safefilter.core.InputError` naming the argument and the
expected shape.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from safefilter.core import InputError, as_float_array, check_int, check_real

__all__ = [
    "LABEL_MODES",
    "PASS_LABELS",
    "LabelConfig",
    "binary_and_soft_labels",
    "candidate_advantage",
    "causal_advantage",
    "chunk_advantage",
    "failure_penalty",
    "failure_penalty_at",
    "safety_aware_advantage",
    "standardize_by_task",
    "task_statistics",
]


#: How chunks are labelled: the paper's equations, or each candidate's own branch outcome.
LABEL_MODES = ("paper", "causal")
#: What sets the pass label: the standardized advantage (the paper's rule) or the failure estimate F.
PASS_LABELS = ("advantage", "failure")


@dataclass(frozen=True)
class LabelConfig:
    """Hyper-parameters of the label pipeline (defaults: the paper's table and text).

    Attributes:
        K: Chunk length :math:`K` (actions per chunk), ``5``.
        gamma: Discount factor :math:`\\gamma \\in (0, 1]`, the PPO one, ``0.99``.
        W: Failure back-tracking window :math:`W` in time steps, ``20``.
        kappa: Decay constant :math:`\\kappa` of the failure penalty in time steps, ``3``.
        lambda_fail: Weight :math:`\\lambda_{fail}` of the failure penalty, ``1``.
        eps: :math:`\\epsilon` of the per-task standardization, ``1e-4``.
        tau_A: Pass threshold :math:`\\tau_A` on the standardized advantage :math:`\\tilde A`, ``-0.21``.
        tau_temp: Temperature :math:`\\tau_{temp}` of the soft label, ``0.25``.
        mode: ``"paper"``: the paper's critic advantage and delayed penalty (the main trajectory's windows and the
            counterfactual groups); ``"causal"``: every candidate by its own branch outcome
            (:func:`causal_advantage`; needs rollouts that scored their candidates).
        pass_label: What sets the pass label y: ``"advantage"``, the paper's y = 1[Ã ≥ τ_A]; or ``"failure"``,
            y = 1[F < 0.5] and the soft label 1 − F (with causal labels, F is the Monte-Carlo failure probability
            within the horizon, so p estimates "this chunk does not lead to a failure"). Ã stays the regression
            target either way.
    """

    K: int = 5
    gamma: float = 0.99
    W: int = 20
    kappa: float = 3.0
    lambda_fail: float = 1.0
    eps: float = 1e-4
    tau_A: float = -0.21
    tau_temp: float = 0.25
    mode: str = "paper"
    pass_label: str = "advantage"

    def __post_init__(self) -> None:
        if self.pass_label not in PASS_LABELS:
            raise InputError(f"pass_label: expected one of {list(PASS_LABELS)}, got {self.pass_label!r}")
        if self.mode not in LABEL_MODES:
            raise InputError(f"mode: expected one of {list(LABEL_MODES)}, got {self.mode!r}")
        check_int(self.K, "K", minimum=1)
        _check_gamma(self.gamma)
        check_int(self.W, "W", minimum=0)
        _check_positive(self.kappa, "kappa")
        check_real(self.lambda_fail, "lambda_fail")
        check_real(self.eps, "eps", minimum=0.0)
        check_real(self.tau_A, "tau_A")
        _check_positive(self.tau_temp, "tau_temp")

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain Python numbers (for HDF5 attributes or JSON)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> LabelConfig:
        """Build from a mapping (e.g. HDF5 attributes); unknown keys are ignored.

        Values are validated as given, never coerced: a K of 2.7 or ``"5"`` is an error, not 2 or 5.

        Raises:
            InputError: naming the field, for a value of the wrong type or out of range.
        """
        if not isinstance(values, Mapping):
            raise InputError(f"values: expected a mapping of LabelConfig fields, got {type(values).__name__}")
        names = {f.name for f in fields(cls)}
        kwargs = {key: value.item() if isinstance(value, np.generic) else value for key, value in values.items()}
        return cls(**{key: value for key, value in kwargs.items() if key in names})


# --------------------------------------------------------------------------------------------------- validation


def _check_positive(value: Any, name: str) -> float:
    return check_real(value, name, 0.0, open_minimum=True)


def _check_gamma(value: Any) -> float:
    return check_real(value, "gamma", 0.0, 1.0, open_minimum=True)


def _check_k(K: Any, T: int) -> int:
    if T < 1:
        raise InputError(f"K: needs T >= 1 steps for a chunk, got T = {T}")
    K = check_int(K, "K")
    if not 1 <= K <= T:
        raise InputError(f"K: expected 1 <= K <= T = {T}, got {K}")
    return K


def _flags(value: Any, name: str, shape: tuple[int | None, ...], expected: str | None = None) -> np.ndarray:
    """Validate 0/1 flags (bool, int or float) of ``shape``; returns float64."""
    array = np.asarray(value) if not isinstance(value, (str, bytes)) and value is not None else value
    if isinstance(array, np.ndarray) and array.dtype == np.bool_:
        array = array.astype(np.float64)
    flags = _array(array, name, shape, expected)
    if not np.all((flags == 0.0) | (flags == 1.0)):
        raise InputError(f"{name}: expected 0/1 flags, got values {np.unique(flags)[:6].tolist()}")
    return flags


def _array(value: Any, name: str, shape: tuple[int | None, ...], expected: str | None = None) -> np.ndarray:
    """:func:`as_float_array`, with the symbolic shape (e.g. ``(T+1,) = (11,)``) in the message."""
    try:
        return as_float_array(value, name, shape)
    except InputError as error:
        if expected is None:
            raise
        got = np.shape(value) if not isinstance(value, (str, bytes)) and value is not None else type(value).__name__
        message = str(error)
        if "expected shape" in message:
            raise InputError(f"{name}: expected shape {expected}, got {got}") from None
        raise


def _sym(symbolic: str, shape: tuple[int, ...]) -> str:
    numbers = "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    return f"{symbolic} = {numbers}"


# ------------------------------------------------------------------------------------------------------ equations


def chunk_advantage(rewards: Any, values: Any, collisions: Any, K: int = 5, gamma: float = 0.99) -> np.ndarray:
    """K-step chunk advantage with the collision mask, for every chunk start t = 0..T−K.

    .. math::

        A_t^K = \\sum_{i=0}^{K-1} \\gamma^i r_{t+i} + \\gamma^K H_{t,K} V(x_{t+K}) - V(x_t),
        \\qquad H_{t,K} = \\prod_{i=1}^{K} \\bigl(1 - d_{t+i}\\bigr).

    A collision at any of x_{t+1}..x_{t+K} sets :math:`H_{t,K} = 0` and drops the bootstrapped value. d_t (the
    flag of the start state) is not part of the mask.

    Args:
        rewards: r_0..r_{T-1}, shape (T,).
        values: Critic values V(x_0)..V(x_T), shape (T+1,).
        collisions: Flags d_0..d_T (0/1 or bool), shape (T+1,).
        K: Chunk length, 1 <= K <= T.
        gamma: Discount factor in (0, 1].

    Returns:
        A_t^K for t = 0..T−K, shape (T−K+1,).

    Raises:
        InputError: On a wrong shape, non-finite value, non-0/1 flag or K outside [1, T].
    """
    r = _array(rewards, "rewards", (None,), "(T,)")
    T = r.shape[0]
    v = _array(values, "values", (T + 1,), _sym("(T+1,)", (T + 1,)))
    d = _flags(collisions, "collisions", (T + 1,), _sym("(T+1,)", (T + 1,)))
    K = _check_k(K, T)
    gamma = _check_gamma(gamma)

    discounts = gamma ** np.arange(K, dtype=np.float64)
    returns = np.lib.stride_tricks.sliding_window_view(r, K) @ discounts  # row t: r_t..r_{t+K-1}
    mask = np.prod(1.0 - np.lib.stride_tricks.sliding_window_view(d[1:], K), axis=1)  # row t: d_{t+1}..d_{t+K}
    return returns + gamma**K * mask * v[K:] - v[: T - K + 1]


def candidate_advantage(rewards: Any, v_start: Any, v_end: Any, collisions: Any, gamma: float = 0.99) -> np.ndarray:
    """Chunk advantage of the N counterfactual branches drawn from one shared state x_t.

    Same formula as :func:`chunk_advantage`, with branch n's own rewards, flags and end state x^n_{t+K}:

    .. math::

        A_{t,n}^K = \\sum_{i=0}^{K-1} \\gamma^i r^n_{t+i} + \\gamma^K H^n_{t,K} V(x^n_{t+K}) - V(x_t),
        \\qquad H^n_{t,K} = \\prod_{i=1}^{K} \\bigl(1 - d^n_{t+i}\\bigr).

    Args:
        rewards: Rewards of each branch, shape (N, K), K >= 1.
        v_start: V(x_t) of the shared state, a scalar.
        v_end: V(x^n_{t+K}) of each branch's end state, shape (N,).
        collisions: d^n_t..d^n_{t+K} of each branch, shape (N, K+1); entry 0 is the shared state's flag and is
            not part of the mask.
        gamma: Discount factor in (0, 1].

    Returns:
        A_{t,n}^K, shape (N,).

    Raises:
        InputError: On a wrong shape, non-finite value or non-0/1 flag.
    """
    r = _array(rewards, "rewards", (None, None), "(N, K)")
    N, K = r.shape
    if K < 1:
        raise InputError(f"rewards: expected shape (N, K) with K >= 1, got {r.shape}")
    v0 = _array(v_start, "v_start", (), "() (a scalar)")
    v1 = _array(v_end, "v_end", (N,), _sym("(N,)", (N,)))
    d = _flags(collisions, "collisions", (N, K + 1), _sym("(N, K+1)", (N, K + 1)))
    gamma = _check_gamma(gamma)

    discounts = gamma ** np.arange(K, dtype=np.float64)
    mask = np.prod(1.0 - d[:, 1:], axis=1)
    return r @ discounts + gamma**K * mask * v1 - float(v0)


def causal_advantage(returns: Any, failed: Any) -> tuple[np.ndarray, np.ndarray]:
    """Group-relative Monte-Carlo advantage and failure probability of the N candidates drawn at one state.

    Each candidate n was executed and continued M times (:class:`~safefilter.data.episode.BranchOutcomes`):

    .. math::

        G_n = \\frac{1}{M} \\sum_m G_{n,m}, \\qquad A_n = G_n - \\frac{1}{N} \\sum_{n'} G_{n'}, \\qquad
        F_n = \\frac{1}{M} \\sum_m \\mathbb{1}[\\text{branch } (n, m) \\text{ failed within } K + H].

    The baseline is the group's own mean return, not a critic: the shared V(x_t), and its noise, cancel.

    Args:
        returns: Discounted returns G_{n,m}, shape (N, M).
        failed: Failure flags, shape (N, M).

    Returns:
        ``(A, F)``, both shape (N,).
    """
    g = _array(returns, "returns", (None, None), "(N, M)")
    f = _flags(failed, "failed", g.shape, _sym("(N, M)", g.shape))
    if g.shape[0] < 1 or g.shape[1] < 1:
        raise InputError(f"returns: expected shape (N, M) with N, M >= 1, got {g.shape}")
    mean = g.mean(axis=1)
    return mean - mean.mean(), f.mean(axis=1)


def failure_penalty_at(chunk_end: Any, failed: bool, t_fail: int, W: int = 20, kappa: float = 3.0) -> np.ndarray:
    """The failure penalty F of chunks that end at the given steps (the formula of :func:`failure_penalty`).

    For chunks that need not start on the main trajectory's grid t = 0..T−K, e.g. a counterfactual group drawn at
    t > T−K: F depends on the chunk only through its end t+K.

    Args:
        chunk_end: t+K of each chunk, shape (M,).
        failed: Whether the episode failed.
        t_fail: T_fail (ignored when ``failed`` is False).
        W: Back-tracking window in steps, >= 0.
        kappa: Decay constant in steps, > 0.

    Returns:
        F, shape (M,), in [0, 1].
    """
    end = _array(chunk_end, "chunk_end", (None,), "(M,)")
    t_fail = check_int(t_fail, "t_fail")
    W = check_int(W, "W", minimum=0)
    kappa = _check_positive(kappa, "kappa")
    if not failed:
        return np.zeros(end.shape, dtype=np.float64)
    lag = t_fail - end
    inside = (lag >= 0) & (lag <= W)
    return np.where(inside, np.exp(-np.where(inside, lag, 0.0) / kappa), 0.0)


def failure_penalty(
    T: int, K: int = 5, failed: bool = False, t_fail: int = -1, W: int = 20, kappa: float = 3.0
) -> np.ndarray:
    """Delayed failure penalty of every chunk start t = 0..T−K.

    .. math::

        F_{t,K} = \\mathbb{1}[\\text{episode fails}] \\cdot
        \\mathbb{1}\\bigl[0 \\le T_{fail} - (t+K) \\le W\\bigr] \\cdot
        \\exp\\Bigl(-\\frac{T_{fail} - (t+K)}{\\kappa}\\Bigr).

    Args:
        T: Episode length (executed steps), T >= 1.
        K: Chunk length, 1 <= K <= T.
        failed: Whether the episode failed.
        t_fail: T_fail, the time step of the first failure event, 0 <= t_fail <= T when ``failed`` (ignored
            otherwise, -1 by convention).
        W: Back-tracking window in steps, >= 0.
        kappa: Decay constant in steps, > 0.

    Returns:
        F_{t,K} for t = 0..T−K, shape (T−K+1,), in [0, 1].

    Raises:
        InputError: On an invalid argument.
    """
    T = check_int(T, "T", minimum=1)
    K = _check_k(K, T)
    if not isinstance(failed, (bool, np.bool_)):
        raise InputError(f"failed: expected a bool, got {type(failed).__name__}")
    t_fail = check_int(t_fail, "t_fail")
    if failed and not 0 <= t_fail <= T:
        raise InputError(f"t_fail: expected 0 <= t_fail <= T = {T} for a failed episode, got {t_fail}")
    return failure_penalty_at(np.arange(T - K + 1) + K, bool(failed), t_fail, W, kappa)


def safety_aware_advantage(advantage: Any, penalty: Any, lambda_fail: float = 1.0) -> np.ndarray:
    """Safety-aware advantage.

    .. math::

        \\overline{A}_t^K = A_t^K - \\lambda_{fail} F_{t,K}.

    Args:
        advantage: A_t^K, shape (M,).
        penalty: F_{t,K}, shape (M,).
        lambda_fail: Penalty weight λ_fail.

    Returns:
        Ā_t^K, shape (M,).
    """
    a = _array(advantage, "advantage", (None,), "(M,)")
    f = _array(penalty, "penalty", (a.shape[0],), _sym("(M,)", a.shape))
    return a - check_real(lambda_fail, "lambda_fail") * f


def _task_ids(task_ids: Any, M: int) -> np.ndarray:
    ids = np.asarray(task_ids) if task_ids is not None and not isinstance(task_ids, (str, bytes)) else None
    if ids is None or ids.dtype == np.bool_ or not np.issubdtype(ids.dtype, np.integer):
        got = "None" if ids is None else str(ids.dtype)
        raise InputError(f"task_ids: expected an integer array of shape (M,) = ({M},), got {got}")
    if ids.shape != (M,):
        raise InputError(f"task_ids: expected shape (M,) = ({M},), got {ids.shape}")
    return ids.astype(np.int64)


def task_statistics(advantages: Any, task_ids: Any) -> dict[int, tuple[float, float, int]]:
    """Per task id: (μ_task, σ_task, count), σ being the population standard deviation (ddof = 0).

    Args:
        advantages: Ā, shape (M,).
        task_ids: Integer task id of each row, shape (M,).
    """
    a = _array(advantages, "advantages", (None,), "(M,)")
    ids = _task_ids(task_ids, a.shape[0])
    stats: dict[int, tuple[float, float, int]] = {}
    for task in np.unique(ids):
        rows = a[ids == task]
        stats[int(task)] = (float(rows.mean()), float(rows.std()), int(rows.size))
    return stats


def standardize_by_task(advantages: Any, task_ids: Any, eps: float = 1e-4) -> np.ndarray:
    """Standardize the safety-aware advantage within each task's buffer.

    .. math::

        \\tilde{A}_t^K = \\frac{\\overline{A}_t^K - \\mu_{task}}{\\sigma_{task} + \\epsilon},

    with μ_task and σ_task the mean and population standard deviation (ddof = 0) over the rows of that task.

    Args:
        advantages: Ā, shape (M,).
        task_ids: Integer task id of each row, shape (M,).
        eps: ε >= 0.

    Returns:
        Ã, shape (M,).
    """
    a = _array(advantages, "advantages", (None,), "(M,)")
    ids = _task_ids(task_ids, a.shape[0])
    eps = check_real(eps, "eps", minimum=0.0)
    out = np.empty_like(a)
    for task in np.unique(ids):
        rows = ids == task
        mu, sigma = a[rows].mean(), a[rows].std()
        if sigma + eps == 0.0:
            raise InputError(f"eps: task {int(task)} has zero spread; needs eps > 0 to standardize")
        out[rows] = (a[rows] - mu) / (sigma + eps)
    return out


def binary_and_soft_labels(a_tilde: Any, tau_A: float = -0.21, tau_temp: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Threshold labels from the standardized advantage.

    .. math::

        y^{binary} = \\mathbb{1}\\bigl[\\tilde{A} \\ge \\tau_A\\bigr], \\qquad
        y^{soft} = \\sigma\\Bigl(\\frac{\\tilde{A} - \\tau_A}{\\tau_{temp}}\\Bigr),
        \\quad \\sigma(z) = \\frac{1}{1 + e^{-z}}.

    1 means "pass" (safe enough), 0 means "reject".

    Args:
        a_tilde: Ã, shape (M,).
        tau_A: Threshold τ_A.
        tau_temp: Temperature τ_temp > 0.

    Returns:
        ``(y_binary, y_soft)``: int8 in {0, 1} and float64 in [0, 1], both shape (M,). At Ã = τ_A exactly,
        y_binary = 1 and y_soft = 0.5.
    """
    a = _array(a_tilde, "a_tilde", (None,), "(M,)")
    tau_A = check_real(tau_A, "tau_A")
    tau_temp = _check_positive(tau_temp, "tau_temp")
    binary = (a >= tau_A).astype(np.int8)
    z = (a - tau_A) / tau_temp
    soft = 0.5 * (1.0 + np.tanh(0.5 * z))  # = 1 / (1 + exp(-z)), without overflow
    return binary, soft
