"""Action spaces: joint targets, joint deltas, and the end-effector DLS controller model."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import safefilter as sf
from safefilter.kinematic.action_space import action_space_from_config


def test_joint_position_and_delta(panda: sf.Robot, rng: np.random.Generator) -> None:
    chunk = rng.normal(0, 0.01, (5, panda.nq))
    q0 = panda.home
    np.testing.assert_allclose(
        sf.JointPosition(0.05, scale=2.0, offset=0.1).waypoints(chunk, q0, panda), 0.1 + 2 * chunk
    )
    delta = sf.JointDelta(0.05).waypoints(chunk, q0, panda)
    np.testing.assert_allclose(delta[0], q0 + chunk[0])
    np.testing.assert_allclose(delta[-1], q0 + chunk.sum(axis=0))


@pytest.mark.parametrize("dt", [0.0, -1.0, float("nan")])
def test_bad_dt(dt: float) -> None:
    with pytest.raises(sf.InputError, match="dt"):
        sf.JointPosition(dt)


def test_frame_jacobian_matches_finite_differences(panda: sf.Robot, rng: np.random.Generator) -> None:
    """The LOCAL_WORLD_ALIGNED frame Jacobian that EEDelta's DLS step uses, against central differences."""
    model, data = panda.model, panda.model.createData()
    fid, eps = panda.ee_frame_id, 1e-6
    for _ in range(5):
        q = rng.uniform(panda.lower, panda.upper)
        jacobian = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        numeric = np.zeros_like(jacobian)
        for i in range(panda.nq):
            dq = np.zeros(panda.nq)
            dq[i] = eps
            plus, minus = panda.frame_pose(q + dq), panda.frame_pose(q - dq)
            numeric[:3, i] = (plus[:3, 3] - minus[:3, 3]) / (2 * eps)
            numeric[3:, i] = pin.log3(plus[:3, :3] @ minus[:3, :3].T) / (2 * eps)
        np.testing.assert_allclose(jacobian, numeric, atol=1e-6)


def test_ee_delta_tracks_small_commands(panda: sf.Robot, rng: np.random.Generator) -> None:
    space = sf.EEDelta(dt=0.05, ik_iterations=3)
    q0 = panda.home
    start = panda.frame_pose(q0)
    action = np.array([0.01, -0.005, 0.008, 0.0, 0.0, 0.02, -1.0])
    waypoints = space.waypoints(action[None], q0, panda)
    end = panda.frame_pose(waypoints[0])
    np.testing.assert_allclose(end[:3, 3] - start[:3, 3], action[:3], atol=2e-4)
    np.testing.assert_allclose(pin.log3(end[:3, :3] @ start[:3, :3].T), action[3:6], atol=2e-3)


def test_ee_delta_scaling(panda: sf.Robot) -> None:
    action = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]])
    scaled = sf.EEDelta(dt=0.05, translation_scale=0.01, ik_iterations=3).waypoints(action, panda.home, panda)
    moved = panda.frame_pose(scaled[0])[:3, 3] - panda.frame_pose(panda.home)[:3, 3]
    assert moved[0] == pytest.approx(0.01, abs=3e-4)


def test_ee_delta_gripper_respects_finger_limits(panda: sf.Robot) -> None:
    space = sf.EEDelta(dt=0.05)
    chunk = np.zeros((6, 7))
    chunk[:, 6] = 1.0  # close from fully open
    waypoints = space.waypoints(chunk, panda.home, panda)
    fingers = np.vstack([panda.home, waypoints])[:, panda.gripper_indices]
    velocity = np.diff(fingers, axis=0) / space.dt
    acceleration = np.diff(np.vstack([np.zeros(2), velocity]), axis=0) / space.dt
    assert np.all(np.abs(velocity) <= panda.velocity_limit[panda.gripper_indices] + 1e-12)
    assert np.all(np.abs(acceleration) <= panda.acceleration_limit[panda.gripper_indices] + 1e-9)
    assert np.all(np.diff(fingers[:, 0]) <= 0) and fingers[-1, 0] == pytest.approx(0.0)  # closes, then holds


def test_ee_delta_validates_width(panda: sf.Robot) -> None:
    with pytest.raises(sf.InputError, match=r"chunk: expected shape \(any, 7\)"):
        sf.EEDelta().validate(np.zeros((5, 6)), panda)


def test_ee_delta_keeps_separate_kinematics_per_robot(panda: sf.Robot, ur5: sf.Robot) -> None:
    """One EEDelta used on two robots maps each with its own model (never another robot's data)."""
    space = sf.EEDelta(dt=0.05)
    action = np.array([[0.005, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]])
    on_panda = space.waypoints(action, panda.home, panda)
    on_ur5 = space.waypoints(action, ur5.home, ur5)
    assert on_panda.shape == (1, 9) and on_ur5.shape == (1, 6)
    np.testing.assert_allclose(on_panda, sf.EEDelta(dt=0.05).waypoints(action, panda.home, panda))


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: sf.JointPosition(scale=float("inf")), "scale"),
        (lambda: sf.JointPosition(offset=float("nan")), "offset"),
        (lambda: sf.JointPosition(scale=[1.0, float("nan")]), "scale"),
        (lambda: sf.JointPosition(scale=0.0), "scale"),
        (lambda: sf.JointDelta(scale=float("nan")), "scale"),
        (lambda: sf.JointDelta(scale=True), "scale"),
        (lambda: sf.EEDelta(translation_scale=float("inf")), "translation_scale"),
        (lambda: sf.EEDelta(damping=float("nan")), "damping"),
        (lambda: sf.EEDelta(ik_iterations=2.5), "ik_iterations"),
        (lambda: sf.EEDelta(ik_iterations=10**9), "ik_iterations"),
        (lambda: sf.JointPosition(dt="0.05"), "dt"),
        (lambda: sf.JointDelta(dt=None), "dt"),
        (lambda: sf.EEDelta(dt=float("nan")), "dt"),
    ],
)
def test_non_finite_or_mistyped_parameters_are_refused_at_construction(build, field: str) -> None:
    with pytest.raises(sf.InputError, match=f"^{field}: "):
        build()


def test_per_joint_scale_is_kept_and_serialised(panda: sf.Robot) -> None:
    space = sf.JointPosition(scale=[2.0] * panda.nq)
    np.testing.assert_array_equal(space.waypoints(np.ones((1, panda.nq)), panda.home, panda), 2.0 * np.ones((1, 9)))
    assert action_space_from_config(space.to_config()).to_config() == space.to_config()


def test_ee_delta_copies_map_chunks_like_the_original(panda: sf.Robot) -> None:
    import copy
    import pickle

    space = sf.EEDelta()
    chunk = np.array([[0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 1.0]] * 3)
    expected = space.waypoints(chunk, panda.home, panda)
    for clone in (copy.deepcopy(space), pickle.loads(pickle.dumps(space))):
        np.testing.assert_array_equal(clone.waypoints(chunk, panda.home, panda), expected)


def _textbook_dls(space: sf.EEDelta, chunk: np.ndarray, q0: np.ndarray, robot: sf.Robot, dq0: np.ndarray) -> np.ndarray:
    """EEDelta's controller model written plainly: forward kinematics, Jacobian and np.linalg.solve per step."""
    model, data = robot.model, robot.model.createData()
    fid, arm, idx = robot.ee_frame_id, robot.arm_indices, robot.gripper_indices
    out, q, v_fingers = np.empty((len(chunk), robot.nq)), q0.copy(), dq0[idx].copy()
    for k, action in enumerate(chunk):
        pin.framesForwardKinematics(model, data, q)
        pose = data.oMf[fid]
        p_target = pose.translation + space.translation_scale * action[:3]
        r_target = pin.exp3(space.rotation_scale * action[3:6]) @ pose.rotation
        q_prev = q.copy()
        for _ in range(space.ik_iterations):
            pin.framesForwardKinematics(model, data, q)
            pose = data.oMf[fid]
            error = np.concatenate([p_target - pose.translation, pin.log3(r_target @ pose.rotation.T)])
            jacobian = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:, arm]
            q[arm] += jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + space.damping**2 * np.eye(6), error)
        g = float(np.clip(action[6], -1.0, 1.0))
        spec = robot.gripper
        target = spec.open_position + (spec.closed_position - spec.open_position) * (g + 1.0) / 2.0
        v_max, a_max = robot.velocity_limit[idx], robot.acceleration_limit[idx]
        v = np.clip(
            np.clip((target - q_prev[idx]) / space.dt, -v_max, v_max),
            v_fingers - a_max * space.dt,
            v_fingers + a_max * space.dt,
        )
        q[idx] = q_prev[idx] + v * space.dt
        v_fingers = (q[idx] - q_prev[idx]) / space.dt
        out[k] = q
    return out


def _random_chunks(robot: sf.Robot, rng: np.random.Generator, scale: float, n: int):
    """(chunk, q0, dq0): EEDelta chunks with translations of about ``scale`` [m] a step, fingers moving."""
    for _ in range(n):
        translation, rotation = rng.normal(0, scale, (5, 3)), rng.normal(0, 3 * scale, (5, 3))
        chunk = np.hstack([translation, rotation, rng.uniform(-1.5, 1.5, (5, 1))])
        q0 = np.clip(robot.home + rng.normal(0, 0.3, robot.nq), robot.lower, robot.upper)
        yield chunk, q0, rng.normal(0, 0.05, robot.nq)


def test_the_pinocchio_controller_is_the_textbook_loop_bit_for_bit(panda: sf.Robot, rng: np.random.Generator) -> None:
    """Its shortcuts (the pose from the Jacobian's pass, LAPACK's gesv called directly, min/max for np.clip) give
    the plain loop's waypoints bit for bit, on small and wide chunks and with the fingers moving."""
    space = sf.EEDelta(dt=0.05)
    for scale in (0.005, 0.02, 0.08):
        for chunk, q0, dq0 in _random_chunks(panda, rng, scale, 20):
            expected = _textbook_dls(space, chunk, q0, panda, dq0)
            np.testing.assert_array_equal(space.waypoints_pinocchio(chunk, q0, panda, dq0), expected)


def _first_difference(a: np.ndarray, b: np.ndarray, tolerance: float) -> int | None:
    rows = np.nonzero(np.abs(a - b).max(axis=1) > tolerance)[0]
    return int(rows[0]) if len(rows) else None


@pytest.mark.parametrize("robot_name", ["panda", "ur5"])
def test_the_compiled_controller_matches_pinocchio(robot_name: str, request, rng: np.random.Generator) -> None:
    """Within 1e-12 rad wherever the chunk is executable; where a wide chunk's waypoints differ by more (the DLS
    amplifies rounding far beyond the limits), a velocity or position limit has already failed, so the checker's
    verdict is the same."""
    robot: sf.Robot = request.getfixturevalue(robot_name)
    space = sf.EEDelta(dt=0.05)
    for scale in (0.005, 0.02, 0.08, 0.3):
        for chunk, q0, dq0 in _random_chunks(robot, rng, scale, 40):
            compiled, reference = (
                space.waypoints(chunk, q0, robot, dq0),
                space.waypoints_pinocchio(chunk, q0, robot, dq0),
            )
            k = _first_difference(compiled, reference, 1e-12)
            if scale <= 0.02:
                assert k is None, (scale, np.abs(compiled - reference).max())  # policy-sized steps: always agree
            if k is None:
                continue
            path = np.vstack([q0, reference])[: k + 2]
            too_fast = np.abs(np.diff(path, axis=0)) > robot.velocity_limit * space.dt
            outside = (path[1:] < robot.lower) | (path[1:] > robot.upper)
            assert too_fast.any() or outside.any(), (scale, k, np.abs(compiled - reference).max())


def test_the_compiled_rotation_maps_match_pinocchio(rng: np.random.Generator) -> None:
    from safefilter.kinematic import _ik_kernels

    matrix, vector = np.empty((3, 3)), np.empty(3)
    for angle in (0.0, 1e-9, 1e-5, 1e-3, 0.5, 2.0, np.pi - 1e-2, np.pi - 1e-4, np.pi - 1e-7):
        for _ in range(50):
            axis = rng.normal(size=3)
            v = angle * axis / np.linalg.norm(axis)
            rotation = pin.exp3(v)
            _ik_kernels.exp3(v, matrix)
            np.testing.assert_allclose(matrix, rotation, atol=1e-14)
            _ik_kernels.log3(rotation, vector)
            np.testing.assert_allclose(vector, pin.log3(rotation), atol=1e-9 if angle > 3 else 1e-13)
    _ik_kernels.log3(pin.exp3(np.array([np.pi, 0.0, 0.0])), vector)  # at pi the sign is either
    np.testing.assert_allclose(np.abs(vector), [np.pi, 0.0, 0.0], atol=1e-12)


def test_a_chain_the_kernel_does_not_cover_maps_through_pinocchio(panda: sf.Robot, monkeypatch) -> None:
    from safefilter.kinematic import action_space

    space, chunk = sf.EEDelta(), np.tile([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 1.0], (3, 1))
    monkeypatch.setattr(action_space, "_COMPILED_ARMS", type(action_space._COMPILED_ARMS)())
    monkeypatch.setattr(action_space, "compiled_chain", lambda model: None)
    np.testing.assert_array_equal(
        space.waypoints(chunk, panda.home, panda), space.waypoints_pinocchio(chunk, panda.home, panda)
    )


def test_a_diverging_ik_holds_its_last_configuration_in_both_paths(panda: sf.Robot) -> None:
    space = sf.EEDelta(translation_scale=1e4)
    chunk = np.tile([1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0], (5, 1))
    for path in (space.waypoints(chunk, panda.home, panda), space.waypoints_pinocchio(chunk, panda.home, panda)):
        ran_away = np.nonzero(~np.all(np.abs(path) <= 100.0, axis=1))[0]
        assert len(ran_away) and np.all(path[ran_away[0] :] == path[ran_away[0]])
