"""`mori spacemouse`: publish a SpaceMouse's twist and buttons over Zenoh.

The node reads the device (:mod:`mori.drivers.spacemouse`), maps its axes into the robot's
base frame and publishes one :class:`mori.net.codec.SpacemouseMsg` every ``1 / rate_hz`` s on
``mori/spacemouse/<name>/twist``, moving or not, so receivers can tell a device at rest from a
node that is gone. The left button closes the gripper, the right one opens it.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from mori.drivers.spacemouse import HidSpacemouse
from mori.errors import ConfigError
from mori.net.codec import BUTTON_CLOSE, BUTTON_OPEN, SpacemouseMsg, spacemouse_key

DEFAULT_AXES = (2, -1, -3, 5, -4, -6)
"""Base axis i = sign * device axis |k| (1-based): a user standing in front of the robot,
facing it (device right = base -y, toward the user = base +x, down = base -z)."""


@dataclass(frozen=True)
class SpacemouseNodeConfig:
    name: str = "default"
    rate_hz: float = 100.0
    axes: tuple[int, ...] = DEFAULT_AXES
    scale: float = 1.0
    """Twist per unit of deflection (before clipping to [-1, 1])."""

    def __post_init__(self) -> None:
        if self.rate_hz < 1.0:
            raise ConfigError(f"rate_hz must be >= 1, got {self.rate_hz}")
        if sorted(abs(a) for a in self.axes) != [1, 2, 3, 4, 5, 6]:
            raise ConfigError(f"axes must be a signed permutation of 1..6, got {self.axes}")


def device_to_twist(axes: np.ndarray, config: SpacemouseNodeConfig) -> np.ndarray:
    idx = np.array([abs(a) - 1 for a in config.axes])
    sign = np.sign(np.array(config.axes, float))
    return np.clip(config.scale * sign * axes[idx], -1.0, 1.0)


def device_buttons(bits: int) -> int:
    """Left button (bit 0) closes, right button (bit 1) opens."""
    return (BUTTON_CLOSE if bits & 1 else 0) | (BUTTON_OPEN if bits & 2 else 0)


def run_node(
    mouse: HidSpacemouse,
    session: zenoh.Session,
    config: SpacemouseNodeConfig,
    *,
    duration_s: float | None = None,
) -> dict:
    """Publish until ``duration_s`` has passed (forever if None); returns counts and rate."""
    pub = session.declare_publisher(spacemouse_key(config.name))
    source = secrets.randbits(32)
    period = 1.0 / config.rate_hz
    t0 = time.monotonic()
    next_t = t0
    seq = 0
    try:
        while duration_s is None or time.monotonic() - t0 < duration_s:
            state = mouse.poll(timeout_s=next_t - time.monotonic())
            now = time.monotonic()
            if now < next_t:
                continue
            seq += 1
            twist = device_to_twist(state.axes, config)
            msg = SpacemouseMsg(
                tuple(float(v) for v in twist),
                device_buttons(state.buttons),
                source,
                seq,
                time.time(),
            )
            pub.put(msg.encode())
            next_t = max(next_t + period, now - period)  # no burst after a stall
    finally:
        pub.undeclare()
    elapsed = time.monotonic() - t0
    return {
        "messages": seq,
        "rate_hz": seq / elapsed if elapsed > 0 else 0.0,
        "reports": mouse.state.reports,
        "unknown_reports": mouse.state.unknown_reports,
    }
