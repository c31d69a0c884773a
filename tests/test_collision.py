"""Collision model: pair sets, sphere lower bounds, motion bounds, pose updates and attachments."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import safefilter as sf
from safefilter.kinematic.collision import CollisionModel


def _model(robot: sf.Robot, scene: sf.Scene, margin: float = 0.01) -> CollisionModel:
    return CollisionModel(robot, scene, margin=margin, self_margin=0.0)


def test_pairs_exclude_fixed_fixed(panda: sf.Robot) -> None:
    model = _model(panda, sf.Scene.table_with_boxes(3, seed=0))
    moving_robot = sum(1 for j in model.parent_joint[: model.n_robot] if j != 0)
    assert model.n_pairs == len(panda.self_pairs) + moving_robot * 4
    names = set(model.pair_names)
    assert ("panda_link0", "table") not in names  # the base is mounted on the table
    assert ("panda_hand", "table") in names


def test_broadphase_bounds_never_exceed_exact_distances(panda: sf.Robot, rng: np.random.Generator) -> None:
    """A positive bound proves separation and never exceeds the exact distance; self pairs (two spheres) always."""
    model = _model(panda, sf.Scene.table_with_boxes(10, seed=1))
    every_pair = np.arange(model.n_pairs)
    tight = 0
    for _ in range(40):
        q = rng.uniform(panda.lower, panda.upper)
        bounds, exact = model.sphere_lower_bounds(q), model.distances(q, every_pair)
        assert np.all((bounds <= exact + 1e-9) | (bounds <= 0.0))
        assert np.all(bounds[model.pair_is_self] <= exact[model.pair_is_self] + 1e-9)
        tight += np.sum((bounds > 0) & (exact - bounds < 0.02))
    assert tight > 0  # the box bound is tight for some pairs (robot links over the table top)


def test_motion_bound_dominates_every_point_displacement(panda: sf.Robot, rng: np.random.Generator) -> None:
    """Sample points of each geometry's bounding box; their travel along a segment never exceeds the bound."""
    model = _model(panda, sf.Scene())
    objects = model.geometry_model.geometryObjects
    corners = []
    for g in objects:
        box = g.geometry.aabb_local
        lo, hi = np.array(box.min_), np.array(box.max_)
        local = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        corners.append(local)
    data = panda.model.createData()

    def points(q: np.ndarray) -> list[np.ndarray]:
        pin.forwardKinematics(panda.model, data, q)
        out = []
        for g, local in zip(objects, corners):
            placement = data.oMi[g.parentJoint] * g.placement
            out.append(local @ placement.rotation.T + placement.translation)
        return out

    for _ in range(30):
        q_a = rng.uniform(panda.lower, panda.upper)
        q_b = np.clip(q_a + rng.normal(0, 0.4, panda.nq), panda.lower, panda.upper)
        bound = model.motion_coefficients @ np.abs(q_b - q_a)
        start = points(q_a)
        for s in np.linspace(0, 1, 11)[1:]:
            moved = points(q_a + s * (q_b - q_a))
            for g in range(len(objects)):
                travel = np.linalg.norm(moved[g] - start[g], axis=1).max()
                assert travel <= s * bound[g] + 1e-9


def test_signed_distance_is_negative_in_penetration(panda: sf.Robot) -> None:
    ee = panda.frame_pose(panda.home)[:3, 3]
    model = _model(panda, sf.Scene().add_sphere("ball", 0.05, (ee, (0, 0, 0, 1))))
    d = model.distances(panda.home, np.arange(model.n_pairs))
    assert d.min() < -0.01


def test_witness_points_span_the_distance(panda: sf.Robot) -> None:
    ee = panda.frame_pose(panda.home)[:3, 3]
    model = _model(panda, sf.Scene().add_sphere("ball", 0.03, (ee + [0.2, 0, 0], (0, 0, 0, 1))))
    pairs = [i for i, (_, b) in enumerate(model.pair_names) if b == "ball"]
    d = model.distances(panda.home, np.array(pairs))
    closest = pairs[int(np.argmin(d))]
    witness = model.witness_points(panda.home, closest)
    assert witness.distance == pytest.approx(d.min())
    assert np.linalg.norm(witness.point_b - witness.point_a) == pytest.approx(witness.distance, abs=1e-6)
    ball = np.array(ee) + [0.2, 0, 0]
    assert np.linalg.norm(witness.point_b - ball) == pytest.approx(0.03, abs=1e-6)


def test_attached_object_moves_with_the_hand(panda: sf.Robot) -> None:
    scene = sf.Scene().add_box("grasped", (0.04, 0.04, 0.04), np.eye(4))
    scene.add_box("wall", (0.02, 1.0, 1.0), ((0.6, 0.0, 0.4), (0, 0, 0, 1)))
    scene.attach("grasped", "panda_hand_tcp", ((0.0, 0.0, 0.0), (0, 0, 0, 1)), touch_links=panda.touch_links)
    model = _model(panda, scene)
    names = set(model.pair_names)
    assert ("grasped", "wall") in names
    assert ("panda_leftfinger", "grasped") not in names and ("panda_link5", "grasped") in names
    gid = model.scene_ids["grasped"]
    pin.forwardKinematics(panda.model, model.data, panda.home)
    model.place(panda.home)
    np.testing.assert_allclose(model.geometry_data.oMg[gid].translation, panda.frame_pose(panda.home)[:3, 3], atol=1e-9)


def test_tight_segment_bound_dominates_point_travel(panda: sf.Robot, rng: np.random.Generator) -> None:
    """The start-tightened bound still dominates the travel of every sampled point (robot geometry vs the world)."""
    scene = sf.Scene().add_sphere("far", 0.01, ((5.0, 5.0, 5.0), (0, 0, 0, 1)))
    model = _model(panda, scene)
    objects = model.geometry_model.geometryObjects
    data = panda.model.createData()
    pair_of = {int(a): p for p, (a, b) in enumerate(zip(model.pair_a, model.pair_b)) if b == model.scene_ids["far"]}
    tighter = 0
    for _ in range(30):
        q_a = rng.uniform(panda.lower, panda.upper)
        q_b = np.clip(q_a + rng.normal(0, 0.3, panda.nq), panda.lower, panda.upper)
        path = np.vstack([q_a, q_b])
        _, centers, origins = model.broadphase(path)
        motion = model.segment_motion_bounds(path, centers, origins)[0]
        static = model.pair_motion_bounds(model.pair_coefficients, np.abs(q_b - q_a))
        tighter += int(np.sum(motion < static - 1e-9))
        assert np.all(motion <= static + 1e-12)
        for g, pair in pair_of.items():
            box = objects[g].geometry.aabb_local
            lo, hi = np.array(box.min_), np.array(box.max_)
            local = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            points = []
            for s in np.linspace(0, 1, 21):
                pin.forwardKinematics(panda.model, data, q_a + s * (q_b - q_a))
                placement = data.oMi[objects[g].parentJoint] * objects[g].placement
                points.append(local @ placement.rotation.T + placement.translation)
            path_length = sum(np.linalg.norm(points[i + 1] - points[i], axis=1) for i in range(20))
            assert path_length.max() <= motion[pair] + 1e-9
    assert tighter > 0


@pytest.mark.parametrize("n_boxes", [10, 200])
def test_segment_bounds_are_sound_and_never_looser_than_the_chain_bounds(
    panda: sf.Robot, rng: np.random.Generator, n_boxes: int
) -> None:
    # What the sweep relies on, checked against exact coal distances along each segment, not against the formula:
    # no pair's distance drops by more than its bound M on a segment, i.e. d(s) >= max(d0 - s M, d1 - (1 - s) M).
    model = _model(panda, sf.Scene.table_with_boxes(n_boxes, seed=3))
    path = np.clip(panda.home + np.cumsum(rng.normal(0, 0.05, (6, panda.nq)), axis=0), panda.lower, panda.upper)
    _, centers, origins = model.broadphase(path)
    got = model.segment_motion_bounds(path, centers, origins)
    chain = model.pair_motion_bounds(model.pair_coefficients_for_path(path), np.abs(np.diff(path, axis=0)))
    assert np.all(got <= chain + 1e-12) and np.any(got < chain - 1e-6)  # tighter somewhere, looser nowhere
    pairs = rng.choice(model.n_pairs, size=min(model.n_pairs, 60), replace=False)
    fractions = np.linspace(0.0, 1.0, 11)
    for k in range(len(path) - 1):
        d = np.array([model.distances(path[k] + s * (path[k + 1] - path[k]), pairs) for s in fractions])
        bound = got[k, pairs]
        lower = np.maximum(d[0] - fractions[:, None] * bound, d[-1] - (1 - fractions[:, None]) * bound)
        assert np.all(d >= lower - 1e-6)


@pytest.mark.parametrize("n_boxes", [0, 10])
def test_broadphase_matches_the_reference_formula(panda: sf.Robot, rng: np.random.Generator, n_boxes: int) -> None:
    model = _model(panda, sf.Scene.table_with_boxes(n_boxes, seed=4))
    path = np.clip(panda.home + np.cumsum(rng.normal(0, 0.1, (4, panda.nq)), axis=0), panda.lower, panda.upper)
    bounds, centers, origins = model.broadphase(path)
    # Written out with Pinocchio's own placements: sphere-sphere bounds, raised by the sphere-to-box bound.
    data = panda.model.createData()
    for s, q in enumerate(path):
        pin.forwardKinematics(panda.model, data, q)
        world = np.array(
            [data.oMi[int(j)].act(c) for j, c in zip(model.parent_joint, model.sphere_center)]
        )  # (G, 3); static objects sit on joint 0, the identity
        np.testing.assert_allclose(centers[:, s].T, world, atol=1e-12)
        np.testing.assert_allclose(origins[s], [data.oMi[j].translation for j in range(panda.model.njoints)])
        expected = (
            np.linalg.norm(world[model.pair_a] - world[model.pair_b], axis=1)
            - model.sphere_radius[model.pair_a]
            - model.sphere_radius[model.pair_b]
        )
        for p in np.nonzero(model.parent_joint[model.pair_b] == 0)[0]:
            a, b = model.pair_a[p], model.pair_b[p]
            local = model._box_rotation[b].T @ (world[a] - model._box_translation[b])
            outside = np.maximum(np.abs(local) - model._box_half[b], 0.0)
            expected[p] = max(expected[p], np.linalg.norm(outside) - model.sphere_radius[a])
        np.testing.assert_allclose(bounds[s], expected, atol=1e-12)


@pytest.mark.parametrize("preset", ["panda", "ur5"])
def test_compiled_joint_placements_match_pinocchio(preset: str, rng: np.random.Generator) -> None:
    robot = sf.Robot.from_preset(preset)
    model = _model(robot, sf.Scene.table_with_boxes(0))
    assert model._chain is not None
    configurations = rng.uniform(robot.lower, robot.upper, (8, robot.nq))
    got = model.joint_placements(configurations).copy()
    data = robot.model.createData()
    for s, q in enumerate(configurations):
        pin.forwardKinematics(robot.model, data, q)
        for j in range(robot.model.njoints):
            np.testing.assert_allclose(got[s, j], data.oMi[j].homogeneous, atol=1e-12)


def test_distance_gradients_match_the_point_jacobian_formula(panda: sf.Robot, rng: np.random.Generator) -> None:
    """The gradient's one-cross-product form equals :math:`n^\\top (J_b(p_b) - J_a(p_a))` with each point's full
    3 x nv Jacobian :math:`J^v - [p - o]_\\times J^\\omega`, self pairs and scene pairs alike."""
    pose = np.eye(4)
    pose[:3, 3] = (0.45, 0.0, 0.35)
    scene = sf.Scene().add_box("box", (0.2, 0.2, 0.2), pose)
    model = _model(panda, scene)
    data = model.data
    pairs = np.arange(len(model.pair_names))
    for _ in range(5):
        q = np.clip(panda.home + rng.normal(0, 0.4, panda.nq), panda.lower, panda.upper)
        distances, gradients, witnesses = model.distance_gradients(q, pairs)

        def point_jacobian(joint: int, point: np.ndarray) -> np.ndarray:
            if joint == 0:
                return np.zeros((3, panda.nq))
            jacobian = pin.getJointJacobian(panda.model, data, joint, pin.LOCAL_WORLD_ALIGNED)
            return jacobian[:3] - np.cross(point - data.oMi[joint].translation, jacobian[3:].T).T

        for i, witness in enumerate(witnesses):
            a, b = model.pair_a[i], model.pair_b[i]
            j_a = point_jacobian(int(model.parent_joint[a]), witness.point_a)
            j_b = point_jacobian(int(model.parent_joint[b]), witness.point_b)
            np.testing.assert_allclose(gradients[i], witness.normal @ (j_b - j_a), atol=1e-12)
        assert np.all(np.isfinite(distances))


@pytest.mark.parametrize("compiled", [True, False])
def test_interval_bounds_are_the_broadphase_bounds_at_the_interpolated_configurations(
    panda: sf.Robot, rng: np.random.Generator, compiled: bool
) -> None:
    """The sweep's midpoint bounds equal the full broadphase's at q_k + s (q_{k+1} - q_k), bit for bit, with the
    compiled chain and through Pinocchio's placements alike, box pairs of moved objects included."""
    model = _model(panda, sf.Scene.table_with_boxes(4, seed=2))
    pose = np.eye(4)
    pose[:3, 3] = (0.5, -0.1, 0.3)
    model.scene.set_pose(list(model.scene.objects)[1], pose)
    model.sync_poses()
    if not compiled:
        model._chain = None
    path = rng.uniform(panda.lower, panda.upper, (6, panda.nq))
    segment, fraction = rng.integers(0, 5, 30), rng.uniform(0.0, 1.0, 30)
    config, pair = np.repeat(np.arange(30), 4), rng.integers(0, model.n_pairs, 120)
    q, bounds = model.interval_bounds(path, segment, fraction, config, pair)
    expected_q = path[segment] + fraction[:, None] * (path[segment + 1] - path[segment])
    np.testing.assert_array_equal(q, expected_q)
    np.testing.assert_array_equal(bounds, model.broadphase(expected_q)[0][config, pair])
    assert np.any(model._box_row[pair] >= 0) and np.any(model._box_row[pair] < 0)  # both kinds of bound ran


def test_grouped_distances_are_the_per_configuration_distances(panda: sf.Robot, rng: np.random.Generator) -> None:
    model = _model(panda, sf.Scene.table_with_boxes(4, seed=3))
    configurations = rng.uniform(panda.lower, panda.upper, (3, panda.nq))
    runs = [(0, np.array([0, 5, 9])), (2, np.array([1])), (1, np.arange(model.n_pairs))]
    config = np.concatenate([np.full(len(pairs), k) for k, pairs in runs])
    pairs = np.concatenate([pairs for _, pairs in runs])
    ends = np.cumsum([len(pairs) for _, pairs in runs])
    got = model.grouped_distances(configurations, config, pairs, ends)
    expected = np.concatenate([model.distances(configurations[k], p) for k, p in runs])
    # Within GJK's relative tolerance, not bitwise: coal starts each pair's GJK from its previous call's result
    # (measured: up to 1.7e-6 of the distance apart).
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-9)
    assert len(got) == 4 + model.n_pairs


def test_segment_bounds_of_chosen_entries_are_those_of_the_full_computation(
    panda: sf.Robot, rng: np.random.Generator
) -> None:
    """Bounding only the entries asked for (the checker asks for those the chain bounds leave open) gives their
    values bit for bit and inf (no bound) elsewhere."""
    model = _model(panda, sf.Scene.table_with_boxes(6, seed=5))
    path = np.clip(panda.home + np.cumsum(rng.normal(0, 0.05, (6, panda.nq)), axis=0), panda.lower, panda.upper)
    _, centers, origins = model.broadphase(path)
    full = model.segment_motion_bounds(path, centers, origins)
    entries = rng.random(full.shape) < 0.05
    entries[2, :] = False  # a segment with no entry at all
    got = model.segment_motion_bounds(path, centers, origins, entries=entries)
    np.testing.assert_array_equal(got[entries], full[entries])
    assert np.all(got[~entries] == np.inf) and entries.sum() > 0
