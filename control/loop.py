"""The 1 kHz loop: drift-compensated pacing, overrun counting, and the tick runner.

Deadlines are absolute (t0 + k * period), so a late tick does not shift every later one. The
wait spins on the clock by default: on a small VM any sleep between ticks makes the next tick
several times slower and jitters by ~0.6 ms (FACTS.md), while spinning keeps the error at a few
microseconds at the price of one core. A loop that falls more than one period behind skips the
deadlines it missed (counted) instead of bursting to catch up.

Timing statistics go to preallocated arrays; nothing is allocated per tick.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from mori.control.controller import CartesianController
from mori.drivers.base import Driver


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    """Ticks whose work ended after their deadline."""
    missed_deadlines: int = 0
    """Deadlines skipped because the loop fell more than a period behind."""


class RateLoop:
    """Fixed-rate pacing against absolute deadlines.

    ``clock`` returns nanoseconds; ``sleep`` (seconds) is used only when ``spin`` is False or
    the deadline is further away than ``spin_threshold_s``. Both are injectable for tests.
    """

    def __init__(
        self,
        period_s: float = 0.001,
        *,
        spin: bool = True,
        spin_threshold_s: float = 0.0005,
        clock: Callable[[], int] = time.perf_counter_ns,
        sleep: Callable[[float], None] = time.sleep,
        history: int = 20_000,
    ) -> None:
        if period_s <= 0:
            raise ValueError("period_s must be > 0")
        self.period_ns = round(period_s * 1e9)
        self.spin = spin
        self.spin_threshold_ns = round(spin_threshold_s * 1e9)
        self.clock = clock
        self.sleep = sleep
        self.stats = LoopStats()
        self.period_error_ns = np.zeros(history, dtype=np.int64)
        """|actual start - deadline| of the latest ticks (a ring of ``history``)."""
        self._deadline = 0
        self._last_start = 0

    def start(self) -> None:
        now = self.clock()
        self._deadline = now + self.period_ns
        self._last_start = now

    def wait(self) -> int:
        """Block until the next deadline; returns how late the tick starts, ns (>= 0)."""
        stats = self.stats
        now = self.clock()
        if now > self._deadline:
            stats.overruns += 1
            behind = (now - self._deadline) // self.period_ns
            if behind >= 1:
                stats.missed_deadlines += int(behind)
                self._deadline += behind * self.period_ns
        else:
            while True:
                remaining = self._deadline - now
                if remaining <= 0:
                    break
                if not self.spin or remaining > self.spin_threshold_ns:
                    self.sleep((remaining - (0 if not self.spin else self.spin_threshold_ns)) / 1e9)
                now = self.clock()
        late = now - self._deadline
        self.period_error_ns[stats.ticks % self.period_error_ns.shape[0]] = late
        stats.ticks += 1
        self._deadline += self.period_ns
        return int(late)

    def period_errors_us(self) -> np.ndarray:
        """Recorded start errors, us, oldest first is not guaranteed after wrap-around."""
        n = min(self.stats.ticks, self.period_error_ns.shape[0])
        return self.period_error_ns[:n] / 1e3


@contextmanager
def realtime_section():
    """Collect garbage once, freeze what survives, and keep the collector off inside.

    A full collection costs ~16 ms with numpy and pinocchio loaded (FACTS.md): never in a tick.
    """
    gc.collect()
    gc.freeze()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
        gc.unfreeze()


def run_ticks(driver: Driver, controller: CartesianController, n: int) -> None:
    """Run ``n`` control ticks against ``driver`` as fast as it steps (simulated time)."""
    for _ in range(n):
        state = driver.read()
        driver.write(controller.tick(state.time, state.q, state.dq))
