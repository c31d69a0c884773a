"""LeRobot (``pip install -e ".[lerobot]"``): rollouts as LeRobotDatasets and back.

- :mod:`~safefilter.integrations.lerobot.dataset`: :func:`export_lerobot` writes episodes as a LeRobotDataset v3.0,
  :func:`read_lerobot` reads one back as episodes for the labelling pipeline.
- :mod:`~safefilter.integrations.lerobot.policy`: :class:`FilteredPolicy`, a LeRobot chunking policy (ACT) whose
  chunks pass the scheduler before they are served, in ``select_action``'s place.

Importing this package needs only numpy; pyarrow and torch are imported when a function is called.
"""
