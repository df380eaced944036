"""Grippers behind one asynchronous interface: a command never blocks the caller's 1 kHz loop.

- :class:`SimGripper`: the simulated Franka Hand of :class:`MujocoDriver`.
- :class:`FrankaHandGripper`: the Franka Hand through ``pylibfranka.Gripper`` in its own
  process (its calls block for up to seconds and hold the GIL, which would stall the loop).
- :class:`Cia402Gripper`: a CANopen gripper in CiA 402 profile position mode through
  ``python-can`` and ``canopen`` (SDO access), its bus traffic in a worker thread.

Every backend: ``move(width, speed)``, ``grasp(width, speed, force)``, ``state()`` (the latest
known width, whether it holds something, whether a command is running, the last error) and
``close()``.
"""

from __future__ import annotations

import abc
import multiprocessing as mp
import os
import queue
import threading
import time
from dataclasses import dataclass

from mori.errors import ConfigError, DriverError


@dataclass(frozen=True)
class GripperState:
    width: float
    """Distance between the fingers, m (the latest reading)."""
    grasped: bool = False
    """The last grasp closed on something (stopped short of its target width)."""
    busy: bool = False
    """A command is still running."""
    error: str | None = None
    """The last command's failure, if it failed."""


def _check(width: float, speed: float, max_width: float) -> None:
    if not (0.0 <= width <= max_width) or not (speed > 0.0):
        raise ConfigError(f"bad gripper command width={width!r} speed={speed!r}")


class Gripper(abc.ABC):
    max_width: float = 0.08

    @abc.abstractmethod
    def move(self, width: float, speed: float = 0.1) -> None:
        """Start moving the fingers to ``width`` (m) at ``speed`` (m/s); returns at once."""

    @abc.abstractmethod
    def grasp(self, width: float, speed: float = 0.1, force: float = 20.0) -> None:
        """Start closing toward ``width`` with ``force`` (N); holds what it closes on."""

    @abc.abstractmethod
    def state(self) -> GripperState:
        """The latest known state (never waits for the device)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device."""


class SimGripper(Gripper):
    """The simulated hand: the MuJoCo driver's finger actuators, stepped by the arm's loop."""

    GRASP_MARGIN = 0.002
    """m the fingers must stop short of a grasp's width to count as holding something."""

    def __init__(self, driver) -> None:
        self.driver = driver
        self._grasp_width: float | None = None

    def move(self, width: float, speed: float = 0.1) -> None:
        _check(width, speed, self.max_width)
        self._grasp_width = None
        self.driver.move_gripper(width, speed)

    def grasp(self, width: float, speed: float = 0.1, force: float = 20.0) -> None:
        _check(width, speed, self.max_width)
        self._grasp_width = width
        self.driver.move_gripper(width, speed)

    def state(self) -> GripperState:
        width = float(self.driver.read().gripper_width)
        grasped = self._grasp_width is not None and width > self._grasp_width + self.GRASP_MARGIN
        return GripperState(width, grasped)


class _Worker:
    """Commands queued to a thread that runs them one by one; the newest command wins."""

    def __init__(self, run, name: str) -> None:
        self._run = run
        self._queue: queue.Queue = queue.Queue(maxsize=1)
        self._lock = threading.Lock()  # busy and the queue change together
        self._stop = threading.Event()
        self.busy = False
        self.error: str | None = None
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, command: tuple) -> None:
        with self._lock:
            try:
                self._queue.get_nowait()  # superseded before it started
            except queue.Empty:
                pass
            self.busy = True
            self._queue.put_nowait(command)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                command = self._queue.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                self._run(command)
                self.error = None
            except Exception as exc:  # reported in state(), never raised into the loop
                self.error = f"{type(exc).__name__}: {exc}"
            finally:
                with self._lock:
                    self.busy = not self._queue.empty()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


# -- CANopen CiA 402 --------------------------------------------------------------------------

CONTROLWORD, STATUSWORD = 0x6040, 0x6041
MODES_OF_OPERATION, MODES_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL, TARGET_POSITION, PROFILE_VELOCITY = 0x6064, 0x607A, 0x6081
PROFILE_POSITION = 1
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE = 0x06, 0x07, 0x0F
CW_NEW_SETPOINT = 0x10
"""Controlword bit 4: take the target position (rising edge)."""
CW_FAULT_RESET = 0x80
SW_OPERATION_ENABLED = 0x27
"""Statusword bits 0, 1, 2, 5 (ready, switched on, operation enabled, quick stop off)."""
SW_STATE_MASK = 0x6F
SW_FAULT = 0x08
SW_TARGET_REACHED = 0x400


@dataclass(frozen=True)
class Cia402Config:
    node_id: int = 1
    counts_per_m: float = 1e6
    """Position units per metre of finger opening (1 um per count by default)."""
    max_width: float = 0.08
    poll_s: float = 0.01
    """Period of position reads while a move runs."""
    timeout_s: float = 5.0
    """A move that has not reached its target by then fails."""
    grasp_tolerance: float = 0.002
    """m short of a grasp's width at which a stalled move counts as holding something."""


class Cia402Gripper(Gripper):
    """A CiA 402 device in profile position mode over SDO (``canopen.RemoteNode``).

    Start-up walks the drive's state machine to operation enabled (fault reset, shutdown,
    switch on, enable operation) in profile position mode. A move writes the target and the
    profile velocity and toggles the new-setpoint bit, then polls the actual position until
    the statusword reports target reached. A grasp is a move toward a narrower width that
    counts as holding when the fingers stall short of it.
    """

    def __init__(self, network, config: Cia402Config | None = None) -> None:
        import canopen

        self._own_network = None
        self.config = cfg = config or Cia402Config()
        self.max_width = cfg.max_width
        self._node = canopen.RemoteNode(cfg.node_id, cia402_object_dictionary())
        network.add_node(self._node)
        self._width = 0.0
        self._grasped = False
        self._enable()
        self._width = self._read_width()
        self._worker = _Worker(self._execute, f"cia402-{cfg.node_id}")

    @classmethod
    def connect(
        cls, interface: str, channel: str, config: Cia402Config | None = None, **bus_kwargs
    ) -> Cia402Gripper:
        """Open a CANopen network on a python-can bus (e.g. ``socketcan``, ``can0``) for one
        gripper; closing the gripper disconnects it."""
        import canopen

        network = canopen.Network()
        try:
            network.connect(interface=interface, channel=channel, **bus_kwargs)
        except Exception as exc:  # python-can raises per-interface error types
            raise DriverError(f"cannot open the CAN bus {interface}:{channel}: {exc}") from exc
        node_id = (config or Cia402Config()).node_id
        try:
            gripper = cls(network, config)
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            network.disconnect()
            raise DriverError(f"the CiA 402 drive (node {node_id}) did not answer: {exc}") from exc
        except BaseException:
            network.disconnect()
            raise
        gripper._own_network = network
        return gripper

    # -- device access (worker thread, and start-up) --

    def _sdo(self, index: int):
        return self._node.sdo[index]

    def _status(self) -> int:
        return int(self._sdo(STATUSWORD).raw)

    def _enable(self) -> None:
        if self._status() & SW_FAULT:
            self._sdo(CONTROLWORD).raw = CW_FAULT_RESET
        self._sdo(MODES_OF_OPERATION).raw = PROFILE_POSITION
        for word in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE):
            self._sdo(CONTROLWORD).raw = word
        status = self._status()
        if status & SW_STATE_MASK != SW_OPERATION_ENABLED:
            raise DriverError(f"the CiA 402 drive did not enable: statusword {status:#06x}")
        if int(self._sdo(MODES_DISPLAY).raw) != PROFILE_POSITION:
            raise DriverError("the CiA 402 drive refused profile position mode")

    def _read_width(self) -> float:
        return int(self._sdo(POSITION_ACTUAL).raw) / self.config.counts_per_m

    def _execute(self, command: tuple) -> None:
        kind, width, speed = command
        cfg = self.config
        self._grasped = False
        self._sdo(PROFILE_VELOCITY).raw = round(speed * cfg.counts_per_m)
        self._sdo(TARGET_POSITION).raw = round(width * cfg.counts_per_m)
        self._sdo(CONTROLWORD).raw = CW_ENABLE | CW_NEW_SETPOINT
        self._sdo(CONTROLWORD).raw = CW_ENABLE
        deadline = time.monotonic() + cfg.timeout_s
        last, still = None, 0
        while True:
            # Status before position: a width read after "target reached" is the final one.
            status = self._status()
            self._width = self._read_width()
            if status & SW_FAULT:
                raise DriverError(f"the drive faulted: statusword {status:#06x}")
            if status & SW_TARGET_REACHED:
                return
            # The fingers stopped moving short of a grasp's width: they hold something.
            still = still + 1 if last is not None and abs(self._width - last) < 1e-5 else 0
            last = self._width
            if kind == "grasp" and still >= 5 and self._width > width + cfg.grasp_tolerance:
                self._grasped = True
                return
            if time.monotonic() > deadline:
                raise DriverError(f"the move to {width:.4f} m timed out at {self._width:.4f} m")
            time.sleep(cfg.poll_s)

    # -- the interface --

    def move(self, width: float, speed: float = 0.1) -> None:
        _check(width, speed, self.max_width)
        self._worker.submit(("move", width, speed))

    def grasp(self, width: float, speed: float = 0.1, force: float = 20.0) -> None:
        _check(width, speed, self.max_width)
        self._worker.submit(("grasp", width, speed))

    def state(self) -> GripperState:
        w = self._worker
        return GripperState(self._width, self._grasped, w.busy, w.error)

    def close(self) -> None:
        self._worker.close()
        if self._own_network is not None:
            self._own_network.disconnect()
            self._own_network = None


def cia402_object_dictionary():
    """The CiA 402 objects this driver uses (for the master and for simulated devices)."""
    import canopen
    from canopen.objectdictionary import ODVariable, datatypes

    od = canopen.ObjectDictionary()
    for index, name, kind in (
        (CONTROLWORD, "Controlword", datatypes.UNSIGNED16),
        (STATUSWORD, "Statusword", datatypes.UNSIGNED16),
        (MODES_OF_OPERATION, "Modes of operation", datatypes.INTEGER8),
        (MODES_DISPLAY, "Modes of operation display", datatypes.INTEGER8),
        (POSITION_ACTUAL, "Position actual value", datatypes.INTEGER32),
        (TARGET_POSITION, "Target position", datatypes.INTEGER32),
        (PROFILE_VELOCITY, "Profile velocity", datatypes.UNSIGNED32),
    ):
        var = ODVariable(name, index)
        var.data_type = kind
        var.access_type = "ro" if index in (STATUSWORD, MODES_DISPLAY, POSITION_ACTUAL) else "rw"
        var.default = 0
        od.add_object(var)
    return od


# -- the Franka Hand --------------------------------------------------------------------------


def _franka_hand_process(robot_ip: str, commands, states, parent: int) -> None:  # pragma: no cover
    import pylibfranka

    try:
        gripper = pylibfranka.Gripper(robot_ip)
    except Exception as exc:
        states.put(("failed", f"{type(exc).__name__}: {exc}"))
        return
    error = None
    while True:
        try:
            command = commands.get(timeout=0.1)
        except queue.Empty:
            command = None
        if command == "close" or os.getppid() != parent:  # closed, or orphaned: let go
            return
        if command is not None:
            kind, width, speed, force = command
            states.put(("busy", None))
            try:
                if kind == "move":
                    gripper.move(width, speed)
                else:
                    gripper.grasp(width, speed, force, 0.005, 0.08)
                error = None
            except Exception as exc:
                error = f"{type(exc).__name__}: {exc}"
        s = gripper.read_once()
        states.put(("state", (float(s.width), bool(s.is_grasped), error)))


class FrankaHandGripper(Gripper):
    """The Franka Hand through ``pylibfranka.Gripper``, in a child process of its own.

    A grasp is libfranka's, with epsilon_inner 5 mm and epsilon_outer 8 cm: it counts as
    holding when the fingers stop between ``width - 5 mm`` and ``width + 8 cm``.
    """

    def __init__(self, robot_ip: str) -> None:
        ctx = mp.get_context("spawn")
        self._commands, self._states = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(
            target=_franka_hand_process,
            args=(robot_ip, self._commands, self._states, os.getpid()),
            daemon=True,
        )
        self._proc.start()
        self._state = GripperState(0.0)
        self._pending = 0
        self._connected = False
        self._failed: str | None = None
        self._ip = robot_ip

    def wait_connected(self, timeout_s: float = 10.0) -> None:
        """Block until the hand has reported a state; a DriverError if it cannot be reached."""
        deadline = time.monotonic() + timeout_s
        while not self._connected:
            self._drain()
            if self._failed is not None:
                raise DriverError(f"cannot reach the Franka Hand at {self._ip}: {self._failed}")
            if not self._proc.is_alive():
                raise DriverError("the Franka Hand's process exited")
            if time.monotonic() > deadline:
                raise DriverError(f"no state from the Franka Hand within {timeout_s:.0f} s")
            time.sleep(0.02)

    def _drain(self) -> None:
        while True:
            try:
                kind, value = self._states.get_nowait()
            except queue.Empty:
                return
            if kind == "failed":
                self._failed = value
            elif kind == "busy":
                self._pending -= 1
                self._state = GripperState(self._state.width, self._state.grasped, True)
            else:
                width, grasped, error = value
                self._state = GripperState(width, grasped, self._pending > 0, error)
                self._connected = True

    def move(self, width: float, speed: float = 0.1) -> None:
        _check(width, speed, self.max_width)
        self._pending += 1
        self._commands.put(("move", width, speed, 0.0))

    def grasp(self, width: float, speed: float = 0.1, force: float = 20.0) -> None:
        _check(width, speed, self.max_width)
        self._pending += 1
        self._commands.put(("grasp", width, speed, force))

    def state(self) -> GripperState:
        self._drain()
        if not self._proc.is_alive():
            return GripperState(self._state.width, error="the Franka Hand process exited")
        s = self._state
        return GripperState(s.width, s.grasped, s.busy or self._pending > 0, s.error)

    def close(self) -> None:
        self._commands.put("close")
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()
