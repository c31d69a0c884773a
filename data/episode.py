"""In-memory records of rollouts: one :class:`Episode` per episode, with its counterfactual candidate groups.

Time indices follow the paper: the episode visits states x_0..x_T, executes actions a_0..a_{T-1} and receives
rewards r_0..r_{T-1}; d_j is the collision flag of time step j (d_0 = 0). Chunks start at planning steps
t = 0, K, 2K, ... and cover actions a_t..a_{t+K-1}.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Observation keys every task writes at every state x_0..x_T.
OBS_KEYS = ("agentview_rgb", "joint_pos", "joint_vel", "ee_pose", "object_poses", "goal")


@dataclass
class BranchOutcomes:
    r"""What became of each candidate of a group when it was executed and then continued for the horizon.

    Each candidate n is executed for its K steps from the group's saved state, then continued for up to H steps
    (``horizon``) by M continuations (the noise-free expert, or seeded base-policy samples); the simulator is
    rolled back after each. Times count control steps from the group's planning step t.

    Attributes:
        failed: A failure event (collision, drop, limit reflex, joint limit) within the K + H steps, shape (N, M).
        t_fail: Step of that failure after t (1..K+H), -1 when none, shape (N, M).
        success: The task succeeded within the K + H steps, shape (N, M).
        returns: Discounted return :math:`\sum_{j<K+H} \gamma^j r_{t+j}` of the K + H steps, shape (N, M).
        precheck: The deployed kinematic precheck passed the candidate at the group's state, shape (N,).
        precheck_features: That check's margins of each candidate
            (:func:`~safefilter.kinematic.features.chunk_features`), shape (N, F); None in files written before
            they were recorded.
    """

    failed: np.ndarray
    t_fail: np.ndarray
    success: np.ndarray
    returns: np.ndarray
    precheck: np.ndarray
    precheck_features: np.ndarray | None = None


#: The datasets of :class:`BranchOutcomes` (``candidates/outcomes/<name>`` in a rollouts file).
OUTCOME_FIELDS = ("failed", "t_fail", "success", "returns", "precheck")
#: Datasets of :class:`BranchOutcomes` that older files lack.
OPTIONAL_OUTCOME_FIELDS = ("precheck_features",)


@dataclass
class CandidateGroup:
    """The N candidate chunks drawn at one planning step, each executed for K steps from the same saved state.

    Attributes:
        t: Planning step (index of the state the chunks start from).
        chunks: The candidates, shape (N, K, 7).
        rewards: Rewards of each branch, shape (N, K).
        collisions: d flags of each branch, d_t..d_{t+K}, shape (N, K+1) (entry 0 is the shared state's flag).
        end_obs: Observation at x_{t+K} of each branch: key -> array (N, ...), same keys as the episode's (the
            image is the one held from the planning step: branches are not rendered).
        failed: Whether each branch hit a failure event within its K steps, shape (N,).
        executed: Which candidate the episode went on with.
        outcomes: Each candidate's own outcome over the horizon, when the rollout scored them (causal labels).
    """

    t: int
    chunks: np.ndarray
    rewards: np.ndarray
    collisions: np.ndarray
    end_obs: dict[str, np.ndarray]
    failed: np.ndarray
    executed: int
    outcomes: BranchOutcomes | None = None


@dataclass
class Episode:
    """One rollout.

    Attributes:
        task: Task family name.
        task_id: Index of the family in the suite.
        instruction: Language instruction.
        seed: Seed of the layout and of the policy noise.
        obs: key -> array with a leading axis of T+1 (states x_0..x_T).
        actions: a_0..a_{T-1}, shape (T, 7).
        rewards: r_0..r_{T-1}, shape (T,).
        dones: shape (T,), 1 at the last step.
        collisions: d_0..d_T, shape (T+1,).
        success: The task's success check held at the end.
        failed: A failure event occurred (collision, drop, joint limit).
        t_fail: Time step of the first failure event, or -1.
        failure: Kind of the first failure event ("" when none).
        candidates: Counterfactual groups, when the rollout drew them.
    """

    task: str
    task_id: int
    instruction: str
    seed: int
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    collisions: np.ndarray
    success: bool
    failed: bool
    t_fail: int = -1
    failure: str = ""
    candidates: list[CandidateGroup] = field(default_factory=list)

    @property
    def length(self) -> int:
        """T, the number of executed steps."""
        return len(self.actions)
