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
    """Modes (int) of continuous gripper commands (any shape), the FR3 convention."""
    return GripperMap(1.0, 0.0, -1.0, threshold).mode(command)


def mode_to_command(mode) -> np.ndarray:
    """The continuous command of each mode (any shape)."""
    return MODE_COMMAND[np.asarray(mode, dtype=np.int64)]


class GripperMap:
    """The three modes in an environment's own gripper command units, either way round.

    ``open``, ``hold`` and ``close`` are the commands executed for each mode. A recorded
    command is classified by where it lies between them: at least ``threshold`` of the way from
    ``hold`` toward ``open`` is OPEN, as far toward ``close`` is CLOSE, anything nearer to
    ``hold`` is HOLD. With open = +1, hold = 0, close = -1 this is :func:`command_to_mode`.
    """

    def __init__(self, open: float, hold: float, close: float, threshold: float = 0.5) -> None:
        values = np.array([open, hold, close], dtype=float)
        if not np.all(np.isfinite(values)):
            raise ValueError("gripper commands must be finite")
        if not (open < hold < close or close < hold < open):
            raise ValueError(
                f"the hold command must lie strictly between open and close, got open {open}, "
                f"hold {hold}, close {close}"
            )
        if not 0.0 < threshold <= 1.0:
            raise ValueError("the gripper threshold must be in (0, 1]")
        self.commands = values
        self.threshold = float(threshold)

    @classmethod
    def of_bounds(
        cls, low: float, high: float, *, close: str = "low", threshold: float = 0.5
    ) -> GripperMap:
        """The bounds of a Box dimension: ``close`` ("low" or "high") names the closing one,
        the other opens, and hold is their midpoint."""
        if close not in ("low", "high"):
            raise ValueError(f"close must be low or high, got {close!r}")
        mid = 0.5 * (low + high)
        if close == "low":
            return cls(high, mid, low, threshold)
        return cls(low, mid, high, threshold)

    def mode(self, command) -> np.ndarray:
        """Modes (int) of commands (any shape) in the environment's units."""
        open_, hold, close = self.commands
        c = np.asarray(command, dtype=float)
        toward_open = (c - hold) / (open_ - hold)  # > 0 on the open side
        toward_close = (c - hold) / (close - hold)
        return np.where(
            toward_open >= self.threshold,
            OPEN,
            np.where(toward_close >= self.threshold, CLOSE, HOLD),
        ).astype(np.int32)

    def command(self, mode) -> np.ndarray:
        """The command of each mode (any shape), in the environment's units."""
        return self.commands[np.asarray(mode, dtype=np.int64)]
