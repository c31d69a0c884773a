"""LeRobot (``pip install -e ".[lerobot]"``): rollouts as LeRobotDatasets and back.

- :mod:`~safefilter.integrations.lerobot.dataset`: :func:`export_lerobot` writes episodes as a LeRobotDataset v3.0,
  :func:`read_lerobot` reads one back as episodes for the labelling pipeline.

Importing this package needs only numpy; pyarrow is imported when a function is called.
"""
