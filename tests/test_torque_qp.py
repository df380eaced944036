"""The torque QP: hard limits over many random states, and the same optimum as another solver."""

import dataclasses

import numpy as np
import pytest
import qpsolvers

from helpers import random_arm_q
from mori.control.impedance import ImpedanceLaw
from mori.control.model import Fr3Model
from mori.control.torque_qp import TorqueQp, TorqueQpConfig, velocity_limits
from mori.description import fr3
from mori.errors import ConfigError


def _random_instance(rng, model):
    q = rng.uniform(fr3.Q_MIN - 0.02, fr3.Q_MAX + 0.02)
    dq = rng.uniform(-1.2, 1.2, 7) * fr3.DQ_MAX
    model.update(q, dq)
    tau_imp = rng.normal(0.0, 1.0, 7) * fr3.TAU_MAX
    tau_prev = rng.uniform(-1.0, 1.0, 7) * fr3.TAU_MAX
    return q, dq, tau_imp, tau_prev


def test_torque_and_rate_limits_hold_over_10000_random_states(rng):
    model, qp = Fr3Model(), TorqueQp()
    d = qp.config.dtau_max_per_tick
    for _ in range(10_000):
        q, dq, tau_imp, tau_prev = _random_instance(rng, model)
        tau = qp.solve(tau_imp, tau_prev, model.Minv, model.coriolis, q, dq)
        assert np.all(np.isfinite(tau))
        assert np.all(np.abs(tau) <= fr3.TAU_MAX)
        assert np.all(np.abs(tau - tau_prev) <= d + 1e-12)
    assert qp.stats.solves == 10_000


def test_joint_limit_rows_are_the_velocity_limits_through_m_inverse(rng):
    # Rows 0..6: (v_lo - dq)/h + M^-1 c <= M^-1 tau + s <= (v_hi - dq)/h + M^-1 c.
    model, qp = Fr3Model(), TorqueQp()
    h = qp.config.velocity_horizon_s
    for _ in range(200):
        q = rng.uniform(fr3.Q_MIN - 0.05, fr3.Q_MAX + 0.05)
        dq = rng.uniform(-1, 1, 7) * fr3.DQ_MAX
        model.update(np.clip(q, fr3.Q_MIN, fr3.Q_MAX), dq)
        qp.solve(np.zeros(7), np.zeros(7), model.Minv, model.coriolis, q, dq)
        lo, hi = velocity_limits(q, margin=0.01, brake=5.0, scale=qp.config.velocity_scale)
        assert np.all(lo <= 0) and np.all(hi >= 0)
        mc = model.Minv @ model.coriolis
        np.testing.assert_allclose(qp.u[:7], (hi - dq) / h + mc, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(qp.l[:7], (lo - dq) / h + mc, rtol=1e-12, atol=1e-9)
        _, _, A, _, _ = qp.problem()
        np.testing.assert_allclose(A[:7, :7], model.Minv, rtol=1e-12)


def test_velocity_limit_vanishes_before_each_position_limit():
    lo, hi = velocity_limits(fr3.Q_MAX - 0.01, margin=0.01, brake=5.0)
    np.testing.assert_allclose(hi, 0.0, atol=1e-6)
    lo, hi = velocity_limits(fr3.Q_MIN + 0.01, margin=0.01, brake=5.0)
    np.testing.assert_allclose(lo, 0.0, atol=1e-6)
    lo, hi = velocity_limits(0.5 * (fr3.Q_MIN + fr3.Q_MAX), margin=0.01, brake=5.0)
    np.testing.assert_allclose(hi, fr3.DQ_MAX)


@pytest.mark.parametrize("solver", ["clarabel", "daqp"])
def test_solution_matches_another_solver(rng, solver):
    if solver not in qpsolvers.available_solvers:
        pytest.skip(f"{solver} not installed")
    model = Fr3Model()
    qp = TorqueQp(TorqueQpConfig(eps=1e-7, max_iter=4000, time_budget_s=0.05))
    law = ImpedanceLaw()
    checked = 0
    for _ in range(100):
        q = random_arm_q(rng, 0.02)
        dq = rng.uniform(-0.5, 0.5, 7) * fr3.DQ_MAX
        model.update(q, dq)
        p_ref = model.p_tcp + rng.normal(0, 0.05, 3)
        tau_imp = law.compute(model, dq, q, p_ref, model.R_tcp.copy(), np.zeros(6)).copy()
        tau_prev = np.clip(tau_imp + rng.normal(0, 1.0, 7), -fr3.TAU_MAX, fr3.TAU_MAX)
        tau = qp.solve(tau_imp, tau_prev, model.Minv, model.coriolis, q, dq).copy()
        if qp.stats.fallbacks:
            continue
        P, c, A, lo, hi = qp.problem()
        x = qpsolvers.solve_qp(P, c, G=np.vstack([A, -A]), h=np.r_[hi, -lo], solver=solver)
        assert x is not None
        ours = np.r_[tau, qp.solution_slack]
        # Same optimum: torques within 5 mNm, objective values within 1e-5 relative, and ours
        # feasible to OSQP's tolerance.
        np.testing.assert_allclose(tau, np.clip(x[:7], qp.tau_lo, qp.tau_hi), atol=5e-3)
        cost_ours, cost_ref = (0.5 * z @ P @ z + c @ z for z in (ours, x))
        assert abs(cost_ours - cost_ref) <= 1e-5 * max(1.0, abs(cost_ref))
        Az = A @ ours
        assert np.all(Az >= lo - 1e-3) and np.all(Az <= hi + 1e-3)
        checked += 1
    assert checked >= 95


def _joint1_at_its_limit_pushed_on(model):
    """Joint 1 2 cm short of its upper limit, moving up at 1 rad/s, pushed up by 20 Nm."""
    q = fr3.Q_HOME.copy()
    q[0] = fr3.Q_MAX[0] - 0.02
    dq = np.zeros(7)
    dq[0] = 1.0
    model.update(q, dq)
    tau_imp = np.zeros(7)
    tau_imp[0] = 20.0
    return q, dq, tau_imp


def test_coupled_rows_make_it_more_than_a_clip():
    # At a joint's upper limit, moving up at speed: the QP must brake the joint even though
    # the impedance torque pushes it further; a clip would pass the push through.
    model, qp = Fr3Model(), TorqueQp()
    q, dq, tau_imp = _joint1_at_its_limit_pushed_on(model)
    tau_prev = np.zeros(7)
    tau_prev[0] = 5.0
    tau = qp.solve(tau_imp, tau_prev, model.Minv, model.coriolis, q, dq)
    assert tau[0] == pytest.approx(tau_prev[0] - qp.config.dtau_max_per_tick)


def test_non_finite_input_falls_back_and_is_counted():
    model, qp = Fr3Model(), TorqueQp()
    q, dq = fr3.Q_HOME.copy(), np.zeros(7)
    model.update(q, dq)
    tau_prev = np.full(7, 2.0)
    tau = qp.solve(np.full(7, np.nan), tau_prev, model.Minv, model.coriolis, q, dq)
    assert np.all(np.isfinite(tau))
    assert np.all(np.abs(tau - tau_prev) <= qp.config.dtau_max_per_tick)
    assert qp.stats.fallback_reasons == {"non_finite_input": 1}


def test_box_optimality_shortcut_gives_the_osqp_solution(rng):
    model = Fr3Model()
    # Velocity rows of a 5 ms horizon at the full limit leave these random states' acceleration
    # bounds wide enough that clip(tau_imp) often meets them; the shortcut does not depend on it.
    # No wall-time bound: a solve stopped early by a loaded machine warm-starts the next one
    # elsewhere, and the sequence of OSQP iterates (within eps of each other) then depends on
    # the machine's load (a CI run beside two training runs saw 5e-3 Nm).
    wide = TorqueQpConfig(velocity_horizon_s=0.005, velocity_scale=1.0, time_budget_s=None)
    fast = TorqueQp(wide)
    full = TorqueQp(dataclasses.replace(wide, always_solve=True))
    compared = 0
    for _ in range(2000):
        q, dq, tau_imp, tau_prev = _random_instance(rng, model)
        tau_imp *= 0.05  # mostly inside the box: both branches get exercised
        shortcuts, falls = fast.stats.box_optimal, full.stats.fallbacks
        inexact = full.stats.inexact
        a = fast.solve(tau_imp, tau_prev, model.Minv, model.coriolis, q, dq).copy()
        b = full.solve(tau_imp, tau_prev, model.Minv, model.coriolis, q, dq)
        # Where the shortcut claimed optimality, OSQP (when it converged within max_iter)
        # finds the same torque.
        converged = full.stats.fallbacks == falls and full.stats.inexact == inexact
        if fast.stats.box_optimal > shortcuts and converged:
            # OSQP stops on residuals relative to the problem's size (eps_rel), so its iterate
            # is that far from the exact box solution: a CI run saw 2.5e-3 Nm at 60 Nm.
            np.testing.assert_allclose(a, b, atol=2e-3, rtol=1e-4)
            compared += 1
    assert compared > 150
    assert 0 < fast.stats.box_optimal < fast.stats.solves
    assert full.stats.box_optimal == 0


def test_a_bounded_solve_uses_the_iterate_not_the_clip(rng):
    # With the iteration bound at its smallest OSQP stops early; its iterate, not
    # clip(tau_imp), is used, and it is counted as inexact rather than as a fallback.
    model, qp = Fr3Model(), TorqueQp(TorqueQpConfig(max_iter=5, always_solve=True))
    q, dq, tau_imp = _joint1_at_its_limit_pushed_on(model)
    tau_prev = np.zeros(7)
    tau = qp.solve(tau_imp, tau_prev, model.Minv, model.coriolis, q, dq)
    assert qp.stats.inexact == 1 and qp.stats.fallbacks == 0
    assert np.all(np.abs(tau - tau_prev) <= qp.config.dtau_max_per_tick)
    assert tau[0] < qp.config.dtau_max_per_tick  # the clip would have pushed +0.5 Nm


def test_the_time_budget_is_positive_or_none():
    assert TorqueQpConfig().time_budget_s == 4e-4  # what a 1 ms real-time tick affords
    assert TorqueQp(TorqueQpConfig(time_budget_s=4e-4)).solver.settings.time_limit == 4e-4
    for bad in (0.0, -1e-4, float("nan")):
        with pytest.raises(ConfigError, match="time_budget_s"):
            TorqueQpConfig(time_budget_s=bad)
