"""Robot models from example-robot-data: presets, limits, margins, collision pairs."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import safefilter as sf


def test_presets_listed_and_loaded(panda: sf.Robot, ur5: sf.Robot) -> None:
    assert {"panda", "ur5"} <= set(sf.Robot.available_presets())
    assert panda.nq == 9 and len(panda.joint_names) == 9
    assert panda.joint_names[0] == "panda_joint1" and panda.joint_names[-1] == "panda_finger_joint2"
    assert ur5.nq == 6 and ur5.joint_names[0] == "shoulder_pan_joint"


def test_unknown_preset_names_the_choices() -> None:
    with pytest.raises(sf.InputError, match=r"unknown robot 'kuka'.*panda"):
        sf.Robot.from_preset("kuka")


def test_limits_come_from_the_urdf(panda: sf.Robot) -> None:
    assert panda.velocity_limit[0] == pytest.approx(2.175)
    assert panda.velocity_limit[6] == pytest.approx(2.61)
    assert panda.velocity_limit[7] == pytest.approx(0.2)
    assert panda.position_lower[3] == pytest.approx(-3.0718)
    assert panda.position_upper[3] == pytest.approx(-0.0698)
    # URDFs carry no acceleration limits: the preset supplies them.
    assert np.all(np.isfinite(panda.acceleration_limit))


def test_overrides_and_margins() -> None:
    robot = sf.Robot.from_preset(
        "panda",
        velocity_limit={"panda_joint1": 1.0},
        acceleration_limit=5.0,
        joint_margin={"panda_joint4": 0.1},
        link_margin={"panda_hand": 0.02},
    )
    assert robot.velocity_limit[0] == 1.0 and robot.velocity_limit[1] == pytest.approx(2.175)
    assert np.all(robot.acceleration_limit == 5.0)
    assert robot.lower[3] == pytest.approx(-3.0718 + 0.1)
    assert robot.upper[3] == pytest.approx(-0.0698 - 0.1)
    hand = [i for i, link in enumerate(robot.geometry_links) if link == "panda_hand"]
    assert np.all(robot.link_margin[hand] == 0.02)
    with pytest.raises(sf.InputError, match="unknown joint"):
        sf.Robot.from_preset("panda", velocity_limit={"nope": 1.0})
    with pytest.raises(sf.InputError, match="joint_margin"):
        sf.Robot.from_preset("panda", joint_margin=-0.1)
    with pytest.raises(sf.InputError, match="link_margin"):
        sf.Robot.from_preset("panda", link_margin={"panda_hand": -1.0})


def test_collision_pairs_drop_srdf_and_adjacent(panda: sf.Robot) -> None:
    model, geometry = panda.model, panda.collision_model
    assert 0 < len(panda.self_pairs) <= 44
    for a, b in panda.self_pairs:
        ja, jb = geometry.geometryObjects[a].parentJoint, geometry.geometryObjects[b].parentJoint
        assert ja != jb
        assert model.parents[ja] != jb and model.parents[jb] != ja
    links = {(panda.geometry_links[a], panda.geometry_links[b]) for a, b in panda.self_pairs}
    # The SRDF disables link5 against link7 (their hulls overlap by design); link0 against link6 stays checked.
    assert ("panda_link5", "panda_link7") not in links and ("panda_link7", "panda_link5") not in links
    assert ("panda_link0", "panda_link6") in links or ("panda_link6", "panda_link0") in links


def test_convex_hulls_contain_the_meshes() -> None:
    hull = sf.Robot.from_preset("panda", convex_hulls=True)
    mesh = sf.Robot.from_preset("panda", convex_hulls=False)
    for g_hull, g_mesh in zip(hull.collision_model.geometryObjects, mesh.collision_model.geometryObjects):
        if type(g_mesh.geometry).__name__.startswith("BVH"):
            assert type(g_hull.geometry).__name__ == "Convex"
            # The hull contains the mesh, so its bounding box can only be larger.
            assert g_hull.geometry.aabb_radius >= g_mesh.geometry.aabb_radius - 1e-9


def test_from_urdf_errors(tmp_path: Path, panda: sf.Robot) -> None:
    with pytest.raises(sf.InputError, match="file not found"):
        sf.Robot.from_urdf(tmp_path / "missing.urdf")
    broken = tmp_path / "broken.urdf"
    broken.write_text(panda.urdf_path.read_text().replace("collision/link3.stl", "collision/nothing.stl"))
    with pytest.raises(sf.InputError, match="nothing.stl was not found"):
        sf.Robot.from_urdf(broken, package_dirs=panda.package_dirs)


def test_from_urdf_matches_preset(panda: sf.Robot) -> None:
    robot = sf.Robot.from_urdf(panda.urdf_path, panda.srdf_path, panda.package_dirs)
    assert robot.joint_names == panda.joint_names
    assert robot.self_pairs == panda.self_pairs
    assert robot.model_hash() != ""


def test_urdf_with_absolute_paths(tmp_path: Path, panda: sf.Robot) -> None:
    path = panda.urdf_with_absolute_paths(tmp_path)
    text = path.read_text()
    assert "package://" not in text and str(panda.package_dirs[0]) in text


def test_frame_pose_matches_pinocchio(panda: sf.Robot) -> None:
    data = panda.model.createData()
    pin.framesForwardKinematics(panda.model, data, panda.home)
    np.testing.assert_allclose(panda.frame_pose(panda.home), data.oMf[panda.ee_frame_id].homogeneous)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"position_upper": float("nan")}, "position_upper"),
        ({"position_lower": float("nan")}, "position_lower"),
        ({"joint_margin": float("nan")}, "joint_margin"),
        ({"position_upper": {"panda_joint1": float("nan")}}, "position_upper['panda_joint1']"),
        ({"position_upper": float("inf")}, "position_upper"),
        ({"position_lower": [-1.0] * 8 + [float("-inf")]}, "position_lower[8]"),
        ({"velocity_limit": "fast"}, "velocity_limit"),
        ({"velocity_limit": float("nan")}, "velocity_limit"),
        ({"acceleration_limit": {"panda_joint2": float("-inf")}}, "acceleration_limit"),
        ({"acceleration_limit": True}, "acceleration_limit"),
    ],
)
def test_non_finite_or_non_numeric_limit_overrides_are_refused(overrides: dict, field: str) -> None:
    with pytest.raises(sf.InputError, match=re.escape(field)):
        sf.Robot.from_preset("panda", **overrides)


def test_a_nan_limit_can_no_longer_let_a_chunk_past_joint_1() -> None:
    # With position_upper=nan accepted, this chunk (joint 1 to 2.95 rad, past its 2.8973 rad limit) passed.
    robot = sf.Robot.from_preset("panda", velocity_limit=float("inf"), acceleration_limit=float("inf"))
    assert np.isinf(robot.velocity_limit).all()  # +inf stays allowed where it means "no limit"
    checker = sf.KinematicChecker(robot, sf.Scene(), sf.JointPosition(dt=0.05))
    start = robot.home.copy()
    start[0] = 2.85
    chunk = np.repeat(start[None], 5, axis=0)
    chunk[-1, 0] = 2.95
    verdict = checker.check(chunk, sf.State(q=start))
    assert not verdict.passed
    # The last waypoint is past the limit (and, with no acceleration limit, the arm stops right there: braking too).
    joint_limits = [(v.step, v.joint) for v in verdict.reasons if v.kind == sf.ViolationKind.JOINT_LIMIT]
    assert joint_limits == [(5, "panda_joint1")]


def test_unknown_robot_keyword_is_named() -> None:
    with pytest.raises(sf.InputError, match=r"unknown keyword\(s\) \['velocity_limt'\].*velocity_limit"):
        sf.Robot.from_preset("panda", velocity_limt=2.0)


def test_binary_or_malformed_robot_files_name_the_file(tmp_path: Path, panda: sf.Robot) -> None:
    binary = tmp_path / "robot.urdf"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" * 16)
    with pytest.raises(sf.InputError, match=r"urdf: .*robot\.urdf is not a readable UTF-8 XML file"):
        sf.Robot.from_urdf(binary)
    not_urdf = tmp_path / "notes.urdf"
    not_urdf.write_text("just some text\n")
    with pytest.raises(sf.InputError, match=r"urdf: .*notes\.urdf has no <robot> element"):
        sf.Robot.from_urdf(not_urdf)
    srdf = tmp_path / "broken.srdf"
    srdf.write_text('<robot name="panda"><disable_collisions link1="panda_link0"')  # truncated XML
    with pytest.raises(sf.InputError, match=r"srdf: .*broken\.srdf could not be parsed"):
        sf.Robot.from_urdf(panda.urdf_path, srdf, panda.package_dirs)
    binary_srdf = tmp_path / "binary.srdf"
    binary_srdf.write_bytes(b"\xff\xfe\x00\x01" * 8)
    with pytest.raises(sf.InputError, match=r"srdf: .*binary\.srdf is not a readable UTF-8 XML file"):
        sf.Robot.from_urdf(panda.urdf_path, binary_srdf, panda.package_dirs)


def test_a_tool_frame_becomes_the_end_effector_and_enters_the_hashes(panda: sf.Robot) -> None:
    offset = np.eye(4)
    offset[2, 3] = 0.05
    tool = sf.Robot.from_preset("panda", tool_frames={"tip": ("panda_hand_tcp", offset)}, ee_frame="tip")
    np.testing.assert_allclose(tool.frame_pose(tool.home), panda.frame_pose(panda.home) @ offset, atol=1e-12)
    assert tool.model_hash() != panda.model_hash() and tool.kinematic_hash() != panda.kinematic_hash()
    assert sf.Robot.from_preset("panda").model_hash() == panda.model_hash()  # no tool frame: the old hash
    with pytest.raises(sf.InputError, match="already a frame"):
        sf.Robot.from_preset("panda", tool_frames={"panda_hand": ("panda_hand", offset)})
    with pytest.raises(sf.InputError, match="parent frame 'nowhere' is not in the model"):
        sf.Robot.from_preset("panda", tool_frames={"tip": ("nowhere", offset)})
    sheared = offset.copy()
    sheared[0, 1] = 0.5
    with pytest.raises(sf.InputError, match="not a rotation"):
        sf.Robot.from_preset("panda", tool_frames={"tip": ("panda_hand", sheared)})
