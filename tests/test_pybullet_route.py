"""The PyBullet reference engine: the same pairs as the checker, hand-built distances, tunnelling caught."""

from __future__ import annotations

import numpy as np

import safefilter as sf
from safefilter.kinematic.reference.pybullet_route import PyBulletReference

# PyBullet pads each hull by a 1 mm collision margin (and rounds box edges by it): distances differ by up to ~1 mm.
DISTANCE_TOLERANCE_M = 0.002


def _min_by_name(names: list[tuple[str, str]], distances: np.ndarray) -> dict[frozenset[str], float]:
    """Smallest distance per unordered name pair (coal has one pair per geometry, PyBullet one per link)."""
    out: dict[frozenset[str], float] = {}
    for name, d in zip(names, distances):
        key = frozenset(name)
        out[key] = min(out.get(key, np.inf), float(d))
    return out


def test_same_pairs_as_safefilter(panda: sf.Robot) -> None:
    scene = sf.Scene.table_with_boxes(3, seed=0)
    collision = sf.KinematicChecker(panda, scene, margin=0.0).collision
    with PyBulletReference(panda, scene) as reference:
        assert {frozenset(n) for n in reference.pair_names} == {frozenset(n) for n in collision.pair_names}
        assert len(set(map(frozenset, reference.pair_names))) == reference.n_pairs


def test_hand_built_collision_and_free_distances(panda: sf.Robot) -> None:
    scene = sf.Scene.table_with_boxes(10, seed=3)
    hand = panda.frame_pose(panda.home, "panda_hand")[:3, 3]
    # A 6 cm cube around the hand: the home configuration penetrates it in any engine.
    scene.add_box("on_hand", (0.06, 0.06, 0.06), (hand, (0, 0, 0, 1)))
    checker = sf.KinematicChecker(panda, scene, margin=0.0)
    collision = checker.collision
    all_pairs = np.arange(collision.n_pairs)
    with PyBulletReference(panda, scene) as reference:
        coal_d = collision.distances(panda.home, all_pairs)
        bullet_d = reference.pair_distances(panda.home, max_distance=0.2)
        coal_hand = _min_by_name(collision.pair_names, coal_d)[frozenset(("panda_hand", "on_hand"))]
        bullet_hand = _min_by_name(reference.pair_names, bullet_d)[frozenset(("panda_hand", "on_hand"))]
        assert coal_hand < 0 and bullet_hand < 0
        assert reference.min_distance(panda.home) < 0
        assert not checker.check_path(np.vstack([panda.home, panda.home])).passed

        # Free: move the cube 12 cm forward (world x); the closest pair and every pair within 15 cm must agree.
        scene.set_pose("on_hand", (hand + np.array([0.12, 0.0, 0.0]), (0, 0, 0, 1)))
        q = panda.home
        collision = checker.collision  # the property picks up the pose change
        coal_by = _min_by_name(collision.pair_names, collision.distances(q, all_pairs))
        bullet_by = _min_by_name(reference.pair_names, reference.pair_distances(q, max_distance=0.2))
        closest = min(coal_by, key=coal_by.__getitem__)
        assert 0.0 < coal_by[closest] < 0.2
        assert abs(coal_by[closest] - bullet_by[closest]) <= DISTANCE_TOLERANCE_M
        near = [key for key, d in coal_by.items() if d < 0.15]
        assert near
        for key in near:
            assert abs(coal_by[key] - bullet_by[key]) <= DISTANCE_TOLERANCE_M, (
                sorted(key),
                coal_by[key],
                bullet_by[key],
            )


def test_reference_catches_tunnelling(fast_panda: sf.Robot) -> None:
    """A 1 cm plate that neither waypoint touches: dense sampling must find it, like the checker's sweep."""
    q0, q1 = fast_panda.home.copy(), fast_panda.home.copy()
    q0[0], q1[0] = -0.8, 0.8
    hand = fast_panda.frame_pose(fast_panda.home, "panda_hand")[:3, 3]
    scene = sf.Scene().add_box("plate", (0.1, 0.01, 0.1), (hand, (0, 0, 0, 1)))
    path = np.vstack([q0, q1])
    with PyBulletReference(fast_panda, scene) as reference:
        assert reference.min_distance(q0) > 0 and reference.min_distance(q1) > 0
        result = reference.check_path(path, resolution_m=0.01)
        assert result.collides and result.step_flags.tolist() == [True]
        assert result.min_distance < 0
    checker = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(dt=0.05), margin=0.0)
    verdict = checker.check(path[1:], sf.State(q=q0))
    assert {v.kind for v in verdict.reasons} == {sf.ViolationKind.SCENE_COLLISION}
