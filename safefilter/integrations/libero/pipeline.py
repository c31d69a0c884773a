"""LIBERO-Spatial in the suite's pipeline: the environment builder that rollouts and the closed loop call."""

from __future__ import annotations

from typing import Any

from safefilter.integrations.libero.suite import SPATIAL

#: The suite name of the commands' ``--suite`` option.
SUITE = SPATIAL
#: The ten task names, the suite's "families".
TASKS = tuple(f"{SPATIAL}_{i}" for i in range(10))
#: Init states 0-32 are for rollouts (training and validation), 33-49 for evaluation.
FIRST_EVAL_INIT = 33


def make_pair(family: str, rollout: Any = None) -> tuple[Any, Any]:
    """A :class:`~.env.LiberoEnv` of task ``family`` and its noisy scripted policy (``rollout.K`` long chunks).

    The :data:`~safefilter.data.parallel.MakePair` of LIBERO: module-level, so that spawned workers unpickle it.
    """
    from safefilter.integrations.libero.env import LiberoEnv
    from safefilter.integrations.libero.policy import LiberoSpatialPolicy

    env = LiberoEnv(family)
    K = 5 if rollout is None else rollout.K
    return env, LiberoSpatialPolicy(env.family, K=K, footprints_m=env.footprints_m)
