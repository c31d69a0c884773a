"""The LIBERO task suites: environments without rendering, and resets to their shipped init states.

LIBERO's ``ControlEnv`` wraps a robosuite ``MountedPanda`` under the ``OSC_POSE`` controller at 20 Hz. With no
renderer and no camera observation it creates no GL context, so it runs on a CPU-only machine without EGL.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safefilter.core import InputError, check_int

#: The suite the closed-loop benchmark runs: 10 "pick up the black bowl ... and place it on the plate" tasks.
SPATIAL = "libero_spatial"
#: No-op control steps after a reset: the shipped init states hold the objects up to 10.5 cm above their resting
#: place (no contact at all right after ``set_init_state``); they settle within about 5 steps. LIBERO's own
#: evaluation waits 10.
SETTLE_STEPS = 10


def get_suite(name: str = SPATIAL) -> Any:
    """The LIBERO benchmark object of ``name`` (its tasks in LIBERO's default order)."""
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if name not in suites:
        raise InputError(f"suite: unknown LIBERO suite {name!r}; expected one of {sorted(suites)}")
    return suites[name]()


def make_env(task_index: int, suite: Any, **overrides: Any) -> Any:
    """A LIBERO ``ControlEnv`` of task ``task_index`` with no renderer and no camera observations.

    ``hard_reset=False``: a reset reuses the compiled MuJoCo model (37 ms) instead of reloading the XML (0.5 s).
    """
    from libero.libero.envs.env_wrapper import ControlEnv

    check_int(task_index, "task_index", 0, suite.get_num_tasks() - 1)
    options: dict[str, Any] = {
        "bddl_file_name": suite.get_task_bddl_file_path(task_index),
        "has_renderer": False,
        "has_offscreen_renderer": False,
        "use_camera_obs": False,
        "camera_names": [],
        "ignore_done": True,
        "hard_reset": False,
    }
    options.update(overrides)
    return ControlEnv(**options)


def reset_to_init(
    env: Any, suite: Any, task_index: int, init_index: int, settle_steps: int = SETTLE_STEPS, seed: int = 0
) -> Any:
    """Reset to the shipped init state ``init_index`` of the task, then let the objects settle (gripper open).

    robosuite's reset draws from numpy's global generator, and the settled state differs from process to process
    unless it is seeded: ``seed`` seeds it (``np.random.seed``) before the reset. Within one process, the first
    reset of an environment settles the fingers 0.2 mm away from later ones (measured; the cause is inside
    robosuite's reset), so a comparison that needs bit-equal states should reset once before it starts.

    Returns:
        The observation after the settling steps.
    """
    states = suite.get_task_init_states(task_index)
    check_int(init_index, "init_index", 0, len(states) - 1)
    np.random.seed(check_int(seed, "seed", 0))  # noqa: NPY002 (robosuite draws from the legacy global generator)
    env.reset()
    obs = env.set_init_state(states[init_index])
    noop = np.zeros(7)
    noop[-1] = -1.0  # open
    for _ in range(check_int(settle_steps, "settle_steps", 0)):
        obs, _, _, _ = env.step(noop)
    return obs


def mujoco_handles(env: Any) -> tuple[Any, Any]:
    """The raw ``mujoco.MjModel`` and ``mujoco.MjData`` behind robosuite's bindings."""
    sim = env.env.sim
    return sim.model._model, sim.data._data
