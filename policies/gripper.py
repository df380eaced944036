"""The gripper's three modes and their mapping to and from a continuous command.

A continuous gripper command c in [-1, 1] maps to a mode: c >= +threshold is OPEN, c <= -threshold
is CLOSE, anything between is HOLD (keep the fingers where they are). The executed command of a
mode is +1 (open), 0 (hold) or -1 (close).
"""

from __future__ import annotations

import numpy as np

OPEN, HOLD, CLOSE = 0, 1, 2
MODE_NAMES = ("open", "hold", "close")
MODE_COMMAND = np.array([1.0, 0.0, -1.0])
"""Continuous command executed for each mode."""


def command_to_mode(command, threshold: float = 0.5) -> np.ndarray:
    """Modes (int) of continuous gripper commands (any shape)."""
    c = np.asarray(command, dtype=float)
    return np.where(c >= threshold, OPEN, np.where(c <= -threshold, CLOSE, HOLD)).astype(np.int32)


def mode_to_command(mode) -> np.ndarray:
    """The continuous command of each mode (any shape)."""
    return MODE_COMMAND[np.asarray(mode, dtype=np.int64)]
