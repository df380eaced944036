"""The real FR3 (or a libfranka-protocol simulator) as an arm-node backend, via ``pylibfranka``.

The robot is the clock: ``readOnce`` blocks until the next 1 kHz state, so the node does not
pace itself (``paced = True``). Each tick reads the state, runs our Cartesian impedance
controller on the measured q, dq, and writes its torque (gravity excluded: the robot
compensates it, as the simulated arm does). Only q and dq are read, so the backend does not
depend on how a peer reports ``O_T_EE`` (joint-7 frame or TCP) or ``tau_J`` (with or without
gravity): the TCP is our own Pinocchio model's.

A reflex (``ControlException``: communication_constraints_violation after a stalled loop,
a torque discontinuity, a joint limit...) ends torque control: the robot brakes, the backend
keeps serving the last state and reports ``fault``; ``recover`` runs the robot's automatic
error recovery and restarts torque control holding the measured pose.

Gripper targets go to a :class:`~mori.drivers.gripper.Gripper` (the Franka Hand, in a process of
its own so that its blocking calls never stall the 1 kHz loop): opening is a move, closing a
grasp.

``pylibfranka`` is an optional dependency (``pip install 'mori[franka]'``); it cannot share a
process with ``franky``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mori.control.trajectory import WorkspaceBox
from mori.description import fr3
from mori.drivers.gripper import Gripper
from mori.errors import ConfigError
from mori.node.arm_node import ControlledBackend

# Collision thresholds (Nm per joint, N/Nm per Cartesian axis): libfranka's examples' values.
TORQUE_THRESHOLDS = [20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0]
FORCE_THRESHOLDS = [20.0, 20.0, 20.0, 25.0, 25.0, 25.0]


@dataclass(frozen=True)
class FrankaReading:
    time: float
    q: np.ndarray
    dq: np.ndarray
    gripper_width: float = 0.0
    tau_ext: np.ndarray = field(default_factory=lambda: np.zeros(7))
    """The robot's estimated external torque (tau_ext_hat_filtered), Nm."""


def _import_pylibfranka():
    try:
        import pylibfranka
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ConfigError("--backend franka needs pylibfranka: pip install 'mori[franka]'") from exc
    return pylibfranka


class FrankaBackend(ControlledBackend):
    """One FR3 in torque control at the robot's own 1 kHz."""

    dt = 0.001
    paced = True

    GRIPPER_READ_EVERY = 16
    """Ticks between reads of the hand's state (it changes at ~10 Hz; a read drains a queue)."""
    GRASP_FORCE = 20.0
    """N with which a closing command grasps."""
    GRASP_BELOW = 0.005
    """m: a gripper target narrower than this is a command to close (the environment sends
    0 or the full opening)."""

    def __init__(
        self, robot_ip: str, workspace: WorkspaceBox, gripper: Gripper | None = None
    ) -> None:
        """``gripper`` (e.g. :class:`FrankaHandGripper`) takes the node's gripper targets;
        without one they are ignored and counted."""
        plf = _import_pylibfranka()
        self._plf = plf
        try:
            self.robot = plf.Robot(robot_ip, plf.RealtimeConfig.kIgnore)
        except plf.NetworkException as exc:
            raise ConfigError(f"cannot reach the FR3 at {robot_ip}: {exc}") from exc
        self.robot.set_collision_behavior(
            TORQUE_THRESHOLDS, TORQUE_THRESHOLDS, FORCE_THRESHOLDS, FORCE_THRESHOLDS
        )
        super().__init__(workspace)
        self.tau = np.zeros(7)
        self.time = 0.0
        self.fault: str | None = None
        self.faults = 0
        self.lost_cycles = 0
        self._control = None
        self._last = None
        self.gripper = gripper
        self.gripper_width = 0.0 if gripper is None else gripper.state().width
        self.gripper_ignored = 0
        self._ticks = 0
        self._start()

    def _start(self) -> None:
        state = self.robot.read_once()
        q, dq = np.asarray(state.q, float), np.asarray(state.dq, float)
        self.controller.reset(q, dq, self.time)
        self._last = FrankaReading(self.time, q, dq)
        self._control = self.robot.start_torque_control()
        self.tau = np.zeros(7)
        # The robot's success rate covers cycles before this control began: the first
        # window is not counted.
        self._window_cycles = -self.SUCCESS_WINDOW

    def reset(self) -> None:
        """Hold the measured pose (a real arm is not teleported home)."""
        self.hold()

    def tick(self) -> FrankaReading:
        if self.fault is not None:
            return self._last
        plf = self._plf
        try:
            state, period = self._control.readOnce()
            dt = period.to_sec()
            self.time += dt
            self._count_lost_cycles(round(dt / self.dt), state)
            q, dq = np.asarray(state.q, float), np.asarray(state.dq, float)
            self.tau = self.controller.tick(self.time, q, dq)
            self._control.writeOnce(plf.Torques(self.tau.tolist()))
        except plf.ControlException as exc:
            self.fault, self.faults = str(exc), self.faults + 1
            self.tau = np.zeros(7)
            return self._last
        self._ticks += 1
        if self.gripper is not None and self._ticks % self.GRIPPER_READ_EVERY == 0:
            self.gripper_width = self.gripper.state().width
        tau_ext = np.asarray(state.tau_ext_hat_filtered, float)
        self._last = FrankaReading(self.time, q, dq, self.gripper_width, tau_ext)
        return self._last

    SUCCESS_WINDOW = 100
    """Cycles over which the robot reports ``control_command_success_rate``."""

    def _count_lost_cycles(self, cycles: int, state) -> None:
        """Add the cycles whose command the robot did not get in time, once per window of
        its success rate (read only then): states this loop skipped and answers that came a
        cycle late alike (each such cycle the robot held the last torque; 20 in a row are a
        reflex)."""
        self._window_cycles += cycles
        if self._window_cycles >= self.SUCCESS_WINDOW:
            # A window longer than the rate's (a skipped state at its end) is taken at the
            # same rate. A rate of 0 under control is a peer that does not report it (every
            # command lost would have been a reflex at the 20th).
            success_rate = state.control_command_success_rate
            if success_rate > 0.0:
                self.lost_cycles += round((1.0 - success_rate) * self._window_cycles)
            self._window_cycles = 0

    def recover(self) -> None:
        """The robot's automatic error recovery, then torque control again where it stands."""
        if self.fault is None:
            return
        # libfranka allows one control at a time: the aborted one must be gone first.
        self._control = None
        self.robot.automatic_error_recovery()
        self.fault = None
        self._start()

    def move_gripper(self, width: float) -> None:
        """Move the fingers to ``width``; a command to close them (below ``GRASP_BELOW``) is a
        grasp: the Franka Hand's move ends in an error on an object in the way, its grasp
        holds it (at any width up to 8 cm)."""
        g = self.gripper
        if g is None:
            self.gripper_ignored += 1
            return
        if width < self.GRASP_BELOW:
            g.grasp(width, speed=fr3.GRIPPER_MAX_SPEED, force=self.GRASP_FORCE)
        else:
            g.move(width, speed=fr3.GRIPPER_MAX_SPEED)

    def close(self) -> None:
        try:
            self.robot.stop()
        finally:
            self.controller.close()
            if self.gripper is not None:
                self.gripper.close()
