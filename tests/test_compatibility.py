"""SafetyFilter and Scheduler refuse layers that do not fit together, at construction, naming both sides."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import safefilter as sf
from safefilter.filter import SafetyFilter
from safefilter.learned.verifier import LearnedVerifier
from safefilter.paths import DEFAULT_FILTER, DEFAULT_STATE_FILTER
from safefilter.scheduler.compatibility import describe_action_space
from safefilter.scheduler.scheduler import Scheduler
from safefilter.scheduler.world_model import StaticWorldModel


@pytest.fixture(scope="module")
def shipped() -> LearnedVerifier:
    return LearnedVerifier.from_checkpoint(DEFAULT_FILTER)


@pytest.fixture(scope="module")
def ee_checker(panda: sf.Robot) -> sf.KinematicChecker:
    return sf.KinematicChecker(panda, sf.Scene(), sf.EEDelta(dt=0.05))


def task_state(panda: sf.Robot, shipped: LearnedVerifier, image: bool = True, **obs_overrides: object) -> sf.State:
    """A State at home with every observation the shipped verifier reads, at plausible values (and a camera image
    when it reads one, unless ``image`` is False)."""
    obs = {"ee_pose": np.r_[panda.frame_pose(panda.home)[:3, 3], 0.0, 0.0, 0.0, 1.0], "goal": [0.5, 0.0, 0.1]}
    # joint_pos and joint_vel (State.dq), ee_pose, goal, then 7 per object
    n_objects = (shipped.model.config.state_dim - 2 * panda.nq - 7 - 3) // 7
    obs["object_poses"] = np.tile([0.5, 0.1, 0.02, 0.0, 0.0, 0.0, 1.0], n_objects)
    obs.update(obs_overrides)
    camera = np.full((64, 64, 3), 128, dtype=np.uint8) if image and shipped.uses_image else None
    obs = {k: v for k, v in obs.items() if v is not None}
    return sf.State(panda.home, dq=np.zeros(panda.nq), image=camera, obs=obs)


def test_the_shipped_verifier_records_what_it_was_trained_on(shipped: LearnedVerifier, panda: sf.Robot) -> None:
    assert shipped.robot_hash == panda.model_hash()
    assert shipped.action_space is not None and shipped.action_space["type"] == "EEDelta"
    assert (shipped.chunk_len, shipped.action_dim) == (5, 7)
    assert set(shipped.required_obs_keys) == {"joint_pos", "joint_vel", "ee_pose", "object_poses", "goal"}
    assert shipped.uses_image


def test_the_state_only_default_reads_the_same_observations_and_no_image(shipped: LearnedVerifier) -> None:
    state_only = LearnedVerifier.from_checkpoint(DEFAULT_STATE_FILTER)
    assert not state_only.uses_image
    assert state_only.required_obs_keys == shipped.required_obs_keys
    assert state_only.robot_kinematic_hash == shipped.robot_kinematic_hash
    assert state_only.action_space == shipped.action_space


def test_a_joint_position_checker_with_the_shipped_verifier_names_both_action_spaces(
    shipped: LearnedVerifier, panda: sf.Robot
) -> None:
    checker = sf.KinematicChecker(panda, sf.Scene(), sf.JointPosition(dt=0.05))
    with pytest.raises(
        sf.InputError,
        match=r"verifier: trained on EEDelta \(dt=0.05 s, 7-D actions\) chunks, the checker's action space is "
        r"JointPosition \(dt=0.05 s, 9-D actions\)",
    ):
        SafetyFilter(checker, shipped)


def test_another_control_period_or_robot_is_refused(shipped: LearnedVerifier, panda: sf.Robot, ur5: sf.Robot) -> None:
    with pytest.raises(sf.InputError, match=r"EEDelta \(dt=0.05 s.*EEDelta \(dt=0.1 s"):
        SafetyFilter(sf.KinematicChecker(panda, sf.Scene(), sf.EEDelta(dt=0.1)), shipped)
    with pytest.raises(sf.InputError, match=r"verifier: trained for robot model .* the checker's robot ur5"):
        SafetyFilter(sf.KinematicChecker(ur5, sf.Scene(), sf.EEDelta(dt=0.05)), shipped)


def test_a_state_missing_an_observation_names_the_key(
    shipped: LearnedVerifier, ee_checker: sf.KinematicChecker, panda: sf.Robot
) -> None:
    flt = SafetyFilter(ee_checker, shipped)
    still = np.zeros((5, 7))
    still[:, 6] = -1.0
    verdict = flt.check(still, task_state(panda, shipped))
    assert verdict.p is not None and [v.kind for v in verdict.reasons] != [sf.ViolationKind.VERIFIER_FAULT]
    with pytest.raises(sf.InputError, match=r"state.obs\[.goal.\]: the verifier reads"):
        flt.check(still, task_state(panda, shipped, goal=None))
    assert flt.uses_image and not SafetyFilter(ee_checker).uses_image
    with pytest.raises(sf.InputError, match=r"state.image: the verifier reads the camera image, .* has none"):
        flt.check(still, task_state(panda, shipped, image=False))
    small = sf.State(
        panda.home, dq=np.zeros(panda.nq), image=np.zeros((32, 48, 3), np.uint8), obs=task_state(panda, shipped).obs
    )
    with pytest.raises(sf.InputError, match=r"state.image: the verifier reads 64 x 64 camera images, got 32 x 48"):
        flt.check(still, small)
    grey = sf.State(panda.home, dq=np.zeros(panda.nq), image=np.zeros((64, 64, 3)), obs=task_state(panda, shipped).obs)
    with pytest.raises(sf.InputError, match=r"state.image: the verifier reads a uint8 camera image, got dtype float64"):
        flt.check(still, grey)
    with pytest.raises(sf.InputError, match=r"state.obs\['joint_vel'\]: .* comes from State.dq or State.obs"):
        flt.check(still, sf.State(panda.home))
    with pytest.raises(sf.InputError, match=r"state.obs\['ee_pose'\]"):
        flt.check(still, sf.State(panda.home, dq=np.zeros(panda.nq)))
    # During warm-up the verifier does not run, so its observations are not needed.
    assert flt.check(still, sf.State(panda.home), use_verifier=False).passed


def test_a_chunk_of_another_length_names_both_lengths(
    shipped: LearnedVerifier, ee_checker: sf.KinematicChecker, panda: sf.Robot
) -> None:
    flt = SafetyFilter(ee_checker, shipped)
    with pytest.raises(sf.InputError, match=r"chunk: the verifier takes chunks of K=5 actions, got K=8"):
        flt.check(np.zeros((8, 7)), task_state(panda, shipped))


def test_a_world_model_of_another_shape_is_refused(shipped: LearnedVerifier, ee_checker: sf.KinematicChecker) -> None:
    flt = SafetyFilter(ee_checker, shipped)
    with pytest.raises(sf.InputError, match=r"world_model: takes chunks of K=8 actions, the verifier K=5"):
        Scheduler(flt, mode="imagine", world_model=StaticWorldModel(K=8, action_dim=7))
    with pytest.raises(
        sf.InputError,
        match=r"world_model: predicts from 9-D actions, the checker's action space "
        r"EEDelta \(dt=0.05 s, 7-D actions\)",
    ):
        Scheduler(flt, mode="imagine", world_model=StaticWorldModel(K=5, action_dim=9))
    assert Scheduler(flt, mode="imagine", world_model=StaticWorldModel(K=5, action_dim=7)).world_model is not None


def test_describe_action_space_drops_what_it_does_not_know() -> None:
    assert describe_action_space(None, None) == "an action space"
    assert describe_action_space({"kind": "ee_delta"}, 7) == "an action space (7-D actions)"
    assert describe_action_space({"type": "JointDelta", "dt": 0.1}, None) == "JointDelta (dt=0.1 s)"


def test_a_verifier_fits_a_robot_of_the_same_kinematics_with_other_limits(
    shipped: LearnedVerifier, panda: sf.Robot
) -> None:
    # The task suite's arm has no acceleration limit, so its model hash differs; its kinematics are the Panda's.
    sim_panda = sf.Robot.from_preset("panda", acceleration_limit=float("inf"))
    assert sim_panda.model_hash() != panda.model_hash()
    assert sim_panda.kinematic_hash() == panda.kinematic_hash() == shipped.robot_kinematic_hash
    SafetyFilter(sf.KinematicChecker(sim_panda, sf.Scene(), sf.EEDelta(dt=0.05)), shipped)


def test_a_checkpoint_recorded_for_another_robot_is_refused_through_the_readme_path(
    tmp_path: Path, panda: sf.Robot, ur5: sf.Robot
) -> None:
    import shutil

    from _checkpoint_edit import read, rewrite

    checker = sf.KinematicChecker(panda, sf.Scene(), sf.EEDelta(dt=0.05))
    folder = tmp_path / "filter"
    shutil.copytree(DEFAULT_FILTER, folder)
    document = read(folder / "verifier.json")
    document["meta"]["robot_kinematic_hash"] = ur5.kinematic_hash()
    rewrite(folder / "verifier.json", document)
    with pytest.raises(sf.InputError, match="verifier: trained for robot model 31c57fbe9514"):
        SafetyFilter(checker, LearnedVerifier.from_checkpoint(folder))
    # An older checkpoint without the kinematic hash is matched by its full model hash, limits included.
    del document["meta"]["robot_kinematic_hash"]
    document["meta"]["robot_hash"] = ur5.model_hash()
    rewrite(folder / "verifier.json", document)
    with pytest.raises(sf.InputError, match=f"verifier: trained for robot model {ur5.model_hash()[:12]}"):
        SafetyFilter(checker, LearnedVerifier.from_checkpoint(folder))
