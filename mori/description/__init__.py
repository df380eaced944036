"""The FR3 + Franka Hand description: one parameter table, two shipped model files."""

from pathlib import Path

_ASSETS = Path(__file__).parent / "assets"


def fr3_mjcf() -> Path:
    """Path of the shipped FR3 + hand MJCF (MuJoCo)."""
    return _ASSETS / "fr3.xml"


def fr3_urdf() -> Path:
    """Path of the shipped FR3 + hand URDF (Pinocchio)."""
    return _ASSETS / "fr3.urdf"
