"""One 1 kHz control tick: model update, watchdog, ruckig reference, impedance law, torque QP.

The 10 Hz side calls :meth:`CartesianController.apply_action` (a delta pose) or
:meth:`set_target` (an absolute pose); the 1 kHz side calls :meth:`tick` with each new robot
state and writes the torque it returns. Nothing non-finite gets through: a bad action or target
is refused and counted, a bad state yields a torque that only brakes, within every limit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mori.control import kernels
from mori.control.impedance import ImpedanceGains, ImpedanceLaw
from mori.control.model import ARM_DOF, Fr3Model
from mori.control.torque_qp import TorqueQp, TorqueQpConfig
from mori.control.trajectory import (
    ActionScale,
    CartesianLimits,
    CartesianSmoother,
    DeltaPoseTargets,
    WorkspaceBox,
)
from mori.errors import ConfigError


@dataclass(frozen=True)
class ControllerConfig:
    """Everything that shapes the 1 kHz controller."""

    dt: float = 0.001
    """Control period, s."""
    gains: ImpedanceGains = field(default_factory=ImpedanceGains)
    qp: TorqueQpConfig = field(default_factory=TorqueQpConfig)
    limits: CartesianLimits = field(default_factory=CartesianLimits)
    action_scale: ActionScale = field(default_factory=ActionScale)
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    hold_after_s: float = 0.5
    """Watchdog: with no new target for this long, the target is frozen at the measured pose."""
    scale_to_torque_limits: bool = True
    """Scale the impedance torque by one factor into the torque limits before the QP."""

    def __post_init__(self) -> None:
        if not (0 < self.dt <= 0.01):
            raise ConfigError(f"dt must be in (0, 0.01] s, got {self.dt!r}")
        if not (self.hold_after_s > 0):
            raise ConfigError("hold_after_s must be > 0")


@dataclass
class ControllerCounters:
    ticks: int = 0
    refused_targets: int = 0
    bad_states: int = 0
    watchdog_holds: int = 0
    saturated_ticks: int = 0
    """Ticks the impedance torque exceeded a joint's limit and was scaled down as a whole."""


class CartesianController:
    """Cartesian impedance control of the FR3 through a torque QP, one call per tick."""

    def __init__(self, config: ControllerConfig | None = None, model: Fr3Model | None = None):
        self.config = cfg = config or ControllerConfig()
        self.model = model or Fr3Model()
        self.law = ImpedanceLaw(cfg.gains)
        self.qp = TorqueQp(cfg.qp)
        self.smoother = CartesianSmoother(cfg.dt, cfg.limits)
        self.targets = DeltaPoseTargets(cfg.action_scale, cfg.workspace)
        self.counters = ControllerCounters()
        self.tau = np.zeros(ARM_DOF)
        self.tau_imp = self.law.tau
        """The impedance torque of the last tick (after the scaling into the limits), Nm."""
        self._brake = np.zeros(ARM_DOF)
        self._last_target_time = 0.0
        self._time = 0.0
        self._holding = False
        self.qp_time_s = 0.0
        """Wall time of the last OSQP solve, s (0 where the box projection was the optimum)."""
        self._warm_up()

    def _warm_up(self) -> None:
        """One tick's computations on the real arrays, so no kernel compiles in the loop."""
        from mori.description import fr3

        q, dq = fr3.Q_HOME.copy(), np.zeros(ARM_DOF)
        self.model.update(q, dq)
        sm = self.smoother
        sm.reset(self.model.p_tcp, self.model.R_tcp)
        tau_imp = self.law.compute(self.model, dq, q, sm.p_ref, sm.R_ref, sm.v_ref)
        self.qp.solve(tau_imp, np.zeros(ARM_DOF), self.model.Minv, self.model.coriolis, q, dq)
        self.qp.stats = type(self.qp.stats)()

    def close(self) -> None:
        self.smoother.close()

    def reset(self, q: np.ndarray, dq: np.ndarray | None = None, time_s: float = 0.0) -> None:
        """Start holding the pose at q; the previous torque is taken as zero."""
        dq = np.zeros(ARM_DOF) if dq is None else dq
        self.model.update(q, dq)
        self.targets.reset(self.model.p_tcp, self.model.R_tcp)
        self.smoother.reset(self.model.p_tcp, self.model.R_tcp)
        self.smoother.set_target(self.targets.p, self.targets.R)
        self.tau[:] = 0.0
        self.qp.reset()
        self._time = self._last_target_time = time_s
        self._holding = False

    @property
    def target(self) -> tuple[np.ndarray, np.ndarray]:
        """The commanded target pose (position, rotation)."""
        return self.targets.p, self.targets.R

    def apply_action(self, action: np.ndarray) -> bool:
        """Move the target by a delta-pose action (6 or more values, first 6 used)."""
        ok = self.targets.apply(action, self.model.p_tcp, self.model.R_tcp)
        if not ok:
            self.counters.refused_targets += 1
            return False
        self._accept_target()
        return True

    def set_target(self, p: np.ndarray, R: np.ndarray) -> bool:
        """Command an absolute target pose (clipped to the workspace box)."""
        p = np.asarray(p, dtype=float)
        R = np.asarray(R, dtype=float)
        if (
            p.shape != (3,)
            or R.shape != (3, 3)
            or not (np.all(np.isfinite(p)) and np.all(np.isfinite(R)))
        ):
            self.counters.refused_targets += 1
            return False
        if abs(np.linalg.det(R) - 1.0) > 1e-3 or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
            self.counters.refused_targets += 1
            return False
        self.targets.reset(p, R)
        self._accept_target()
        return True

    def _accept_target(self) -> None:
        self.smoother.set_target(self.targets.p, self.targets.R)
        self._last_target_time = self._time
        self._holding = False

    def tick(self, time_s: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """The torque (7,), Nm, gravity excluded, to command for the next period."""
        self.counters.ticks += 1
        self._time = time_s
        if not (kernels.all_finite(q) and kernels.all_finite(dq)):
            # No model can be evaluated: ramp the torque toward zero within the rate limit.
            self.counters.bad_states += 1
            lo, hi = self.qp.torque_box(self.tau)
            np.clip(self._brake, lo, hi, out=self.tau)
            return self.tau
        model = self.model
        model.update(q, dq)
        if not self._holding and time_s - self._last_target_time > self.config.hold_after_s:
            # Targets stopped: hold where the arm is instead of chasing a stale target.
            self.counters.watchdog_holds += 1
            self.targets.reset(model.p_tcp, model.R_tcp)
            self.smoother.set_target(self.targets.p, self.targets.R)
            self._holding = True
        sm = self.smoother
        sm.step()
        # The law, the scaling and the QP's data in one compiled call; OSQP only if needed.
        law = self.law
        flags = kernels.control_law(
            model.p_tcp,
            model.R_tcp,
            model.J,
            model.Minv,
            model.coriolis,
            q,
            dq,
            sm.p_ref,
            sm.R_ref,
            sm.v_ref,
            self.config.scale_to_torque_limits,
            self.tau,
            *law.kernel_args,
            *self.qp.kernel_args,
        )
        law.ok = bool(flags & kernels.LAW_OK)
        if flags & kernels.SATURATED:
            # Clipping each joint separately (in the QP) would turn the wrench: a saturated
            # wrist yields, the hand twists, jams, and springs loose. One common factor keeps
            # the wrench's direction and only softens it.
            self.counters.saturated_ticks += 1
        solver = not flags & kernels.BOX_OPTIMAL  # OSQP runs in finish(): time only that
        t0 = time.perf_counter() if solver else 0.0
        self.qp.finish(flags, law.tau)
        self.qp_time_s = time.perf_counter() - t0 if solver else 0.0
        self.tau[:] = self.qp.tau
        return self.tau
