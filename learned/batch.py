"""Verifier inputs: the batch record every backbone reads, and the recipe that turns observations into a state vector.

A :class:`ContextBatch` holds B contexts (instruction, image, proprioceptive state) each paired with one candidate
chunk. The N candidates of one planning step are N rows that share the same context.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
import torch

from safefilter.core import InputError, State, as_float_array

#: The state-spec key of the kinematic precheck's margins of each candidate (kinematic/features.py). Unlike the
#: other keys it belongs to the chunk, not to the state: it is the last piece of the state vector, one row each.
PRECHECK_FEATURES = "precheck_features"

# The modality names of the pooling masks, in the order of the pooled feature z = [z_text; z_image; z_state; z_action].
MODALITIES: tuple[str, ...] = ("text", "image", "state", "action")


@dataclass
class ContextBatch:
    """One batch of verifier inputs. B = batch size, K = chunk length, A = action dimension.

    Attributes:
        instructions: B language instructions ("" when there is none: the text modality then pools to zeros).
        states: (B, S) float32 state vectors, built by :class:`StateSpec`.
        chunks: (B, K, A) float32 candidate action chunks (EEDelta actions: [m], [rad], gripper).
        images: (B, H, W, 3) uint8 camera images, or None when the backbone uses no image.
        hidden_states: (B, T, D) hidden states computed outside (for :class:`HiddenStatesBackbone`), else None.
        masks: Modality masks ``{"text", "image", "state", "action"} -> (B, T)`` in {0, 1} that go with
            ``hidden_states``, else None.
    """

    instructions: list[str]
    states: torch.Tensor
    chunks: torch.Tensor
    images: torch.Tensor | None = None
    hidden_states: torch.Tensor | None = None
    masks: dict[str, torch.Tensor] | None = None

    def to(self, device: torch.device | str) -> ContextBatch:
        """A copy with every tensor on ``device`` (the instructions are shared)."""
        return replace(
            self,
            states=self.states.to(device),
            chunks=self.chunks.to(device),
            images=None if self.images is None else self.images.to(device),
            hidden_states=None if self.hidden_states is None else self.hidden_states.to(device),
            masks=None if self.masks is None else {name: mask.to(device) for name, mask in self.masks.items()},
        )

    def __len__(self) -> int:
        return int(self.chunks.shape[0])

    def validate(
        self, chunk_len: int | None = None, action_dim: int | None = None, state_dim: int | None = None
    ) -> None:
        """Check that the fields agree on B and, when given, on K, A and S.

        Raises:
            InputError: naming the first field whose type or shape is wrong.
        """
        if not isinstance(self.chunks, torch.Tensor) or self.chunks.ndim != 3:
            raise InputError(f"batch.chunks: expected a (B, K, A) tensor, got {_describe(self.chunks)}")
        batch_size = int(self.chunks.shape[0])
        if chunk_len is not None and self.chunks.shape[1] != chunk_len:
            raise InputError(f"batch.chunks: expected K = {chunk_len} actions per chunk, got {self.chunks.shape[1]}")
        if action_dim is not None and self.chunks.shape[2] != action_dim:
            raise InputError(f"batch.chunks: expected action dimension {action_dim}, got {self.chunks.shape[2]}")
        if not isinstance(self.instructions, (list, tuple)) or not all(isinstance(s, str) for s in self.instructions):
            raise InputError("batch.instructions: expected a list of str")
        if len(self.instructions) != batch_size:
            raise InputError(
                f"batch.instructions: expected {batch_size} strings (one per chunk), got {len(self.instructions)}"
            )
        if not isinstance(self.states, torch.Tensor) or self.states.ndim != 2 or self.states.shape[0] != batch_size:
            raise InputError(f"batch.states: expected a ({batch_size}, S) tensor, got {_describe(self.states)}")
        if state_dim is not None and self.states.shape[1] != state_dim:
            raise InputError(f"batch.states: expected state dimension S = {state_dim}, got {self.states.shape[1]}")
        if self.images is not None and (
            not isinstance(self.images, torch.Tensor)
            or self.images.ndim != 4
            or self.images.shape[0] != batch_size
            or self.images.shape[3] != 3
        ):
            raise InputError(
                f"batch.images: expected a ({batch_size}, H, W, 3) uint8 tensor, got {_describe(self.images)}"
            )


def _describe(value: object) -> str:
    if isinstance(value, torch.Tensor):
        return f"tensor of shape {tuple(value.shape)} and dtype {value.dtype}"
    return type(value).__name__


@dataclass(frozen=True)
class StateSpec:
    """Which observations make the state vector, in order.

    ``"joint_pos"`` is ``State.q``; ``"joint_vel"`` is ``State.obs["joint_vel"]`` when given, else ``State.dq``;
    every other key comes from ``State.obs`` at run time and from ``obs/<key>`` in rollout files. Each observation
    is flattened and the pieces are concatenated in the order of ``keys``. :data:`PRECHECK_FEATURES`, if named, is
    the last key: the precheck's margins of each candidate, which the filter computes and the rollout files record
    per candidate (``candidates/outcomes/precheck_features``); the ``*_from_state`` and ``*_from_obs`` methods build
    the state's part, the :attr:`context_keys`.

    Attributes:
        keys: Observation names, e.g. ``("joint_pos", "ee_pose", "object_poses", "goal")``.
    """

    keys: tuple[str, ...] = ("joint_pos", "ee_pose", "object_poses", "goal")

    def __post_init__(self) -> None:
        if isinstance(self.keys, str) or not all(isinstance(key, str) and key for key in self.keys):
            raise InputError(f"StateSpec.keys: expected a tuple of non-empty str, got {self.keys!r}")
        if len(set(self.keys)) != len(self.keys):
            raise InputError(f"StateSpec.keys: duplicate names in {self.keys!r}")
        if PRECHECK_FEATURES in self.keys[:-1]:
            raise InputError(f"StateSpec.keys: {PRECHECK_FEATURES!r} must be the last key, got {self.keys!r}")
        object.__setattr__(self, "keys", tuple(self.keys))

    @property
    def reads_precheck_features(self) -> bool:
        """Whether the state vector ends with the precheck's margins of each candidate."""
        return bool(self.keys) and self.keys[-1] == PRECHECK_FEATURES

    @property
    def context_keys(self) -> tuple[str, ...]:
        """The keys read from the state (or the file's ``obs``): every key but :data:`PRECHECK_FEATURES`."""
        return self.keys[:-1] if self.reads_precheck_features else self.keys

    def pieces_from_state(self, state: State) -> list[np.ndarray]:
        """The flattened observation of each key, read from a run-time :class:`State`.

        Raises:
            InputError: naming a key the state does not carry.
        """
        pieces = []
        for key in self.context_keys:
            if key == "joint_pos":
                value = state.q
            elif key in state.obs:  # e.g. the simulator's measured joint_vel, as its rollout files record it
                value = state.obs[key]
            elif key == "joint_vel" and state.dq is not None:
                value = state.dq
            else:
                raise InputError(
                    f"state.obs[{key!r}]: the verifier's state spec {self.context_keys} needs it, the state has "
                    f"obs keys {sorted(state.obs)}"
                )
            pieces.append(np.ravel(value))
        return pieces

    def vector_from_state(self, state: State) -> np.ndarray:
        """The state vector (S,) float32 of a run-time :class:`State`.

        Raises:
            InputError: naming a key the state does not carry.
        """
        pieces = self.pieces_from_state(state)
        return np.concatenate(pieces).astype(np.float32) if pieces else np.zeros(0, dtype=np.float32)

    def vector_from_obs(self, obs: Mapping[str, np.ndarray], t: int | np.ndarray) -> np.ndarray:
        """Row(s) ``t`` of each ``obs/<key>`` array, flattened and concatenated.

        Args:
            obs: Observation arrays of one episode, each (T+1, ...).
            t: One row index, or an integer array of M row indices.

        Returns:
            (S,) float32 for an int ``t``, (M, S) float32 for an array.

        Raises:
            InputError: naming a missing key or an out-of-range row.
        """
        rows = np.asarray(t)
        if not np.issubdtype(rows.dtype, np.integer):
            raise InputError(f"t: expected an int or an integer array, got dtype {rows.dtype}")
        pieces = []
        for key in self.context_keys:
            if key not in obs:
                raise InputError(f"obs[{key!r}]: the state spec {self.keys} needs it, the file has {sorted(obs)}")
            array = np.asarray(obs[key])
            if rows.size and (rows.min() < -array.shape[0] or rows.max() >= array.shape[0]):
                raise InputError(f"t: row {rows.max()} is out of range for obs[{key!r}] with {array.shape[0]} rows")
            selected = array[rows]
            pieces.append(selected.reshape(*rows.shape, -1))
        if not pieces:
            return np.zeros((*rows.shape, 0), dtype=np.float32)
        return np.concatenate(pieces, axis=-1).astype(np.float32)

    def sizes_from_state(self, state: State) -> tuple[int, ...]:
        """The flattened size of each key's observation (e.g. (9, 7, 28, 3)), e.g. for one state token per key."""
        return tuple(piece.size for piece in self.pieces_from_state(state))

    def sizes_from_obs(self, obs: Mapping[str, np.ndarray]) -> tuple[int, ...]:
        """The flattened size of each key's observation row in rollout ``obs`` arrays (T+1, ...)."""
        return tuple(int(np.prod(np.asarray(obs[key]).shape[1:], dtype=np.int64)) for key in self.context_keys)


def batch_from_state(
    chunks: np.ndarray,
    state: State,
    state_spec: StateSpec,
    chunk_len: int,
    action_dim: int,
    need_image: bool,
    precheck_features: np.ndarray | None = None,
) -> ContextBatch:
    """One batch of the N candidate chunks of one run-time state (all rows share the context).

    Args:
        chunks: (N, K, A) or (K, A) candidate chunks.
        state: The current state; its ``instruction`` may be None (the text then pools to zeros).
        state_spec: How to build the state vector.
        chunk_len: K expected by the model.
        action_dim: A expected by the model.
        need_image: Whether the backbone reads the image (then ``state.image`` must be (H, W, 3) uint8).
        precheck_features: (N, F) the precheck's margins of each chunk, when the spec reads them.

    Raises:
        InputError: on a wrong chunk shape, a non-finite value, a missing state key, a missing image, or missing
            precheck features.
    """
    array = np.asarray(chunks) if not isinstance(chunks, (str, bytes)) else chunks
    if isinstance(array, np.ndarray) and array.ndim == 2:
        array = array[None]
    array = as_float_array(array, "chunks", (None, chunk_len, action_dim))
    if array.shape[0] == 0:
        raise InputError("chunks: expected at least one candidate chunk, got N = 0")
    n = array.shape[0]
    vector = state_spec.vector_from_state(state)
    if not np.all(np.isfinite(vector)):
        raise InputError("state: the state vector holds NaN or inf")
    states = torch.from_numpy(vector)[None].expand(n, -1)
    if state_spec.reads_precheck_features:
        if precheck_features is None:
            raise InputError(
                "precheck_features: the verifier reads the precheck's margins of each chunk; pass them"
                " (safefilter.kinematic.features.features_of_many), as SafetyFilter does"
            )
        features = as_float_array(precheck_features, "precheck_features", (n, None)).astype(np.float32)
        states = torch.cat([states, torch.from_numpy(features)], dim=1)
    images = None
    if need_image:
        if state.image is None:
            raise InputError("state.image: the verifier's backbone reads the camera image, the state has none")
        image = np.asarray(state.image)
        if image.dtype != np.uint8:
            raise InputError(f"state.image: expected dtype uint8, got {image.dtype}")
        # A State's arrays are read-only; torch wants a tensor it may own, so the one image is copied.
        images = torch.from_numpy(image.copy())[None].expand(n, -1, -1, -1)
    instruction = state.instruction if state.instruction is not None else ""
    return ContextBatch(
        instructions=[instruction] * n,
        states=states,
        chunks=torch.from_numpy(array.astype(np.float32)),
        images=images,
    )
