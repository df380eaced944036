"""mori: an FR3 stack from joint torques up to a MoRI human-in-the-loop learner."""

import os
import sys

# Cameras render offscreen: without a display, MuJoCo's default (GLFW) cannot open a context.
# Set before MuJoCo is first imported; a user's own MUJOCO_GL wins.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

from mori.description import fr3_mjcf, fr3_urdf

__all__ = ["fr3_mjcf", "fr3_urdf"]
__version__ = "0.1.0"
