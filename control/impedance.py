"""The Cartesian impedance law of the FR3 (fr3.md), with per-axis error clipping.

    tau = J^T (-K e - D (J dq - v_ref)) + N (k_n (q_n - q) - d_n dq) + C(q, dq) dq

with e = [p - p_ref; log(R R_ref^T)] (world frame), D = 2 zeta sqrt(K), d_n = 2 sqrt(k_n), and
the null-space projector N = I - J^T (J J^T + lambda I)^-1 J. Clipping e per axis
("reference limiting") caps the spring force a far target can produce, which is how RL
controllers bound contact forces. Gravity is not added: the robot (and our simulator) adds it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from mori.control.model import ARM_DOF, Fr3Model
from mori.description import fr3
from mori.errors import ConfigError


def _vec(values: tuple[float, ...] | list[float], n: int, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ConfigError(f"{name} must be {n} finite non-negative numbers, got {values!r}")
    return arr


@dataclass(frozen=True)
class ImpedanceGains:
    """Gains of the Cartesian impedance law.

    The defaults (3000 N/m, 150 Nm/rad, critically damped on the apparent inertia, error clipped
    at 2 cm / 0.2 rad so the spring never pushes harder than 60 N / 30 Nm) are the stiff,
    clipped regime RL controllers use on contact-rich tasks; they hold 1 mm against the FR3's
    joint friction.
    """

    stiffness: tuple[float, ...] = (3000.0, 3000.0, 3000.0, 150.0, 150.0, 150.0)
    """Cartesian stiffness K, [x, y, z] in N/m then [rx, ry, rz] in Nm/rad."""
    damping_ratio: float = 1.0
    """zeta in D = 2 zeta sqrt(K Lambda_ii), Lambda = (J M^-1 J^T)^-1 the TCP's apparent inertia
    (critical damping of each axis; with ``inertia_aware_damping`` off, D = 2 zeta sqrt(K))."""
    inertia_aware_damping: bool = True
    """Scale the damping with the diagonal of the Cartesian inertia at each tick."""
    error_clip: tuple[float, ...] = (0.02, 0.02, 0.02, 0.2, 0.2, 0.2)
    """Largest |e| per axis, m then rad (caps the spring force at K * clip)."""
    nullspace_stiffness: float = 10.0
    """k_n of the null-space posture task, Nm/rad."""
    nullspace_posture: tuple[float, ...] = tuple(float(v) for v in fr3.Q_HOME)
    """q_n, rad."""
    pinv_damping: float = 1e-4
    """lambda of the damped pseudo-inverse in the null-space projector."""

    def __post_init__(self) -> None:
        _vec(self.stiffness, 6, "stiffness")
        _vec(self.error_clip, 6, "error_clip")
        if not np.all(np.isfinite(self.nullspace_posture)) or len(self.nullspace_posture) != 7:
            raise ConfigError("nullspace_posture must be 7 finite numbers")
        for name in ("damping_ratio", "nullspace_stiffness", "pinv_damping"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be finite and >= 0, got {value!r}")


@dataclass
class ImpedanceLaw:
    """Evaluates the law into a preallocated torque; call after ``model.update(q, dq)``."""

    gains: ImpedanceGains = field(default_factory=ImpedanceGains)

    def __post_init__(self) -> None:
        g = self.gains
        self.K = np.asarray(g.stiffness, dtype=float)
        self.D = 2.0 * g.damping_ratio * np.sqrt(self.K)
        self.clip = np.asarray(g.error_clip, dtype=float)
        self.k_n = g.nullspace_stiffness
        self.d_n = 2.0 * np.sqrt(g.nullspace_stiffness)
        self.q_n = np.asarray(g.nullspace_posture, dtype=float)
        self.lam_I = g.pinv_damping * np.eye(6)
        # Work arrays: the law allocates nothing per call beyond what numpy's matmul does.
        self.error = np.zeros(6)
        self.wrench = np.zeros(6)
        self.v_tcp = np.zeros(6)
        self.tau = np.zeros(ARM_DOF)
        self._tau_n = np.zeros(ARM_DOF)
        self._JJt = np.zeros((6, 6))
        self.inertia_aware = g.inertia_aware_damping
        self._two_zeta_sqrtK = 2.0 * g.damping_ratio * np.sqrt(self.K)
        self._JMinv = np.zeros((6, ARM_DOF))
        self._Lambda_inv = np.zeros((6, 6))
        self._eye6 = np.eye(6)
        self._neg_clip = -self.clip
        self._negJT = np.zeros((ARM_DOF, 6))
        self._tmp6 = np.zeros(6)
        self._tmp7 = np.zeros(ARM_DOF)

    def compute(
        self,
        model: Fr3Model,
        dq: np.ndarray,
        q: np.ndarray,
        p_ref: np.ndarray,
        R_ref: np.ndarray,
        v_ref: np.ndarray,
    ) -> np.ndarray:
        """Impedance torque (7,), Nm, tracking (p_ref, R_ref) with reference twist v_ref (6,)."""
        e, w, v = self.error, self.wrench, self.v_tcp
        np.subtract(model.p_tcp, p_ref, out=e[:3])
        e[3:] = pin.log3(model.R_tcp @ R_ref.T)
        np.minimum(e, self.clip, out=e)
        np.maximum(e, self._neg_clip, out=e)
        J = model.J
        np.dot(J, dq, out=v)
        v -= v_ref
        # -wrench = K e + D (v - v_ref)
        np.multiply(self.K, e, out=w)
        if self.inertia_aware:
            self._update_damping(model)
        v *= self.D
        w += v
        np.dot(self._neg_JT(J), w, out=self.tau)
        if self.k_n > 0.0:
            tau_n = self._tau_n
            np.subtract(self.q_n, q, out=tau_n)
            tau_n *= self.k_n
            np.multiply(dq, self.d_n, out=self._tmp7)
            tau_n -= self._tmp7
            # N tau_n = tau_n - J^T (J J^T + lam I)^-1 J tau_n
            np.dot(J, J.T, out=self._JJt)
            self._JJt += self.lam_I
            np.dot(J, tau_n, out=self._tmp6)
            _, x, info = dposv(self._JJt, self._tmp6)
            if info == 0:
                np.dot(J.T, x, out=self._tmp7)
                tau_n -= self._tmp7
                self.tau += tau_n
        self.tau += model.coriolis
        return self.tau

    def _update_damping(self, model: Fr3Model) -> None:
        # Lambda^-1 = J M^-1 J^T; only the diagonal of Lambda is needed: solve for all of it.
        np.dot(model.J, model.Minv, out=self._JMinv)
        np.dot(self._JMinv, model.J.T, out=self._Lambda_inv)
        self._Lambda_inv += self.lam_I
        _, Lam, info = dposv(self._Lambda_inv, self._eye6)
        if info == 0:
            np.multiply(self._two_zeta_sqrtK, np.sqrt(np.diagonal(Lam)), out=self.D)

    def _neg_JT(self, J: np.ndarray) -> np.ndarray:
        np.negative(J.T, out=self._negJT)
        return self._negJT
