r"""Calibration of verifier scores into pass probabilities, and the choice of the pass threshold τ_p.

The verifier's classifier outputs a logit :math:`\ell` (raw score :math:`\sigma(\ell)`). Training with 30% negative
batches and the focal loss shifts and distorts these scores, so the deployed probability is re-mapped on the
validation split (chunks of episodes never seen in training):

* **temperature scaling**: :math:`p = \sigma(\ell / T)`, T > 0 fitted by minimising the validation negative
  log-likelihood; it is strictly monotone, so it changes probabilities but never the order of chunks;
* **Platt scaling**: :math:`p = \sigma(\ell / T + b)`, T and b fitted the same way. The bias b is what undoes the
  prior shift of training on 30%-negative batches (a constant logit offset that a temperature cannot remove), so
  it is the pipeline's default;
* **isotonic regression**: :math:`p = g(\ell)` with g the non-decreasing step function that minimises the squared
  error to the validation labels (pool-adjacent-violators), linearly interpolated between the fitted points and
  held constant beyond them.

Then τ_p is chosen on the same split, either by a stated optimality criterion (:func:`choose_tau_p`) or by the
split-conformal rule (:func:`conformal_tau_p`), whose false-pass bound holds in finite samples. A chunk passes when
:math:`p \ge \tau_p`.

Fail closed: a non-finite logit (NaN, ±inf) maps to probability 0, i.e. it is always rejected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from safefilter.core import InputError, check_probability, check_real
from safefilter.learned.metrics import verification_metrics

__all__ = [
    "CALIBRATION_METHODS",
    "TAU_CRITERIA",
    "Calibration",
    "ThresholdChoice",
    "calibration_from_dict",
    "choose_tau_p",
    "conformal_tau_p",
    "fit_calibration",
    "isotonic_fit",
]

CALIBRATION_METHODS = ("identity", "temperature", "platt", "isotonic")
TAU_CRITERIA = ("f1_at_false_pass", "f1", "youden", "recall_at_false_reject")

#: Search interval of log T for temperature scaling: T in [e^-6, e^6] covers every useful temperature.
_LOG_T_BOUNDS = (-6.0, 6.0)
#: The temperatures the fit can produce; a loaded calibration outside them was not fitted here (corrupt or edited).
_T_BOUNDS = (math.exp(_LOG_T_BOUNDS[0]), math.exp(_LOG_T_BOUNDS[1]))
#: Bound of |b| for Platt scaling, in the fit and on load. b undoes a shift of class priors between the training
#: batches and the validation split: b = logit(rate_val) - logit(rate_train). For class rates anywhere in
#: [1e-6, 1 - 1e-6] that is at most 2 ln(1e6 - 1) < 28, so |b| <= 30 admits every real prior correction, while a
#: larger bias no longer reflects the data but would push every p to 0 or 1 (bias = 1e6 passes everything).
_BIAS_BOUND = 30.0
#: Most isotonic knots kept: the fit has one per distinct validation logit; a checkpoint's split is far smaller.
_MAX_KNOTS = 1_000_000


def _finite_vector(value: Any, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != 1 or array.size == 0:
        raise InputError(f"{name}: expected a non-empty 1-D array, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name}: expected finite values, got {int(np.sum(~np.isfinite(array)))} non-finite")
    return array


def _labels(value: Any, name: str, length: int) -> np.ndarray:
    array = np.asarray(value)
    if array.shape != (length,):
        raise InputError(f"{name}: expected shape ({length},), got {array.shape}")
    if array.dtype != bool and not np.all(np.isin(array, (0, 1))):
        raise InputError(f"{name}: expected booleans or 0/1 values")
    return array.astype(bool)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # Split by sign so that exp never overflows.
    out = np.empty_like(x)
    positive = x >= 0
    out[positive] = 1.0 / (1.0 + np.exp(-x[positive]))
    e = np.exp(x[~positive])
    out[~positive] = e / (1.0 + e)
    return out


def isotonic_fit(x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
    r"""Isotonic (non-decreasing) least-squares fit of y on x by pool-adjacent-violators.

    Solves

    .. math::

        \min_{g \text{ non-decreasing}} \sum_i \left(g(x_i) - y_i\right)^2

    Equal x values are pooled first (they must share one fitted value).

    Args:
        x: (n,) finite inputs.
        y: (n,) finite targets.

    Returns:
        ``(knots_x, knots_y)``: the sorted distinct x values and the fitted, non-decreasing value at each.
    """
    xs = _finite_vector(x, "x")
    ys = _finite_vector(y, "y")
    if ys.shape != xs.shape:
        raise InputError(f"y: expected shape {xs.shape}, got {ys.shape}")
    knots_x, inverse = np.unique(xs, return_inverse=True)
    weight = np.bincount(inverse).astype(np.float64)
    level = np.bincount(inverse, weights=ys) / weight
    # Stack of blocks (mean, weight, count of knots); merge while the last two violate monotonicity.
    means: list[float] = []
    weights: list[float] = []
    sizes: list[int] = []
    for m, w in zip(level.tolist(), weight.tolist()):
        means.append(m)
        weights.append(w)
        sizes.append(1)
        while len(means) > 1 and means[-2] > means[-1]:
            w_total = weights[-2] + weights[-1]
            merged = (means[-2] * weights[-2] + means[-1] * weights[-1]) / w_total
            size = sizes[-2] + sizes[-1]
            del means[-1], weights[-1], sizes[-1]
            means[-1], weights[-1], sizes[-1] = merged, w_total, size
    knots_y = np.repeat(np.asarray(means), np.asarray(sizes))
    return knots_x, knots_y


@dataclass
class Calibration:
    r"""A fitted map from verifier logits to pass probabilities.

    Attributes:
        method: ``"identity"`` (:math:`p = \sigma(\ell)`, the raw score), ``"temperature"``
            (:math:`p = \sigma(\ell / T)`), ``"platt"`` (:math:`p = \sigma(\ell / T + b)`) or ``"isotonic"``
            (:math:`p = g(\ell)`, see :func:`isotonic_fit`).
        temperature: T of temperature / Platt scaling, in [e^-6, e^6] (the fit's search interval); exactly 1 for
            the other methods.
        bias: b of Platt scaling, |b| <= 30 (see ``_BIAS_BOUND``); exactly 0 for the other methods.
        knots_x: Isotonic knots (sorted logits); empty for the other methods.
        knots_y: Fitted probabilities at the knots (non-decreasing, in [0, 1]).
        fit_info: Diagnostics of the fit (validation NLL before / after, number of chunks).
    """

    method: str = "identity"
    temperature: float = 1.0
    bias: float = 0.0
    knots_x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    knots_y: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fit_info: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in CALIBRATION_METHODS:
            raise InputError(f"method: expected one of {list(CALIBRATION_METHODS)}, got {self.method!r}")
        self.temperature = check_real(self.temperature, "temperature", *_T_BOUNDS)
        self.bias = check_real(self.bias, "bias", -_BIAS_BOUND, _BIAS_BOUND)
        if self.bias != 0.0 and self.method != "platt":
            raise InputError(f"bias: non-zero only for method 'platt', got {self.bias!r} for {self.method!r}")
        # apply() divides by T for every non-isotonic method, so an identity map with T != 1 would scale silently.
        if self.temperature != 1.0 and self.method in ("identity", "isotonic"):
            raise InputError(f"temperature: 1 for method {self.method!r}, got {self.temperature!r}")
        self.knots_x = np.asarray(self.knots_x, dtype=np.float64).reshape(-1)
        self.knots_y = np.asarray(self.knots_y, dtype=np.float64).reshape(-1)
        if self.method != "isotonic" and (self.knots_x.size or self.knots_y.size):
            raise InputError(f"knots_x / knots_y: only for method 'isotonic', got knots for {self.method!r}")
        if self.knots_x.size > _MAX_KNOTS:
            raise InputError(f"knots_x: expected at most {_MAX_KNOTS} knots, got {self.knots_x.size}")
        if self.method == "isotonic":
            ok = (
                self.knots_x.size > 0
                and self.knots_x.shape == self.knots_y.shape
                and np.all(np.isfinite(self.knots_x))
                and np.all(np.isfinite(self.knots_y))
                and np.all(np.diff(self.knots_x) > 0)
                and np.all(np.diff(self.knots_y) >= 0)
                and np.all((self.knots_y >= 0) & (self.knots_y <= 1))
            )
            if not ok:
                raise InputError(
                    "knots_x / knots_y: expected equal-length finite knots, x strictly and y weakly increasing, "
                    "y in [0, 1]"
                )

    def apply(self, logits: Any) -> np.ndarray:
        """Pass probabilities of ``logits`` (any shape); non-finite logits give 0 (fail closed)."""
        z = np.asarray(logits, dtype=np.float64)
        finite = np.isfinite(z)
        safe = np.where(finite, z, 0.0)
        if self.method == "isotonic":
            p = np.interp(safe, self.knots_x, self.knots_y)
        else:
            p = _sigmoid(safe.reshape(-1) / self.temperature + self.bias).reshape(z.shape)
        return np.where(finite, p, 0.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able parameters, ``kind`` = the method (round-trips through :func:`calibration_from_dict`)."""
        return {
            "kind": self.method,
            "temperature": float(self.temperature),
            "bias": float(self.bias),
            "knots_x": self.knots_x.tolist(),
            "knots_y": self.knots_y.tolist(),
            "fit_info": {k: float(v) for k, v in self.fit_info.items()},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        """Rebuild from :meth:`to_dict` output.

        Every parameter must be what :func:`fit_calibration` can produce: finite numbers (never strings or bools),
        T in [e^-6, e^6], |b| <= 30, valid knots, and ``fit_info`` a mapping of names to finite numbers.

        Raises:
            InputError: naming the field of a malformed or implausible dict.
        """
        if not isinstance(data, dict) or "kind" not in data:
            raise InputError("calibration: expected a dict with a 'kind' key (the method)")
        unknown = set(data) - {"kind", "temperature", "bias", "knots_x", "knots_y", "fit_info"}
        if unknown:
            raise InputError(f"calibration: unknown keys {sorted(unknown)}")
        if not isinstance(data["kind"], str):
            raise InputError(f"calibration.kind: expected a method name, got {data['kind']!r}")
        knots = {}
        for name in ("knots_x", "knots_y"):
            values = data.get(name, [])
            if not isinstance(values, list):
                raise InputError(f"calibration.{name}: expected a list of numbers, got {type(values).__name__}")
            knots[name] = [check_real(value, f"calibration.{name}[{i}]") for i, value in enumerate(values)]
        fit_info = data.get("fit_info", {})
        if not isinstance(fit_info, dict):
            raise InputError(f"calibration.fit_info: expected a mapping, got {type(fit_info).__name__}")
        return cls(
            method=data["kind"],
            temperature=check_real(data.get("temperature", 1.0), "calibration.temperature"),
            bias=check_real(data.get("bias", 0.0), "calibration.bias"),
            knots_x=np.asarray(knots["knots_x"], dtype=np.float64),
            knots_y=np.asarray(knots["knots_y"], dtype=np.float64),
            fit_info={str(k): check_real(v, f"calibration.fit_info[{k!r}]") for k, v in fit_info.items()},
        )


def calibration_from_dict(data: dict[str, Any]) -> Calibration:
    """Rebuild a :class:`Calibration` from :meth:`Calibration.to_dict` output (e.g. a checkpoint's meta)."""
    return Calibration.from_dict(data)


def _nll(p: np.ndarray, y: np.ndarray) -> float:
    eps = 1e-12
    return float(-np.mean(np.where(y, np.log(np.maximum(p, eps)), np.log(np.maximum(1.0 - p, eps)))))


def _logsigmoid(x: np.ndarray) -> np.ndarray:
    return -np.logaddexp(0.0, -x)


def fit_calibration(logits_val: Any, valid_val: Any, method: str = "temperature") -> Calibration:
    r"""Fit a :class:`Calibration` on validation logits and validity labels.

    Temperature scaling minimises the mean negative log-likelihood over log T in [-6, 6] (bounded Brent search):

    .. math::

        T^\ast = \arg\min_T \; -\frac{1}{n} \sum_i \left[ y_i \log \sigma(\ell_i / T)
                 + (1 - y_i) \log\left(1 - \sigma(\ell_i / T)\right) \right]

    Platt scaling minimises the same NLL of :math:`\sigma(\ell / T + b)` over (log T, b) (L-BFGS-B, log T in
    [-6, 6], b in [-30, 30]). Isotonic regression fits :func:`isotonic_fit` of y on ℓ.

    Args:
        logits_val: (n,) finite validation logits.
        valid_val: (n,) validity labels (1 = valid / pass).
        method: One of :data:`CALIBRATION_METHODS`.

    Returns:
        The fitted calibration; ``fit_info`` holds ``n``, ``nll_raw`` and ``nll_calibrated``.
    """
    z = _finite_vector(logits_val, "logits_val")
    y = _labels(valid_val, "valid_val", z.size)
    if method not in CALIBRATION_METHODS:
        raise InputError(f"method: expected one of {list(CALIBRATION_METHODS)}, got {method!r}")
    nll_raw = _nll(_sigmoid(z.copy()), y)
    if method == "identity":
        calibration = Calibration()
    elif method == "temperature":
        sign = np.where(y, 1.0, -1.0)

        def objective(log_t: float) -> float:
            return float(-np.mean(_logsigmoid(sign * z / math.exp(log_t))))

        best = minimize_scalar(objective, bounds=_LOG_T_BOUNDS, method="bounded", options={"xatol": 1e-6})
        calibration = Calibration(method="temperature", temperature=float(math.exp(best.x)))
    elif method == "platt":
        sign = np.where(y, 1.0, -1.0)

        def platt_objective(params: np.ndarray) -> tuple[float, np.ndarray]:
            log_t, b = float(params[0]), float(params[1])
            u = z / math.exp(log_t) + b
            value = float(-np.mean(_logsigmoid(sign * u)))
            # d/du of -log σ(s u) is -s σ(-s u).
            g = -sign * _sigmoid(-sign * u)
            return value, np.array([float(np.mean(g * -(u - b))), float(np.mean(g))])

        fitted = minimize(
            platt_objective,
            x0=np.zeros(2),
            jac=True,
            method="L-BFGS-B",
            bounds=[_LOG_T_BOUNDS, (-_BIAS_BOUND, _BIAS_BOUND)],
        )
        calibration = Calibration(method="platt", temperature=float(math.exp(fitted.x[0])), bias=float(fitted.x[1]))
    else:
        knots_x, knots_y = isotonic_fit(z, y.astype(np.float64))
        calibration = Calibration(method="isotonic", knots_x=knots_x, knots_y=np.clip(knots_y, 0.0, 1.0))
    calibration.fit_info = {
        "n": float(z.size),
        "nll_raw": nll_raw,
        "nll_calibrated": _nll(calibration.apply(z), y),
    }
    return calibration


@dataclass(frozen=True)
class ThresholdChoice:
    """A chosen pass threshold and how it was chosen.

    Attributes:
        tau_p: The threshold; a chunk passes when p >= tau_p.
        criterion: The rule's name.
        description: The rule in words.
        validation: :func:`~safefilter.learned.metrics.verification_metrics` of the rule on the validation data.
    """

    tau_p: float
    criterion: str
    description: str
    validation: dict[str, float | int]

    def to_dict(self) -> dict[str, Any]:
        return {
            "tau_p": self.tau_p,
            "criterion": self.criterion,
            "description": self.description,
            "validation": dict(self.validation),
        }


def _candidate_thresholds(p: np.ndarray) -> np.ndarray:
    """One threshold per distinct pass set {p >= tau}: midpoints between sorted distinct scores, plus the ends.

    Midpoints rather than the scores themselves keep the decision of every validation chunk and leave margin on
    both sides for unseen chunks. The first candidate (0) passes everything; the last rejects everything.
    """
    u = np.unique(p)
    reject_all = (u[-1] + 1.0) / 2.0 if u[-1] < 1.0 else float(np.nextafter(1.0, 2.0))
    return np.concatenate([[0.0], (u[:-1] + u[1:]) / 2.0, [reject_all]])


def choose_tau_p(
    p_val: Any,
    valid_val: Any,
    criterion: str = "f1_at_false_pass",
    max_false_pass: float = 0.02,
    max_false_reject: float = 0.2,
) -> ThresholdChoice:
    r"""Choose τ_p on validation probabilities by a stated criterion (a chunk passes when p >= τ_p).

    Criteria (F1, false-pass rate FPR and false-reject rate FRR as in :mod:`safefilter.learned.metrics`, computed
    on the validation chunks for every distinct pass set):

    * ``"f1_at_false_pass"`` (default): maximise the invalid-class F1 among the thresholds whose validation
      false-pass rate is at most ``max_false_pass``; ties go to the smallest FRR, then the smallest τ_p. The
      constraint is always satisfiable (rejecting everything has FPR 0), so a threshold always exists. This puts
      the dangerous error (passing a bad chunk) under a hard cap and then trades the rest.
    * ``"f1"``: maximise the invalid-class F1 (ties: smallest FPR).
    * ``"youden"``: maximise Youden's J = invalid recall − FRR = 1 − FPR − FRR (ties: smallest FPR).
    * ``"recall_at_false_reject"``: reject as many invalid chunks as possible (minimise FPR) among the thresholds
      whose FRR is at most ``max_false_reject``; ties go to the smallest FRR. This is the scheduler's trade: every
      false reject costs a resample, so at an FRR of r a stream of valid candidates needs 1 / (1 − r) samples per
      step on average (1.25 at r = 0.2), and within that budget the filter stops the most bad chunks.

    Args:
        p_val: (n,) calibrated validation pass probabilities in [0, 1].
        valid_val: (n,) validity labels (1 = valid).
        criterion: One of :data:`TAU_CRITERIA`.
        max_false_pass: The FPR cap of ``"f1_at_false_pass"``, in [0, 1].
        max_false_reject: The FRR cap of ``"recall_at_false_reject"``, in [0, 1].

    Returns:
        The :class:`ThresholdChoice`, with the validation metrics at the chosen threshold.
    """
    p = _finite_vector(p_val, "p_val")
    if np.any((p < 0) | (p > 1)):
        raise InputError("p_val: expected probabilities in [0, 1]")
    y = _labels(valid_val, "valid_val", p.size)
    if criterion not in TAU_CRITERIA:
        raise InputError(f"criterion: expected one of {list(TAU_CRITERIA)}, got {criterion!r}")
    max_false_pass = check_probability(max_false_pass, "max_false_pass")
    max_false_reject = check_probability(max_false_reject, "max_false_reject")
    taus = _candidate_thresholds(p)
    # Passed counts per threshold from the sorted scores: pass set {p >= tau}.
    p_valid, p_invalid = np.sort(p[y]), np.sort(p[~y])
    passed_valid = p_valid.size - np.searchsorted(p_valid, taus, side="left")
    passed_invalid = p_invalid.size - np.searchsorted(p_invalid, taus, side="left")
    n_valid, n_invalid = int(y.sum()), int((~y).sum())
    tp = n_invalid - passed_invalid  # invalid and rejected
    fp = n_valid - passed_valid  # valid and rejected
    fn = passed_invalid
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(2 * tp + fp + fn > 0, 2.0 * tp / (2 * tp + fp + fn), 0.0)
        fpr = fn / n_invalid if n_invalid else np.zeros_like(taus)
        frr = fp / n_valid if n_valid else np.zeros_like(taus)
    if criterion == "f1_at_false_pass":
        feasible = fpr <= max_false_pass + 1e-12
        # lexsort: last key is primary. Maximise F1, then minimise FRR, then minimise tau.
        keys = (taus, frr, -np.where(feasible, f1, -np.inf))
        description = (
            f"maximise invalid-class F1 on the validation split subject to false-pass rate <= {max_false_pass:g} "
            "(ties: lowest false-reject rate, then lowest tau_p)"
        )
    elif criterion == "recall_at_false_reject":
        feasible = frr <= max_false_reject + 1e-12  # always satisfiable: passing everything has FRR 0
        keys = (frr, np.where(feasible, fpr, np.inf))
        description = (
            f"minimise the false-pass rate on the validation split subject to false-reject rate <= "
            f"{max_false_reject:g} (ties: lowest false-reject rate)"
        )
    elif criterion == "f1":
        keys = (taus, fpr, -f1)
        description = "maximise invalid-class F1 on the validation split (ties: lowest false-pass rate)"
    else:
        keys = (taus, fpr, -(1.0 - fpr - frr))
        description = "maximise Youden's J = 1 - FPR - FRR on the validation split (ties: lowest false-pass rate)"
    best = int(np.lexsort(keys)[0])
    tau = float(taus[best])
    return ThresholdChoice(
        tau_p=tau,
        criterion=criterion,
        description=description,
        validation=verification_metrics(y, p >= tau),
    )


def conformal_tau_p(p_val_invalid: Any, alpha: float) -> ThresholdChoice:
    r"""Split-conformal τ_p that bounds the false-pass rate of invalid chunks by α.

    Let :math:`s_1 \le \dots \le s_n` be the sorted scores (pass probabilities) of the n **invalid** chunks of a
    calibration split that the model was not trained on, and :math:`k = \lceil (n + 1)(1 - \alpha) \rceil`. The
    threshold is the smallest float strictly above :math:`s_k`, so a chunk passes iff :math:`p > s_k`. When
    :math:`k > n` (too few invalid chunks: :math:`n < 1/\alpha - 1`) the threshold rejects every probability.

    **Guarantee.** If the scores of the calibration invalid chunks and of a new invalid chunk are exchangeable
    (e.g. drawn i.i.d. from the same distribution, with the model and the calibration map fixed independently of
    them), then

    .. math::

        \Pr\left[p_{n+1} \ge \tau_p \mid \text{chunk } n{+}1 \text{ invalid}\right] \le \alpha ,

    a *marginal*, finite-sample bound: the probability is over the draw of the calibration set and of the new
    chunk together; no assumption on the model or on the score distribution is needed. Ties only make the rule
    more conservative. With continuous scores it is also nearly tight, :math:`\ge \alpha - 1/(n+1)`. For one
    fixed calibration set the realised false-pass rate is random (Beta-distributed around α, spread
    :math:`\approx \sqrt{\alpha(1-\alpha)/n}`); the bound holds on average over calibration sets, not for each.

    Caveats of this setting: (1) chunks of one episode are correlated, so chunk-level exchangeability holds only
    approximately even with an episode-level split; (2) the bound covers the invalid class only and says nothing
    about the false-reject rate; (3) because the rule depends on scores only through their order, applying it to
    probabilities from a monotone calibration map fitted on the same split is safe: a strictly increasing map
    (temperature) gives the same pass set as on the logits, and a non-decreasing one (isotonic) a subset of it.

    Args:
        p_val_invalid: (n,) scores of the invalid calibration chunks, in [0, 1].
        alpha: Target false-pass level, in (0, 1).

    Returns:
        The :class:`ThresholdChoice`; ``validation`` holds the in-sample rates on the invalid chunks.
    """
    s = _finite_vector(p_val_invalid, "p_val_invalid")
    if np.any((s < 0) | (s > 1)):
        raise InputError("p_val_invalid: expected probabilities in [0, 1]")
    alpha = check_real(alpha, "alpha", 0.0, 1.0, open_minimum=True, open_maximum=True)
    n = s.size
    k = math.ceil((n + 1) * (1.0 - alpha) - 1e-12)  # the tolerance keeps exact products like 0.9*10 at 9
    if k > n:
        tau = float(np.nextafter(1.0, 2.0))
    else:
        tau = float(np.nextafter(np.sort(s)[k - 1], np.inf))
    return ThresholdChoice(
        tau_p=tau,
        criterion="conformal",
        description=(
            f"split-conformal: pass iff p > the k-th smallest of the n = {n} invalid validation scores, "
            f"k = ceil((n+1)(1-alpha)) = {k}, alpha = {alpha:g}; P(pass | invalid) <= alpha marginally"
        ),
        validation=verification_metrics(np.zeros(n, dtype=bool), s >= tau),
    )
