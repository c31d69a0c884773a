"""Scenes: shapes, poses, attachments and TOML/YAML files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import safefilter as sf
from safefilter.kinematic.scene import as_pose, matrix_to_quat_xyzw, quat_xyzw_to_matrix


def test_quaternion_round_trip(rng: np.random.Generator) -> None:
    for _ in range(50):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        back = matrix_to_quat_xyzw(quat_xyzw_to_matrix(quat))
        assert min(np.abs(back - quat).max(), np.abs(back + quat).max()) < 1e-9


def test_pose_forms_agree() -> None:
    yaw = 0.3
    matrix = as_pose(((1.0, 2.0, 3.0), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))))
    assert matrix[0, 3] == 1.0 and matrix[2, 3] == 3.0
    assert matrix[0, 0] == pytest.approx(math.cos(yaw)) and matrix[1, 0] == pytest.approx(math.sin(yaw))
    np.testing.assert_array_equal(as_pose(matrix), matrix)


@pytest.mark.parametrize(
    "pose",
    [np.eye(3), np.full((4, 4), np.nan), ((0, 0), (0, 0, 0, 1)), ((0, 0, 0), (0, 0, 0, 0)), 2.0 * np.eye(4)],
)
def test_bad_poses_raise(pose: object) -> None:
    with pytest.raises(sf.InputError, match="pose"):
        sf.Scene().add_sphere("s", 0.1, pose)  # type: ignore[arg-type]


def test_shapes_and_errors(tmp_path: Path) -> None:
    scene = sf.Scene()
    scene.add_box("b", (0.1, 0.2, 0.3), np.eye(4))
    scene.add_sphere("s", 0.05, np.eye(4))
    scene.add_cylinder("c", 0.05, 0.2, np.eye(4))
    scene.add_capsule("k", 0.05, 0.2, np.eye(4))
    assert len(scene) == 4 and "b" in scene
    np.testing.assert_allclose(scene["b"].geometry.halfSide, [0.05, 0.1, 0.15])
    with pytest.raises(sf.InputError, match="already used"):
        scene.add_sphere("s", 0.1, np.eye(4))
    with pytest.raises(sf.InputError, match="positive"):
        scene.add_box("neg", (0.1, -0.2, 0.3), np.eye(4))
    with pytest.raises(sf.InputError, match="mesh file not found"):
        scene.add_mesh("m", tmp_path / "nothing.stl", np.eye(4))
    with pytest.raises(sf.InputError, match="no object named 'x'"):
        scene.set_pose("x", np.eye(4))


def test_mesh_object(panda: sf.Robot) -> None:
    mesh = panda.package_dirs[0] / "example-robot-data/robots/panda_description/meshes/collision/hand.stl"
    scene = sf.Scene().add_mesh("hand_copy", mesh, np.eye(4), scale=2.0)
    assert scene["hand_copy"].geometry.aabb_radius > 0.1


def test_set_pose_does_not_change_structure() -> None:
    scene = sf.Scene().add_box("b", (0.1, 0.1, 0.1), np.eye(4))
    version = scene.structure_version
    scene.set_pose("b", ((0.5, 0.0, 0.0), (0, 0, 0, 1)))
    assert scene.structure_version == version and scene["b"].pose[0, 3] == 0.5
    scene.remove("b")
    assert scene.structure_version == version + 1 and len(scene) == 0


@pytest.mark.parametrize("suffix", [".toml", ".yaml"])
def test_file_round_trip(tmp_path: Path, suffix: str) -> None:
    scene = sf.Scene.table_with_boxes(4, seed=3)
    scene.add_cylinder("can", 0.03, 0.12, ((0.4, 0.1, 0.06), (0, 0, 0, 1)))
    scene.attach("can", "panda_hand", ((0, 0, 0.1), (0, 0, 0, 1)), touch_links=["panda_leftfinger"])
    path = tmp_path / f"scene{suffix}"
    scene.save(path)
    loaded = sf.Scene.load(path)
    assert list(loaded.objects) == list(scene.objects)
    for name in scene.objects:
        np.testing.assert_allclose(loaded[name].pose, scene[name].pose, atol=1e-12)
        assert loaded[name].params == scene[name].params
    assert loaded["can"].attached_to == "panda_hand" and loaded["can"].touch_links == ("panda_leftfinger",)


@pytest.mark.parametrize(
    ("text", "suffix", "message"),
    [
        ("objects = [ {name = 'a' ", ".toml", "malformed"),
        ("objects: [{name: a, type: box}]", ".yaml", "needs the field 'size'"),
        ("objects: [{name: a, type: cone, radius: 1}]", ".yaml", "type: expected box"),
        ("objects: [{type: box, size: [1, 1, 1]}]", ".yaml", "missing field 'name'"),
        ("- 1\n- 2", ".yaml", "mapping"),
        ("objects: [{name: a, type: sphere, radius: -1}]", ".yaml", "positive"),
    ],
)
def test_malformed_scene_files(tmp_path: Path, text: str, suffix: str, message: str) -> None:
    path = tmp_path / f"bad{suffix}"
    path.write_text(text)
    with pytest.raises(sf.InputError, match=message):
        sf.Scene.load(path)


@pytest.mark.parametrize("suffix", [".toml", ".yaml"])
def test_a_binary_scene_file_names_the_file(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"scene{suffix}"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00" * 8)
    with pytest.raises(sf.InputError, match=rf"scene file .*scene\{suffix}: not a readable UTF-8 text file"):
        sf.Scene.load(path)


def test_missing_scene_file(tmp_path: Path) -> None:
    with pytest.raises(sf.InputError, match="not found"):
        sf.Scene.load(tmp_path / "none.toml")


def _wall_and_hand(panda: sf.Robot) -> tuple[sf.KinematicChecker, np.ndarray, np.ndarray]:
    """A checker with a wall 1 m away from the hand, a hold chunk, and a pose that puts the wall on the hand."""
    hand = panda.frame_pose(panda.home, "panda_hand")
    away = hand.copy()
    away[:3, 3] += (0.0, 1.0, 0.0)
    scene = sf.Scene().add_box("wall", (0.05, 0.3, 0.3), away)
    checker = sf.KinematicChecker(panda, scene, sf.JointPosition(0.05), margin=0.01)
    return checker, np.repeat(panda.home[None], 5, axis=0), hand


def test_scene_edited_in_place_raises_and_set_pose_moves_the_wall(panda: sf.Robot) -> None:
    """Issue 12, item 6: a pose edited in place used to move the wall unseen; only set_pose moves it now."""
    checker, chunk, hand = _wall_and_hand(panda)
    scene, state = checker.scene, sf.State(panda.home)
    assert checker.check(chunk, state).passed
    wall = scene["wall"]
    with pytest.raises(ValueError, match="read-only"):
        wall.pose[:3, 3] = hand[:3, 3]
    with pytest.raises(ValueError, match="read-only"):
        wall.pose[0, 3] = np.nan
    with pytest.raises(ValueError, match="WRITEABLE"):
        wall.pose.setflags(write=True)
    with pytest.raises(sf.InputError, match="'wall': pose is read-only; move objects with Scene.set_pose"):
        wall.pose = hand  # type: ignore[misc]
    with pytest.raises(sf.InputError, match="version is read-only"):
        wall.version = 99  # type: ignore[misc]
    assert checker.check(chunk, state).passed
    np.testing.assert_array_equal(wall.pose[:3, 3], hand[:3, 3] + (0.0, 1.0, 0.0))
    scene.set_pose("wall", hand)
    verdict = checker.check(chunk, state)
    assert not verdict.passed
    assert {v.kind for v in verdict.reasons} == {sf.ViolationKind.SCENE_COLLISION}
    with pytest.raises(ValueError, match="read-only"):
        scene["wall"].pose[:3, 3] = 0.0  # the pose set_pose stored is read-only too


def test_scene_sizes_and_object_table_cannot_be_edited(panda: sf.Robot) -> None:
    checker, chunk, _ = _wall_and_hand(panda)
    scene, state = checker.scene, sf.State(panda.home)
    wall = scene["wall"]
    with pytest.raises(TypeError, match="does not support item assignment"):
        wall.params["size"] = [5.0, 5.0, 5.0]  # type: ignore[index]
    assert wall.params["size"] == (0.05, 0.3, 0.3)
    # The geometry handed out is a copy: growing it does not grow the wall the checker sees.
    copy = wall.geometry
    copy.halfSide = np.array([5.0, 5.0, 5.0])
    np.testing.assert_allclose(wall.geometry.halfSide, [0.025, 0.15, 0.15])
    assert checker.check(chunk, state).passed
    with pytest.raises(TypeError, match="does not support item assignment"):
        scene.objects["wall"] = wall  # type: ignore[index]
    with pytest.raises(AttributeError):
        scene.pose_version = 0  # type: ignore[misc]
    with pytest.raises(AttributeError):
        scene.structure_version = 0  # type: ignore[misc]
    assert scene.to_dict()["objects"][0]["size"] == [0.05, 0.3, 0.3]
