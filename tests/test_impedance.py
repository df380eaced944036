"""The compiled impedance law against the equation of fr3.md written out in NumPy."""

import numpy as np
import pinocchio as pin

from helpers import random_arm_q
from mori.control import kernels
from mori.control.impedance import ImpedanceGains, ImpedanceLaw
from mori.control.model import Fr3Model


def reference_law(model, q, dq, p_ref, R_ref, v_ref, gains):
    K = np.asarray(gains.stiffness)
    J, Minv = model.J, model.Minv
    e = np.r_[model.p_tcp - p_ref, pin.log3(model.R_tcp @ R_ref.T)]
    e = np.clip(e, -np.asarray(gains.error_clip), gains.error_clip)
    Lam = np.linalg.inv(J @ Minv @ J.T + gains.pinv_damping * np.eye(6))
    D = 2 * gains.damping_ratio * np.sqrt(K * np.diag(Lam))
    tau = J.T @ (-K * e - D * (J @ dq - v_ref))
    N = np.eye(7) - J.T @ np.linalg.solve(J @ J.T + gains.pinv_damping * np.eye(6), J)
    k_n = gains.nullspace_stiffness
    tau += N @ (k_n * (np.asarray(gains.nullspace_posture) - q) - 2 * np.sqrt(k_n) * dq)
    return tau + model.coriolis


def test_law_matches_the_reference_equation(rng):
    model, gains = Fr3Model(), ImpedanceGains()
    law = ImpedanceLaw(gains)
    for _ in range(200):
        q, dq = random_arm_q(rng), rng.normal(0, 0.5, 7)
        model.update(q, dq)
        p_ref = model.p_tcp + rng.normal(0, 0.03, 3)  # some beyond the 2 cm clip
        R_ref = pin.exp3(rng.normal(0, 0.2, 3)) @ model.R_tcp
        v_ref = rng.normal(0, 0.1, 6)
        tau = law.compute(model, dq, q, p_ref, R_ref, v_ref)
        assert law.ok
        np.testing.assert_allclose(
            tau, reference_law(model, q, dq, p_ref, R_ref, v_ref, gains), rtol=1e-9, atol=1e-9
        )


def test_spring_pulls_toward_the_reference():
    # With no velocity, a reference 1 cm above pulls the TCP up: J^T f with f_z > 0.
    model = Fr3Model()
    q = random_arm_q(np.random.default_rng(1))
    model.update(q, np.zeros(7))
    law = ImpedanceLaw(ImpedanceGains(nullspace_stiffness=0.0))
    tau = law.compute(
        model, np.zeros(7), q, model.p_tcp + [0, 0, 0.01], model.R_tcp.copy(), np.zeros(6)
    )
    wrench = np.linalg.lstsq(model.J.T, tau - model.coriolis, rcond=None)[0]
    np.testing.assert_allclose(wrench, [0, 0, 30.0, 0, 0, 0], atol=1e-6)  # K_z * 1 cm


def test_log3_matches_pinocchio_including_near_pi(rng):
    out = np.zeros(3)
    angles = np.r_[
        rng.uniform(0, np.pi, 300), np.pi - np.logspace(-8, -2, 20), np.logspace(-9, -3, 20)
    ]
    for angle in angles:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = pin.exp3(angle * axis)
        kernels.log3(R, out)
        np.testing.assert_allclose(pin.exp3(out), R, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(out), angle, atol=1e-7)


def test_the_reference_is_the_anchor_turned_by_exp_r_from_zero_to_pi(rng):
    # ruckig's sample [p, r, dp, dr] about an anchor: R = R_anchor exp(r), v = [dp; R_anchor dr].
    p, R, v = np.zeros(3), np.zeros((3, 3)), np.zeros(6)
    angles = np.r_[0.0, np.logspace(-12, -3, 30), rng.uniform(0, np.pi, 300)]
    for angle in angles:
        axis = rng.normal(size=3)
        r = angle * axis / np.linalg.norm(axis)
        anchor = pin.exp3(rng.normal(size=3))
        sample = np.r_[rng.normal(size=3), r, rng.normal(size=6)]
        kernels.cartesian_reference(sample, anchor, p, R, v)
        np.testing.assert_allclose(R, anchor @ pin.exp3(r), rtol=0, atol=1e-15)
        np.testing.assert_array_equal(p, sample[:3])
        np.testing.assert_array_equal(v[:3], sample[6:9])
        np.testing.assert_allclose(v[3:], anchor @ sample[9:], rtol=0, atol=1e-14)
