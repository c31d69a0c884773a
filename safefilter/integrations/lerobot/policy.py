"""A LeRobot policy behind the filter: every predicted chunk is checked whole before any of its actions runs.

:class:`FilteredPolicy` sits where ``policy.select_action`` sits in a LeRobot control loop. When its action queue is
empty it predicts one chunk (``predict_action_chunk``, in the policy's normalised units), draws candidates around it,
maps each to physical units with the policy's post-processor and to the filter's action space, and lets the
:class:`~safefilter.Scheduler` choose: the first candidate the layers pass, a repair, the argmax-Â fallback or the
safe hold. The chosen chunk fills the queue; ``select_action`` serves it one action at a time.

Candidate 0 is the policy's own chunk; candidate i ≥ 1 adds seeded Gaussian noise of ``perturbation_std`` (in the
normalised units, where 1 is one standard deviation of the training actions) to it. ACT predicts the same chunk for
the same observation (its latent is zero at inference), so the noise is what gives the scheduler other choices.

LeRobot is duck-typed: any object with ``predict_action_chunk(batch)`` and ``reset()`` and either
``chunk_inference_spec()`` (lerobot ≥ 0.7) or a ``config`` with ``chunk_size`` / ``n_action_steps`` /
``n_obs_steps`` serves. A policy that needs an observation history (``n_obs_steps`` > 1: diffusion, VQ-BeT) is
refused: its chunk call reads queues that only its own ``select_action`` fills.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from safefilter.core import InputError, State, check_real

#: ``to_filter(chunk, state) -> chunk`` and ``from_filter``: the policy's physical action space <-> the filter's.
ChunkMap = Callable[[np.ndarray, State], np.ndarray]


def chunk_steps(policy: Any) -> tuple[int, int]:
    """``(prediction_steps, execution_steps)`` of a chunking policy, refusing what a chunk call cannot serve.

    Raises:
        InputError: naming ``policy`` for a policy without ``predict_action_chunk``, with an observation history,
            temporal ensembling, or no positive chunk length.
    """
    if not callable(getattr(policy, "predict_action_chunk", None)):
        raise InputError(f"policy: {type(policy).__name__} has no predict_action_chunk(batch): not a chunking policy")
    spec = getattr(policy, "chunk_inference_spec", None)
    if callable(spec):
        try:
            declared = spec()
        except ValueError as error:  # lerobot's refusal of history-based or ensembling configurations
            raise InputError(f"policy: {type(policy).__name__}: {error}") from error
        return int(declared.prediction_steps), int(declared.execution_steps)
    config = getattr(policy, "config", None)
    history = int(getattr(config, "n_obs_steps", 1))
    if history != 1:
        raise InputError(
            f"policy: {type(policy).__name__} reads n_obs_steps={history} observations: a history-based policy, "
            "which only its own select_action can serve"
        )
    if getattr(config, "temporal_ensemble_coeff", None) is not None:
        raise InputError("policy: temporal ensembling mixes chunks action by action: set temporal_ensemble_coeff=None")
    predicted = getattr(config, "chunk_size", None) or getattr(config, "horizon", None)
    if not isinstance(predicted, int) or predicted <= 0:
        raise InputError(f"policy: {type(policy).__name__}: no positive chunk_size in its config")
    return predicted, int(getattr(config, "n_action_steps", predicted))


def checked_chunk(chunk: Any, steps: int) -> Any:
    """``predict_action_chunk``'s output for one observation, refused unless a finite (1, S >= steps, A) tensor.

    Raises:
        InputError: naming ``policy.predict_action_chunk``.
    """
    import torch

    if not isinstance(chunk, torch.Tensor) or chunk.ndim != 3 or chunk.shape[0] != 1:
        shape = tuple(chunk.shape) if hasattr(chunk, "shape") else type(chunk).__name__
        raise InputError(f"policy.predict_action_chunk: expected a (1, S, A) tensor (one observation), got {shape}")
    if chunk.shape[1] < steps:
        raise InputError(f"policy.predict_action_chunk: {chunk.shape[1]} steps, fewer than its {steps} executed")
    if not bool(torch.isfinite(chunk).all()):
        raise InputError("policy.predict_action_chunk: NaN or inf in the chunk")
    return chunk.detach()


def perturbed(chunk: Any, std: float, seed: Any) -> Any:
    """``chunk`` plus Gaussian noise of ``std`` (normalised units) drawn from ``seed``; the chunk itself at std 0."""
    if std <= 0:
        return chunk
    import torch

    noise = np.random.default_rng(seed).normal(0.0, std, tuple(chunk.shape))
    return chunk + torch.as_tensor(noise, dtype=chunk.dtype)


def physical_steps(postprocessor: Callable[[Any], Any] | None, chunk: Any, steps: int) -> np.ndarray:
    """A normalised (1, S, A) chunk -> its first ``steps`` actions (steps, A) in physical units.

    Raises:
        InputError: naming ``postprocessor`` when its output is not a finite (1, S, A) array.
    """
    out = postprocessor(chunk) if postprocessor is not None else chunk
    physical = np.asarray(out.detach().cpu().numpy() if hasattr(out, "detach") else out, dtype=np.float64)
    if physical.ndim != 3 or not np.all(np.isfinite(physical)):
        # A non-finite action must not reach a clip or a filter that could make it look like a valid one.
        raise InputError(f"postprocessor: expected a finite (1, S, A) chunk, got shape {physical.shape}")
    return physical[0, :steps]


class FilteredPolicy:
    """A LeRobot chunking policy whose chunks pass the safety filter before they run.

    Args:
        policy: The LeRobot policy (``PreTrainedPolicy``; in eval mode).
        scheduler: The :class:`~safefilter.Scheduler` that chooses among the candidates (its filter's K must be the
            policy's execution steps).
        state_from_observation: ``(observation) -> State``: the robot's state for the filter, from the raw
            observation batch the loop passes to :meth:`select_action` (joint positions [rad] at least).
        preprocessor: The policy's pre-processor (``make_pre_post_processors``); None: the batch goes in as it is.
        postprocessor: Its post-processor, which maps a whole chunk (1, S, A) to physical units; None: identity.
        to_filter: The policy's physical chunk (K, A) -> the filter's action space; None: the same space.
        from_filter: The inverse, applied to the chosen chunk before it is served; None: the same space.
        perturbation_std: Noise of candidates 1..N-1, in the normalised action units.
        seed: Seed of that noise (each chunk call draws from (seed, call index, candidate index)).
    """

    def __init__(
        self,
        policy: Any,
        scheduler: Any,
        state_from_observation: Callable[[dict[str, Any]], State],
        preprocessor: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        postprocessor: Callable[[Any], Any] | None = None,
        to_filter: ChunkMap | None = None,
        from_filter: ChunkMap | None = None,
        perturbation_std: float = 0.1,
        seed: int = 0,
    ) -> None:
        self.prediction_steps, self.execution_steps = chunk_steps(policy)
        self.policy = policy
        self.scheduler = scheduler
        self.state_from_observation = state_from_observation
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.to_filter = to_filter
        self.from_filter = from_filter
        self.perturbation_std = check_real(perturbation_std, "perturbation_std", 0.0)
        self.seed = int(seed)
        self.calls = 0
        self.last_decision: Any = None
        self._queue: deque[np.ndarray] = deque()

    def reset(self) -> None:
        """Start a new episode: empty the queue and reset the policy."""
        self._queue.clear()
        self.last_decision = None
        self.calls = 0
        self.policy.reset()

    def select_action(self, observation: dict[str, Any]) -> Any:
        """The next action, shape (1, A), as a float32 torch tensor in the policy's physical units."""
        import torch

        if not self._queue:
            self._queue.extend(self._decide(observation))
        return torch.as_tensor(self._queue.popleft(), dtype=torch.float32)[None]

    def _decide(self, observation: dict[str, Any]) -> np.ndarray:
        """One scheduler decision: the chosen chunk in physical units, (K, A)."""
        state = self.state_from_observation(observation)
        if not isinstance(state, State):
            raise InputError(f"state_from_observation: expected a safefilter.State, got {type(state).__name__}")
        normalised = self._predict(observation)
        call, self.calls = self.calls, self.calls + 1

        def sample(state: State, i: int) -> np.ndarray:
            chunk = normalised if i == 0 else perturbed(normalised, self.perturbation_std, (self.seed, call, i))
            physical = physical_steps(self.postprocessor, chunk, self.execution_steps)
            return physical if self.to_filter is None else np.asarray(self.to_filter(physical, state))

        decision = self.scheduler.step(sample, state)
        self.last_decision = decision
        chosen = np.asarray(decision.chunk, dtype=np.float64)
        return chosen if self.from_filter is None else np.asarray(self.from_filter(chosen, state), dtype=np.float64)

    def _predict(self, observation: dict[str, Any]) -> Any:
        """The policy's chunk for the observation, (1, S, A) in its normalised units."""
        import torch

        batch = self.preprocessor(observation) if self.preprocessor is not None else observation
        with torch.inference_mode():
            return checked_chunk(self.policy.predict_action_chunk(batch), self.execution_steps)
