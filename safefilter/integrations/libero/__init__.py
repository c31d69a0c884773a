"""LIBERO (``pip install -e ".[libero]"``): its tasks in MuJoCo, seen by safefilter's kinematic checker.

- :mod:`~safefilter.integrations.libero.suite`: the LIBERO-Spatial tasks, an environment without rendering, a reset
  to a shipped init state.
- :mod:`~safefilter.integrations.libero.scene`: the robot's joints in safefilter's Panda convention, and the MuJoCo
  scene (table, objects, fixtures: all boxes) as a :class:`~safefilter.Scene` in the robot's base frame, kept in
  sync with the simulator.

Importing this package needs only numpy; the functions import ``libero`` and ``mujoco`` when called.
"""
