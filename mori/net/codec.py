"""The binary wire format of mori's Zenoh messages: little-endian, versioned, fixed size.

Every message starts with a 2-byte magic and a 1-byte version; a decoder refuses any other
size, magic or version, and any non-finite or out-of-range value, with a :class:`DecodeError`
whose ``reason`` is the counter the receiver increments.

Spacemouse twist, key ``mori/spacemouse/<name>/twist``, version 1, 48 bytes::

    offset  type     field
    0       u16      magic 0x4D53 ("SM" little-endian)
    2       u8       version (1)
    3       u8       buttons: bit 0 = close the gripper, bit 1 = open it
    4       u32      source: a random id per publisher run (a new id restarts ``seq``)
    8       u64      seq: +1 per message of this source
    16      f64      stamp: the publisher's Unix time, s
    24      6 x f32  twist [vx, vy, vz, wx, wy, wz] in the robot base frame, each in [-1, 1]
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np


class DecodeError(ValueError):
    """A message that must not be used; ``reason`` names why (a counter name)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


SPACEMOUSE_MAGIC = 0x4D53
SPACEMOUSE_VERSION = 1
_SPACEMOUSE = struct.Struct("<HBBIQd6f")
SPACEMOUSE_SIZE = _SPACEMOUSE.size
BUTTON_CLOSE = 1
BUTTON_OPEN = 2


def spacemouse_key(name: str = "default") -> str:
    return f"mori/spacemouse/{name}/twist"


@dataclass(frozen=True)
class SpacemouseMsg:
    twist: tuple[float, float, float, float, float, float]
    buttons: int
    source: int
    seq: int
    stamp: float

    def encode(self) -> bytes:
        return _SPACEMOUSE.pack(
            SPACEMOUSE_MAGIC,
            SPACEMOUSE_VERSION,
            self.buttons,
            self.source,
            self.seq,
            self.stamp,
            *self.twist,
        )

    @property
    def twist_array(self) -> np.ndarray:
        return np.array(self.twist, dtype=np.float64)


def decode_spacemouse(data: bytes) -> SpacemouseMsg:
    if len(data) != SPACEMOUSE_SIZE:
        raise DecodeError("malformed", f"{len(data)} bytes, expected {SPACEMOUSE_SIZE}")
    magic, version, buttons, source, seq, stamp, *twist = _SPACEMOUSE.unpack(data)
    if magic != SPACEMOUSE_MAGIC:
        raise DecodeError("malformed", f"magic {magic:#06x}")
    if version != SPACEMOUSE_VERSION:
        raise DecodeError("version", f"version {version}, this build reads {SPACEMOUSE_VERSION}")
    if not (math.isfinite(stamp) and all(math.isfinite(v) for v in twist)):
        raise DecodeError("nonfinite", "a non-finite stamp or twist")
    # f32 rounding of a value published as exactly 1.0 stays 1.0; allow nothing beyond it.
    if any(abs(v) > 1.0 for v in twist):
        raise DecodeError("range", f"twist {twist} outside [-1, 1]")
    if buttons & ~(BUTTON_CLOSE | BUTTON_OPEN):
        raise DecodeError("range", f"unknown button bits {buttons:#04x}")
    return SpacemouseMsg(tuple(twist), buttons, source, seq, stamp)
