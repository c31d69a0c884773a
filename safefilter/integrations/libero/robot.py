"""The LIBERO Panda as a safefilter :class:`~safefilter.Robot`: example-robot-data's Panda with robosuite's grip site.

robosuite's ``MountedPanda`` has the kinematics of example-robot-data's Panda. Its end effector for the
``OSC_POSE`` controller is the site ``gripper0_grip_site``: 0.0965 m along the hand's z axis, rotated −90° about it.
:func:`libero_panda` adds that site as a tool frame and drives it; its base is at the origin, and the scene is read
in the base frame (:class:`~safefilter.integrations.libero.scene.MujocoScene`).
"""

from __future__ import annotations

import numpy as np

from safefilter.kinematic.robot import Robot

#: The tool frame of robosuite's grip site.
GRIP_SITE = "libero_grip_site"
#: ``gripper0_grip_site`` in example-robot-data's ``panda_hand`` frame (4 x 4): 0.0965 m along z, −90° about z.
GRIP_SITE_IN_HAND = np.array(
    [
        [0.0, 1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0965],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def libero_panda(**overrides: object) -> Robot:
    """example-robot-data's Panda with the grip site as its end-effector frame (``overrides``: :class:`Robot`'s)."""
    options: dict[str, object] = {"tool_frames": {GRIP_SITE: ("panda_hand", GRIP_SITE_IN_HAND)}, "ee_frame": GRIP_SITE}
    options.update(overrides)
    return Robot.from_preset("panda", **options)
