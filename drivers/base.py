"""The arm backend interface every FR3 driver implements (simulated or real)."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np


def _zeros7() -> np.ndarray:
    return np.zeros(7)


@dataclass
class RobotState:
    """One reading of the arm. Drivers update one record in place; ``copy()`` to keep it."""

    time: float = 0.0
    """Robot time, s."""
    q: np.ndarray = field(default_factory=_zeros7)
    """Joint positions, rad (7,)."""
    dq: np.ndarray = field(default_factory=_zeros7)
    """Joint velocities, rad/s (7,)."""
    tau_J: np.ndarray = field(default_factory=_zeros7)
    """Measured joint torques, Nm (7,): the commanded torque plus gravity, as on the FR3."""
    tau_ext: np.ndarray = field(default_factory=_zeros7)
    """Estimated external torque: what the environment applies to the joints, Nm (7,)."""
    gripper_width: float = 0.0
    """Distance between the fingers, m."""

    def copy(self) -> RobotState:
        return RobotState(
            self.time,
            self.q.copy(),
            self.dq.copy(),
            self.tau_J.copy(),
            self.tau_ext.copy(),
            self.gripper_width,
        )


class Driver(abc.ABC):
    """An FR3 backend: read the state, write joint torques, command the gripper, close.

    Torques written are the desired torques *without* gravity: like the real robot, every
    backend adds gravity compensation itself. ``write`` holds one control period: on the real
    arm the next state arrives 1 ms later; the simulator steps its physics by one period.
    Used as a context manager, the driver leaves the arm safe (zero torque, then closed) on exit,
    and a fault while closing never hides the exception that caused the exit.
    """

    dt: float = 0.001
    """Control period, s."""

    @abc.abstractmethod
    def read(self) -> RobotState:
        """The latest state (a record owned by the driver, updated in place)."""

    @abc.abstractmethod
    def write(self, tau: np.ndarray) -> None:
        """Command joint torques (7,), Nm, gravity excluded, for the next control period."""

    @abc.abstractmethod
    def move_gripper(self, width: float, speed: float = 0.1) -> None:
        """Start moving the fingers to ``width`` (m) at ``speed`` (m/s); returns at once."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop commanding the arm and release the backend."""

    def __enter__(self) -> Driver:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.write(np.zeros(7))
        except Exception:
            if exc_type is None:
                raise
        finally:
            try:
                self.close()
            except Exception:
                if exc_type is None:
                    raise
