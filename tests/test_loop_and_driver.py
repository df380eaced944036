"""Pacing of the rate loop (on an injected clock) and the simulated driver's contract."""

import numpy as np
import pytest

from mori.control.loop import RateLoop, realtime_section
from mori.description import fr3
from mori.drivers.mujoco_driver import MujocoDriver
from mori.errors import DriverError


class FakeClock:
    """A clock that advances by a fixed work time per tick and by whatever is slept."""

    def __init__(self):
        self.now = 0

    def __call__(self) -> int:
        self.now += 1000  # every clock read costs 1 us
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += round(seconds * 1e9)


def test_deadlines_do_not_drift_and_overruns_are_counted():
    clock = FakeClock()
    loop = RateLoop(0.001, spin=False, clock=clock, sleep=clock.sleep)
    loop.start()
    start = clock.now
    for k in range(1000):
        loop.wait()
        clock.now += 300_000 if k != 500 else 2_500_000  # 0.3 ms of work, one 2.5 ms stall
    # Absolute deadlines: 1000 ticks end near 1 s + the stall's skipped periods, not later.
    assert loop.stats.overruns == 1
    assert loop.stats.missed_deadlines == 1  # the 1 ms deadline inside the stall
    assert clock.now - start == pytest.approx(1.0e9 + 1e6, abs=1e6)
    errs = loop.period_errors_us()
    assert np.median(errs) < 5


def test_spinning_wait_on_the_real_clock_is_accurate():
    loop = RateLoop(0.001, spin=True)
    with realtime_section():
        loop.start()
        for _ in range(200):
            loop.wait()
    # Loose: a shared CI machine may preempt us; the benchmark reports the real numbers.
    assert np.median(loop.period_errors_us()) < 100


def test_gripper_moves_asynchronously_at_its_speed():
    driver = MujocoDriver(gripper_width0=0.08)
    driver.move_gripper(0.02, speed=0.05)
    assert driver.read().gripper_width == pytest.approx(0.08)  # returned at once, nothing moved
    widths = []
    for _ in range(1500):
        driver.write(np.zeros(7))
        widths.append(driver.read().gripper_width)
    widths = np.array(widths)
    # 6 cm at 5 cm/s: about 1.2 s, never faster than the commanded speed.
    assert np.all(np.diff(widths) >= -0.05 * 0.001 - 1e-4)
    assert widths[600] > 0.04
    assert widths[-1] == pytest.approx(0.02, abs=1e-3)
    with pytest.raises(DriverError):
        driver.move_gripper(float("nan"))


def test_non_finite_torque_is_refused_by_the_driver():
    driver = MujocoDriver()
    q0 = driver.read().q.copy()
    driver.write(np.full(7, np.nan))
    assert driver.refused_torques == 1
    assert np.all(np.isfinite(driver.read().q))
    np.testing.assert_allclose(driver.read().q, q0, atol=1e-6)


def test_context_manager_zeroes_torque_and_closes_even_on_error():
    driver = MujocoDriver()
    with pytest.raises(RuntimeError, match="boom"):
        with driver:
            driver.write(np.full(7, 5.0))
            raise RuntimeError("boom")
    assert np.all(driver.data.ctrl[:7] == 0.0)
    with pytest.raises(DriverError):
        driver.write(np.zeros(7))


def test_external_torque_estimate_sees_a_contact():
    from mori.drivers.mujoco_scene import add_box

    # A fixed block just under the fingertips; pushing down on it shows up in tau_ext.
    driver = MujocoDriver(
        additions=[add_box("block", (0.3069, 0.0, 0.465), (0.05, 0.05, 0.01), free=False)]
    )
    assert np.allclose(driver.read().tau_ext, 0.0)
    for _ in range(300):
        driver.write(np.array([0.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    tau_ext = driver.read().tau_ext
    assert np.linalg.norm(tau_ext) > 0.5
    assert tau_ext[1] < 0  # the block pushes back against joint 2
    assert fr3.Q_MIN[1] < driver.read().q[1] < fr3.Q_MAX[1]
