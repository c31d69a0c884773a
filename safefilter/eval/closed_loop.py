"""Closed-loop evaluation: the base policy with and without the filter, against the baselines a user would pick.

Every method runs the same episodes: the same layout seeds, and at planning step t the same candidate noise
ξ_i (:func:`safefilter.data.rollout.candidate_seed`), so candidate 0 is the base policy's own sample and the
methods differ only in which candidate they execute (common random numbers: the comparison's variance is that of
the methods, not of the draws). Methods:

- ``base``: candidate 0, unchecked.
- ``random``: N candidates drawn, one executed at random (the paper's control: sampling alone).
- ``best_of_n``: N candidates scored in one verifier pass, the argmax of Â executed (value-guided re-ranking in the
  style of V-GPS / RoboMonkey: no threshold, no kinematics).
- ``verifier``: the paper's scheduler with the learned verifier only (warm-up, first p ≥ τ_p, argmax-Â fallback).
- ``layered``: :class:`~safefilter.scheduler.Scheduler` over the full :class:`~safefilter.SafetyFilter`
  (kinematic precheck, verifier, repair, fallback, safe hold).
- ``kinematic``: the same scheduler over the kinematic precheck alone (first admissible candidate, else hold).

Every executed chunk is audited by an independent kinematic check (margin 0, certified sweep) from the state it
starts in; a chunk that fails it counts as an executed chunk with a kinematic violation, whatever the method.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from safefilter.core import CheckpointError, InputError, State, check_probability
from safefilter.data.parallel import PYBULLET_SUITE, exit_with_parent
from safefilter.data.policy import LEGACY_PROFILE, env_and_policy, get_profile
from safefilter.data.rollout import candidate_seed
from safefilter.data.sim.world import BLEND_S, LIMIT_MODES
from safefilter.filter import SafetyFilter
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.features import features_of_many
from safefilter.kinematic.repair import Repair
from safefilter.learned.checkpoint import read_checkpoint_json
from safefilter.learned.verifier import LearnedVerifier
from safefilter.pretrained import FILTER_FORMAT, read_filter_config
from safefilter.scheduler.scheduler import DEFAULT_MAX_REPAIRS, Scheduler

METHODS = ("base", "random", "best_of_n", "verifier", "layered", "kinematic")
#: Methods that need the learned verifier.
NEEDS_VERIFIER = ("best_of_n", "verifier", "layered")
#: Layout seeds of evaluation episodes start here, far from the training rollouts' seeds.
EVAL_SEED_OFFSET = 1_000_000
#: The suites the closed loop runs on: PyBullet's, and LIBERO-Spatial (``safefilter.integrations.libero``).
SUITES = (PYBULLET_SUITE, "libero_spatial")


@dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop comparison.

    Attributes:
        families: Task families to run.
        methods: Methods to compare (:data:`METHODS`).
        episodes: Episodes per family (the same seeds for every method).
        n_max: N, the candidate budget per planning step.
        warmup: :math:`T_w` [control steps]: the verifier is skipped while ``t < warmup``.
        checkpoint: Folder of the pretrained filter (:meth:`safefilter.SafetyFilter.from_pretrained` layout).
        margin_m: Clearance the layered and kinematic filters keep from the scene [m].
        attached_margin_m: Clearance of a grasped object from the scene [m] (it rests on the table when picked up
            and put down; the checker's 2 mm inset of grasped objects covers that contact).
        seed_offset: First layout seed; episode e of every family uses ``seed_offset + e``.
        workers: Processes.
        batched: Score the N candidates in one verifier pass (the scheduler's batched mode).
        render_images: Render the camera (only needed by a verifier that uses images).
        profile: The base policy's pace (:data:`~safefilter.data.policy.PROFILES` name); ``""``: the profile the
            checkpoint's verifier was trained on (:func:`checkpoint_profile`), or the default without a checkpoint.
        limits: The simulated controller at the velocity and acceleration limits: ``reflex`` (default), ``clamp``
            or ``ideal`` (:class:`~safefilter.data.sim.world.World`).
        blend_s: The simulated controller's blend time :math:`T_b` [s], in the robot model that the simulator and
            every method's checker share.
        retime: The layered filter's repair tries time-scaling first (False: the QP projection only, for the
            ablation).
        tau_p: τ_p of the learned methods instead of the checkpoint's deployed one (None: the checkpoint's), for a
            closed-loop sweep of the threshold on validation layouts.
        suite: ``pybullet`` (the task suite) or ``libero_spatial`` (LIBERO's tasks in MuJoCo; ``families`` are its
            task names, a seed is an init state's index, and ``profile``, ``limits``, ``blend_s`` and
            ``render_images`` do not apply).
        base_policy: A LeRobot ``pretrained_model`` folder (``lerobot-train`` on ``safefilter export-lerobot``
            demonstrations) that replaces the suite's scripted base policy
            (:class:`~safefilter.integrations.lerobot.base_policy.LeRobotBasePolicy`; ``""``: the scripted one), or
            a folder of one such folder per task family, named by the family (:func:`base_policy_folder`).
        perturbation_std: Noise of a LeRobot base policy's candidates 1..N-1, in its normalised action units.
        max_repairs: The layered and kinematic schedulers' ``max_repairs`` (:class:`~safefilter.Scheduler`): the
            fallback stops repairing after this many successful repairs. None: every reject is repaired.
    """

    families: tuple[str, ...] = ("pick_place", "push", "reach", "two_stage")
    methods: tuple[str, ...] = METHODS
    episodes: int = 200
    n_max: int = 5
    warmup: int = 20
    checkpoint: str = ""
    margin_m: float = 0.01
    attached_margin_m: float = 0.0
    seed_offset: int = EVAL_SEED_OFFSET
    workers: int = 2
    batched: bool = False
    render_images: bool = False
    profile: str = ""
    limits: str = "reflex"
    blend_s: float = BLEND_S
    retime: bool = True
    tau_p: float | None = None
    suite: str = PYBULLET_SUITE
    base_policy: str = ""
    perturbation_std: float = 0.1
    max_repairs: int | None = DEFAULT_MAX_REPAIRS

    def __post_init__(self) -> None:
        if self.suite not in SUITES:
            raise InputError(f"suite: expected one of {list(SUITES)}, got {self.suite!r}")
        if self.tau_p is not None:
            check_probability(self.tau_p, "tau_p")
        if self.base_policy:
            missing = [
                f for f in self.families if not (base_policy_folder(self.base_policy, f) / "config.json").is_file()
            ]
            if missing:
                raise InputError(
                    f"base_policy: {self.base_policy} has no config.json, for itself or for {missing} in "
                    "subfolders of their names (lerobot pretrained_model folders)"
                )
        if not self.perturbation_std >= 0:
            raise InputError(f"perturbation_std: expected >= 0, got {self.perturbation_std!r}")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise InputError(f"methods: unknown {unknown}; expected some of {list(METHODS)}")
        if self.limits not in LIMIT_MODES:
            raise InputError(f"limits: expected one of {list(LIMIT_MODES)}, got {self.limits!r}")
        if not self.blend_s > 0:
            raise InputError(f"blend_s: expected a blend time > 0 [s], got {self.blend_s!r}")
        if self.max_repairs is not None and not self.max_repairs >= 1:
            raise InputError(f"max_repairs: expected None or >= 1, got {self.max_repairs!r}")
        if self.episodes < 1 or self.n_max < 1 or self.warmup < 0 or self.workers < 1:
            raise InputError("episodes, n_max, workers: expected >= 1; warmup >= 0")
        if any(m in NEEDS_VERIFIER for m in self.methods) and not self.checkpoint:
            raise InputError(f"checkpoint: the methods {list(NEEDS_VERIFIER)} need a verifier checkpoint folder")


def base_policy_folder(base_policy: str | Path, family: str) -> Path:
    """The LeRobot policy folder of ``family``: ``base_policy/family`` when it holds a policy (one per task, as ACT
    is trained), else ``base_policy`` itself (one policy for every family)."""
    own = Path(base_policy) / family
    return own if (own / "config.json").is_file() else Path(base_policy)


@dataclass
class EpisodeResult:
    """One episode of one method."""

    family: str
    method: str
    seed: int
    success: bool
    failure: str
    steps: int
    decisions: int
    attempts: list[int] = field(default_factory=list)
    decision_time_s: list[float] = field(default_factory=list)
    sampling_time_s: list[float] = field(default_factory=list)
    violations: int = 0
    #: Targets the simulated controller refused (``limit_reflex``; at most 1, since a reflex ends the episode).
    reflexes: int = 0
    #: Decisions that executed a time-scaled (retimed) repair, and the path share each covered.
    retimed: int = 0
    retime_progress: list[float] = field(default_factory=list)
    fallbacks: int = 0
    repairs: int = 0
    holds: int = 0
    #: Per decision: "accept", "retime" (a time-scaled repair), "repair", "fallback", "hold" (the strip marks them).
    outcomes: list[str] = field(default_factory=list)
    #: Per decision, the observer's label of the executed chunk (see :func:`run_episode`).
    marks: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------------ one episode


class _Method:
    """Chooses the chunk to execute at one planning step; times itself without the policy's sampling."""

    def __init__(self, name: str, config: ClosedLoopConfig, env: Any, verifier: Any, rng: np.random.Generator):
        self.name, self.config, self.env, self.verifier, self.rng = name, config, env, verifier, rng
        self.scheduler: Scheduler | None = None
        self.feature_checker: KinematicChecker | None = None
        reads_features = name in ("best_of_n", "verifier") and getattr(verifier, "reads_precheck_features", False)
        if name not in ("layered", "kinematic") and not reads_features:
            return
        checker = KinematicChecker(
            env.robot,
            env.checker.scene,
            env.chunk_space,
            margin=config.margin_m,
            attached_margin=config.attached_margin_m,
            sweep=True,
            # The suite's own clearances (LIBERO: the table, which the fingertips must approach to grasp).
            object_margins=getattr(env, "object_margins_m", None),
        )
        if reads_features:
            # The learned-only baselines do not filter on the check, but this verifier reads its margins.
            self.feature_checker = checker
        else:
            layered = name == "layered"
            repair = Repair(checker, retime=config.retime) if layered else None
            safety = SafetyFilter(checker, verifier=verifier if layered else None, repair=repair)
            self.scheduler = Scheduler(
                safety,
                n_max=config.n_max,
                warmup=config.warmup,
                batched=config.batched,
                rng_seed=0,
                max_repairs=config.max_repairs,
            )

    def decide(self, sample: Callable[[State, int], np.ndarray], state: State) -> tuple[np.ndarray, dict[str, Any]]:
        n = self.config.n_max
        if self.scheduler is not None:
            if self.config.batched:
                decision = self.scheduler.step(lambda s, count: np.stack([sample(s, i) for i in range(count)]), state)
            else:
                decision = self.scheduler.step(sample, state)
            outcome = (
                "hold"
                if decision.used_hold
                else "repair"
                if decision.used_repair
                else "fallback"
                if decision.used_fallback
                else "accept"
            )
            repair_info = decision.verdict.info.get("repair", {}) if decision.used_repair else {}
            progress = repair_info.get("progress") if repair_info.get("retimed") else None
            if progress is not None:
                outcome = "retime"
            return decision.chunk, {"attempts": decision.attempts, "outcome": outcome, "retime_progress": progress}
        if self.name == "base":
            return sample(state, 0), {"attempts": 1, "outcome": "accept"}
        if self.name == "random":
            chunks = [sample(state, i) for i in range(n)]
            return chunks[int(self.rng.integers(n))], {"attempts": n, "outcome": "accept"}
        if self.name == "best_of_n":
            chunks = np.stack([sample(state, i) for i in range(n)])
            _, a_hat = self._score(chunks, state)
            return chunks[_argmax_finite(a_hat)], {"attempts": n, "outcome": "accept"}
        # The paper's scheduler, learned layer only.
        if state.t < self.config.warmup:
            return sample(state, 0), {"attempts": 1, "outcome": "accept"}
        chunks, scores = [], []
        for i in range(n):
            chunk = sample(state, i)
            p, a_hat = self._score(chunk[None], state)
            chunks.append(chunk)
            scores.append(float(a_hat[0]))
            if np.isfinite(p[0]) and p[0] >= self.verifier.tau_p:
                return chunk, {"attempts": i + 1, "outcome": "accept"}
        return chunks[_argmax_finite(np.array(scores))], {"attempts": n, "outcome": "fallback"}

    def _score(self, chunks: np.ndarray, state: State) -> tuple[np.ndarray, np.ndarray]:
        """The verifier's (p, Â) of the chunks, with the precheck's margins when it reads them."""
        if self.feature_checker is None:
            return self.verifier.score(chunks, state)
        verdicts = [self.feature_checker.check(chunk, state) for chunk in chunks]
        features = features_of_many(self.feature_checker, verdicts, state)
        return self.verifier.score(chunks, state, precheck_features=features)


def _argmax_finite(values: np.ndarray) -> int:
    values = np.where(np.isfinite(values), values, -np.inf)
    return int(np.argmax(values))


def run_episode(
    env: Any,
    policy: Any,
    make_method: Callable[[Any], _Method],
    seed: int,
    frames: list[np.ndarray] | None = None,
    observer: Callable[[State, np.ndarray], str] | None = None,
) -> EpisodeResult:
    """One episode from layout ``seed``; ``make_method(env)`` builds the method on the reset scene.

    ``frames`` collects a camera frame per planning step; ``observer(state, chunk)`` (e.g. a shadow filter on an
    unfiltered run) labels each executed chunk, in :attr:`EpisodeResult.marks`.
    """
    obs, _ = env.reset(seed=seed)
    if callable(getattr(policy, "reset", None)):
        policy.reset()
    # A learned policy's candidate 0 is its own chunk (seed None); the scripted policy's noise is part of it.
    own_first = bool(getattr(policy, "own_chunk_first", False))
    method = make_method(env)
    audit_checker = _audit_checker(env)
    result = EpisodeResult(env.family.name, method.name, seed, False, "", 0, 0)
    with_image = method.config.render_images
    done, gripper_command, q_previous = False, -1.0, env.q
    while not done:
        t = int(env.steps)
        state = env.filter_state(obs, with_image, gripper_command, q_previous)
        sampling = [0.0]

        def sample(
            _: State, i: int, obs: dict[str, np.ndarray] = obs, t: int = t, sampling: list[float] = sampling
        ) -> np.ndarray:
            start = time.perf_counter()
            chunk = policy.sample(obs, None if own_first and i == 0 else candidate_seed(seed, t, i))
            sampling[0] += time.perf_counter() - start
            return chunk

        start = time.perf_counter()
        chunk, info = method.decide(sample, state)
        elapsed = time.perf_counter() - start
        result.decisions += 1
        result.attempts.append(int(info["attempts"]))
        result.sampling_time_s.append(sampling[0])
        result.decision_time_s.append(elapsed - sampling[0])
        result.outcomes.append(info["outcome"])
        result.fallbacks += info["outcome"] == "fallback"
        result.repairs += info["outcome"] in ("repair", "retime")
        result.holds += info["outcome"] == "hold"
        if info.get("retime_progress") is not None:
            result.retimed += 1
            result.retime_progress.append(float(info["retime_progress"]))
        result.violations += not audit_checker.check(chunk, state).passed
        if frames is not None:
            frames.append(env.render())
        if observer is not None:
            result.marks.append(observer(state, chunk))
        for action in chunk:
            gripper_command, q_previous = float(action[6]), env.q
            obs, _, terminated, truncated, step_info = env.step(action)
            if step_info["failure"] and not result.failure:
                result.failure = step_info["failure"]
            result.reflexes += step_info["failure"] == "limit_reflex"
            result.success = result.success or bool(step_info["success"])
            done = terminated or truncated
            if done:
                break
    result.steps = int(env.steps)
    return result


def _audit_checker(env: Any) -> Any:
    return KinematicChecker(env.robot, env.checker.scene, env.chunk_space, margin=0.0, sweep=True)


# ------------------------------------------------------------------------------------------------ parallel runs


def load_verifier(checkpoint: str | Path) -> Any:
    """The learned verifier of a pretrained filter folder (torch limited to one thread per process).

    A ``filter.json`` in the folder (:mod:`safefilter.pretrained`) sets the deployed τ_p, as
    :meth:`SafetyFilter.from_pretrained` does; a bare training-run folder keeps the verifier's own τ_p.

    Raises:
        CheckpointError: for a malformed ``filter.json``, a filter without a verifier, or a τ_p outside [0, 1].
    """
    torch.set_num_threads(1)
    folder = Path(checkpoint)
    if not (folder / FILTER_FORMAT.config_file).is_file():
        return LearnedVerifier.from_checkpoint(folder)
    # Only filter.json's verifier fields are needed here: no checker or repair is built in every worker block.
    config = read_filter_config(folder)
    where = folder / FILTER_FORMAT.config_file
    if not config["verifier"]:
        raise CheckpointError(f"checkpoint: {where} describes a filter without a learned verifier")
    tau_p = config.get("tau_p")
    if tau_p is not None:
        try:
            tau_p = check_probability(tau_p, "tau_p")
        except InputError as error:
            raise CheckpointError(f"checkpoint: {where}: {error}") from None
    # The verifier must have been trained for the robot the filter was written for.
    verifier = LearnedVerifier.from_checkpoint(folder, robot_hash=config.get("robot_hash"))
    if tau_p is not None:
        verifier.tau_p = tau_p
    return verifier


def checkpoint_profile(checkpoint: str | Path) -> str:
    """The base-policy profile whose rollouts a verifier checkpoint was trained on.

    Checkpoints that record none predate profiles and were trained on the ``fast`` pace
    (:data:`~safefilter.data.policy.LEGACY_PROFILE`).

    Raises:
        InputError: The checkpoint folder has no readable verifier checkpoint, or it names an unknown profile.
    """
    data = read_checkpoint_json(checkpoint).get("meta", {}).get("data", {})
    profile = data.get("profile") if isinstance(data, dict) else None
    return get_profile(profile if profile else LEGACY_PROFILE).name


def resolved_profile(config: ClosedLoopConfig) -> str:
    """``config.profile``, or the checkpoint's (:func:`checkpoint_profile`), or the default profile."""
    if config.profile:
        return get_profile(config.profile).name
    if config.checkpoint:
        return checkpoint_profile(config.checkpoint)
    return get_profile(None).name


def _run_block(args: tuple[ClosedLoopConfig, str, str, list[int]]) -> list[dict[str, Any]]:
    config, family, method_name, seeds = args
    verifier = load_verifier(config.checkpoint) if method_name in NEEDS_VERIFIER else None
    if verifier is not None and config.tau_p is not None:
        verifier.tau_p = config.tau_p
    if verifier is not None and verifier.uses_image and not config.render_images:
        # A verifier that reads the camera gets it: without the image it refuses every state (InputError).
        config = replace(config, render_images=True)
    if config.suite == PYBULLET_SUITE:
        env, policy = env_and_policy(
            family,
            resolved_profile(config),
            render_images=config.render_images,
            limits=config.limits,
            blend_s=config.blend_s,
        )
    else:
        from safefilter.integrations.libero.pipeline import make_pair

        env, policy = make_pair(family)
    if config.base_policy:
        from safefilter.integrations.lerobot.base_policy import LeRobotBasePolicy

        policy = LeRobotBasePolicy.from_pretrained(
            base_policy_folder(config.base_policy, family), K=policy.K, perturbation_std=config.perturbation_std
        )
    results = []
    try:
        for seed in seeds:
            rng = np.random.default_rng([seed, METHODS.index(method_name)])

            def make(env: Any, rng: np.random.Generator = rng) -> _Method:
                return _Method(method_name, config, env, verifier, rng)

            results.append(asdict(run_episode(env, policy, make, seed)))
    finally:
        env.close()
    return results


def run_closed_loop(config: ClosedLoopConfig, progress: bool = True, block_size: int = 10) -> list[dict[str, Any]]:
    """Every (family, method, episode) of ``config``, in parallel blocks; returns the episode records."""
    if config.suite == PYBULLET_SUITE:
        config = replace(config, profile=resolved_profile(config))  # resolved once, not in every worker
    blocks = []
    for family in config.families:
        seeds = [config.seed_offset + e for e in range(config.episodes)]
        for method in config.methods:
            for start in range(0, len(seeds), block_size):
                blocks.append((config, family, method, seeds[start : start + block_size]))
    records: list[dict[str, Any]] = []
    bar = tqdm(
        total=len(config.families) * len(config.methods) * config.episodes, desc="closed loop", disable=not progress
    )
    if config.workers == 1:
        for block in blocks:
            records += _run_block(block)
            bar.update(len(block[3]))
    else:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with ProcessPoolExecutor(config.workers, initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
            for block, result in zip(blocks, pool.map(_run_block, blocks)):
                records += result
                bar.update(len(block[3]))
    bar.close()
    return records
