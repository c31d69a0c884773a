"""Open-loop error of a world model against the simulator, with and without the safety filter's gate.

:func:`rollout_error` chains a model's predictions over an imagined horizon of H chunks from each planning step of
a recorded episode and compares them with the recorded states x_{t+K}, .., x_{t+HK}. :func:`gated_rollout_error`
does the same with the filter's per-chunk verdicts as a gate: a rejected chunk is never imagined, and it ends its
imagined rollout. Any object with the ``WorldModel`` shape (``predict(state, chunk) -> State``) can be measured;
:class:`~safefilter.scheduler.world_model.StaticWorldModel` (nothing moves) is the reference a learned model has to
beat.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from safefilter.core import InputError, State, check_int
from safefilter.learned.dynamics.data import PathLike, Track, read_tracks
from safefilter.learned.dynamics.features import valid_quaternions

#: The revolute arm joints the joint error is measured on (the Panda's two finger joints are prismatic, in [m]).
ARM_JOINTS = 7
METRICS = ("ee_position_m", "object_position_m", "joint_rad")


@dataclass
class RolloutErrorReport:
    """Open-loop errors of chained predictions, per imagined chunk h = 1..H.

    Attributes:
        K: Chunk length.
        horizon_chunks: H.
        windows: Imagined rollouts started.
        calls: ``predict`` calls made (or, gated, that would be made).
        samples: metric → H arrays of per-rollout errors at step h (rollouts still imagined at h). Metrics:
            ``ee_position_m`` ‖p̂_ee − p_ee‖ [m]; ``object_position_m`` max over the tracked objects of ‖p̂ − p‖ [m]
            (the worst object; rollouts without objects are left out); ``joint_rad`` ‖q̂ − q‖ over the 7 arm joints
            [rad].
    """

    K: int
    horizon_chunks: int
    windows: int
    calls: int
    samples: dict[str, list[np.ndarray]]

    def count(self, metric: str) -> np.ndarray:
        """Samples per step, shape (H,)."""
        return np.array([len(s) for s in self.samples[metric]])

    def mean(self, metric: str) -> np.ndarray:
        """Mean error per step, shape (H,) (NaN where no rollout reached the step)."""
        return np.array([float(np.mean(s)) if len(s) else math.nan for s in self.samples[metric]])

    def p90(self, metric: str) -> np.ndarray:
        """90th percentile of the error per step, shape (H,) (NaN where no rollout reached the step)."""
        return np.array([float(np.percentile(s, 90)) if len(s) else math.nan for s in self.samples[metric]])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: per metric, mean, p90 and count per step (NaN as None)."""

        def clean(values: np.ndarray) -> list[float | None]:
            return [None if math.isnan(v) else float(v) for v in values]

        out: dict[str, Any] = {"K": self.K, "horizon_chunks": self.horizon_chunks, "windows": self.windows}
        out["calls"] = self.calls
        for metric in METRICS:
            out[metric] = {
                "mean": clean(self.mean(metric)),
                "p90": clean(self.p90(metric)),
                "n": self.count(metric).tolist(),
            }
        return out

    def table(self) -> str:
        """Markdown table: one row per imagined chunk."""
        lines = [
            "| chunk h | steps | ee pos mean [mm] | ee pos p90 [mm] | object pos mean [mm] | object pos p90 [mm] "
            "| joints mean [rad] | joints p90 [rad] | n |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        columns = [self.mean("ee_position_m") * 1e3, self.p90("ee_position_m") * 1e3]
        columns += [self.mean("object_position_m") * 1e3, self.p90("object_position_m") * 1e3]
        columns += [self.mean("joint_rad"), self.p90("joint_rad")]
        counts = self.count("ee_position_m")
        for h in range(self.horizon_chunks):
            cells = [f"{columns[0][h]:.1f}", f"{columns[1][h]:.1f}", f"{columns[2][h]:.1f}", f"{columns[3][h]:.1f}"]
            cells += [f"{columns[4][h]:.4f}", f"{columns[5][h]:.4f}"]
            lines.append(f"| {h + 1} | {(h + 1) * self.K} | " + " | ".join(cells) + f" | {counts[h]} |")
        return "\n".join(lines)


def _step_errors(
    predicted: State, joint_pos: np.ndarray, ee_pose: np.ndarray, object_poses: np.ndarray
) -> dict[str, float | None]:
    """Errors of one predicted state against the recorded one (see :class:`RolloutErrorReport`)."""
    if "ee_pose" not in predicted.obs or "object_poses" not in predicted.obs:
        raise InputError("model.predict: expected a State with obs 'ee_pose' and 'object_poses'")
    ee_error = float(np.linalg.norm(predicted.obs["ee_pose"][:3] - ee_pose[:3]))
    joint_error = float(np.linalg.norm(predicted.q[:ARM_JOINTS] - joint_pos[:ARM_JOINTS]))
    slots = object_poses.reshape(-1, 7)
    predicted_slots = predicted.obs["object_poses"].reshape(-1, 7)
    valid = valid_quaternions(slots[:, 3:])
    object_error = (
        float(np.max(np.linalg.norm(predicted_slots[valid, :3] - slots[valid, :3], axis=1))) if valid.any() else None
    )
    values = [ee_error, joint_error] + ([] if object_error is None else [object_error])
    if not all(math.isfinite(v) for v in values):
        raise FloatingPointError("model.predict: a prediction is not finite")
    return {"ee_position_m": ee_error, "object_position_m": object_error, "joint_rad": joint_error}


def _check_horizon(horizon_chunks: int, K: int) -> None:
    check_int(horizon_chunks, "horizon_chunks", minimum=1)
    check_int(K, "K", minimum=1)


def _imagined_errors(
    model: Any, track: Track, start_chunk: int, horizon_chunks: int, K: int
) -> list[dict[str, float | None]]:
    """Chain ``model.predict`` over H executed chunks from planning step start_chunk·K; errors per step."""
    t = start_chunk * K
    state = State(
        q=track.joint_pos[t],
        instruction=track.instruction,
        t=t,
        obs={"ee_pose": track.ee_pose[t], "object_poses": track.object_poses[t], "goal": track.goal[t]},
    )
    errors = []
    for h in range(horizon_chunks):
        begin = t + h * K
        state = model.predict(state, track.actions[begin : begin + K])
        end = begin + K
        errors.append(_step_errors(state, track.joint_pos[end], track.ee_pose[end], track.object_poses[end]))
    return errors


def _report(K: int, horizon_chunks: int, rollouts: list[list[dict[str, float | None]]]) -> RolloutErrorReport:
    samples: dict[str, list[np.ndarray]] = {}
    for metric in METRICS:
        per_step: list[list[float]] = [[] for _ in range(horizon_chunks)]
        for errors in rollouts:
            for h, step in enumerate(errors):
                if step[metric] is not None:
                    per_step[h].append(float(step[metric]))  # type: ignore[arg-type]
        samples[metric] = [np.array(values) for values in per_step]
    calls = sum(len(errors) for errors in rollouts)
    return RolloutErrorReport(K=K, horizon_chunks=horizon_chunks, windows=len(rollouts), calls=calls, samples=samples)


def _all_rollouts(
    model: Any,
    paths: PathLike | Sequence[PathLike],
    horizon_chunks: int,
    episodes: Sequence[int] | None,
    K: int,
    progress: bool,
) -> list[tuple[Track, int, list[dict[str, float | None]]]]:
    """(track, start chunk, errors) of every full H-chunk window starting at a planning step."""
    out = []
    tracks = read_tracks(paths, episodes)
    for track in tqdm(tracks, desc="rollout error", unit="episode", disable=not progress):
        for start_chunk in range(track.T // K - horizon_chunks + 1):
            out.append((track, start_chunk, _imagined_errors(model, track, start_chunk, horizon_chunks, K)))
    return out


def rollout_error(
    model: Any,
    paths: PathLike | Sequence[PathLike],
    horizon_chunks: int = 10,
    episodes: Sequence[int] | None = None,
    K: int = 5,
    progress: bool = False,
) -> RolloutErrorReport:
    """Open-loop prediction error of a world model against the simulator's recorded states.

    From every planning step t = 0, K, 2K, .. of every episode with t + H K ≤ T, the model's predictions are chained
    over the H executed chunks a_{t+hK}..a_{t+(h+1)K-1}, h = 0..H-1 (each prediction feeds the next), and compared
    with the recorded x_{t+(h+1)K}:

    .. math::

        e^{ee}_h = \\lVert \\hat p^{ee}_{t+hK} - p^{ee}_{t+hK} \\rVert, \\quad
        e^{obj}_h = \\max_{j\\ \\mathrm{tracked}} \\lVert \\hat p^{j}_{t+hK} - p^{j}_{t+hK} \\rVert, \\quad
        e^{q}_h = \\lVert \\hat q^{arm}_{t+hK} - q^{arm}_{t+hK} \\rVert

    Args:
        model: Anything with ``predict(state, chunk) -> State`` (the WorldModel protocol).
        paths: Rollout files.
        horizon_chunks: H, imagined chunks per rollout.
        episodes: Global episode indices to use (all when None), e.g. a trained model's ``meta["val_episodes"]``.
        K: Chunk length.
        progress: Show a tqdm progress bar over episodes.

    Returns:
        The errors per step (every rollout reaches every step: the population is the same at each h).

    Raises:
        InputError: On bad arguments, files, or a model whose predictions lack ``ee_pose`` / ``object_poses``.
    """
    _check_horizon(horizon_chunks, K)
    rollouts = _all_rollouts(model, paths, horizon_chunks, episodes, K, progress)
    return _report(K, horizon_chunks, [errors for _, _, errors in rollouts])


@dataclass
class GatedRolloutReport:
    """World-model calls and errors with and without the safety filter's gate.

    Attributes:
        ungated: Every chunk imagined (each rollout has H calls).
        gated: Only admitted chunks imagined; a rollout stops at its first rejected chunk.
        truncated_windows: Rollouts that stopped before H chunks.
    """

    ungated: RolloutErrorReport
    gated: RolloutErrorReport
    truncated_windows: int

    @property
    def calls_saved(self) -> int:
        return self.ungated.calls - self.gated.calls

    @property
    def fraction_saved(self) -> float:
        return self.calls_saved / self.ungated.calls if self.ungated.calls else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "calls_ungated": self.ungated.calls,
            "calls_gated": self.gated.calls,
            "calls_saved": self.calls_saved,
            "fraction_saved": self.fraction_saved,
            "truncated_windows": self.truncated_windows,
            "ungated": self.ungated.to_dict(),
            "gated": self.gated.to_dict(),
        }


def _admitted_flags(admitted: Mapping[int, Any] | Sequence[Any], track: Track, K: int) -> np.ndarray:
    """The per-chunk admitted flags of one episode, validated."""
    try:
        flags = admitted[track.episode]  # type: ignore[index]
    except (KeyError, IndexError):
        raise InputError(f"admitted: no entry for episode {track.episode}") from None
    flags = np.asarray(flags)
    allowed = {track.T // K, math.ceil(track.T / K)}
    if flags.dtype != bool or flags.ndim != 1 or len(flags) not in allowed:
        raise InputError(
            f"admitted[{track.episode}]: expected a bool array with one entry per chunk ({sorted(allowed)} entries for "
            f"T = {track.T}), got dtype {flags.dtype} shape {flags.shape}"
        )
    return flags


def gated_rollout_error(
    model: Any,
    paths: PathLike | Sequence[PathLike],
    admitted: Mapping[int, Any] | Sequence[Any],
    horizon_chunks: int = 10,
    episodes: Sequence[int] | None = None,
    K: int = 5,
    progress: bool = False,
) -> GatedRolloutReport:
    """:func:`rollout_error` with and without the gate: rejected chunks are never imagined.

    Gated, an imagined rollout from planning step t runs over its leading admitted chunks and stops at the first
    rejected one: the world model is not called on it, and the states after it would follow a chunk the robot never
    executes. Without the gate every one of the H chunks is imagined. The gated errors are those of the ungated chain
    on the admitted prefix (the same calls, so the same predictions for a deterministic model).

    Args:
        model: Anything with ``predict(state, chunk) -> State``.
        paths: Rollout files.
        admitted: Per global episode index, a bool array over its chunks c = 0, 1, .. (chunk c is a_{cK}..
            a_{cK+K-1}; T // K entries, or one more for a last partial chunk): the safety filter's verdict. A
            sequence must cover every episode; a mapping, every evaluated one.
        horizon_chunks: H.
        episodes: Global episode indices to use (all when None).
        K: Chunk length.
        progress: Show a tqdm progress bar.

    Returns:
        Calls and errors with and without the gate.

    Raises:
        InputError: On bad arguments, files or ``admitted`` entries.
    """
    _check_horizon(horizon_chunks, K)
    if not isinstance(admitted, (Mapping, Sequence)) or isinstance(admitted, (str, bytes)):
        raise InputError(
            f"admitted: expected a mapping or sequence episode -> bool array, got {type(admitted).__name__}"
        )
    # Validate every flag array before spending model calls.
    flags = {track.episode: _admitted_flags(admitted, track, K) for track in read_tracks(paths, episodes)}
    rollouts = _all_rollouts(model, paths, horizon_chunks, episodes, K, progress)
    gated, truncated = [], 0
    for track, start_chunk, errors in rollouts:
        window = flags[track.episode][start_chunk : start_chunk + horizon_chunks]
        imagined = int(np.argmin(window)) if not window.all() else horizon_chunks
        truncated += imagined < horizon_chunks
        gated.append(errors[:imagined])
    ungated_report = _report(K, horizon_chunks, [errors for _, _, errors in rollouts])
    return GatedRolloutReport(
        ungated=ungated_report, gated=_report(K, horizon_chunks, gated), truncated_windows=truncated
    )
