"""Delta-pose targets and the ruckig reference."""

import numpy as np
import pinocchio as pin
import pytest

from mori.control.trajectory import (
    ActionScale,
    CartesianLimits,
    CartesianSmoother,
    DeltaPoseTargets,
    WorkspaceBox,
)
from mori.errors import ConfigError

DT = 0.001


def _run(smoother, n):
    p, R, v = [], [], []
    for _ in range(n):
        assert smoother.step()
        p.append(smoother.p_ref.copy())
        R.append(smoother.R_ref.copy())
        v.append(smoother.v_ref.copy())
    return np.array(p), R, np.array(v)


def test_reference_respects_cartesian_limits_on_random_target_streams(rng):
    lim = CartesianLimits()
    sm = CartesianSmoother(DT, lim)
    p0, R0 = np.array([0.4, 0.0, 0.4]), np.diag([1.0, -1.0, -1.0])
    sm.reset(p0, R0)
    ps, Rs, vs = [], [], []
    for _ in range(30):  # a new target every 100 ms, as from a 10 Hz policy
        p_t = p0 + rng.uniform(-0.15, 0.15, 3)
        R_t = pin.exp3(rng.uniform(-0.6, 0.6, 3)) @ R0
        sm.set_target(p_t, R_t)
        p, R, v = _run(sm, 100)
        ps.append(p)
        Rs += R
        vs.append(v)
        # The rotation vector relative to the anchor stays small: the anchor follows.
        assert np.linalg.norm(sm.rotation_vector) < 1.2
    p, v = np.concatenate(ps), np.concatenate(vs)
    tol = 1.0 + 1e-6
    assert np.abs(v[:, :3]).max() <= lim.max_velocity * tol
    # Finite differences of the reference are consistent with the limits it reports.
    v_fd = np.diff(p, axis=0) / DT
    assert np.abs(v_fd).max() <= lim.max_velocity * tol + 1e-9
    a_fd = np.diff(v[:, :3], axis=0) / DT
    assert np.abs(a_fd).max() <= lim.max_acceleration * tol + 1e-6
    w_fd = np.array([pin.log3(Rs[k + 1] @ Rs[k].T) / DT for k in range(len(Rs) - 1)])
    # Per-axis limits on the rotation vector bound the angular speed by sqrt(3) w_max.
    assert np.linalg.norm(w_fd, axis=1).max() <= np.sqrt(3) * lim.max_angular_velocity * 1.02
    sm.close()


def test_reference_reaches_the_target_and_stops():
    sm = CartesianSmoother(DT)
    p0, R0 = np.array([0.4, 0.0, 0.4]), np.eye(3)
    sm.reset(p0, R0)
    R_t = pin.exp3(np.array([0.0, 0.4, 0.2])) @ R0
    sm.set_target(p0 + [0.1, -0.05, 0.02], R_t)
    _run(sm, 2000)
    np.testing.assert_allclose(sm.p_ref, p0 + [0.1, -0.05, 0.02], atol=1e-9)
    np.testing.assert_allclose(sm.R_ref, R_t, atol=1e-9)
    np.testing.assert_allclose(sm.v_ref, 0.0, atol=1e-9)
    sm.close()


def test_limits_beyond_the_fr3_are_refused():
    with pytest.raises(ConfigError):
        CartesianLimits(max_velocity=3.5)
    with pytest.raises(ConfigError):
        CartesianLimits(max_angular_jerk=0.0)


def test_delta_actions_are_scaled_clipped_and_boxed():
    box = WorkspaceBox(low=(0.3, -0.2, 0.1), high=(0.6, 0.2, 0.5))
    targets = DeltaPoseTargets(ActionScale(translation=0.02, rotation=0.1), box)
    R0 = np.diag([1.0, -1.0, -1.0])
    p0 = np.array([0.4, 0.0, 0.3])
    targets.reset(p0, R0)
    assert targets.apply(np.array([0.5, 0, 0, 0, 0, 0.5, 1.0]), p0, R0)
    np.testing.assert_allclose(targets.p, p0 + [0.01, 0, 0])
    np.testing.assert_allclose(pin.log3(targets.R @ R0.T), [0, 0, 0.05], atol=1e-12)
    # Out-of-range actions are clipped to [-1, 1] before scaling.
    targets.reset(p0, R0)
    targets.apply(np.array([7.0, 0, 0, 0, 0, 0]), p0, R0)
    np.testing.assert_allclose(targets.p, p0 + [0.02, 0, 0])
    # Many steps never leave the box, and never lead the measured pose by more than the limit.
    for _ in range(100):
        targets.apply(np.array([1.0, 1.0, 1.0, 0, 0, 0]), targets.p.copy(), R0)
    np.testing.assert_allclose(targets.p, box.high)
    targets.reset(p0, R0)
    for _ in range(100):
        targets.apply(np.array([-1.0, 0, 0, 0, 0, 0]), p0, R0)
    np.testing.assert_allclose(targets.p, p0 - [0.05, 0, 0])


def test_non_finite_actions_never_move_the_target():
    targets = DeltaPoseTargets()
    R0 = np.eye(3)
    p0 = np.array([0.4, 0.0, 0.3])
    targets.reset(p0, R0)
    for bad in (np.full(7, np.nan), np.array([0, 0, np.inf, 0, 0, 0, 0.0]), np.zeros(3)):
        assert not targets.apply(bad, p0, R0)
    np.testing.assert_array_equal(targets.p, p0)
    np.testing.assert_array_equal(targets.R, R0)
    assert targets.refused_non_finite == 3


def test_random_rotations_stay_within_the_boxed_cone_about_the_nominal_orientation(rng):
    box = WorkspaceBox(max_rotation=0.6)
    targets = DeltaPoseTargets(ActionScale(), box)
    R_nominal = np.asarray(box.nominal_rotation).reshape(3, 3)
    p0 = np.array([0.45, 0.0, 0.3])
    targets.reset(p0, R_nominal)
    worst = 0.0
    for _ in range(2000):
        # The measured pose follows the target, so the lead limit never binds here.
        targets.apply(rng.uniform(-1, 1, 6), p0, targets.R.copy())
        worst = max(worst, float(np.linalg.norm(pin.log3(R_nominal.T @ targets.R))))
    assert 0.59 < worst <= 0.6 + 1e-9
    with pytest.raises(ConfigError):
        WorkspaceBox(nominal_rotation=(1.0,) * 9)


def test_an_input_ruckig_raises_on_stops_the_reference_instead_of_crashing_the_tick():
    # ruckig raises RuckigError (rather than returning an error code) for inputs it cannot
    # handle; a training run met one with denormal velocities. An absurd current velocity
    # makes it raise deterministically.
    sm = CartesianSmoother(0.001)
    p = np.array([0.5, 0.0, 0.3])
    sm.reset(p, np.diag([1.0, -1.0, -1.0]))
    sm._inp.current_velocity = [1e10, 0, 0, 0, 0, 0]
    assert not sm.step()
    assert sm.errors == 1
    for _ in range(3):
        assert sm.step()  # the reference stopped where it was and goes on from there
    np.testing.assert_allclose(sm.p_ref, p, atol=1e-12)
    np.testing.assert_array_equal(sm.v_ref, 0.0)
    sm.close()
