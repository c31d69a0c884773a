"""PyBullet task suite: a Panda on a table, four task families, Gymnasium environments."""

from safefilter.data.sim.env import TaskEnv
from safefilter.data.sim.tasks import FAMILIES

__all__ = ["FAMILIES", "TaskEnv"]
