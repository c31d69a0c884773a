"""Pretrained filter folders: ``filter.json`` (the face's checkpoint format), its scene and a verifier checkpoint.

A folder holds ``filter.json``, a :mod:`safefilter.io` checkpoint document of format :data:`FILTER_FORMAT` (robot
preset and model hash, action space, scene, margins, thresholds, repair, whether a verifier is present), an
optional ``scene.toml`` and, when ``"verifier": true``, the learned verifier's checkpoint. :func:`write_filter_config`
writes ``filter.json``, :func:`ship_filter` a whole folder from a training run, and :func:`filter_parts` reads one
back for :meth:`SafetyFilter.from_pretrained <safefilter.filter.SafetyFilter.from_pretrained>`.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.core import CheckpointError, InputError, check_probability, check_real
from safefilter.io import FolderFormat, read_folder, write_bytes, write_folder
from safefilter.kinematic.action_space import ActionSpace, EEDelta, action_space_from_config
from safefilter.kinematic.checker import KinematicChecker
from safefilter.kinematic.repair import Repair
from safefilter.kinematic.robot import Robot
from safefilter.kinematic.scene import Scene

FILTER_FORMAT = FolderFormat("safefilter-filter", 2, "filter.json")
SCENE_NAME = "scene.toml"
#: The fields every ``filter.json`` holds besides its format.
_REQUIRED_FIELDS = ("robot", "action_space", "margin", "self_margin", "repair", "verifier")
#: The optional fields, with the value their absence means.
_OPTIONAL_FIELDS: dict[str, Any] = {
    "robot_hash": None,
    "scene": None,
    "sweep": True,
    "tau_p": None,
    "verifier_budget_s": None,
}
#: Written by safefilter.io around the filter's own fields.
_ENVELOPE_FIELDS = ("format", "format_version", "document_sha256")


def check_tau_p(value: Any, name: str = "tau_p") -> float:
    """A deployed pass threshold: a finite number in the open interval (0, 1).

    τ_p = 0 would pass every chunk (p >= 0 always) and τ_p = 1 almost none, so neither is a threshold.

    Raises:
        InputError: naming ``name``.
    """
    return check_real(value, name, 0.0, 1.0, open_minimum=True, open_maximum=True)


def _check_bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise InputError(f"{name}: expected true or false, got {value!r}")
    return value


def _check_optional_str(value: Any, name: str) -> str | None:
    if value is not None and not (isinstance(value, str) and value):
        raise InputError(f"{name}: expected a non-empty string or null, got {value!r}")
    return value


def _check_robot(value: Any, name: str) -> str:
    if value not in Robot.available_presets():
        raise InputError(f"{name}: expected one of {Robot.available_presets()}, got {value!r}")
    return str(value)


def _check_action_space(value: Any, name: str) -> dict[str, Any]:
    try:
        action_space_from_config(value)
    except InputError as error:  # the action space names its own field (damping, dt, ...), not this one
        raise InputError(str(error) if str(error).startswith(name) else f"{name}: {error}") from None
    return dict(value)


def _check_scene(value: Any, name: str) -> str | dict[str, Any] | None:
    # A scene file lives in the checkpoint folder: a bare file name, never a path out of it.
    if isinstance(value, str) and value and Path(value).name == value and value not in (".", ".."):
        return value
    if value is None or isinstance(value, dict):
        return value
    raise InputError(f"{name}: expected null, a file name in the folder or a mapping, got {value!r}")


def _check_repair(value: Any, name: str) -> bool | dict[str, Any]:
    if isinstance(value, bool):
        return value
    if not isinstance(value, dict):
        raise InputError(f"{name}: expected true, false or a mapping of Repair arguments, got {value!r}")
    accepted = set(inspect.signature(Repair).parameters) - {"checker"}
    unknown = sorted(set(value) - accepted)
    if unknown:
        raise InputError(f"{name}: unknown Repair arguments {unknown}; expected some of {sorted(accepted)}")
    return dict(value)


def _check_margin(value: Any, name: str) -> float:
    return check_real(value, name + " [m]", 0.0)


def _check_budget(value: Any, name: str) -> float | None:
    return None if value is None else check_real(value, name + " [s]", 0.0, open_minimum=True)


#: How each field of ``filter.json`` is checked: ``check(value, name) -> value``, raising InputError.
_CHECKS: dict[str, Callable[[Any, str], Any]] = {
    "robot": _check_robot,
    "robot_hash": _check_optional_str,
    "action_space": _check_action_space,
    "scene": _check_scene,
    "margin": _check_margin,
    "self_margin": _check_margin,
    "sweep": _check_bool,
    "tau_p": lambda value, name: None if value is None else check_tau_p(value, name),  # null: the verifier's own
    "repair": _check_repair,
    "verifier": _check_bool,
    "verifier_budget_s": _check_budget,
}


def read_filter_config(path: str | Path) -> dict[str, Any]:
    """The ``filter.json`` document of a pretrained filter folder, every field checked.

    The document hash (:mod:`safefilter.io`) catches corruption and naive edits; these checks catch a
    hash-consistent document that is still wrong. Optional fields that are absent get their default.

    Raises:
        CheckpointError: for a missing or malformed ``filter.json``, another format or version, a missing or
            unknown field, or a field of the wrong type or out of range, naming the file and the field.
    """
    folder = Path(path)
    where = folder / FILTER_FORMAT.config_file
    config, _ = read_folder(folder, FILTER_FORMAT)
    unknown = sorted(set(config) - set(_CHECKS) - set(_ENVELOPE_FIELDS))
    if unknown:
        raise CheckpointError(f"checkpoint: {where}: unknown fields {unknown}")
    for key in _REQUIRED_FIELDS:
        if key not in config:
            raise CheckpointError(f"checkpoint: {where}: missing field {key!r}")
    checked = {key: config[key] for key in _ENVELOPE_FIELDS}
    for key, check in _CHECKS.items():
        try:
            checked[key] = check(config.get(key, _OPTIONAL_FIELDS.get(key)), key)
        except InputError as error:
            raise CheckpointError(f"checkpoint: {where}: {error}") from None
    return checked


def filter_parts(path: str | Path) -> dict[str, Any]:
    """The :class:`~safefilter.filter.SafetyFilter` arguments a pretrained filter folder describes.

    Args:
        path: The folder.

    Returns:
        ``checker``, ``verifier`` (a ``LearnedVerifier`` or None), ``repair`` (or None), ``tau_p`` (None: the
        verifier's own) and ``verifier_budget_s`` [s] (or None).

    Raises:
        CheckpointError: for a missing or malformed ``filter.json`` (or one of another format or version), a robot
            model that differs from the one the folder was written for, or a verifier checkpoint that does not load.
    """
    folder = Path(path)
    config_path = folder / FILTER_FORMAT.config_file
    config = read_filter_config(folder)
    robot = Robot.from_preset(config["robot"])
    expected_hash = config["robot_hash"]
    if expected_hash is not None and expected_hash != robot.model_hash():
        raise CheckpointError(f"checkpoint: {config_path}: robot_hash does not match the installed {robot.name} model")
    checker = KinematicChecker(
        robot,
        _scene_from_config(config["scene"], folder),
        action_space_from_config(config["action_space"]),
        margin=config["margin"],
        self_margin=config["self_margin"],
        sweep=config["sweep"],
    )
    repair_config = config["repair"]
    repair = None
    if repair_config:
        try:
            repair = Repair(checker, **(repair_config if isinstance(repair_config, dict) else {}))
        except (InputError, TypeError, ValueError) as error:  # a value Repair refuses (or cannot take)
            raise CheckpointError(f"checkpoint: {config_path}: repair: {error}") from None
    verifier = None
    if config["verifier"]:
        from safefilter.learned.verifier import LearnedVerifier  # lazy: torch loads only when a verifier is used

        verifier = LearnedVerifier.from_checkpoint(folder, robot_hash=robot.model_hash())
    return {
        "checker": checker,
        "verifier": verifier,
        "repair": repair,
        "tau_p": config["tau_p"],
        "verifier_budget_s": config["verifier_budget_s"],
    }


def _scene_from_config(value: str | dict[str, Any] | None, folder: Path) -> Scene:
    """None: an empty scene; a file name: a scene file in the checkpoint folder; a mapping: an inline scene."""
    if value is None:
        return Scene()
    if isinstance(value, str):
        return Scene.load(folder / value)
    return Scene.from_dict(value, source="filter.json scene")  # read_filter_config checked it is a mapping


def _jsonable(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_filter_config(
    path: str | Path,
    robot_preset: str,
    action_space: ActionSpace,
    scene: Scene | str | None = None,
    margin: float = 0.01,
    self_margin: float = 0.0,
    sweep: bool = True,
    tau_p: float | None = None,
    repair: bool | dict[str, Any] = True,
    verifier: bool = True,
    verifier_budget_s: float | None = None,
) -> Path:
    """Write ``filter.json`` (and ``scene.toml`` for a :class:`~safefilter.Scene`) into a checkpoint directory.

    The verifier's own files are written by the learned layer into the same directory. Every file is written
    atomically.

    Args:
        path: The checkpoint directory (created when missing).
        robot_preset: A :meth:`Robot.available_presets` name.
        action_space: The action space the policy's chunks use.
        scene: A scene (written to ``scene.toml``), the name of a scene file already in the directory, or None for
            an empty scene.
        margin: Scene clearance [m].
        self_margin: Self clearance [m].
        sweep: Certify the motion between waypoints.
        tau_p: Acceptance threshold, in (0, 1); None takes the verifier's own.
        repair: False for no repair, True for the default one, or a mapping of :class:`~safefilter.Repair` keyword
            arguments.
        verifier: Whether the directory holds a learned verifier to load.
        verifier_budget_s: Verifier time budget [s], or None.

    Returns:
        The path of ``filter.json``.

    Raises:
        InputError: for a ``tau_p`` outside (0, 1), a field :func:`read_filter_config` would refuse, or values
            JSON cannot hold (nothing is written then).
    """
    folder = Path(path)
    robot = Robot.from_preset(robot_preset)
    if tau_p is not None:
        tau_p = check_tau_p(tau_p)
    action_config = {k: _jsonable(v) for k, v in action_space.to_config().items()}
    action_space_from_config(action_config)  # what is written must load back
    scene_entry: str | None
    if isinstance(scene, Scene):
        scene.save(folder / SCENE_NAME)
        scene_entry = SCENE_NAME
    else:
        scene_entry = scene
    config = {
        "robot": robot_preset,
        "robot_hash": robot.model_hash(),
        "action_space": action_config,
        "scene": scene_entry,
        "margin": float(margin),
        "self_margin": float(self_margin),
        "sweep": bool(sweep),
        "tau_p": tau_p,
        "repair": {k: _jsonable(v) for k, v in repair.items()} if isinstance(repair, dict) else bool(repair),
        "verifier": bool(verifier),
        "verifier_budget_s": verifier_budget_s,
    }
    for key, check in _CHECKS.items():  # what is written must load back
        check(config[key], key)
    return write_folder(folder, FILTER_FORMAT, config)


def ship_filter(
    verifier_dir: str | Path,
    out: str | Path,
    criterion: str = "youden",
    data: list[str] | None = None,
    tau_p: float | None = None,
) -> float:
    """Write a pretrained filter folder from a training run: its verifier checkpoint and ``filter.json``.

    ``filter.json`` is for the simulator's Panda: EEDelta at the control rate, a 10 mm margin, the default repair.
    The deployed τ_p (in ``filter.json``) follows ``criterion`` on the run's validation split
    (:func:`~safefilter.learned.evaluate.deployed_tau_p`); the copied checkpoint keeps the offline table's own τ_p.

    Args:
        verifier_dir: A ``safefilter train`` run's ``verifier/`` folder.
        out: The filter folder (created when missing).
        criterion: A τ_p criterion of :func:`~safefilter.learned.calibrate.choose_tau_p`, or ``"checkpoint"``.
        data: The run's training files (default: their recorded relative names; checked by content hash).
        tau_p: The deployed τ_p as a number in [0, 1], chosen outside the run (for example by a closed-loop sweep,
            ``safefilter evaluate-closed-loop --tau-p``, on validation layouts); ``criterion`` is then unused.

    Returns:
        The deployed τ_p.

    Raises:
        CheckpointError: for a verifier checkpoint that does not load.
    """
    # Lazy: torch and PyBullet load only when a filter is shipped.
    from safefilter.data.sim.world import CONTROL_HZ
    from safefilter.learned.checkpoint import VERIFIER_FORMAT
    from safefilter.learned.evaluate import deployed_tau_p

    verifier_dir, out = Path(verifier_dir), Path(out)
    if tau_p is not None:
        tau_p = check_probability(tau_p, "tau_p")
    # With τ_p given, the checkpoint's own τ_p is still read: the run must hold a verifier checkpoint that loads.
    own = deployed_tau_p(verifier_dir, "checkpoint" if tau_p is not None else criterion, data)
    tau_p = own if tau_p is None else tau_p
    # The weights first: a verifier.json is never beside weights it does not record.
    for name in (VERIFIER_FORMAT.weights_file, VERIFIER_FORMAT.config_file):
        write_bytes(out / str(name), (verifier_dir / str(name)).read_bytes())
    write_filter_config(out, "panda", EEDelta(dt=1.0 / CONTROL_HZ, ik_iterations=2), margin=0.01, tau_p=tau_p)
    return tau_p
