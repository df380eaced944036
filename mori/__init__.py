"""mori: an FR3 stack from joint torques up to a MoRI human-in-the-loop learner."""

from mori.description import fr3_mjcf, fr3_urdf

__all__ = ["fr3_mjcf", "fr3_urdf"]
__version__ = "0.1.0"
