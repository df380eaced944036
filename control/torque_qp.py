"""The torque QP solved every 1 ms tick with OSQP's native API.

    min_{tau, s}  ||tau - tau_imp||^2_W + w_s ||s||^2
    s.t.          ddq_lo <= M^-1 (tau - c) + s <= ddq_hi      (joint position + velocity limits)
                  tau_lo <= tau <= tau_hi                      (torque limits and torque rate)

ddq = M^-1 (tau - c) is the joint acceleration the torque produces (gravity is compensated by
the robot); its bounds bring each joint's velocity, with a time constant, inside a
position-dependent limit: the FR3's own shrinking velocity limit (fr3.md) and a braking curve
that stops the joint a margin short of its position limit. The slacks s make every instance
feasible: the torque box is never empty because the previous command always lies inside it.
The coupling through M^-1 is the point; a box alone would be a clip.

Matrices are allocated once, updated in place and warm-started. The iteration count and the
wall time are bounded; on any failure the torque falls back to the impedance torque clipped to
the box, and the reason is counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from mori.control import kernels
from mori.control.model import ARM_DOF
from mori.description import fr3
from mori.errors import ConfigError

N = ARM_DOF
_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_SOLVED_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_MAX_ITER = int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
_TIME_LIMIT = int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)


@dataclass(frozen=True)
class TorqueQpConfig:
    """Limits and solver settings of the torque QP."""

    tau_max: tuple[float, ...] = tuple(float(v) for v in fr3.TAU_MAX)
    """Torque limit per joint, Nm."""
    dtau_max_per_tick: float = 0.5
    """Largest change of the commanded torque per tick, Nm (the robot's reflex is 1 Nm/ms)."""
    velocity_horizon_s: float = 0.05
    """Time constant with which a joint may close the gap to its velocity bound, s. It must be
    long against the torque-rate limit: at 0.5 Nm/tick a saturated wrist torque (12 Nm) takes 24
    ticks to reach zero, so a bound that starts braking 5 ms short of the limit is too late
    (measured: a hand pressing 60 N on the drawer's bar slipped off, and joint 6 overshot its
    limit with a 5 ms horizon; with 50 ms it peaked at 0.90 of it, 0.89 with the 0.9 cap)."""
    brake_acceleration: float = 5.0
    """Deceleration of the braking curve that keeps joints off their position limits, rad/s^2."""
    position_margin: float = 0.01
    """Distance short of each position limit at which the braking curve reaches zero speed, rad."""
    velocity_scale: float = 0.9
    """Cap of the bound as a fraction of the FR3's maximum joint velocities (DQ_MAX; the shrinking
    limit and the braking curve apply unscaled below it): a margin under the robot's reflex at
    DQ_MAX itself, for what the torque-rate limit lets overshoot."""
    torque_weight: float = 1.0
    """W in the objective (same for every joint)."""
    slack_weight: float = 1e3
    """w_s: price of violating a joint-limit row, per (rad/s^2)^2."""
    max_iter: int = 200
    """OSQP iteration bound."""
    time_budget_s: float | None = 4e-4
    """OSQP wall-time bound per solve, s: what a 1 ms real-time tick can afford. None: no
    wall-time bound (``max_iter`` alone bounds the work), so that a solve, and with it a
    simulated episode, does not depend on how loaded the machine is."""
    eps: float = 1e-5
    """OSQP absolute and relative tolerance."""
    always_solve: bool = False
    """Call OSQP even when the box projection of tau_imp is already optimal. By default a
    tick first checks whether clip(tau_imp) satisfies every joint-limit row with zero slack;
    if so it is the exact optimum (the minimiser over the box, feasible for the rest at no
    cost) and OSQP is not needed. Away from joint limits that is most ticks."""

    def __post_init__(self) -> None:
        if len(self.tau_max) != N or not all(np.isfinite(t) and t > 0 for t in self.tau_max):
            raise ConfigError(f"tau_max must be {N} positive numbers, got {self.tau_max!r}")
        for name in (
            "dtau_max_per_tick",
            "velocity_horizon_s",
            "brake_acceleration",
            "velocity_scale",
            "torque_weight",
            "slack_weight",
            "eps",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
        budget = self.time_budget_s
        if budget is not None and not (np.isfinite(budget) and budget > 0):
            raise ConfigError(f"time_budget_s must be a positive number or None, got {budget!r}")
        if self.position_margin < 0 or self.max_iter < 1:
            raise ConfigError("position_margin must be >= 0 and max_iter >= 1")


def velocity_limits(q: np.ndarray, *, margin: float, brake: float, scale: float = 1.0):
    """Position-dependent joint velocity bounds (lo <= 0 <= hi), rad/s.

    The FR3's published shrinking limit, intersected with a braking curve that reaches zero
    speed ``margin`` short of each position limit.
    """
    up_room = np.maximum(0.0, fr3.DQ_LIMIT_A_UPPER - q)
    lo_room = np.maximum(0.0, q - fr3.DQ_LIMIT_A_LOWER)
    hi = np.minimum(
        scale * fr3.DQ_MAX, np.maximum(0.0, -fr3.DQ_LIMIT_C + np.sqrt(fr3.DQ_LIMIT_K * up_room))
    )
    lo = np.minimum(
        scale * fr3.DQ_MAX, np.maximum(0.0, -fr3.DQ_LIMIT_C + np.sqrt(fr3.DQ_LIMIT_K * lo_room))
    )
    hi = np.minimum(hi, np.sqrt(2.0 * brake * np.maximum(0.0, fr3.Q_MAX - margin - q)))
    lo = np.minimum(lo, np.sqrt(2.0 * brake * np.maximum(0.0, q - fr3.Q_MIN - margin)))
    return -lo, hi


@dataclass
class QpStats:
    """Counters of the QP since construction."""

    solves: int = 0
    """Ticks the QP was solved (by OSQP or by the box-optimality check)."""
    box_optimal: int = 0
    """Ticks where the box projection was provably optimal and OSQP was not called."""
    inexact: int = 0
    """Ticks OSQP hit its iteration or time bound and its (finite) iterate was used."""
    fallbacks: int = 0
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    last_status: str = "unsolved"
    last_iter: int = 0

    def count_fallback(self, reason: str) -> None:
        self.fallbacks += 1
        self.fallback_reasons[reason] = self.fallback_reasons.get(reason, 0) + 1


class TorqueQp:
    """One preallocated, warm-started OSQP problem, solved once per tick by :meth:`solve`."""

    def __init__(self, config: TorqueQpConfig | None = None) -> None:
        self.config = cfg = config or TorqueQpConfig()
        self.tau_max = np.asarray(cfg.tau_max, dtype=float)
        w = np.r_[np.full(N, cfg.torque_weight), np.full(N, cfg.slack_weight)]
        self.P = sp.csc_matrix(np.diag(w))
        dense_A = np.zeros((2 * N, 2 * N))
        dense_A[:N, :N] = 1.0  # pattern of M^-1 (dense)
        dense_A[:N, N:] = np.eye(N)
        dense_A[N:, :N] = np.eye(N)
        self.A = sp.csc_matrix(dense_A)
        # In CSC order, column j < N holds M^-1[:, j] then the box row's 1 (kernels.qp_data).
        self.Ax = self.A.data.copy()
        self.q = np.zeros(2 * N)
        self.l = np.zeros(2 * N)
        self.u = np.zeros(2 * N)
        self.l[:N], self.u[:N] = -1e3, 1e3
        self.l[N:], self.u[N:] = -self.tau_max, self.tau_max
        # q, l and u are rewritten every tick; a reset sets OSQP up from these first values,
        # not from the last tick's, so that an episode does not depend on the one before.
        self._initial_qlu = (self.q.copy(), self.l.copy(), self.u.copy())
        self._setup()
        self.stats = QpStats()
        self.tau = np.zeros(N)
        self.tau_lo = np.zeros(N)
        self.tau_hi = np.zeros(N)
        self.ddq_lo = np.zeros(N)
        self.ddq_hi = np.zeros(N)
        self.solution_slack = np.zeros(N)
        """Slacks of the joint-limit rows at the last solution, rad/s^2."""
        # The limits as one (8, 7) array and the scalars as one vector: the kernel's arguments.
        self.kernel_limits = np.stack(
            [
                self.tau_max,
                fr3.DQ_LIMIT_A_UPPER,
                fr3.DQ_LIMIT_A_LOWER,
                fr3.DQ_LIMIT_C,
                fr3.DQ_LIMIT_K,
                cfg.velocity_scale * fr3.DQ_MAX,
                fr3.Q_MAX - cfg.position_margin,
                fr3.Q_MIN + cfg.position_margin,
            ]
        ).astype(float)
        self.kernel_scalars = np.array(
            [
                cfg.dtau_max_per_tick,
                2.0 * cfg.brake_acceleration,
                1.0 / cfg.velocity_horizon_s,
                cfg.torque_weight,
                float(cfg.always_solve),
            ]
        )
        self.kernel_args = (
            self.kernel_limits,
            self.kernel_scalars,
            self.tau_lo,
            self.tau_hi,
            self.q,
            self.l,
            self.u,
            self.Ax,
            self.tau,
        )
        """What :func:`kernels.qp_prepare` and :func:`kernels.control_law` take of the QP, in
        their order."""
        kernels.warm_up()

    def _setup(self) -> None:
        cfg = self.config
        # OSQP's own default time limit (1e10 s) is no limit: leave it when there is no budget
        budget = {} if cfg.time_budget_s is None else {"time_limit": cfg.time_budget_s}
        q0, lower0, upper0 = self._initial_qlu
        self.solver = osqp.OSQP()
        self.solver.setup(
            self.P,
            q0,
            self.A,
            lower0,
            upper0,
            verbose=False,
            warm_starting=True,
            polishing=False,
            max_iter=cfg.max_iter,
            eps_abs=cfg.eps,
            eps_rel=cfg.eps,
            check_termination=5,
            **budget,
        )
        # OSQP's Python wrapper re-validates and copies on every update and builds a namespace
        # on every solve (~30 us); the extension object it wraps takes the arrays as they are.
        self._native = self.solver._solver

    def reset(self) -> None:
        """A fresh solver (no warm start, no adapted rho): episodes do not depend on the last."""
        self._setup()

    def torque_box(self, tau_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The torque and torque-rate box around the previous command, written in place."""
        kernels.torque_box(
            tau_prev, self.tau_max, self.config.dtau_max_per_tick, self.tau_lo, self.tau_hi
        )
        return self.tau_lo, self.tau_hi

    def solve(
        self,
        tau_imp: np.ndarray,
        tau_prev: np.ndarray,
        Minv: np.ndarray,
        coriolis: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
    ) -> np.ndarray:
        """The commanded torque (7,), Nm, nearest to ``tau_imp`` within every limit.

        ``Minv`` is the inverse mass matrix and ``coriolis`` C(q, dq) dq at (q, dq).
        ``tau_prev`` must lie inside the torque limits (the previous output always does).
        The returned array is owned by the QP and overwritten on the next call.
        """
        flags = kernels.qp_prepare(tau_imp, tau_prev, Minv, coriolis, q, dq, *self.kernel_args)
        return self.finish(flags, tau_imp)

    def finish(self, flags: int, tau_imp: np.ndarray) -> np.ndarray:
        """The torque from a problem :func:`kernels.qp_prepare` (or :func:`kernels.control_law`)
        has set up and flagged: the box projection where it is the optimum, else OSQP's."""
        stats = self.stats
        stats.solves += 1
        if flags & kernels.NON_FINITE_INPUT:
            stats.count_fallback("non_finite_input")
            return self.tau  # the previous torque within the box, written by the kernel
        lo, hi = self.tau_lo, self.tau_hi
        if flags & kernels.BOX_OPTIMAL:
            stats.box_optimal += 1
            self.solution_slack[:] = 0.0
            return self.tau
        native = self._native
        native.update_data_vec(q=self.q, l=self.l, u=self.u)
        native.update_data_mat(P_x=None, P_i=None, A_x=self.Ax, A_i=None)
        native.solve()
        info = native.info
        status = info.status_val
        stats.last_iter = info.iter
        solution = native.solution.x
        if status != _SOLVED and status != _SOLVED_INACCURATE:
            stats.last_status = info.status
            if (status == _MAX_ITER or status == _TIME_LIMIT) and kernels.all_finite(solution):
                # A bounded ADMM run stops near the optimum: its iterate keeps most of the
                # joint-limit rows, which clip(tau_imp) would ignore (measured: a hand pressed
                # into a table then flung the arm past its velocity limits).
                stats.inexact += 1
                self.solution_slack = solution[N:]
                kernels.clip_into(solution[:N], lo, hi, self.tau)
                return self.tau
            stats.count_fallback(str(info.status).replace(" ", "_"))
            kernels.clip_into(tau_imp, lo, hi, self.tau)
            return self.tau
        self.solution_slack = solution[N:]
        if not kernels.all_finite(solution):
            stats.count_fallback("non_finite_solution")
            kernels.clip_into(tau_imp, lo, hi, self.tau)
            return self.tau
        # The box is a hard limit: OSQP's tolerance must not leak through it.
        kernels.clip_into(solution[:N], lo, hi, self.tau)
        return self.tau

    def problem(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last problem as dense (P, q, A, l, u), for cross-checking with another solver."""
        A = self.A.copy()
        A.data[:] = self.Ax
        return self.P.toarray(), self.q.copy(), A.toarray(), self.l.copy(), self.u.copy()
