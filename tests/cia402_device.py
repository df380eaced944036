"""A simulated CiA 402 gripper drive on python-can's virtual bus (a canopen LocalNode).

It implements the drive state machine (switch on disabled -> ready to switch on -> switched on
-> operation enabled, fault reset), profile position mode (a rising new-setpoint bit starts a
move to the target position at the profile velocity; statusword bit 10 says target reached),
and an optional object between the fingers that stops them (a grasp).
"""

from __future__ import annotations

import threading
import time

import canopen

from mori.drivers.gripper import (
    CONTROLWORD,
    CW_NEW_SETPOINT,
    MODES_DISPLAY,
    MODES_OF_OPERATION,
    POSITION_ACTUAL,
    PROFILE_POSITION,
    PROFILE_VELOCITY,
    STATUSWORD,
    SW_TARGET_REACHED,
    TARGET_POSITION,
    cia402_object_dictionary,
)

SWITCH_ON_DISABLED, READY, SWITCHED_ON, ENABLED, FAULT = 0x40, 0x21, 0x23, 0x27, 0x08


class SimulatedCia402Drive:
    def __init__(self, channel: str, node_id: int = 1, *, position: int = 80_000) -> None:
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = canopen.LocalNode(node_id, cia402_object_dictionary())
        self.network.add_node(self.node)
        self.state = SWITCH_ON_DISABLED
        self.mode = 0
        self.position = float(position)
        self.target = position
        self.velocity = 0
        self.moving = False
        self.reached = True
        self.object_counts: int | None = None
        """Fingers cannot close below this opening (something is held), counts."""
        self.controlwords: list[int] = []
        self._last_cw = 0
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._motion, daemon=True)
        self._thread.start()

    def _on_write(self, index, subindex, od, data) -> None:
        value = od.decode_raw(data)
        if index == MODES_OF_OPERATION:
            self.mode = value
        elif index == TARGET_POSITION:
            self.target = value
        elif index == PROFILE_VELOCITY:
            self.velocity = value
        elif index == CONTROLWORD:
            self.controlwords.append(value)
            rising = value & CW_NEW_SETPOINT and not self._last_cw & CW_NEW_SETPOINT
            self._last_cw = value
            if value & 0x80:
                if self.state == FAULT:
                    self.state = SWITCH_ON_DISABLED
            elif value & 0x0F == 0x06 and self.state in (SWITCH_ON_DISABLED, SWITCHED_ON):
                self.state = READY
            elif value & 0x0F == 0x07 and self.state in (READY, ENABLED):
                self.state = SWITCHED_ON
            elif value & 0x0F == 0x0F and self.state in (SWITCHED_ON, ENABLED):
                self.state = ENABLED
                if rising and self.mode == PROFILE_POSITION:
                    self.moving, self.reached = True, False

    def _on_read(self, index, subindex, od):
        if index == STATUSWORD:
            return self.state | (SW_TARGET_REACHED if self.reached else 0)
        if index == POSITION_ACTUAL:
            return round(self.position)
        if index == MODES_DISPLAY:
            return self.mode
        return None

    def _motion(self, dt: float = 0.002) -> None:
        while not self._stop.is_set():
            if self.moving and self.state == ENABLED:
                step = self.velocity * dt
                error = self.target - self.position
                self.position += max(-step, min(step, error))
                if self.object_counts is not None:
                    self.position = max(self.position, float(self.object_counts))
                if abs(self.target - self.position) < 1.0:
                    self.moving, self.reached = False, True
            time.sleep(dt)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.network.disconnect()
