"""Rotation conversions shared by the environments and the node."""

from __future__ import annotations

import mujoco
import numpy as np


def rotation_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """A rotation matrix as a unit quaternion, xyzw (the order the wire and observations use)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(-1))
    return np.array([q[1], q[2], q[3], q[0]])
