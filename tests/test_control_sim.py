"""The controller on the simulated FR3: settling, limits, bad input (simulated time)."""

import numpy as np
import pinocchio as pin
import pytest

from mori.control.controller import CartesianController
from mori.description import fr3
from mori.drivers.mujoco_driver import MujocoDriver


@pytest.fixture
def arm():
    driver = MujocoDriver()
    controller = CartesianController()
    state = driver.read()
    controller.reset(state.q, state.dq, state.time)
    yield driver, controller
    controller.close()


class LimitMonitor:
    """Checks every tick: torque limits, torque rate, joint position and velocity limits."""

    def __init__(self, rate: float):
        self.rate = rate
        self.prev = np.zeros(7)
        self.max_rate = 0.0

    def check(self, tau, state):
        assert np.all(np.isfinite(tau))
        assert np.all(np.abs(tau) <= fr3.TAU_MAX)
        self.max_rate = max(self.max_rate, float(np.abs(tau - self.prev).max()))
        assert np.all(np.abs(tau - self.prev) <= self.rate + 1e-12)
        self.prev[:] = tau
        assert np.all(state.q >= fr3.Q_MIN) and np.all(state.q <= fr3.Q_MAX)
        assert np.all(np.abs(state.dq) <= fr3.DQ_MAX)


def test_settles_on_a_reachable_target_within_2mm_and_0p02rad_in_1p5s(arm):
    driver, controller = arm
    p0, R0 = (x.copy() for x in controller.target)
    p_t = p0 + np.array([0.1, 0.1, -0.1])
    R_t = pin.exp3(np.array([0.0, 0.0, 0.3])) @ R0
    monitor = LimitMonitor(controller.config.qp.dtau_max_per_tick)
    settled_at = None
    for k in range(2000):
        if k % 100 == 0:  # a 10 Hz stream of the same target
            assert controller.set_target(p_t, R_t)
        state = driver.read()
        tau = controller.tick(state.time, state.q, state.dq)
        monitor.check(tau, state)
        driver.write(tau)
        p, R = driver.tcp_pose()
        inside = np.linalg.norm(p - p_t) < 0.002 and np.linalg.norm(pin.log3(R @ R_t.T)) < 0.02
        settled_at = (settled_at or driver.time) if inside else None
    assert settled_at is not None and settled_at < 1.5
    assert not driver.joint_limit_active()
    assert controller.qp.stats.fallbacks == 0


def test_target_beyond_a_joint_limit_never_drives_the_joint_past_it(arm):
    # A tool roll of 2.7 rad from home asks joint 7 for ~3.5 rad, past its 3.0159 rad limit.
    driver, controller = arm
    p0, R0 = (x.copy() for x in controller.target)
    R_t = R0 @ pin.exp3(np.array([0.0, 0.0, 2.7]))
    monitor = LimitMonitor(controller.config.qp.dtau_max_per_tick)
    q7_max = -np.inf
    for k in range(3000):
        if k % 100 == 0:
            controller.set_target(p0, R_t)
        state = driver.read()
        tau = controller.tick(state.time, state.q, state.dq)
        monitor.check(tau, state)
        driver.write(tau)
        q7_max = max(q7_max, state.q[6])
        assert not driver.joint_limit_active(), "MuJoCo's own limit had to stop the joint"
    assert q7_max < fr3.Q_MAX[6]
    assert q7_max > fr3.Q_MAX[6] - 0.03  # it was pushed all the way to the limit


def test_nan_and_out_of_box_actions_never_reach_a_torque(arm):
    driver, controller = arm
    rng = np.random.default_rng(7)
    monitor = LimitMonitor(controller.config.qp.dtau_max_per_tick)
    box = controller.config.workspace
    refused = 0
    for k in range(3000):
        if k % 100 == 0:
            kind = k // 100 % 3
            if kind == 0:
                action = np.full(7, np.nan)
            elif kind == 1:
                action = rng.normal(0, 50.0, 7)  # far outside [-1, 1]
                action[2] = np.inf
            else:
                action = rng.normal(0, 50.0, 7)
            ok = controller.apply_action(action)
            refused += not ok
            assert box.contains(controller.target[0])
            assert np.all(np.isfinite(controller.target[1]))
        state = driver.read()
        tau = controller.tick(state.time, state.q, state.dq)
        monitor.check(tau, state)
        driver.write(tau)
    assert refused == controller.counters.refused_targets == 20
    assert driver.refused_torques == 0


def test_watchdog_holds_the_measured_pose_when_targets_stop(arm):
    driver, controller = arm
    p0, R0 = (x.copy() for x in controller.target)
    controller.set_target(p0 + np.array([0.3, 0.0, 0.0]), R0)  # sent once, then silence
    for _ in range(1500):
        state = driver.read()
        driver.write(controller.tick(state.time, state.q, state.dq))
    assert controller.counters.watchdog_holds == 1
    p_hold = controller.target[0].copy()
    assert 0.05 < p_hold[0] - p0[0] < 0.25  # frozen where the arm was at 0.5 s, not at the goal
    for _ in range(500):
        state = driver.read()
        driver.write(controller.tick(state.time, state.q, state.dq))
    p, _ = driver.tcp_pose()
    assert np.linalg.norm(p - p_hold) < 0.003


def test_non_finite_state_only_brakes(arm):
    driver, controller = arm
    state = driver.read()
    controller.tau[:] = 3.0
    tau = controller.tick(state.time, np.full(7, np.nan), state.dq)
    np.testing.assert_allclose(tau, 2.5)
    assert controller.counters.bad_states == 1


def test_zero_torque_floats_because_the_simulator_compensates_gravity():
    driver = MujocoDriver()
    q0 = driver.read().q.copy()
    for _ in range(500):
        driver.write(np.zeros(7))
    np.testing.assert_allclose(driver.read().q, q0, atol=1e-6)
    # tau_J reports gravity like the real robot: commanded torque + g(q).
    from mori.control.model import Fr3Model

    model = Fr3Model(finger_width=driver.read().gripper_width)
    model.update(driver.read().q, np.zeros(7))
    np.testing.assert_allclose(driver.read().tau_J, model.gravity, atol=1e-6)
