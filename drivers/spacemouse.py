"""A 3Dconnexion SpaceMouse read straight from its Linux ``hidraw`` device (no extra package).

The device sends HID input reports: id 1 with the translation (3 x int16, little-endian; newer
models append the rotation, 6 x int16 in one report), id 2 with the rotation (3 x int16) and
id 3 with the buttons (a bitmask). Raw axes are in the device frame (x right, y toward the
user, z down, as seen by a user facing the device) and about +-350 at full deflection.

``/dev/hidraw*`` nodes are usually root-only: add a udev rule such as
``KERNEL=="hidraw*", ATTRS{idVendor}=="256f", MODE="0666"`` (and ``046d`` for older models).
"""

from __future__ import annotations

import glob
import os
import select
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mori.errors import DriverError

VENDORS = {0x046D: "3Dconnexion (Logitech id)", 0x256F: "3Dconnexion"}
FULL_SCALE = 350.0


@dataclass(frozen=True)
class HidDevice:
    path: str
    vendor: int
    product: int
    name: str


def find_spacemice(sysfs: str = "/sys/class/hidraw") -> list[HidDevice]:
    """SpaceMouse-like hidraw devices (by vendor id) listed under ``sysfs``."""
    found = []
    for uevent in sorted(glob.glob(f"{sysfs}/hidraw*/device/uevent")):
        fields = dict(
            line.split("=", 1) for line in Path(uevent).read_text().splitlines() if "=" in line
        )
        try:
            _bus, vendor, product = (int(v, 16) for v in fields.get("HID_ID", "").split(":"))
        except ValueError:
            continue
        if vendor in VENDORS:
            node = "/dev/" + Path(uevent).parent.parent.name
            found.append(HidDevice(node, vendor, product, fields.get("HID_NAME", "?")))
    return found


class SpacemouseState:
    """The newest axes and buttons, updated from raw HID reports."""

    def __init__(self) -> None:
        self.raw = np.zeros(6)
        self.buttons = 0
        self.reports = 0
        self.unknown_reports = 0

    def feed(self, report: bytes) -> None:
        if not report:
            return
        rid, body = report[0], report[1:]
        if rid == 1 and len(body) >= 12:
            self.raw[:] = struct.unpack_from("<6h", body)
        elif rid == 1 and len(body) >= 6:
            self.raw[:3] = struct.unpack_from("<3h", body)
        elif rid == 2 and len(body) >= 6:
            self.raw[3:] = struct.unpack_from("<3h", body)
        elif rid == 3 and len(body) >= 1:
            self.buttons = int.from_bytes(body[:4], "little")
        else:
            self.unknown_reports += 1
            return
        self.reports += 1

    @property
    def axes(self) -> np.ndarray:
        """Device-frame axes scaled to [-1, 1]."""
        return np.clip(self.raw / FULL_SCALE, -1.0, 1.0)


class HidSpacemouse:
    """Non-blocking reader of one hidraw node (or any file that yields HID reports)."""

    REPORT_SIZE = 64

    def __init__(self, path: str | None = None, *, fd: int | None = None) -> None:
        """Open ``path`` (default: the first SpaceMouse found), or read an open ``fd`` that
        delivers one report per read (a hidraw node, or a SOCK_SEQPACKET socket in tests)."""
        self.state = SpacemouseState()
        if fd is not None:
            self.fd, self.path = fd, f"fd {fd}"
            return
        if path is None:
            devices = find_spacemice()
            if not devices:
                raise DriverError(
                    "no SpaceMouse found: looked for /sys/class/hidraw/hidraw*/device/uevent "
                    f"with a vendor id in {', '.join(f'{v:04x}' for v in VENDORS)} "
                    "(3Dconnexion). Is it plugged in? Pass --device /dev/hidrawN to choose one."
                )
            path = devices[0].path
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as exc:
            raise DriverError(
                f"cannot open the SpaceMouse at {path}: {exc.strerror}. hidraw nodes are "
                "root-only by default: add a udev rule (see mori.drivers.spacemouse)."
            ) from exc
        self.path = path

    def poll(self, timeout_s: float = 0.0) -> SpacemouseState:
        """Read every report available within ``timeout_s``; returns the updated state."""
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout_s))
        while ready:
            try:
                report = os.read(self.fd, self.REPORT_SIZE)
            except BlockingIOError:
                break
            if not report:  # end of file: the device is gone
                raise DriverError(f"the SpaceMouse at {self.path} disconnected")
            self.state.feed(report)
            ready, _, _ = select.select([self.fd], [], [], 0.0)
        return self.state

    def close(self) -> None:
        os.close(self.fd)
