"""The run-time learned verifier: scores the N candidate chunks of one state in a single forward pass."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from safefilter.core import CheckpointError, InputError, State, check_probability
from safefilter.learned.batch import ContextBatch, StateSpec, batch_from_state
from safefilter.learned.checkpoint import load_checkpoint
from safefilter.learned.model import VerifierModel


@runtime_checkable
class CalibrationLike(Protocol):
    """What the verifier needs from a calibration: logits (N,) -> pass probabilities (N,) in [0, 1]."""

    def apply(self, logits: np.ndarray) -> np.ndarray: ...


def _sigmoid(logits: np.ndarray) -> np.ndarray:
    """σ(x) = (1 + tanh(x / 2)) / 2: equal to 1 / (1 + e^−x), and it never overflows."""
    return 0.5 * (1.0 + np.tanh(0.5 * logits))


class LearnedVerifier:
    """Safety confidence p and predicted advantage Â of candidate chunks, from a trained :class:`VerifierModel`.

    Fail closed: a non-finite logit gives p = 0 (rejected) and a non-finite Â gives −inf (never picked by the
    fallback); calibrated probabilities outside [0, 1] are clipped and NaN ones become 0.

    Args:
        model: The trained model (set to eval mode here).
        state_spec: How to build the state vector from a :class:`State` (must give ``model.config.state_dim``).
        calibration: Maps logits to calibrated pass probabilities (``.apply(logits) -> p``); None uses σ(logit).
        tau_p: Pass threshold on the calibrated p (a chunk passes when p >= tau_p).
        device: Torch device of the forward pass.
    """

    def __init__(
        self,
        model: VerifierModel,
        state_spec: StateSpec,
        calibration: CalibrationLike | None = None,
        tau_p: float = 0.5,
        device: str | torch.device = "cpu",
    ) -> None:
        if calibration is not None and not callable(getattr(calibration, "apply", None)):
            raise InputError(
                f"calibration: expected an object with .apply(logits) -> p, got {type(calibration).__name__}"
            )
        tau_p = check_probability(tau_p, "tau_p")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.state_spec = state_spec
        self.calibration = calibration
        self.tau_p = tau_p
        self.meta: dict[str, Any] = {}

    @classmethod
    def from_checkpoint(
        cls,
        directory: str | Path,
        robot_hash: str | None = None,
        device: str | torch.device = "cpu",
        **backbone_runtime: Any,
    ) -> LearnedVerifier:
        """Load a checkpoint: its model, state spec, calibration (``meta["calibration"]``) and ``tau_p``.

        ``tau_p`` is ``meta["thresholds"]["tau_p"]`` (0.5 when the checkpoint records none). The calibration is
        rebuilt by ``safefilter.learned.calibrate.calibration_from_dict``; without one, p = σ(logit).

        Raises:
            CheckpointError: on every refusal of :func:`load_checkpoint`, or a calibration without a ``kind``.
            InputError: on an unreadable calibration or threshold.
        """
        model, meta = load_checkpoint(directory, robot_hash=robot_hash, **backbone_runtime)
        calibration = None
        if meta.get("calibration") is not None:
            calibration_dict = meta["calibration"]
            if not isinstance(calibration_dict, dict) or "kind" not in calibration_dict:
                raise CheckpointError(
                    f"checkpoint meta.calibration: expected a dict with 'kind', got {calibration_dict!r}"
                )
            from safefilter.learned.calibrate import calibration_from_dict

            calibration = calibration_from_dict(calibration_dict)
        thresholds = meta.get("thresholds") or {}
        tau_p = thresholds.get("tau_p", 0.5)
        verifier = cls(model, model.config.state_spec, calibration=calibration, tau_p=tau_p, device=device)
        verifier.meta = meta
        return verifier

    @property
    def chunk_len(self) -> int:
        return self.model.config.chunk_len

    @property
    def action_dim(self) -> int:
        return self.model.config.action_dim

    def make_batch(
        self,
        chunks: np.ndarray,
        state: State,
        hidden_states: np.ndarray | torch.Tensor | None = None,
        masks: dict[str, np.ndarray | torch.Tensor] | None = None,
    ) -> ContextBatch:
        """The :class:`ContextBatch` of ``score`` (all N rows share the state's context).

        Raises:
            InputError: on bad shapes, missing state keys, a missing image, or missing hidden states.
        """
        if not isinstance(state, State):
            raise InputError(f"state: expected a safefilter State, got {type(state).__name__}")
        backbone = self.model.backbone
        batch = batch_from_state(chunks, state, self.state_spec, self.chunk_len, self.action_dim, backbone.uses_image)
        if backbone.uses_hidden_states:
            if hidden_states is None or masks is None:
                raise InputError(
                    "hidden_states, masks: this verifier's backbone needs the hidden states and masks of your model"
                )
            batch.hidden_states = torch.as_tensor(hidden_states, dtype=torch.float32)
            batch.masks = {name: torch.as_tensor(mask, dtype=torch.float32) for name, mask in masks.items()}
        return batch

    def score_logits(self, batch: ContextBatch) -> tuple[np.ndarray, np.ndarray]:
        """Raw (logit (N,), a_hat (N,)) float64 of a ready batch, in one forward pass."""
        with torch.inference_mode():
            logit, a_hat = self.model(batch.to(self.device) if self.device.type != "cpu" else batch)
        return logit.double().cpu().numpy(), a_hat.double().cpu().numpy()

    def probabilities(self, logits: np.ndarray) -> np.ndarray:
        """Calibrated pass probabilities of logits, fail closed (non-finite -> 0)."""
        logits = np.asarray(logits, dtype=np.float64)
        finite = np.isfinite(logits)
        if self.calibration is None:
            p = _sigmoid(np.where(finite, logits, 0.0))
        else:
            p = np.asarray(self.calibration.apply(np.where(finite, logits, 0.0)), dtype=np.float64)
            if p.shape != logits.shape:
                raise InputError(f"calibration.apply: returned shape {p.shape} for logits of shape {logits.shape}")
            p = np.clip(np.nan_to_num(p, nan=0.0), 0.0, 1.0)
        return np.where(finite, p, 0.0)

    def score(
        self,
        chunks: np.ndarray,
        state: State,
        hidden_states: np.ndarray | torch.Tensor | None = None,
        masks: dict[str, np.ndarray | torch.Tensor] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Score N candidate chunks of one state in one forward pass.

        Args:
            chunks: (N, K, A) candidates, or one chunk (K, A).
            state: The current state (instruction, image, q and the obs the state spec names).
            hidden_states: (N, T, D) from your model, only for a hidden-states backbone.
            masks: Modality masks (N, T) going with ``hidden_states``.

        Returns:
            ``(p, a_hat)``, each (N,) float64: the calibrated pass probability and the predicted advantage.

        Raises:
            InputError: on bad shapes, non-finite chunks, missing state keys, or a missing image when the
                backbone needs one.
        """
        logits, a_hat = self.score_logits(self.make_batch(chunks, state, hidden_states, masks))
        return self.probabilities(logits), np.where(np.isfinite(a_hat), a_hat, -np.inf)

    def passes(self, p: np.ndarray) -> np.ndarray:
        """Boolean (N,): p >= tau_p (NaN never passes)."""
        p = np.asarray(p, dtype=np.float64)
        return np.isfinite(p) & (p >= self.tau_p)
