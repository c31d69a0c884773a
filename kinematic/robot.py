"""Robot models: Pinocchio kinematics, coal collision geometry, joint limits and self-collision pairs.

The model, its data and its collision pairs are built once here; the checker calls the fast functions on them.
"""

from __future__ import annotations

import hashlib
import inspect
import re
import sys
import sysconfig
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from safefilter.core import InputError, as_float_array, check_real

ArrayOrMap = Sequence[float] | np.ndarray | Mapping[str, float] | float | None


def example_robot_data_share() -> Path:
    """The ``share`` folder that holds ``example-robot-data/robots/...`` (example-robot-data 6 has no loader).

    cmeel installs it under ``cmeel.prefix/share`` next to the site-packages that holds the wheel, which need not be
    this interpreter's own (a venv that reaches its dependencies through another site folder), so every entry of
    ``sys.path`` is tried: a site folder, or one inside ``cmeel.prefix`` (cmeel's ``.pth`` adds
    ``cmeel.prefix/lib/pythonX.Y/site-packages``).
    """
    roots = [sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *sys.path]
    for root in map(Path, roots):
        parts = root.parts
        prefix = Path(*parts[: parts.index("cmeel.prefix") + 1]) if "cmeel.prefix" in parts else root / "cmeel.prefix"
        share = prefix / "share"
        if (share / "example-robot-data" / "robots").is_dir():
            return share
    raise InputError("example-robot-data: its share folder was not found; install the 'example-robot-data' package")


@dataclass(frozen=True)
class GripperSpec:
    """A parallel gripper driven by one command.

    Attributes:
        joint_names: The finger joints; all follow the same command.
        open_position: Finger joint position when open [m].
        closed_position: Finger joint position when closed [m].
    """

    joint_names: tuple[str, ...]
    open_position: float
    closed_position: float


@dataclass(frozen=True)
class Preset:
    """A manipulator shipped by example-robot-data.

    Attributes:
        urdf: URDF path relative to the robots folder.
        srdf: SRDF path relative to the robots folder, or None.
        ee_frame: Frame that the end-effector action spaces drive.
        acceleration_limit: Per-joint acceleration limits [rad/s^2] or [m/s^2]; URDFs carry none.
        gripper: The gripper, or None.
        home: A collision-free home configuration, or None to take the SRDF's ``default`` state.
        touch_links: Links allowed to touch a grasped object.
    """

    urdf: str
    srdf: str | None
    ee_frame: str
    acceleration_limit: tuple[float, ...]
    gripper: GripperSpec | None = None
    home: tuple[float, ...] | None = None
    touch_links: tuple[str, ...] = ()


# Acceleration limits: Franka's datasheet for the Panda arm; UR's typical joint accelerations for the UR5.
PRESETS: dict[str, Preset] = {
    "panda": Preset(
        urdf="panda_description/urdf/panda.urdf",
        srdf="panda_description/srdf/panda.srdf",
        ee_frame="panda_hand_tcp",
        acceleration_limit=(15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0, 10.0, 10.0),
        gripper=GripperSpec(("panda_finger_joint1", "panda_finger_joint2"), open_position=0.04, closed_position=0.0),
        home=(0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398, 0.04, 0.04),
        touch_links=("panda_hand", "panda_leftfinger", "panda_rightfinger"),
    ),
    "ur5": Preset(
        urdf="ur_description/urdf/ur5_robot.urdf",
        srdf="ur_description/srdf/ur5.srdf",
        ee_frame="tool0",
        acceleration_limit=(15.0, 15.0, 15.0, 25.0, 25.0, 25.0),
        home=(0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0),
        touch_links=("wrist_3_link", "ee_link"),
    ),
}


def _limit_value(value: object, name: str, allow_inf: bool) -> float:
    """One override value: a real number, never NaN; +inf only where it means "no limit" (``allow_inf``)."""
    if allow_inf and isinstance(value, (float, np.floating)) and value == np.inf:
        return float("inf")
    return check_real(value, name)


def _per_joint(
    value: ArrayOrMap, name: str, joint_names: Sequence[str], base: np.ndarray, allow_inf: bool = False
) -> np.ndarray:
    """Override ``base`` by a scalar, a full array or a ``{joint_name: value}`` map.

    Overrides must be real numbers: NaN compares False with everything and would switch a limit off, so it is
    refused, and so is inf, except for velocity and acceleration limits (``allow_inf``), where +inf means none.
    """
    out = base.astype(np.float64, copy=True)
    if value is None:
        return out
    if isinstance(value, Mapping):
        for joint, v in value.items():
            if joint not in joint_names:
                raise InputError(f"{name}: unknown joint {joint!r}; expected one of {list(joint_names)}")
            out[list(joint_names).index(joint)] = _limit_value(v, f"{name}[{joint!r}]", allow_inf)
        return out
    if np.isscalar(value):
        out[:] = _limit_value(value, name, allow_inf)
        return out
    if isinstance(value, (str, bytes)):
        raise InputError(f"{name}: expected a number, an array of {len(joint_names)} or a joint -> value map")
    values = np.asarray(value, dtype=object).ravel().tolist() if np.ndim(value) == 1 else None
    if values is None or len(values) != len(joint_names):
        return as_float_array(value, name, (len(joint_names),))  # raises, naming the expected shape
    return np.array([_limit_value(v, f"{name}[{i}]", allow_inf) for i, v in enumerate(values)], dtype=np.float64)


def _read_xml(path: Path, field: str) -> str:
    """The text of a URDF or SRDF file, or an InputError naming the field and the file."""
    if not path.is_file():
        raise InputError(f"{field}: file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"{field}: {path} is not a readable UTF-8 XML file: {error}") from None
    if "<robot" not in text:
        raise InputError(f"{field}: {path} has no <robot> element")
    return text


def _add_tool_frames(model: pin.Model, frames: Mapping[str, tuple[str, object]]) -> dict[str, tuple[str, np.ndarray]]:
    """Add each tool frame ``name -> (parent frame, 4 x 4 pose in it)`` to ``model``; returns them validated.

    A tool centre point the URDF does not name (a grip site, a camera) becomes a frame like any other, so the action
    space's IK and :meth:`Robot.frame_pose` can use it.
    """
    out: dict[str, tuple[str, np.ndarray]] = {}
    for name, spec in frames.items():
        if not isinstance(name, str) or not name or model.existFrame(name):
            raise InputError(f"tool_frames: {name!r} is empty or already a frame of the model")
        if not isinstance(spec, (tuple, list)) or len(spec) != 2 or not isinstance(spec[0], str):
            raise InputError(f"tool_frames[{name!r}]: expected (parent frame name, 4x4 pose in it)")
        parent, pose = spec
        if not model.existFrame(parent):
            raise InputError(f"tool_frames[{name!r}]: parent frame {parent!r} is not in the model")
        matrix = as_float_array(pose, f"tool_frames[{name!r}] pose", (4, 4))
        rotation = matrix[:3, :3]
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9) or np.linalg.det(rotation) < 0:
            raise InputError(f"tool_frames[{name!r}] pose: the 3x3 block is not a rotation")
        parent_frame = model.frames[model.getFrameId(parent)]
        placement = parent_frame.placement * pin.SE3(rotation, matrix[:3, 3])
        model.addFrame(
            pin.Frame(name, parent_frame.parentJoint, model.getFrameId(parent), placement, pin.FrameType.OP_FRAME)
        )
        out[name] = (parent, matrix.copy())
    return out


def _hash_tool_frames(digest: object, frames: Mapping[str, tuple[str, np.ndarray]]) -> None:
    """Tool frames enter the robot's hashes (nothing, for a robot without them: the older hashes hold)."""
    for name, (parent, pose) in sorted(frames.items()):
        digest.update(f"tool {name} {parent}".encode())  # type: ignore[attr-defined]
        digest.update(np.round(pose, 9).tobytes())  # type: ignore[attr-defined]


def _check_robot_keywords(kwargs: Mapping[str, object]) -> None:
    """Refuse keywords that :class:`Robot` does not take, naming them and the ones it does."""
    allowed = {
        name
        for name, parameter in inspect.signature(Robot.__init__).parameters.items()
        if parameter.kind is inspect.Parameter.KEYWORD_ONLY
    } - {"name", "urdf_path", "srdf_path", "package_dirs"}
    unknown = sorted(set(kwargs) - allowed)
    if unknown:
        raise InputError(f"Robot: unknown keyword(s) {unknown}; expected some of {sorted(allowed)}")


def _resolve_package_uris(urdf_text: str, package_dirs: Sequence[Path]) -> str:
    """Rewrite ``package://pkg/...`` mesh URIs into absolute paths (PyBullet does not resolve them)."""

    def resolve(match: re.Match[str]) -> str:
        relative = match.group(1)
        for root in package_dirs:
            candidate = Path(root) / relative
            if candidate.exists():
                return str(candidate)
        raise InputError(f"urdf mesh: package://{relative} was not found under package_dirs={list(package_dirs)}")

    return re.sub(r"package://([^\"'<>\s]+)", resolve, urdf_text)


class Robot:
    """A manipulator: kinematic tree, collision geometry, limits and self-collision pairs.

    Attributes:
        name: Model name.
        model: Pinocchio kinematic model (nq == nv: revolute and prismatic joints only).
        collision_model: Pinocchio geometry model holding the robot's collision geometries and self pairs.
        joint_names: Names of the nq actuated joints, in configuration order.
        nq: Number of configuration variables.
        position_lower: Lower position limits [rad] or [m], before joint margins.
        position_upper: Upper position limits [rad] or [m], before joint margins.
        velocity_limit: Velocity limits [rad/s] or [m/s].
        acceleration_limit: Acceleration limits [rad/s^2] or [m/s^2].
        acceleration_blend_s: :math:`T_b` [s], how long the robot's interpolating controller takes to blend one
            velocity change between consecutive targets: an acceleration is measured as
            :math:`(v_k - v_{k-1}) / T_b`. None: the control period (each change within one period, the raw
            second difference). See :mod:`safefilter.kinematic.limits`.
        joint_margin: Per-joint margins [rad] or [m] that shrink the position limits.
        link_margin: Per-geometry extra clearance [m], taken from per-link margins.
        ee_frame: Frame driven by end-effector action spaces.
        gripper: The gripper, or None.
        home: A default configuration, shape (nq,).
        touch_links: Links allowed to touch a grasped object.
        tool_frames: Frames added to the URDF's, ``name -> (parent frame, 4x4 pose in it)``: a tool centre point
            the URDF does not name (e.g. a simulator's grip site), usable as ``ee_frame``. They enter both hashes.
        urdf_path: The URDF loaded.
        package_dirs: Folders that resolve ``package://`` URIs.
    """

    def __init__(
        self,
        model: pin.Model,
        collision_model: pin.GeometryModel,
        *,
        name: str,
        urdf_path: Path,
        srdf_path: Path | None,
        package_dirs: Sequence[Path],
        ee_frame: str | None = None,
        acceleration_limit: ArrayOrMap = None,
        acceleration_blend_s: float | None = None,
        velocity_limit: ArrayOrMap = None,
        position_lower: ArrayOrMap = None,
        position_upper: ArrayOrMap = None,
        joint_margin: ArrayOrMap = None,
        link_margin: Mapping[str, float] | None = None,
        gripper: GripperSpec | None = None,
        home: Sequence[float] | np.ndarray | None = None,
        touch_links: Sequence[str] = (),
        tool_frames: Mapping[str, tuple[str, object]] | None = None,
    ) -> None:
        if model.nq != model.nv:
            raise InputError(
                f"urdf: expected revolute/prismatic joints only (nq == nv), got nq={model.nq} nv={model.nv}; "
                "continuous and floating joints are not supported"
            )
        self.name = name
        self.model = model
        self.tool_frames = _add_tool_frames(model, tool_frames or {})
        self.data = model.createData()
        self.collision_model = collision_model
        self.urdf_path = Path(urdf_path)
        self.srdf_path = Path(srdf_path) if srdf_path is not None else None
        self.package_dirs = [Path(p) for p in package_dirs]
        self.nq = int(model.nq)
        # Joint 0 is the universe; each remaining joint has one configuration variable.
        self.joint_names: list[str] = [model.names[j] for j in range(1, model.njoints)]
        if ee_frame is None:
            ee_frame = model.frames[model.nframes - 1].name
        if not model.existFrame(ee_frame):
            raise InputError(f"ee_frame: frame {ee_frame!r} is not in the model")
        self.ee_frame = ee_frame
        self.ee_frame_id = int(model.getFrameId(ee_frame))

        self.position_lower = _per_joint(position_lower, "position_lower", self.joint_names, model.lowerPositionLimit)
        self.position_upper = _per_joint(position_upper, "position_upper", self.joint_names, model.upperPositionLimit)
        self.velocity_limit = _per_joint(
            velocity_limit, "velocity_limit", self.joint_names, model.velocityLimit, allow_inf=True
        )
        default_acc = np.full(self.nq, np.inf)
        self.acceleration_limit = _per_joint(
            acceleration_limit, "acceleration_limit", self.joint_names, default_acc, allow_inf=True
        )
        self.acceleration_blend_s = (
            None
            if acceleration_blend_s is None
            else check_real(acceleration_blend_s, "acceleration_blend_s", 0.0, open_minimum=True)
        )
        self.joint_margin = _per_joint(joint_margin, "joint_margin", self.joint_names, np.zeros(self.nq))
        for label, array in (("velocity_limit", self.velocity_limit), ("acceleration_limit", self.acceleration_limit)):
            if np.any(array <= 0) or np.any(np.isnan(array)):
                raise InputError(f"{label}: expected positive limits, got {array}")
        if np.any(self.joint_margin < 0):
            raise InputError(f"joint_margin: expected values >= 0, got {self.joint_margin}")
        if np.any(self.position_lower + self.joint_margin > self.position_upper - self.joint_margin):
            raise InputError("position_lower/position_upper: the joint margins leave an empty range")

        self.geometry_names = [g.name for g in collision_model.geometryObjects]
        self.geometry_links = [model.frames[g.parentFrame].name for g in collision_model.geometryObjects]
        self.link_margin = np.zeros(collision_model.ngeoms)
        links = set(self.geometry_links)
        for link, margin in (link_margin or {}).items():
            if link not in links:
                raise InputError(f"link_margin: unknown link {link!r}; expected one of {sorted(links)}")
            if not np.isfinite(margin) or margin < 0:
                raise InputError(f"link_margin[{link!r}]: expected a finite value >= 0 [m], got {margin}")
            for i, geometry_link in enumerate(self.geometry_links):
                if geometry_link == link:
                    self.link_margin[i] = float(margin)
        self.self_pairs: list[tuple[int, int]] = [(p.first, p.second) for p in collision_model.collisionPairs]
        self.gripper = gripper
        if gripper is not None:
            for joint in gripper.joint_names:
                if joint not in self.joint_names:
                    raise InputError(f"gripper: unknown joint {joint!r}")
        self.gripper_indices = (
            np.array([self.joint_names.index(j) for j in gripper.joint_names], dtype=int)
            if gripper is not None
            else np.zeros(0, dtype=int)
        )
        self.arm_indices = np.array([i for i in range(self.nq) if i not in set(self.gripper_indices)], dtype=int)
        if home is None:
            home = model.referenceConfigurations["default"] if "default" in model.referenceConfigurations else None
        self.home = (
            as_float_array(home, "home", (self.nq,))
            if home is not None
            else np.clip(pin.neutral(model), self.lower, self.upper)
        )
        self.touch_links = tuple(touch_links)

    # ----------------------------------------------------------------------------------------------- loading
    @staticmethod
    def available_presets() -> list[str]:
        """Names accepted by :meth:`from_preset`."""
        return sorted(PRESETS)

    @classmethod
    def from_preset(cls, name: str, *, convex_hulls: bool = True, **overrides: object) -> Robot:
        """Load a manipulator shipped by example-robot-data.

        Args:
            name: One of :meth:`available_presets`.
            convex_hulls: Replace each mesh by its convex hull (faster, and conservative: the hull contains the mesh).
            **overrides: Keyword arguments of :class:`Robot` (limits, margins, ...).
        """
        if name not in PRESETS:
            raise InputError(f"preset: unknown robot {name!r}; expected one of {cls.available_presets()}")
        preset = PRESETS[name]
        share = example_robot_data_share()
        robots = share / "example-robot-data" / "robots"
        kwargs: dict[str, object] = {
            "ee_frame": preset.ee_frame,
            "acceleration_limit": preset.acceleration_limit,
            "gripper": preset.gripper,
            "home": preset.home,
            "touch_links": preset.touch_links,
        }
        kwargs.update(overrides)
        return cls.from_urdf(
            robots / preset.urdf,
            srdf=robots / preset.srdf if preset.srdf else None,
            package_dirs=[share],
            convex_hulls=convex_hulls,
            name=name,
            **kwargs,  # type: ignore[arg-type]
        )

    @classmethod
    def from_urdf(
        cls,
        urdf: str | Path,
        srdf: str | Path | None = None,
        package_dirs: Sequence[str | Path] | None = None,
        *,
        convex_hulls: bool = True,
        name: str | None = None,
        **kwargs: object,
    ) -> Robot:
        """Load any URDF (and optional SRDF).

        Collision pairs start from all pairs of geometries on different links; the pairs that the SRDF disables and
        those between adjacent links (joined by one joint) are dropped.

        Args:
            urdf: Path to the URDF file.
            srdf: Path to an SRDF whose ``disable_collisions`` entries are honoured, or None.
            package_dirs: Folders that resolve ``package://`` URIs; defaults to example-robot-data's share folder.
            convex_hulls: Replace each mesh by its convex hull.
            name: Model name; defaults to the URDF's.
            **kwargs: Keyword arguments of :class:`Robot`.
        """
        _check_robot_keywords(kwargs)
        urdf = Path(urdf)
        urdf_text = _read_xml(urdf, "urdf")
        if srdf is not None:
            _read_xml(Path(srdf), "srdf")
        dirs = [Path(p) for p in package_dirs] if package_dirs else [example_robot_data_share()]
        # Resolve every mesh up front so that a missing one fails with a clear message rather than inside Pinocchio.
        _resolve_package_uris(urdf_text, dirs)
        for mesh in re.findall(r'<mesh[^>]*filename="([^"]+)"', urdf_text):
            if not mesh.startswith("package://") and not (urdf.parent / mesh).exists() and not Path(mesh).exists():
                raise InputError(f"urdf mesh: {mesh} was not found")
        try:
            model = pin.buildModelFromUrdf(str(urdf))
            collision_model = pin.buildGeomFromUrdf(
                model, str(urdf), pin.GeometryType.COLLISION, package_dirs=[str(d) for d in dirs]
            )
        except (RuntimeError, ValueError) as error:
            raise InputError(f"urdf: {urdf} could not be parsed: {error}") from None
        if convex_hulls:
            for geometry_object in collision_model.geometryObjects:
                geometry = geometry_object.geometry
                if isinstance(geometry, coal.BVHModelBase):
                    geometry.buildConvexHull(True, "Qt")
                    geometry_object.geometry = geometry.convex
        for geometry_object in collision_model.geometryObjects:
            geometry_object.geometry.computeLocalAABB()
        collision_model.addAllCollisionPairs()
        if srdf is not None:
            try:
                pin.removeCollisionPairs(model, collision_model, str(srdf))
            except (RuntimeError, ValueError) as error:
                raise InputError(f"srdf: {srdf} could not be parsed: {error}") from None
            if "default" not in model.referenceConfigurations:
                try:
                    pin.loadReferenceConfigurations(model, str(srdf), False)
                except (RuntimeError, ValueError):
                    pass
        for pair in list(collision_model.collisionPairs):
            j1 = collision_model.geometryObjects[pair.first].parentJoint
            j2 = collision_model.geometryObjects[pair.second].parentJoint
            if model.parents[j1] == j2 or model.parents[j2] == j1:
                collision_model.removeCollisionPair(pair)
        return cls(
            model,
            collision_model,
            name=name or model.name,
            urdf_path=urdf,
            srdf_path=Path(srdf) if srdf is not None else None,
            package_dirs=dirs,
            **kwargs,  # type: ignore[arg-type]
        )

    # ----------------------------------------------------------------------------------------------- queries
    @property
    def lower(self) -> np.ndarray:
        """Effective lower position limits (limits shrunk by the joint margins)."""
        return self.position_lower + self.joint_margin

    @property
    def upper(self) -> np.ndarray:
        """Effective upper position limits (limits shrunk by the joint margins)."""
        return self.position_upper - self.joint_margin

    def is_prismatic(self) -> np.ndarray:
        """Boolean mask, True for prismatic joints (shape (nq,))."""
        return np.array(["JointModelP" in self.model.joints[j].shortname() for j in range(1, self.model.njoints)])

    def frame_pose(self, q: np.ndarray, frame: str | None = None) -> np.ndarray:
        """World pose (4x4) of ``frame`` (default: the end-effector frame) at configuration q."""
        frame_id = self.ee_frame_id if frame is None else int(self.model.getFrameId(frame))
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        return self.data.oMf[frame_id].homogeneous.copy()

    def model_hash(self) -> str:
        """SHA-256 over the URDF, SRDF and effective limits: identifies this robot model in checkpoints."""
        digest = hashlib.sha256()
        digest.update(self.urdf_path.read_bytes())
        if self.srdf_path is not None:
            digest.update(self.srdf_path.read_bytes())
        for array in (self.lower, self.upper, self.velocity_limit, self.acceleration_limit):
            digest.update(np.round(array, 9).tobytes())
        if self.acceleration_blend_s is not None:  # absent from the hashes of robots that predate it
            digest.update(f"blend {self.acceleration_blend_s:.9f}".encode())
        _hash_tool_frames(digest, self.tool_frames)
        return digest.hexdigest()

    def kinematic_hash(self) -> str:
        """SHA-256 over the URDF, SRDF and joint names, without the limits: the robot a learned layer knows.

        A verifier learns from the robot's kinematics and observations; its limits are the checker's business, so a
        verifier trained in a simulator with looser limits still fits a checker with the real ones. Checkpoints
        record both hashes; :meth:`model_hash` (limits included) ties a filter.json to its checker.
        """
        digest = hashlib.sha256()
        digest.update(self.urdf_path.read_bytes())
        if self.srdf_path is not None:
            digest.update(self.srdf_path.read_bytes())
        digest.update("\n".join(self.joint_names).encode())
        _hash_tool_frames(digest, self.tool_frames)
        return digest.hexdigest()

    def urdf_with_absolute_paths(self, out_dir: str | Path) -> Path:
        """Write a copy of the URDF whose ``package://`` URIs are absolute paths (for PyBullet)."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        target = out_dir / f"{self.name}_absolute.urdf"
        target.write_text(_resolve_package_uris(self.urdf_path.read_text(), self.package_dirs))
        return target

    def __repr__(self) -> str:
        return (
            f"Robot({self.name!r}, nq={self.nq}, geometries={self.collision_model.ngeoms}, "
            f"self_pairs={len(self.self_pairs)})"
        )
