"""Scenes: static and attached collision objects, their poses, and TOML/YAML files.

Poses are 4x4 homogeneous transforms, or ``(xyz, quat_xyzw)``. Changing a pose never rebuilds a collision model:
the checker reads each object's pose at check time and only rebuilds when objects are added, removed, attached or
detached (``Scene.structure_version`` changes).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import coal
import numpy as np
import tomli_w
import tomllib
import yaml

from safefilter.core import InputError, as_float_array
from safefilter.io import write_text

Pose = np.ndarray | tuple[Sequence[float], Sequence[float]]


def quat_xyzw_to_matrix(quat: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in quat)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n < 1e-9:
        raise InputError("pose quaternion: expected a non-zero quaternion (x, y, z, w)")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    quat = np.array(q)
    return quat / np.linalg.norm(quat)


def as_pose(pose: Any, name: str = "pose") -> np.ndarray:
    """Validate a pose given as a 4x4 array or ``(xyz, quat_xyzw)``; return the 4x4 transform."""
    if isinstance(pose, (tuple, list)) and len(pose) == 2:
        xyz = as_float_array(pose[0], f"{name} xyz", (3,))
        quat = as_float_array(pose[1], f"{name} quat_xyzw", (4,))
        matrix = np.eye(4)
        matrix[:3, :3] = quat_xyzw_to_matrix(quat)
        matrix[:3, 3] = xyz
        return matrix
    matrix = as_float_array(pose, f"{name} (expected a 4x4 transform or (xyz, quat_xyzw))", (4, 4))
    rotation = matrix[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
        raise InputError(f"{name}: expected a rigid transform, the 3x3 block is not a rotation")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise InputError(f"{name}: expected a homogeneous transform, the last row is not [0, 0, 0, 1]")
    return matrix


def _positive(value: Any, name: str, shape: tuple[int, ...] = ()) -> np.ndarray:
    array = as_float_array(np.atleast_1d(value) if shape == () else value, name, shape or (1,))
    if np.any(array <= 0):
        raise InputError(f"{name}: expected positive sizes [m], got {array.tolist()}")
    return array


def _read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array``, itself made read-only: the view's write flag cannot be turned back on."""
    array.setflags(write=False)
    return array.view()


def _frozen_params(params: Mapping[str, Any]) -> Mapping[str, Any]:
    """Shape parameters as a read-only mapping, lists as tuples: a size cannot be edited behind the model's back."""
    return MappingProxyType({key: tuple(value) if isinstance(value, list) else value for key, value in params.items()})


def _update(obj: SceneObject, **fields: Any) -> None:
    """The Scene's own way to change an object; every other assignment raises."""
    for key, value in fields.items():
        object.__setattr__(obj, key, value)


class SceneObject:
    """One collision object. Read-only: the Scene's methods are the one way to change it.

    Attributes:
        name: Unique name.
        shape: ``box``, ``sphere``, ``cylinder``, ``capsule`` or ``mesh``.
        params: Shape parameters in metres (``size`` full extents, ``radius``, ``length``, ``path`` and ``scale``),
            a read-only mapping.
        pose: World pose (4x4, read-only), or the pose in the attachment link's frame when ``attached_to`` is set.
        geometry: A copy of the coal collision geometry, built once (a copy: editing it changes nothing).
        attached_to: Robot link that carries the object (a grasped object), or None for a static object.
        touch_links: Robot links allowed to touch the object while it is attached.
        version: Increases on every pose change of this object.
    """

    __slots__ = ("_geometry", "attached_to", "name", "params", "pose", "shape", "touch_links", "version")
    name: str
    shape: str
    params: Mapping[str, Any]
    pose: np.ndarray
    _geometry: coal.CollisionGeometry
    attached_to: str | None
    touch_links: tuple[str, ...]
    version: int

    def __init__(
        self, name: str, shape: str, params: Mapping[str, Any], pose: np.ndarray, geometry: coal.CollisionGeometry
    ) -> None:
        _update(
            self,
            name=name,
            shape=shape,
            params=_frozen_params(params),
            pose=_read_only(pose),
            _geometry=geometry,
            attached_to=None,
            touch_links=(),
            version=0,
        )

    @property
    def geometry(self) -> coal.CollisionGeometry:
        return self._geometry.clone()

    def __setattr__(self, name: str, value: Any) -> None:
        raise InputError(f"scene object {self.name!r}: {name} is read-only; move objects with Scene.set_pose")

    def __delattr__(self, name: str) -> None:
        raise InputError(f"scene object {self.name!r}: {name} is read-only")

    def __repr__(self) -> str:
        where = f", attached_to={self.attached_to!r}" if self.attached_to is not None else ""
        return f"SceneObject({self.name!r}, {self.shape!r}, {dict(self.params)}{where})"


class Scene:
    """Collision objects around the robot. Objects change only through its methods (``set_pose``, ``attach``, ...).

    Attributes:
        objects: The objects, by name, in insertion order (a read-only view).
        structure_version: Increases when objects are added, removed, attached or detached.
        pose_version: Increases on every pose change.
    """

    def __init__(self) -> None:
        self._objects: dict[str, SceneObject] = {}
        self._structure_version = 0
        self._pose_version = 0

    @property
    def objects(self) -> Mapping[str, SceneObject]:
        return MappingProxyType(self._objects)

    @property
    def structure_version(self) -> int:
        return self._structure_version

    @property
    def pose_version(self) -> int:
        return self._pose_version

    # ------------------------------------------------------------------------------------------- building
    def _add(self, name: str, shape: str, params: dict[str, Any], geometry: coal.CollisionGeometry, pose: Any) -> None:
        if not isinstance(name, str) or not name:
            raise InputError(f"scene object name: expected a non-empty str, got {name!r}")
        if name in self._objects:
            raise InputError(f"scene object {name!r}: the name is already used")
        geometry.computeLocalAABB()
        self._objects[name] = SceneObject(name, shape, params, as_pose(pose, f"{name}.pose"), geometry)
        self._structure_version += 1

    def add_box(self, name: str, size: Sequence[float], pose: Pose) -> Scene:
        """Add a box of full extents ``size`` = (x, y, z) [m]."""
        s = _positive(size, f"{name}.size", (3,))
        self._add(name, "box", {"size": s.tolist()}, coal.Box(*s), pose)
        return self

    def add_sphere(self, name: str, radius: float, pose: Pose) -> Scene:
        """Add a sphere of ``radius`` [m]."""
        r = float(_positive(radius, f"{name}.radius")[0])
        self._add(name, "sphere", {"radius": r}, coal.Sphere(r), pose)
        return self

    def add_cylinder(self, name: str, radius: float, length: float, pose: Pose) -> Scene:
        """Add a cylinder along its local z axis, of ``radius`` and full ``length`` [m]."""
        r = float(_positive(radius, f"{name}.radius")[0])
        h = float(_positive(length, f"{name}.length")[0])
        self._add(name, "cylinder", {"radius": r, "length": h}, coal.Cylinder(r, h), pose)
        return self

    def add_capsule(self, name: str, radius: float, length: float, pose: Pose) -> Scene:
        """Add a capsule along its local z axis: ``radius`` [m], and ``length`` [m] between its sphere centres."""
        r = float(_positive(radius, f"{name}.radius")[0])
        h = float(_positive(length, f"{name}.length")[0])
        self._add(name, "capsule", {"radius": r, "length": h}, coal.Capsule(r, h), pose)
        return self

    def add_mesh(self, name: str, path: str | Path, pose: Pose, scale: float = 1.0) -> Scene:
        """Add a mesh file (STL, OBJ, DAE, ...), checked through its convex hull (which contains the mesh)."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{name}.path: mesh file not found: {path}")
        s = float(_positive(scale, f"{name}.scale")[0])
        try:
            bvh = coal.MeshLoader().load(str(path), np.full(3, s))
            bvh.buildConvexHull(True, "Qt")
        except (RuntimeError, ValueError) as error:
            raise InputError(f"{name}.path: mesh {path} could not be loaded: {error}") from None
        self._add(name, "mesh", {"path": str(path), "scale": s}, bvh.convex, pose)
        return self

    def set_pose(self, name: str, pose: Pose) -> None:
        """Move an object (world pose, or link-frame pose if attached). Never rebuilds a collision model."""
        obj = self[name]
        _update(obj, pose=_read_only(as_pose(pose, f"{name}.pose")), version=obj.version + 1)
        self._pose_version += 1

    def remove(self, name: str) -> None:
        """Remove an object."""
        self[name]
        del self._objects[name]
        self._structure_version += 1

    def attach(self, name: str, link: str, pose_in_link: Pose, touch_links: Sequence[str] = ()) -> None:
        """Attach an object to a robot link (a grasped object): it then moves with the link.

        Args:
            name: The object.
            link: The robot link (frame name) that carries it.
            pose_in_link: Object pose in the link's frame.
            touch_links: Links allowed to touch it (for example the fingers); the carrying link always is.
        """
        obj = self[name]
        pose = _read_only(as_pose(pose_in_link, f"{name}.pose_in_link"))
        _update(obj, pose=pose, attached_to=str(link), touch_links=tuple(str(t) for t in touch_links))
        self._structure_version += 1

    def detach(self, name: str, world_pose: Pose) -> None:
        """Detach an object and leave it at ``world_pose``."""
        obj = self[name]
        _update(obj, pose=_read_only(as_pose(world_pose, f"{name}.pose")), attached_to=None, touch_links=())
        self._structure_version += 1

    # -------------------------------------------------------------------------------------------- access
    def __getitem__(self, name: str) -> SceneObject:
        if not isinstance(name, str) or name not in self._objects:
            raise InputError(f"scene: no object named {name!r}; the scene holds {list(self._objects)}")
        return self._objects[name]

    def __contains__(self, name: object) -> bool:
        return name in self._objects

    def __iter__(self) -> Iterator[SceneObject]:
        return iter(list(self._objects.values()))

    def __len__(self) -> int:
        return len(self._objects)

    # ------------------------------------------------------------------------------------------- file I/O
    def to_dict(self) -> dict[str, Any]:
        entries = []
        for obj in self:
            params = {key: list(value) if isinstance(value, tuple) else value for key, value in obj.params.items()}
            entry: dict[str, Any] = {"name": obj.name, "type": obj.shape, **params}
            entry["xyz"] = obj.pose[:3, 3].tolist()
            entry["quat_xyzw"] = matrix_to_quat_xyzw(obj.pose[:3, :3]).tolist()
            if obj.attached_to is not None:
                entry["attached_to"] = obj.attached_to
                entry["touch_links"] = list(obj.touch_links)
            entries.append(entry)
        return {"objects": entries}

    @classmethod
    def from_dict(cls, content: Any, source: str = "scene") -> Scene:
        if not isinstance(content, dict) or not isinstance(content.get("objects", []), list):
            raise InputError(f"{source}: expected a mapping with an 'objects' list")
        scene = cls()
        for index, entry in enumerate(content.get("objects", [])):
            where = f"{source}: objects[{index}]"
            if not isinstance(entry, dict):
                raise InputError(f"{where}: expected a mapping")
            try:
                name, kind = entry["name"], entry["type"]
            except KeyError as missing:
                raise InputError(f"{where}: missing field {missing}") from None
            pose = (entry.get("xyz", [0.0, 0.0, 0.0]), entry.get("quat_xyzw", [0.0, 0.0, 0.0, 1.0]))
            try:
                if kind == "box":
                    scene.add_box(name, entry["size"], pose)
                elif kind == "sphere":
                    scene.add_sphere(name, entry["radius"], pose)
                elif kind in ("cylinder", "capsule"):
                    getattr(scene, f"add_{kind}")(name, entry["radius"], entry["length"], pose)
                elif kind == "mesh":
                    scene.add_mesh(name, entry["path"], pose, entry.get("scale", 1.0))
                else:
                    raise InputError(f"{where}.type: expected box, sphere, cylinder, capsule or mesh, got {kind!r}")
            except KeyError as missing:
                raise InputError(f"{where}: a {kind} needs the field {missing}") from None
            if entry.get("attached_to") is not None:
                scene.attach(name, entry["attached_to"], pose, entry.get("touch_links", ()))
        return scene

    def save(self, path: str | Path) -> None:
        """Write the scene to ``.toml``, ``.yaml`` or ``.yml``, atomically."""
        path = Path(path)
        content = self.to_dict()
        if path.suffix == ".toml":
            text = tomli_w.dumps(content)
        elif path.suffix in (".yaml", ".yml"):
            text = yaml.safe_dump(content, sort_keys=False)
        else:
            raise InputError(f"scene path: expected a .toml, .yaml or .yml file, got {path}")
        write_text(path, text)

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        """Read a scene from ``.toml``, ``.yaml`` or ``.yml``."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"scene file: not found: {path}")
        if path.suffix not in (".toml", ".yaml", ".yml"):
            raise InputError(f"scene file: expected a .toml, .yaml or .yml file, got {path}")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as error:
            raise InputError(f"scene file {path}: not a readable UTF-8 text file: {error}") from None
        try:
            content = tomllib.loads(text) if path.suffix == ".toml" else yaml.safe_load(text)
        except (tomllib.TOMLDecodeError, yaml.YAMLError) as error:
            raise InputError(f"scene file {path}: malformed: {error}") from None
        return cls.from_dict(content, source=f"scene file {path}")

    @classmethod
    def table_with_boxes(
        cls, n_boxes: int = 10, seed: int = 0, table_height_m: float = 0.0, reach_m: float = 0.75
    ) -> Scene:
        """A table top whose surface is at ``table_height_m``, plus ``n_boxes`` random boxes on it.

        The boxes stand in front of and beside a robot at the origin, outside a 0.25 m keep-out radius around its
        base, inside ``reach_m``.
        """
        rng = np.random.default_rng(seed)
        scene = cls().add_box("table", (1.6, 1.6, 0.05), ((0.3, 0.0, table_height_m - 0.025), (0, 0, 0, 1)))
        placed = 0
        while placed < n_boxes:
            radius = rng.uniform(0.3, reach_m)
            angle = rng.uniform(-0.75 * math.pi, 0.75 * math.pi)
            size = rng.uniform(0.03, 0.12, size=3)
            xyz = (radius * math.cos(angle), radius * math.sin(angle), table_height_m + size[2] / 2 + 0.001)
            yaw = rng.uniform(-math.pi, math.pi)
            scene.add_box(f"box{placed}", size, (xyz, (0, 0, math.sin(yaw / 2), math.cos(yaw / 2))))
            placed += 1
        return scene
