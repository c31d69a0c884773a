"""The world-model protocol and the gate that keeps rejected chunks out of it.

A world model (the bundled learned dynamics model in :mod:`safefilter.learned.dynamics.model`, or a user's
video world model) imagines the state after a chunk. In the scheduler's imagine mode, only the chunk the
scheduler chose is ever imagined: a candidate the filter rejected, and a rollout the scheduler truncated, never
reach the model, which is what saves its compute (the paper's "Preemptive Compute Filtering").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from safefilter.core import InputError, State, as_float_array, check_int


@runtime_checkable
class WorldModel(Protocol):
    """Anything that predicts the state after executing a chunk.

    The chunk is in the filter's action space, shape (K, action_dim); the returned state is the one after its K
    steps (``t`` advanced by the model as it sees fit).
    """

    def predict(self, state: State, chunk: np.ndarray) -> State:
        """The state after executing ``chunk`` from ``state``."""
        ...


@dataclass
class GateCounter:
    """How many imagined chunks went to the world model, and how many the gate held back.

    Attributes:
        calls: ``predict`` calls made.
        gated: Steps whose chunk was held back (the filter rejected every candidate, or the rollout was truncated).
        candidates_rejected: Candidates that the filter rejected, none of which reached the model.
    """

    calls: int = 0
    gated: int = 0
    candidates_rejected: int = 0

    @property
    def saved(self) -> int:
        """World-model calls saved against imagining every candidate: rejected candidates plus gated steps."""
        return self.candidates_rejected + self.gated


def gated_predict(
    world_model: WorldModel,
    state: State,
    chunk: np.ndarray | None,
    admitted: bool,
    counter: GateCounter | None = None,
    candidates_rejected: int = 0,
) -> State | None:
    """Call ``world_model.predict(state, chunk)`` only for an admitted chunk.

    Args:
        world_model: The model to gate.
        state: The state the chunk starts from.
        chunk: The chunk the scheduler chose, or None.
        admitted: True when the scheduler admits ``chunk`` to imagination (it passed the filter, or it is the
            fallback choice and the rollout was not truncated).
        counter: Statistics to update, or None.
        candidates_rejected: How many candidates the filter rejected at this step (for ``counter``).

    Returns:
        The predicted state, or None when the gate held the chunk back.

    Raises:
        InputError: when the model returns something other than a :class:`~safefilter.State`.
    """
    if counter is not None:
        counter.candidates_rejected += int(candidates_rejected)
    if not admitted or chunk is None:
        if counter is not None:
            counter.gated += 1
        return None
    predicted = world_model.predict(state, np.array(chunk, dtype=np.float64, copy=True))
    if counter is not None:
        counter.calls += 1
    if not isinstance(predicted, State):
        raise InputError(f"world_model.predict: expected a safefilter.State, got {type(predicted).__name__}")
    return predicted


class StaticWorldModel:
    """The reference world model: nothing moves (x_{t+K} = x_t). A learned model must beat it.

    Args:
        K: Chunk length (t advances by K).
        action_dim: Width of a chunk's actions (7 for the EEDelta chunks of the task suite).
    """

    def __init__(self, K: int = 5, action_dim: int = 7) -> None:
        self.K = check_int(K, "K", minimum=1)
        self.action_dim = check_int(action_dim, "action_dim", minimum=1)

    @property
    def chunk_len(self) -> int:
        """K, the chunk length this model takes (checked against the verifier's by the scheduler)."""
        return self.K

    def predict(self, state: State, chunk: np.ndarray) -> State:
        as_float_array(chunk, "chunk", (self.K, self.action_dim))
        return State(
            q=state.q.copy(), image=state.image, instruction=state.instruction, t=state.t + self.K, obs=dict(state.obs)
        )
