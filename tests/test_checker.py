"""KinematicChecker.check on hand-built cases, bad input, and the scheduler's many-candidates path."""

from __future__ import annotations

import time

import numpy as np
import pytest
from _threads import run_concurrently

import safefilter as sf

SELF_COLLIDING = np.array([-1.966, 1.657, 0.093, -2.724, 0.716, 2.911, 0.655, 0.04, 0.04])


@pytest.fixture
def table_checker(panda: sf.Robot) -> sf.KinematicChecker:
    return sf.KinematicChecker(panda, sf.Scene.table_with_boxes(10, seed=0), sf.JointPosition(dt=0.05), margin=0.01)


def test_known_free_configuration_passes(table_checker: sf.KinematicChecker, panda: sf.Robot) -> None:
    verdict = table_checker.check(np.repeat(panda.home[None], 5, axis=0), sf.State(panda.home))
    assert verdict.passed and verdict.status == sf.Status.PASS and verdict.reasons == []
    assert verdict.flags.shape == (5,) and not verdict.flags.any()
    assert 0.01 < verdict.min_distance < 1.0
    assert {"validate", "waypoints", "limits", "collision", "total"} <= verdict.timings.keys()


def test_self_collision_is_reported(fast_panda: sf.Robot) -> None:
    checker = sf.KinematicChecker(fast_panda, sf.Scene(), sf.JointPosition(dt=1.0), margin=0.01)
    verdict = checker.check(SELF_COLLIDING[None], sf.State(fast_panda.home))
    assert not verdict.passed
    waypoint_hits = [v for v in verdict.reasons if v.kind == sf.ViolationKind.SELF_COLLISION and not v.segment]
    assert waypoint_hits and all(v.step == 1 and v.amount < 0 for v in waypoint_hits)
    assert ("panda_link0", "panda_link6") in {v.pair for v in waypoint_hits}
    assert verdict.flags.tolist() == [True] and verdict.min_distance < 0


def test_scene_collision_is_reported_at_its_step(panda: sf.Robot) -> None:
    ee = panda.frame_pose(panda.home)[:3, 3]
    scene = sf.Scene().add_box("obstacle", (0.1, 0.1, 0.1), (ee + [0.0, 0.0, -0.12], (0, 0, 0, 1)))
    checker = sf.KinematicChecker(panda, scene, sf.JointPosition(dt=0.05), margin=0.01)
    # Lower the hand 2 cm per step: the fingertips reach the box top (7 cm below them) after a few steps.
    chunk = sf.EEDelta(dt=0.05, ik_iterations=3).waypoints(
        np.tile([0.0, 0.0, -0.02, 0.0, 0.0, 0.0, -1.0], (5, 1)), panda.home, panda
    )
    verdict = checker.check(chunk, sf.State(panda.home))
    scene_hits = [v for v in verdict.reasons if v.kind == sf.ViolationKind.SCENE_COLLISION]
    assert scene_hits and {v.pair[1] for v in scene_hits} == {"obstacle"}
    first = min(v.step for v in scene_hits)
    assert verdict.flags.tolist() == [k >= first for k in range(1, 6)]
    assert first >= 2  # the first waypoints stay clear


def test_limit_violated_at_named_step_and_joint(table_checker: sf.KinematicChecker, panda: sf.Robot) -> None:
    chunk = np.repeat(panda.home[None], 5, axis=0)
    chunk[3:, 3] = panda.upper[3] + 0.05  # joint 4 beyond its upper limit from step 4 on
    verdict = table_checker.check(chunk, sf.State(panda.home))
    limits = [v for v in verdict.reasons if v.kind == sf.ViolationKind.JOINT_LIMIT]
    assert [(v.step, v.joint) for v in limits] == [(4, "panda_joint4"), (5, "panda_joint4")]
    assert limits[0].amount == pytest.approx(0.05)
    jumps = [v for v in verdict.reasons if v.kind == sf.ViolationKind.VELOCITY_LIMIT]
    assert [(v.step, v.joint) for v in jumps] == [(4, "panda_joint4")]


def test_velocity_from_the_current_state(table_checker: sf.KinematicChecker, panda: sf.Robot) -> None:
    chunk = np.repeat(panda.home[None], 3, axis=0)
    chunk[:, 0] += 0.2  # 0.2 rad in the first 0.05 s: 4 rad/s > 2.175 rad/s
    verdict = table_checker.check(chunk, sf.State(panda.home))
    assert any(v.kind == sf.ViolationKind.VELOCITY_LIMIT and v.step == 1 for v in verdict.reasons)


def test_acceleration_uses_dq0(table_checker: sf.KinematicChecker, panda: sf.Robot) -> None:
    chunk = np.repeat(panda.home[None], 2, axis=0)
    dq0 = np.zeros(panda.nq)
    dq0[0] = 2.0  # moving at 2 rad/s, then stopping dead in one period: 40 rad/s^2 > 15
    verdict = table_checker.check(chunk, sf.State(panda.home, dq=dq0))
    assert any(v.kind == sf.ViolationKind.ACCELERATION_LIMIT and v.step == 1 for v in verdict.reasons)
    assert table_checker.check(chunk, sf.State(panda.home)).passed


@pytest.mark.parametrize(
    ("chunk", "message"),
    [
        (np.zeros((5, 8)), r"chunk: expected shape \(any, 9\)"),
        (np.zeros(9), r"chunk: expected shape"),
        (np.full((5, 9), np.nan), "finite"),
        (np.full((5, 9), np.inf), "finite"),
        (np.zeros((0, 9)), "at least one"),
        (np.array([["a"] * 9]), "dtype"),
        ("home", "numeric array"),
        (None, "numeric array"),
    ],
)
def test_bad_chunks_raise(table_checker: sf.KinematicChecker, panda: sf.Robot, chunk: object, message: str) -> None:
    with pytest.raises(sf.InputError, match=message):
        table_checker.check(chunk, sf.State(panda.home))


def test_bad_states_raise(table_checker: sf.KinematicChecker, panda: sf.Robot) -> None:
    with pytest.raises(sf.InputError, match=r"state.q: expected shape \(9,\)"):
        table_checker.check(np.zeros((1, 9)), sf.State(np.zeros(7)))
    with pytest.raises(sf.InputError, match="safefilter.State"):
        table_checker.check(np.zeros((1, 9)), panda.home)  # type: ignore[arg-type]


@pytest.mark.parametrize("field", ["margin", "self_margin"])
def test_negative_margin_raises(panda: sf.Robot, field: str) -> None:
    with pytest.raises(sf.InputError, match=f"{field}: expected a finite number with 0.0 <= {field}"):
        sf.KinematicChecker(panda, sf.Scene(), **{field: -0.01})


def test_random_garbage_never_passes(
    table_checker: sf.KinematicChecker, panda: sf.Robot, rng: np.random.Generator
) -> None:
    """Fuzz: malformed chunks raise InputError; none comes back passed."""
    for _ in range(200):
        shape = tuple(int(s) for s in rng.integers(0, 12, size=rng.integers(0, 4)))
        chunk = rng.normal(size=shape)
        if chunk.size:
            chunk.flat[rng.integers(chunk.size)] = rng.choice([np.nan, np.inf, -np.inf, 0.0])
        try:
            verdict = table_checker.check(chunk, sf.State(panda.home))
        except sf.InputError:
            continue
        assert chunk.ndim == 2 and chunk.shape[1] == 9 and np.all(np.isfinite(chunk))
        # Standard-normal joint targets leave the fingers' [0, 0.04] m range or jump far beyond 2.6 rad/s.
        assert not verdict.passed and verdict.reasons


def test_pose_update_does_not_rebuild(table_checker: sf.KinematicChecker, panda: sf.Robot) -> None:
    model = table_checker.collision
    ee = panda.frame_pose(panda.home)[:3, 3]
    table_checker.scene.set_pose("box0", (ee, (0, 0, 0, 1)))
    verdict = table_checker.check(panda.home[None], sf.State(panda.home))
    assert table_checker.collision is model
    assert any(v.pair is not None and v.pair[1] == "box0" for v in verdict.reasons)
    table_checker.scene.add_sphere("new", 0.01, ((2.0, 2.0, 2.0), (0, 0, 0, 1)))
    assert table_checker.collision is not model


def test_check_many_matches_check(
    table_checker: sf.KinematicChecker, panda: sf.Robot, rng: np.random.Generator
) -> None:
    state = sf.State(panda.home)
    chunks = panda.home + np.cumsum(rng.normal(0, 0.02, (6, 5, panda.nq)), axis=1)
    many = table_checker.check_many(chunks, state)
    for chunk, verdict in zip(chunks, many):
        single = sf.KinematicChecker(panda, table_checker.scene, sf.JointPosition(dt=0.05), margin=0.01).check(
            chunk, state
        )
        assert verdict.passed == single.passed
        assert [str(v) for v in verdict.reasons] == [str(v) for v in single.reasons]
        assert verdict.min_distance == pytest.approx(single.min_distance)


def test_ur5_checks(ur5: sf.Robot) -> None:
    checker = sf.KinematicChecker(ur5, sf.Scene.table_with_boxes(5, seed=2), sf.JointDelta(dt=0.05))
    verdict = checker.check(np.full((5, 6), 0.01), sf.State(ur5.home))
    assert verdict.passed, verdict.summary()


def test_a_nan_distance_rejects(
    table_checker: sf.KinematicChecker, panda: sf.Robot, monkeypatch: pytest.MonkeyPatch
) -> None:
    """If coal ever returned NaN, the pair counts as colliding: the verdict is a reject, never a pass."""
    import pinocchio as pin

    class Broken:
        min_distance = float("nan")

    monkeypatch.setattr(pin, "computeDistance", lambda *args: Broken())
    ee = panda.frame_pose(panda.home)[:3, 3]
    table_checker.scene.set_pose("box0", ((ee[0], ee[1], ee[2] - 0.15), (0, 0, 0, 1)))  # close enough to need coal
    verdict = table_checker.check(panda.home[None], sf.State(panda.home))
    assert not verdict.passed
    assert any(v.amount == -np.inf for v in verdict.reasons)


def test_attached_margin_applies_to_a_held_object_only(panda: sf.Robot) -> None:
    q = panda.home.copy()
    tcp = panda.frame_pose(q)
    # A 4 cm box held at the TCP, its bottom 4 mm above a table top: clear at 0 mm, inside a 10 mm margin.
    top = tcp[2, 3] - 0.02 - 0.004
    scene = sf.Scene().add_box("table", (1.0, 1.0, 0.05), ((0.4, 0.0, top - 0.025), (0, 0, 0, 1)))
    scene.add_box("cube", (0.04, 0.04, 0.04), np.eye(4))
    scene.attach("cube", panda.ee_frame, np.eye(4), touch_links=panda.touch_links)
    hold = np.tile(q, (2, 1))
    strict = sf.KinematicChecker(panda, scene, margin=0.01)
    gentle = sf.KinematicChecker(panda, scene, margin=0.01, attached_margin=0.0)
    assert any(r.pair == ("cube", "table") for r in strict.check(hold, sf.State(q)).reasons)
    verdict = gentle.check(hold, sf.State(q))
    assert not any(r.pair == ("cube", "table") for r in verdict.reasons)
    with pytest.raises(sf.InputError, match="attached_margin"):
        sf.KinematicChecker(panda, scene, attached_margin=-1.0)


def test_object_margins_replace_the_margin_for_named_objects(panda: sf.Robot) -> None:
    q = panda.home.copy()
    tcp = panda.frame_pose(q)
    # A table top 5 mm below the lowest robot part: inside a 10 mm margin.
    scene = sf.Scene().add_box("table", (1.0, 1.0, 0.05), ((0.4, 0.0, tcp[2, 3] - 0.3), (0, 0, 0, 1)))
    gap = sf.KinematicChecker(panda, scene, margin=0.0).check(np.tile(q, (2, 1)), sf.State(q)).min_distance
    scene.set_pose("table", ((0.4, 0.0, tcp[2, 3] - 0.3 + gap - 0.005), (0, 0, 0, 1)))
    plain = sf.KinematicChecker(panda, scene, margin=0.01)
    close = {r.pair[1] for r in plain.check(np.tile(q, (2, 1)), sf.State(q)).reasons if r.pair}
    distance = plain.check(np.tile(q, (2, 1)), sf.State(q)).min_distance
    assert close == {"table"} and 0.0 < distance < 0.01
    low = sf.KinematicChecker(panda, scene, margin=0.01, object_margins={"table": distance / 2})
    assert low.check(np.tile(q, (2, 1)), sf.State(q)).passed
    high = sf.KinematicChecker(panda, scene, margin=0.0, object_margins={"table": 0.01})
    assert not high.check(np.tile(q, (2, 1)), sf.State(q)).passed
    for margins, match in (({"shelf": 0.0}, "not a static object"), ({"table": -0.1}, "clearance"), ([1], "mapping")):
        with pytest.raises(sf.InputError, match=f"object_margins.*{match}"):
            sf.KinematicChecker(panda, scene, object_margins=margins)  # type: ignore[arg-type]


HUGE = [1e6, 1e30, 1e300]


def _median_seconds(call, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


@pytest.mark.parametrize("factor", HUGE)
@pytest.mark.parametrize("space", ["JointPosition", "JointDelta", "EEDelta"])
def test_a_huge_chunk_is_rejected_at_the_limits_within_10_ms(panda: sf.Robot, space: str, factor: float) -> None:
    action_space = getattr(sf, space)()
    checker = sf.KinematicChecker(panda, sf.Scene.table_with_boxes(8, seed=0), action_space)
    state = sf.State(panda.home)
    if space == "JointPosition":
        chunk = np.tile(panda.home * factor, (8, 1))
    else:
        chunk = np.zeros((8, action_space.action_dim(panda)))
        chunk[:, 0] = factor  # a joint step of `factor` rad, or an end-effector step of `factor` m
    verdict = checker.check(chunk, state)
    assert not verdict.passed
    assert {v.kind for v in verdict.reasons} <= {
        sf.ViolationKind.JOINT_LIMIT,
        sf.ViolationKind.VELOCITY_LIMIT,
        sf.ViolationKind.ACCELERATION_LIMIT,
        sf.ViolationKind.BRAKING,
    }
    assert verdict.info["stopped_at"] == "limits"
    assert verdict.flags.all()  # collisions were not evaluated, so no step is called collision-free
    assert _median_seconds(lambda: checker.check(chunk, state)) < 0.010


def test_ee_delta_of_5000_m_is_rejected_within_10_ms(panda: sf.Robot) -> None:
    checker = sf.KinematicChecker(panda, sf.Scene.table_with_boxes(8, seed=0), sf.EEDelta())
    chunk = np.zeros((8, 7))
    chunk[:, 0] = 5000.0
    assert not checker.check(chunk, sf.State(panda.home)).passed
    assert _median_seconds(lambda: checker.check(chunk, sf.State(panda.home))) < 0.010


def test_a_complete_check_of_a_huge_ramp_stops_at_the_sweep_budget(panda: sf.Robot) -> None:
    # A ramp of 1e5 rad per step took 37 s in the sweep before the work bound; now it is bounded and fails closed.
    checker = sf.KinematicChecker(panda, sf.Scene.table_with_boxes(8, seed=0), sf.JointPosition())
    chunk = panda.home + np.arange(1, 6)[:, None] * 1e5
    start = time.perf_counter()
    verdict = checker.check(chunk, sf.State(panda.home), complete=True)
    assert time.perf_counter() - start < 5.0
    assert not verdict.passed
    assert sf.ViolationKind.SWEEP_BUDGET in {v.kind for v in verdict.reasons}


def test_a_built_checker_leaves_no_kernel_to_compile_in_its_first_check(panda: sf.Robot) -> None:
    # CI's cold numba cache once put 6 s of compilation into the first check that reached the sweep.
    from safefilter.kinematic import _kernels

    checker = sf.KinematicChecker(panda, sf.Scene.table_with_boxes(8, seed=0), sf.JointPosition())
    kernels = (
        _kernels.sweep_select,
        _kernels.sweep_children,
        _kernels.sweep_exact,
        _kernels.interval_bounds,
        _kernels.limits_pass,
        _kernels.segment_motion_bounds,
    )
    before = [len(kernel.signatures) for kernel in kernels]
    assert all(before)
    chunk = panda.home + np.arange(1, 6)[:, None] * np.linspace(0.01, 0.05, panda.nq)
    checker.check(chunk, sf.State(panda.home), complete=True)
    checker.check(panda.home + np.arange(1, 6)[:, None] * 1e5, sf.State(panda.home), complete=True)
    assert [len(kernel.signatures) for kernel in kernels] == before


def test_an_exhausted_sweep_budget_rejects_a_segment_the_full_sweep_decides(fast_panda: sf.Robot) -> None:
    scene = sf.Scene().add_box("wall", (0.3, 0.004, 0.4), ((0.45, 0.0, 0.35), (0, 0, 0, 1)))
    q_left, q_right = fast_panda.home.copy(), fast_panda.home.copy()
    q_left[0], q_right[0] = -0.5, 0.5
    tight = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(), margin=0.0, sweep_max_evaluations=1)
    verdict = tight.check(q_right[None], sf.State(q_left))
    assert not verdict.passed and verdict.flags.tolist() == [True]
    budget = [v for v in verdict.reasons if v.kind == sf.ViolationKind.SWEEP_BUDGET]
    assert budget and all(v.segment and "1 evaluations were spent" in v.detail for v in budget)
    full = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(), margin=0.0)
    reasons = full.check(q_right[None], sf.State(q_left)).reasons
    assert reasons and sf.ViolationKind.SWEEP_BUDGET not in {v.kind for v in reasons}


def test_a_complete_check_also_reports_collisions_of_a_limit_failing_chunk(panda: sf.Robot) -> None:
    checker = sf.KinematicChecker(panda, sf.Scene(), sf.JointPosition(), margin=0.0)
    chunk = SELF_COLLIDING.copy()[None]  # far from home: breaks the velocity limits too
    fast = checker.check(chunk, sf.State(panda.home))
    complete = checker.check(chunk, sf.State(panda.home), complete=True)
    assert sf.ViolationKind.SELF_COLLISION not in {v.kind for v in fast.reasons}
    assert sf.ViolationKind.SELF_COLLISION in {v.kind for v in complete.reasons}
    assert {v.kind for v in fast.reasons} < {v.kind for v in complete.reasons}


def test_a_tensor_that_requires_grad_is_an_input_error(table_checker: sf.KinematicChecker, panda: sf.Robot) -> None:
    import torch

    chunk = torch.tensor(np.repeat(panda.home[None], 3, axis=0), requires_grad=True)
    with pytest.raises(sf.InputError, match=r"chunk: got a tensor that requires grad; pass tensor\.detach\(\)"):
        table_checker.check(chunk, sf.State(panda.home))
    assert table_checker.check(chunk.detach(), sf.State(panda.home)).passed


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"margin": "0.01"}, "margin"),
        ({"self_margin": None}, "self_margin"),
        ({"margin": True}, "margin"),
        ({"sweep": "yes"}, "sweep"),
        ({"sweep_max_evaluations": 0}, "sweep_max_evaluations"),
        ({"sweep_max_evaluations": 2.5}, "sweep_max_evaluations"),
        ({"scene": "table"}, "scene"),
        ({"action_space": "JointPosition"}, "action_space"),
    ],
)
def test_bad_checker_arguments_name_the_field(panda: sf.Robot, kwargs: dict, field: str) -> None:
    with pytest.raises(sf.InputError, match=f"^{field}: "):
        sf.KinematicChecker(panda, **kwargs)


def test_concurrent_checks_give_the_sequential_results(panda: sf.Robot) -> None:
    # Under heavy thread switching, EEDelta checks that shared one Pinocchio Data returned other waypoints in 174 of
    # 2,400 calls. Every call now holds the checker's lock and each thread maps chunks with its own Data.
    checker = sf.KinematicChecker(panda, sf.Scene.table_with_boxes(4, seed=0), sf.EEDelta())
    rng = np.random.default_rng(0)
    chunks = rng.normal(0.0, 0.01, (24, 6, 7))
    states = [sf.State(panda.home + rng.normal(0.0, 0.05, panda.nq)) for _ in range(4)]
    expected = [[checker.check(c, s).waypoints for c in chunks] for s in states]
    results = run_concurrently(lambda i: [checker.check(c, states[i]).waypoints for _ in range(5) for c in chunks], 4)
    assert sorted(results) == [0, 1, 2, 3]
    for i in range(4):
        for j, waypoints in enumerate(results[i]):
            np.testing.assert_array_equal(waypoints, expected[i][j % len(chunks)])


def _cruise_to(panda: sf.Robot, end: float, speed: float) -> tuple[np.ndarray, sf.State]:
    """A 4-step chunk cruising the base joint at ``speed`` [rad/s] (no acceleration) to ``end`` [rad]."""
    step = speed * 0.05
    q0 = panda.home.copy()
    q0[0] = end - 4 * step
    dq0 = np.zeros(panda.nq)
    dq0[0] = speed
    chunk = np.tile(q0, (4, 1))
    chunk[:, 0] = q0[0] + step * np.arange(1, 5)
    return chunk, sf.State(q0, dq0)


def test_a_chunk_ending_at_full_speed_near_a_limit_is_rejected_for_braking(panda: sf.Robot) -> None:
    """panda_joint1: 2.175 rad/s, 15 rad/s^2, dt 0.05 s: n = ceil(2.9) = 3, stop = v dt (n - 1) / 2 = 0.10875 rad."""
    checker = sf.KinematicChecker(panda, sf.Scene(), sf.JointPosition(dt=0.05))
    upper, v_max = panda.upper[0], panda.velocity_limit[0]
    chunk, state = _cruise_to(panda, upper - 0.01, v_max)  # every limit holds; 1 cm left to stop in
    verdict = checker.check(chunk, state)
    assert not verdict.passed and verdict.info["stopped_at"] == "limits"
    assert [(v.kind, v.step, v.joint) for v in verdict.reasons] == [(sf.ViolationKind.BRAKING, 4, "panda_joint1")]
    assert verdict.reasons[0].amount == pytest.approx(0.10875 - 0.01, abs=1e-9)
    # complete=True runs the collision stages too and finds the same single reason.
    assert [v.kind for v in checker.check(chunk, state, complete=True).reasons] == [sf.ViolationKind.BRAKING]
    # Just inside the stopping distance it passes; just outside it does not.
    assert checker.check(*_cruise_to(panda, upper - 0.10875 - 1e-4, v_max)).passed
    assert not checker.check(*_cruise_to(panda, upper - 0.10875 + 1e-4, v_max)).passed
    # At half speed n = ceil(1.45) = 2: the stop is v dt / 2 = 0.0271875 rad.
    assert checker.check(*_cruise_to(panda, upper - 0.0271875 - 1e-4, v_max / 2)).passed
    assert not checker.check(*_cruise_to(panda, upper - 0.0271875 + 1e-4, v_max / 2)).passed


def test_non_finite_waypoints_from_finite_parameters_are_rejected(panda: sf.Robot) -> None:
    """The second line behind the action spaces' finite parameters: a scale whose product overflows."""
    checker = sf.KinematicChecker(panda, sf.Scene(), sf.JointPosition(scale=1e300))
    with np.errstate(over="ignore"):
        verdict = checker.check(np.full((3, 9), 1e10), sf.State(panda.home))
    assert not verdict.passed and verdict.flags.tolist() == [True, True, True]
    assert [(v.kind, v.step) for v in verdict.reasons] == [(sf.ViolationKind.INVALID_INPUT, 0)]
    assert "non-finite joints" in verdict.reasons[0].detail


def test_a_nan_distance_at_a_waypoint_is_a_collision(fast_panda: sf.Robot, monkeypatch: pytest.MonkeyPatch) -> None:
    """coal failing on a pair (NaN) must count as a collision, not compare false and clear it."""
    hand = fast_panda.frame_pose(fast_panda.home, "panda_hand")[:3, 3]
    scene = sf.Scene().add_box("cube", (0.04, 0.04, 0.04), (hand, (0, 0, 0, 1)))
    checker = sf.KinematicChecker(fast_panda, scene, sf.JointPosition(), margin=0.0, sweep=False)
    # The checker's own comparison, given NaN: its waypoint distances come from grouped_distances.
    monkeypatch.setattr(type(checker.collision), "grouped_distances", lambda self, q, k, pairs, ends: pairs * np.nan)
    verdict = checker.check(fast_panda.home[None], sf.State(fast_panda.home))
    assert not verdict.passed and verdict.flags.tolist() == [True]
    assert any(v.kind == sf.ViolationKind.SCENE_COLLISION and v.pair[1] == "cube" for v in verdict.reasons)
