"""Compiled kernels of the 1 kHz tick (numba).

A numpy call on 7-element arrays costs about a microsecond of interpreter and dispatch overhead
on this class of machine; the impedance law and the QP's bounds need some sixty of them. Each
kernel here does the same work in one call. They are compiled once and cached on disk
(``cache=True``), allocate nothing, and write into arrays the caller owns.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_PI = math.pi
WORK_SIZE = 196
"""Length of the scratch array :func:`impedance` needs."""

# Flags returned by :func:`qp_prepare` and :func:`control_law`.
LAW_OK = 1
"""The impedance law's 6x6 systems were positive definite."""
SATURATED = 2
"""The impedance torque exceeded a joint's limit and was scaled down as a whole."""
BOX_OPTIMAL = 4
"""The box projection of the impedance torque is the QP's optimum: the torque is final."""
NON_FINITE_INPUT = 8
"""The impedance torque or M^-1 was not finite: the torque is the previous one, boxed."""


@numba.njit(cache=True)
def log3(R: np.ndarray, out: np.ndarray) -> None:
    """Rotation vector of R (the inverse of Rodrigues' formula), robust near 0 and pi."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = 0.5 * (tr - 1.0)
    vx = R[2, 1] - R[1, 2]
    vy = R[0, 2] - R[2, 0]
    vz = R[1, 0] - R[0, 1]
    # atan2(sin, cos) is accurate at every angle, where acos(cos) loses half the digits near pi.
    theta = math.atan2(0.5 * math.sqrt(vx * vx + vy * vy + vz * vz), c)
    if theta < 1e-5:
        k = 0.5 + theta * theta / 12.0
        out[0], out[1], out[2] = k * vx, k * vy, k * vz
        return
    if theta < _PI - 1e-3:
        k = theta / (2.0 * math.sin(theta))
        out[0], out[1], out[2] = k * vx, k * vy, k * vz
        return
    # Near pi: the symmetric part is c I + (1 - c) a a^T; take the axis from its largest
    # diagonal entry, the sign from the antisymmetric part.
    i = 0
    if R[1, 1] > R[i, i]:
        i = 1
    if R[2, 2] > R[i, i]:
        i = 2
    a = np.empty(3)
    d = math.sqrt(max(0.0, (R[i, i] - c) / (1.0 - c)))
    for j in range(3):
        a[j] = (0.5 * (R[i, j] + R[j, i])) / ((1.0 - c) * d) if j != i else d
    if a[0] * vx + a[1] * vy + a[2] * vz < 0.0:
        a = -a
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    for j in range(3):
        out[j] = theta * a[j] / n


@numba.njit(cache=True)
def _exp3_entries(x: float, y: float, z: float):
    """The 9 entries (row-major) of the rotation matrix of rotation vector (x, y, z):
    Rodrigues' formula, its coefficients by their series near 0."""
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0  # sin(t) / t
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0  # (1 - cos t) / t^2
        c = 1.0 - 0.5 * t2 + t2 * t2 / 24.0  # cos t
    else:
        t = math.sqrt(t2)
        a = math.sin(t) / t
        c = math.cos(t)
        b = (1.0 - c) / t2
    return (
        c + b * x * x, b * x * y - a * z, b * x * z + a * y,
        b * x * y + a * z, c + b * y * y, b * y * z - a * x,
        b * x * z - a * y, b * y * z + a * x, c + b * z * z,
    )  # fmt: skip


@numba.njit(cache=True)
def cartesian_reference(
    sample: np.ndarray, R_anchor: np.ndarray, p: np.ndarray, R: np.ndarray, v: np.ndarray
) -> None:
    """The reference pose and twist from ruckig's sample [p, r, dp, dr] about an anchor:
    p, R = R_anchor exp(r), v = [dp; R_anchor dr] (world frame)."""
    e = _exp3_entries(sample[3], sample[4], sample[5])
    for i in range(3):
        a0, a1, a2 = R_anchor[i, 0], R_anchor[i, 1], R_anchor[i, 2]
        p[i] = sample[i]
        v[i] = sample[6 + i]
        v[3 + i] = a0 * sample[9] + a1 * sample[10] + a2 * sample[11]
        for j in range(3):
            R[i, j] = a0 * e[j] + a1 * e[3 + j] + a2 * e[6 + j]


@numba.njit(cache=True)
def arm_terms(
    J_world: np.ndarray,
    p: np.ndarray,
    Minv_in: np.ndarray,
    nle: np.ndarray,
    g: np.ndarray,
    J: np.ndarray,
    Minv: np.ndarray,
    coriolis: np.ndarray,
) -> None:
    """The controller's terms from Pinocchio's: the (6, 7) Jacobian of the point p in the
    world-aligned frame (linear rows v_p = v_O + w x p of the world-frame Jacobian), M^-1 and
    C(q, dq) dq = nle - g."""
    for j in range(J_world.shape[1]):
        wx, wy, wz = J_world[3, j], J_world[4, j], J_world[5, j]
        J[0, j] = J_world[0, j] + (wy * p[2] - wz * p[1])
        J[1, j] = J_world[1, j] + (wz * p[0] - wx * p[2])
        J[2, j] = J_world[2, j] + (wx * p[1] - wy * p[0])
        J[3, j], J[4, j], J[5, j] = wx, wy, wz
        coriolis[j] = nle[j] - g[j]
    for i in range(Minv.shape[0]):
        for j in range(Minv.shape[1]):
            Minv[i, j] = Minv_in[i, j]


@numba.njit(cache=True)
def _cholesky6(A: np.ndarray, L: np.ndarray) -> bool:
    """L L^T = A for a 6x6 symmetric positive definite A; False if it is not."""
    for i in range(6):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    return True


@numba.njit(cache=True)
def _cholesky_solve6(L: np.ndarray, b: np.ndarray, x: np.ndarray) -> None:
    """x = (L L^T)^-1 b."""
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(5, -1, -1):
        s = x[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@numba.njit(cache=True)
def _gram6(A: np.ndarray, B: np.ndarray, lam: float, out: np.ndarray) -> None:
    """out = A B^T + lam I for (6, 7) A and B whose product is symmetric (J J^T, J M^-1 J^T):
    the lower triangle is computed and mirrored."""
    for i in range(6):
        for j in range(i + 1):
            s = 0.0
            for k in range(7):
                s += A[i, k] * B[j, k]
            out[i, j] = s
            out[j, i] = s
        out[i, i] += lam


@numba.njit(cache=True)
def impedance(
    p: np.ndarray,
    R: np.ndarray,
    J: np.ndarray,
    Minv: np.ndarray,
    coriolis: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    p_ref: np.ndarray,
    R_ref: np.ndarray,
    v_ref: np.ndarray,
    K: np.ndarray,
    D: np.ndarray,
    two_zeta_sqrtK: np.ndarray,
    inertia_aware: bool,
    clip: np.ndarray,
    k_n: float,
    d_n: float,
    q_n: np.ndarray,
    lam: float,
    work: np.ndarray,
    tau: np.ndarray,
    error: np.ndarray,
) -> bool:
    """The impedance torque into ``tau`` (see :mod:`mori.control.impedance` for the law).

    ``D`` is updated in place when ``inertia_aware``. ``work`` is (WORK_SIZE,) scratch. Returns
    False if a 6x6 system was not positive definite (that part of the law is then skipped).
    """
    ok = True
    # Error: position, then log(R R_ref^T); clipped per axis.
    RRt = work[0:9].reshape(3, 3)
    for i in range(3):
        error[i] = p[i] - p_ref[i]
        for j in range(3):
            RRt[i, j] = R[i, 0] * R_ref[j, 0] + R[i, 1] * R_ref[j, 1] + R[i, 2] * R_ref[j, 2]
    log3(RRt, error[3:6])
    for i in range(6):
        error[i] = min(clip[i], max(-clip[i], error[i]))
    if inertia_aware:
        # Lambda^-1 = J M^-1 J^T (+ lam I); D_ii = 2 zeta sqrt(K_i Lambda_ii).
        JMinv = work[9:51].reshape(6, 7)
        for i in range(6):
            for j in range(7):
                s = 0.0
                for k in range(7):
                    s += J[i, k] * Minv[k, j]
                JMinv[i, j] = s
        Li = work[51:87].reshape(6, 6)
        _gram6(JMinv, J, lam, Li)
        L = work[87:123].reshape(6, 6)
        if _cholesky6(Li, L):
            e_i = work[123:129]
            col = work[129:135]
            for i in range(6):
                e_i[:] = 0.0
                e_i[i] = 1.0
                _cholesky_solve6(L, e_i, col)
                D[i] = two_zeta_sqrtK[i] * math.sqrt(max(0.0, col[i]))
        else:
            ok = False
    # Wrench: -(K e + D (J dq - v_ref)).
    w = work[135:141]
    for i in range(6):
        v = -v_ref[i]
        for k in range(7):
            v += J[i, k] * dq[k]
        w[i] = -(K[i] * error[i] + D[i] * v)
    for k in range(7):
        s = coriolis[k]
        for i in range(6):
            s += J[i, k] * w[i]
        tau[k] = s
    if k_n > 0.0:
        tau_n = work[141:148]
        for k in range(7):
            tau_n[k] = k_n * (q_n[k] - q[k]) - d_n * dq[k]
        # N tau_n = tau_n - J^T (J J^T + lam I)^-1 J tau_n
        JJt = work[148:184].reshape(6, 6)
        _gram6(J, J, lam, JJt)
        Jt = work[184:190]
        for i in range(6):
            s = 0.0
            for k in range(7):
                s += J[i, k] * tau_n[k]
            Jt[i] = s
        x = work[190:196]
        L = work[87:123].reshape(6, 6)
        if _cholesky6(JJt, L):
            _cholesky_solve6(L, Jt, x)
            for k in range(7):
                s = tau_n[k]
                for i in range(6):
                    s -= J[i, k] * x[i]
                tau[k] += s
        else:
            ok = False
    return ok


@numba.njit(cache=True)
def qp_data(
    q: np.ndarray,
    dq: np.ndarray,
    Minv: np.ndarray,
    coriolis: np.ndarray,
    tau_imp: np.ndarray,
    tau_lo: np.ndarray,
    tau_hi: np.ndarray,
    a_hi: np.ndarray,
    a_lo: np.ndarray,
    c: np.ndarray,
    k: np.ndarray,
    v_max: np.ndarray,
    stop_hi: np.ndarray,
    stop_lo: np.ndarray,
    two_brake: float,
    inv_h: float,
    torque_weight: float,
    qvec: np.ndarray,
    lvec: np.ndarray,
    uvec: np.ndarray,
    Ax: np.ndarray,
) -> None:
    """Fill the QP's q, l, u and the M^-1 entries of A (CSC order) for one tick.

    Velocity bounds per joint: min(v_max, max(0, -c + sqrt(k (a - q)))) on each side (the FR3's
    shrinking limit), intersected with sqrt(2 brake (stop - q)) (the braking curve).
    """
    n = 7
    for j in range(n):
        hi = min(v_max[j], max(0.0, -c[j] + math.sqrt(k[j] * max(0.0, a_hi[j] - q[j]))))
        lo = min(v_max[j], max(0.0, -c[j] + math.sqrt(k[j] * max(0.0, q[j] - a_lo[j]))))
        hi = min(hi, math.sqrt(two_brake * max(0.0, stop_hi[j] - q[j])))
        lo = min(lo, math.sqrt(two_brake * max(0.0, q[j] - stop_lo[j])))
        mc = 0.0
        for i in range(n):
            mc += Minv[j, i] * coriolis[i]
        uvec[j] = (hi - dq[j]) * inv_h + mc
        lvec[j] = (-lo - dq[j]) * inv_h + mc
        lvec[n + j] = tau_lo[j]
        uvec[n + j] = tau_hi[j]
        qvec[j] = -torque_weight * tau_imp[j]
        # Column j of A: M^-1[:, j] then the box row's 1.
        for i in range(n):
            Ax[j * (n + 1) + i] = Minv[i, j]


@numba.njit(cache=True)
def qp_prepare(
    tau_imp: np.ndarray,
    tau_prev: np.ndarray,
    Minv: np.ndarray,
    coriolis: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    limits: np.ndarray,
    scalars: np.ndarray,
    tau_lo: np.ndarray,
    tau_hi: np.ndarray,
    qvec: np.ndarray,
    lvec: np.ndarray,
    uvec: np.ndarray,
    Ax: np.ndarray,
    tau: np.ndarray,
) -> int:
    """One tick's torque QP up to the solver: the torque box, then (for finite inputs) the
    problem's data and the box projection, flagged BOX_OPTIMAL where it is the optimum.

    ``limits`` rows: tau_max, the shrinking-limit a_hi, a_lo, c, k, v_max, stop_hi, stop_lo;
    ``scalars``: dtau per tick, 2 brake, 1 / horizon, torque weight, always_solve (0 or 1).
    Non-finite input: ``tau`` is the previous torque (NaN as 0) within the box.
    """
    torque_box(tau_prev, limits[0], scalars[0], tau_lo, tau_hi)
    if not (all_finite(tau_imp) and all_finite(Minv)):
        for j in range(tau.shape[0]):
            v = tau_prev[j]
            tau[j] = min(tau_hi[j], max(tau_lo[j], 0.0 if math.isnan(v) else v))
        return NON_FINITE_INPUT
    qp_data(
        q, dq, Minv, coriolis, tau_imp, tau_lo, tau_hi, limits[1], limits[2], limits[3],
        limits[4], limits[5], limits[6], limits[7], scalars[1], scalars[2], scalars[3],
        qvec, lvec, uvec, Ax,
    )  # fmt: skip
    # The box projection is written either way: the bounded-solver fallbacks start from it.
    optimal = box_optimum_if_feasible(tau_imp, tau_lo, tau_hi, Minv, lvec, uvec, tau)
    return BOX_OPTIMAL if optimal and scalars[4] == 0.0 else 0


@numba.njit(cache=True)
def control_law(
    p: np.ndarray,
    R: np.ndarray,
    J: np.ndarray,
    Minv: np.ndarray,
    coriolis: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    p_ref: np.ndarray,
    R_ref: np.ndarray,
    v_ref: np.ndarray,
    scale_into_tau_max: bool,
    tau_prev: np.ndarray,
    gains: np.ndarray,
    q_n: np.ndarray,
    law_scalars: np.ndarray,
    work: np.ndarray,
    tau_imp: np.ndarray,
    error: np.ndarray,
    limits: np.ndarray,
    qp_scalars: np.ndarray,
    tau_lo: np.ndarray,
    tau_hi: np.ndarray,
    qvec: np.ndarray,
    lvec: np.ndarray,
    uvec: np.ndarray,
    Ax: np.ndarray,
    tau: np.ndarray,
) -> int:
    """A controller tick from the model's terms to the QP's data in one call: the impedance
    law (:func:`impedance`), the common scaling into the torque limits, :func:`qp_prepare`.

    ``gains`` rows: K, 2 zeta sqrt(K), error clip, D (written); ``law_scalars``: k_n, d_n,
    the pseudo-inverse damping, inertia-aware damping (0 or 1). Returns the flags.
    """
    flags = 0
    if impedance(
        p, R, J, Minv, coriolis, q, dq, p_ref, R_ref, v_ref, gains[0], gains[3], gains[1],
        law_scalars[3] != 0.0, gains[2], law_scalars[0], law_scalars[1], q_n, law_scalars[2],
        work, tau_imp, error,
    ):  # fmt: skip
        flags |= LAW_OK
    if scale_into_tau_max and scale_into_limits(tau_imp, limits[0]) > 1.0:
        flags |= SATURATED
    return flags | qp_prepare(
        tau_imp, tau_prev, Minv, coriolis, q, dq, limits, qp_scalars, tau_lo, tau_hi, qvec,
        lvec, uvec, Ax, tau,
    )  # fmt: skip


@numba.njit(cache=True)
def torque_box(tau_prev: np.ndarray, tau_max: np.ndarray, d: float, lo: np.ndarray, hi: np.ndarray):
    for j in range(tau_prev.shape[0]):
        lo[j] = max(-tau_max[j], tau_prev[j] - d)
        hi[j] = min(tau_max[j], tau_prev[j] + d)


@numba.njit(cache=True)
def reflex_code(
    dq: np.ndarray, dq_max: np.ndarray, p: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> int:
    """0 if every |dq_j| <= dq_max_j and lo <= p <= hi; 1 for a joint too fast; 2 for p
    outside the box (numpy's any() costs several microseconds per call at this size)."""
    for j in range(dq.shape[0]):
        if abs(dq[j]) > dq_max[j]:
            return 1
    for i in range(p.shape[0]):
        if p[i] < lo[i] or p[i] > hi[i]:
            return 2
    return 0


@numba.njit(cache=True)
def scale_into_limits(x: np.ndarray, limit: np.ndarray) -> float:
    """Scale ``x`` in place by one factor so that |x_j| <= limit_j for every j; returns the
    largest |x_j| / limit_j before scaling (1 or less: nothing was done)."""
    r = 0.0
    for j in range(x.shape[0]):
        r = max(r, abs(x[j]) / limit[j])
    if r > 1.0:
        for j in range(x.shape[0]):
            x[j] /= r
    return r


@numba.njit(cache=True)
def clip_into(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, out: np.ndarray) -> None:
    for j in range(x.shape[0]):
        out[j] = min(hi[j], max(lo[j], x[j]))


@numba.njit(cache=True)
def all_finite(x: np.ndarray) -> bool:
    for v in x.flat:
        if not math.isfinite(v):
            return False
    return True


_warm = False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, not in the first 1 ms tick."""
    global _warm
    if _warm:
        return
    z3, z6, z7, z14 = np.zeros(3), np.zeros(6), np.zeros(7), np.zeros(14)
    eye3, J, M = np.eye(3), np.zeros((6, 7)), np.eye(7)
    log3(eye3, z3)
    cartesian_reference(np.zeros(12), eye3, np.zeros(3), np.zeros((3, 3)), np.zeros(6))
    arm_terms(J, z3, M, z7, z7, np.zeros((6, 7)), np.eye(7), np.zeros(7))
    impedance(
        z3, eye3, J, M, z7, z7, z7, z3, eye3, z6, z6, np.zeros(6), z6, True, z6, 1.0, 1.0,
        z7, 1e-4, np.zeros(WORK_SIZE), np.zeros(7), np.zeros(6),
    )  # fmt: skip
    qp_data(
        z7, z7, M, z7, z7, z7, z7, z7, z7, z7, z7, z7, z7, z7, 1.0, 1.0, 1.0,
        np.zeros(14), np.zeros(14), np.zeros(14), np.zeros(70),
    )  # fmt: skip
    torque_box(z7, z7, 0.5, np.zeros(7), np.zeros(7))
    clip_into(z7, z7, z7, np.zeros(7))
    scale_into_limits(np.zeros(7), np.ones(7))
    reflex_code(z7, np.ones(7), z3, z3, np.ones(3))
    all_finite(z14)
    box_optimum_if_feasible(z7, z7, z7, M, z14, z14, np.zeros(7))
    limits, qp_scalars = np.ones((8, 7)), np.zeros(5)
    qp_args = (np.zeros(7), np.zeros(7), np.zeros(14), np.zeros(14), np.zeros(14), np.zeros(70))
    qp_prepare(z7, z7, M, z7, z7, z7, limits, qp_scalars, *qp_args, np.zeros(7))
    control_law(
        z3, eye3, J, M, z7, z7, z7, z3, eye3, z6, True, z7, np.ones((4, 6)), z7, np.ones(4),
        np.zeros(WORK_SIZE), np.zeros(7), np.zeros(6), limits, qp_scalars, *qp_args,
        np.zeros(7),
    )  # fmt: skip
    _warm = True


@numba.njit(cache=True)
def box_optimum_if_feasible(
    tau_imp: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    Minv: np.ndarray,
    lvec: np.ndarray,
    uvec: np.ndarray,
    out: np.ndarray,
) -> bool:
    """Write clip(tau_imp, lo, hi) to ``out``; True if it satisfies every joint-limit row with
    zero slack, in which case it is the exact optimum of the whole QP (it minimises the
    objective over the box alone and is feasible for the rest at no slack cost)."""
    n = tau_imp.shape[0]
    for j in range(n):
        out[j] = min(hi[j], max(lo[j], tau_imp[j]))
    for j in range(n):
        y = 0.0
        for i in range(n):
            y += Minv[j, i] * out[i]
        if y < lvec[j] or y > uvec[j]:
            return False
    return True
