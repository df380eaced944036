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

from mori.control import kernels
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
        # One (4, 6) array holds K, 2 zeta sqrt(K), the error clip and D, so that the tick's
        # kernel takes them as one argument; the names are views into it.
        self.kernel_gains = np.zeros((4, 6))
        self.K, self._two_zeta_sqrtK, self.clip, self.D = self.kernel_gains
        self.K[:] = np.asarray(g.stiffness, dtype=float)
        self._two_zeta_sqrtK[:] = 2.0 * g.damping_ratio * np.sqrt(self.K)
        self.D[:] = self._two_zeta_sqrtK
        self.clip[:] = np.asarray(g.error_clip, dtype=float)
        self.k_n = g.nullspace_stiffness
        self.d_n = 2.0 * np.sqrt(g.nullspace_stiffness)
        self.q_n = np.asarray(g.nullspace_posture, dtype=float)
        self.inertia_aware = bool(g.inertia_aware_damping)
        # Outputs and scratch: the law allocates nothing per call.
        self.error = np.zeros(6)
        self.tau = np.zeros(ARM_DOF)
        self.ok = True
        self._work = np.zeros(kernels.WORK_SIZE)
        self.kernel_args = (
            self.kernel_gains,
            self.q_n,
            np.array([self.k_n, self.d_n, g.pinv_damping, float(self.inertia_aware)]),
            self._work,
            self.tau,
            self.error,
        )
        """What :func:`kernels.control_law` takes of the law, in its order."""
        kernels.warm_up()

    def compute(
        self,
        model: Fr3Model,
        dq: np.ndarray,
        q: np.ndarray,
        p_ref: np.ndarray,
        R_ref: np.ndarray,
        v_ref: np.ndarray,
    ) -> np.ndarray:
        """Impedance torque (7,), Nm, tracking (p_ref, R_ref) with reference twist v_ref (6,).

        The clipped error lands in ``self.error``, the damping used in ``self.D``.
        """
        self.ok = kernels.impedance(
            model.p_tcp,
            model.R_tcp,
            model.J,
            model.Minv,
            model.coriolis,
            q,
            dq,
            p_ref,
            R_ref,
            v_ref,
            self.K,
            self.D,
            self._two_zeta_sqrtK,
            self.inertia_aware,
            self.clip,
            self.k_n,
            self.d_n,
            self.q_n,
            self.gains.pinv_damping,
            self._work,
            self.tau,
            self.error,
        )
        return self.tau
