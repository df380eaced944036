"""The controller's Pinocchio model: Jacobian by finite differences, dynamics vs the full model."""

import numpy as np
import pinocchio as pin

from helpers import random_arm_q
from mori.control.model import Fr3Model, load_full_model


def test_jacobian_matches_finite_differences(rng):
    model = Fr3Model()
    eps = 1e-6
    for _ in range(20):
        q = random_arm_q(rng)
        model.update(q, np.zeros(7))
        J = model.J.copy()
        p0, R0 = model.tcp_pose(q)
        J_fd = np.zeros((6, 7))
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = eps
            p1, R1 = model.tcp_pose(q + dq)
            J_fd[:3, i] = (p1 - p0) / eps
            # World-frame angular velocity: R1 = exp(w eps) R0.
            J_fd[3:, i] = pin.log3(R1 @ R0.T) / eps
        np.testing.assert_allclose(J, J_fd, atol=1e-5)


def test_arm_model_is_the_full_model_with_fingers_locked(rng):
    model = Fr3Model(finger_width=0.0)
    full = load_full_model()
    data = full.createData()
    for _ in range(20):
        q, dq = random_arm_q(rng), rng.normal(0, 0.5, 7)
        model.update(q, dq)
        qf, vf = np.r_[q, 0.0, 0.0], np.r_[dq, 0.0, 0.0]
        pin.computeAllTerms(full, data, qf, vf)
        np.testing.assert_allclose(model.M, data.M[:7, :7], atol=1e-12)
        np.testing.assert_allclose(model.gravity, data.g[:7], atol=1e-12)
        np.testing.assert_allclose(model.coriolis, (data.nle - data.g)[:7], atol=1e-12)
        np.testing.assert_allclose(model.Minv @ model.M, np.eye(7), atol=1e-9)


def test_coriolis_is_the_velocity_product_term(rng):
    # c(q, dq) = C(q, dq) dq is quadratic in dq: c(q, 2 dq) = 4 c(q, dq).
    model = Fr3Model()
    q, dq = random_arm_q(rng), rng.normal(0, 0.5, 7)
    model.update(q, dq)
    c1 = model.coriolis.copy()
    model.update(q, 2 * dq)
    np.testing.assert_allclose(model.coriolis, 4 * c1, atol=1e-10)
