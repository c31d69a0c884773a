"""The run-time learned verifier: scores the N candidate chunks of one state in a single forward pass."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from safefilter.core import CheckpointError, InputError, State, check_probability, check_real
from safefilter.learned.backbones.embedded import EmbeddedBackbone
from safefilter.learned.batch import ContextBatch, StateSpec, batch_from_state
from safefilter.learned.checkpoint import VERIFIER_FORMAT, load_checkpoint
from safefilter.learned.fused import FusedForward
from safefilter.learned.model import VerifierModel


@runtime_checkable
class CalibrationLike(Protocol):
    """What the verifier needs from a calibration: logits (N,) -> pass probabilities (N,) in [0, 1]."""

    def apply(self, logits: np.ndarray) -> np.ndarray: ...


def _deployed_meta(meta: dict[str, Any]) -> tuple[float, CalibrationLike | None, dict[str, Any] | None]:
    """``(tau_p, calibration, action_space)`` of a checkpoint's meta; InputError names the bad field."""
    thresholds = meta.get("thresholds")
    if not isinstance(thresholds, dict) or "tau_p" not in thresholds:
        raise InputError("meta.thresholds.tau_p: missing; a deployed verifier must record its pass threshold")
    # Open interval: tau_p = 0 passes every chunk (p >= 0 always), tau_p = 1 passes almost none.
    tau_p = check_real(thresholds["tau_p"], "meta.thresholds.tau_p", 0.0, 1.0, open_minimum=True, open_maximum=True)
    calibration = None
    recorded = meta.get("calibration")
    if recorded is not None:
        if not isinstance(recorded, dict) or "kind" not in recorded:
            raise InputError(f"meta.calibration: expected a mapping with 'kind', got {recorded!r}")
        from safefilter.learned.calibrate import calibration_from_dict  # lazy: scipy loads only when calibrated

        try:
            calibration = calibration_from_dict(recorded)
        except InputError as error:
            raise InputError(f"meta.calibration: {error}") from None
    action_space = meta.get("action_space")
    if action_space is not None and not isinstance(action_space, dict):
        raise InputError(f"meta.action_space: expected a mapping or null, got {type(action_space).__name__}")
    return tau_p, calibration, copy.deepcopy(action_space)


def _sigmoid(logits: np.ndarray) -> np.ndarray:
    """σ(x) = (1 + tanh(x / 2)) / 2: equal to 1 / (1 + e^−x), and it never overflows."""
    return 0.5 * (1.0 + np.tanh(0.5 * logits))


class LearnedVerifier:
    """Safety confidence p and predicted advantage Â of candidate chunks, from a trained :class:`VerifierModel`.

    Fail closed: a non-finite logit gives p = 0 (rejected) and a non-finite Â gives −inf (never picked by the
    fallback); calibrated probabilities outside [0, 1] are clipped and NaN ones become 0.

    What the verifier was trained for is exposed read-only, so that a filter can refuse an incompatible one at
    construction: :attr:`robot_hash`, :attr:`action_space`, :attr:`chunk_len`, :attr:`action_dim` and
    :attr:`required_obs_keys`.

    Args:
        model: The trained model (set to eval mode here).
        state_spec: How to build the state vector from a :class:`State` (must give ``model.config.state_dim``).
        calibration: Maps logits to calibrated pass probabilities (``.apply(logits) -> p``); None uses σ(logit).
        tau_p: Pass threshold on the calibrated p (a chunk passes when p >= tau_p).
        device: Torch device of the forward pass.
        fast: Score through :class:`~safefilter.learned.fused.FusedForward`, the inference-only forward (same
            outputs up to float32 rounding, 2x faster at the shipped size), whenever the model has an embedded
            backbone and is in eval mode; False always runs the ``nn.Module``. The fused path copies the weights
            when the verifier is built and copies them again when they have been changed in place since (see
            :attr:`fast_path`). Settable at any time.
    """

    def __init__(
        self,
        model: VerifierModel,
        state_spec: StateSpec,
        calibration: CalibrationLike | None = None,
        tau_p: float = 0.5,
        device: str | torch.device = "cpu",
        fast: bool = True,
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
        self._robot_hash: str | None = None
        self._robot_kinematic_hash: str | None = None
        self._action_space: dict[str, Any] | None = None
        self.fast = bool(fast)
        self._fused: FusedForward | None = None
        self._current_fast_path()  # built now, so that the first score does not pay for it

    @classmethod
    def from_checkpoint(
        cls,
        directory: str | Path,
        robot_hash: str | None = None,
        device: str | torch.device = "cpu",
        fast: bool = True,
        **backbone_runtime: Any,
    ) -> LearnedVerifier:
        """Load a checkpoint: its model, state spec, calibration (``meta["calibration"]``) and ``tau_p``.

        ``tau_p`` is ``meta["thresholds"]["tau_p"]``, required and in the open interval (0, 1): 0 would pass
        every chunk and 1 none. The calibration, when recorded, is rebuilt by
        ``safefilter.learned.calibrate.calibration_from_dict`` (which refuses implausible parameters); without one,
        p = σ(logit). ``meta["robot_hash"]``, ``meta["robot_kinematic_hash"]`` and ``meta["action_space"]`` become
        :attr:`robot_hash`, :attr:`robot_kinematic_hash` and :attr:`action_space`.

        Args:
            directory: The checkpoint folder.
            robot_hash: When given, the checkpoint must record this ``Robot.model_hash()``. Without it any robot's
                verifier loads: compare :attr:`robot_hash` with your robot's before use.
            device: Torch device of the forward pass.
            fast: Score through the fused inference path (see :class:`LearnedVerifier`).
            **backbone_runtime: Objects the backbone config cannot carry (e.g. ``tokenizer=``).

        Raises:
            CheckpointError: on every refusal of :func:`load_checkpoint`, and for a missing or malformed
                ``meta.thresholds`` / ``meta.thresholds.tau_p``, ``meta.calibration`` or ``meta.action_space``,
                each named in the message.
        """
        model, meta = load_checkpoint(directory, robot_hash=robot_hash, **backbone_runtime)
        where = Path(directory) / VERIFIER_FORMAT.config_file
        try:
            tau_p, calibration, action_space = _deployed_meta(meta)
        except InputError as error:
            raise CheckpointError(f"checkpoint: {where}: {error}") from None
        verifier = cls(model, model.config.state_spec, calibration=calibration, tau_p=tau_p, device=device, fast=fast)
        verifier.meta = meta
        verifier._robot_hash = meta.get("robot_hash")
        kinematic_hash = meta.get("robot_kinematic_hash")
        if kinematic_hash is not None and not isinstance(kinematic_hash, str):
            raise CheckpointError(f"checkpoint: {where}: meta.robot_kinematic_hash: expected a str or null")
        verifier._robot_kinematic_hash = kinematic_hash
        verifier._action_space = action_space
        return verifier

    @property
    def robot_hash(self) -> str | None:
        """``Robot.model_hash()`` of the robot the checkpoint was trained for; None when it records none or the
        verifier was built in memory."""
        return self._robot_hash

    @property
    def robot_kinematic_hash(self) -> str | None:
        """``Robot.kinematic_hash()`` (URDF, SRDF, joints; no limits) of the robot the checkpoint was trained on;
        None when it records none."""
        return self._robot_kinematic_hash

    @property
    def action_space(self) -> dict[str, Any] | None:
        """The action-space description the checkpoint records (``meta["action_space"]``, a copy), or None."""
        return copy.deepcopy(self._action_space)

    @property
    def chunk_len(self) -> int:
        """K: the number of actions (control steps) in each chunk the verifier scores."""
        return self.model.config.chunk_len

    @property
    def action_dim(self) -> int:
        """A: the width of one action, in the units of the action space the verifier was trained on."""
        return self.model.config.action_dim

    @property
    def uses_image(self) -> bool:
        """Whether the verifier reads the camera: every :class:`State` it scores must then carry ``image``, an
        (H, W, 3) uint8 array."""
        return bool(self.model.backbone.uses_image)

    @property
    def image_size(self) -> int | None:
        """The side of the square camera image the verifier reads [px] (None: it reads none, or any size)."""
        size = getattr(self.model.backbone, "image_size", None) if self.uses_image else None
        return int(size) if size is not None else None

    @property
    def required_obs_keys(self) -> tuple[str, ...]:
        """The observations the state spec reads from every :class:`State`, in order: ``"joint_pos"`` is
        ``State.q`` [rad], ``"joint_vel"`` is ``State.dq`` [rad/s] (or ``obs["joint_vel"]``), every other key is
        ``State.obs[key]``. The precheck's margins, if the spec reads them, are not an observation: see
        :attr:`reads_precheck_features`."""
        return tuple(self.state_spec.context_keys)

    @property
    def reads_precheck_features(self) -> bool:
        """Whether :meth:`score` needs ``precheck_features``, the kinematic check's margins of each chunk
        (:func:`~safefilter.kinematic.features.features_of_many`; :class:`~safefilter.SafetyFilter` passes them)."""
        return self.state_spec.reads_precheck_features

    def make_batch(
        self,
        chunks: np.ndarray,
        state: State,
        hidden_states: np.ndarray | torch.Tensor | None = None,
        masks: dict[str, np.ndarray | torch.Tensor] | None = None,
        precheck_features: np.ndarray | None = None,
    ) -> ContextBatch:
        """The :class:`ContextBatch` of ``score`` (all N rows share the state's context).

        Raises:
            InputError: on bad shapes, missing state keys, a missing image, or missing hidden states.
        """
        if not isinstance(state, State):
            raise InputError(f"state: expected a safefilter State, got {type(state).__name__}")
        backbone = self.model.backbone
        batch = batch_from_state(
            chunks,
            state,
            self.state_spec,
            self.chunk_len,
            self.action_dim,
            backbone.uses_image,
            precheck_features=precheck_features,
        )
        if backbone.uses_hidden_states:
            if hidden_states is None or masks is None:
                raise InputError(
                    "hidden_states, masks: this verifier's backbone needs the hidden states and masks of your model"
                )
            batch.hidden_states = torch.as_tensor(hidden_states, dtype=torch.float32)
            batch.masks = {name: torch.as_tensor(mask, dtype=torch.float32) for name, mask in masks.items()}
        return batch

    @property
    def fast_path(self) -> FusedForward | None:
        """The fused forward that scores the batches it supports, or None when :attr:`fast` is off, the model is
        in training mode or its backbone is not the embedded one. Rebuilt here when :attr:`model` was replaced or
        its weights were changed in place (their version counters moved) since it was built."""
        return self._current_fast_path()

    def _current_fast_path(self) -> FusedForward | None:
        if not self.fast or self.model.training or not isinstance(self.model.backbone, EmbeddedBackbone):
            return None
        if self._fused is None or self._fused.model is not self.model or not self._fused.is_current():
            self._fused = FusedForward(self.model)
        return self._fused

    def score_logits(self, batch: ContextBatch) -> tuple[np.ndarray, np.ndarray]:
        """Raw (logit (N,), a_hat (N,)) float64 of a ready batch, in one forward pass.

        Raises:
            InputError: on a batch that does not match the model (naming the field).
        """
        fused = self.fast_path
        if fused is not None:
            # The eager model checks the batch against its configuration; the fused path does not.
            config = self.model.config
            batch.validate(chunk_len=config.chunk_len, action_dim=config.action_dim, state_dim=config.state_dim)
        with torch.inference_mode():
            if fused is not None and fused.supports(batch):
                # One conversion of the (N, 2) output; columns are copied so callers get contiguous arrays.
                out = fused(batch).double().cpu().numpy()
                return out[:, 0].copy(), out[:, 1].copy()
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
        precheck_features: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Score N candidate chunks of one state in one forward pass.

        Args:
            chunks: (N, K, A) candidates, or one chunk (K, A).
            state: The current state (instruction, image, q and the obs the state spec names).
            hidden_states: (N, T, D) from your model, only for a hidden-states backbone.
            masks: Modality masks (N, T) going with ``hidden_states``.
            precheck_features: (N, F) the kinematic check's margins of each chunk, only for a verifier that
                reads them (:attr:`reads_precheck_features`).

        Returns:
            ``(p, a_hat)``, each (N,) float64: the calibrated pass probability and the predicted advantage.

        Raises:
            InputError: on bad shapes, non-finite chunks, missing state keys, or a missing image when the
                backbone needs one.
        """
        batch = self.make_batch(chunks, state, hidden_states, masks, precheck_features=precheck_features)
        logits, a_hat = self.score_logits(batch)
        return self.probabilities(logits), np.where(np.isfinite(a_hat), a_hat, -np.inf)

    def passes(self, p: np.ndarray) -> np.ndarray:
        """Boolean (N,): p >= tau_p (NaN never passes)."""
        p = np.asarray(p, dtype=np.float64)
        return np.isfinite(p) & (p >= self.tau_p)
