"""From the policy's 10 Hz delta-pose actions to a smooth 1 kHz Cartesian reference.

- :class:`DeltaPoseTargets` turns an action (6-D delta pose in [-1, 1], scaled) into a commanded
  target: added to the previous target, clipped to a workspace box and to a largest lead over
  the measured pose. Non-finite actions are refused and counted; they never move the target.
- :class:`CartesianSmoother` runs ruckig on 6 DOF (position + a rotation vector) within the
  configured Cartesian velocity, acceleration and jerk limits. The rotation vector is taken
  relative to an anchor orientation that is re-set to the current reference at every new target,
  so it stays small and the per-DOF limits mean what they say.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import ruckig

from mori.control import kernels
from mori.errors import ConfigError

FR3_CARTESIAN_LIMITS = {
    "translation": (3.0, 9.0, 4500.0),
    "rotation": (2.5, 17.0, 8500.0),
}
"""FR3 Cartesian (velocity, acceleration, jerk) limits: m/s.. and rad/s.. (fr3.md)."""


@dataclass(frozen=True)
class CartesianLimits:
    """Limits of the smoothed reference; each must lie within the FR3's own Cartesian limits."""

    max_velocity: float = 0.5
    """m/s, per translational axis."""
    max_acceleration: float = 2.0
    """m/s^2"""
    max_jerk: float = 400.0
    """m/s^3"""
    max_angular_velocity: float = 1.5
    """rad/s, per rotation-vector axis."""
    max_angular_acceleration: float = 10.0
    """rad/s^2"""
    max_angular_jerk: float = 800.0
    """rad/s^3"""

    def __post_init__(self) -> None:
        pairs = (
            ("translation", (self.max_velocity, self.max_acceleration, self.max_jerk)),
            (
                "rotation",
                (self.max_angular_velocity, self.max_angular_acceleration, self.max_angular_jerk),
            ),
        )
        for kind, values in pairs:
            for value, bound in zip(values, FR3_CARTESIAN_LIMITS[kind], strict=True):
                if not (np.isfinite(value) and 0 < value <= bound):
                    raise ConfigError(
                        f"{kind} limit {value!r} must be in (0, {bound}] (the FR3's own limit)"
                    )


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box the commanded TCP position is clipped to, m, base frame."""

    low: tuple[float, float, float] = (0.25, -0.35, 0.02)
    high: tuple[float, float, float] = (0.75, 0.35, 0.65)
    nominal_rotation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
    """Row-major 3x3 TCP orientation the target's orientation is bounded around (pointing
    down, the home orientation)."""
    max_rotation: float = 1.0
    """Largest rotation of the target away from ``nominal_rotation``, rad: a policy exploring
    with random rotations would otherwise wind the hand into the joint limits."""

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.low, float), np.asarray(self.high, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ConfigError(
                f"workspace box needs low < high per axis, got {self.low}, {self.high}"
            )
        R0 = np.asarray(self.nominal_rotation, float)
        if R0.shape != (9,) or not np.allclose(R0.reshape(3, 3) @ R0.reshape(3, 3).T, np.eye(3)):
            raise ConfigError("nominal_rotation must be a row-major 3x3 rotation matrix")
        if not 0.0 < self.max_rotation <= np.pi:
            raise ConfigError(f"max_rotation must be in (0, pi], got {self.max_rotation}")

    def contains(self, p: np.ndarray) -> bool:
        return bool(np.all(p >= self.low) and np.all(p <= self.high))


@dataclass(frozen=True)
class ActionScale:
    """Size of a unit action: the delta pose the policy commands per step."""

    translation: float = 0.02
    """m per unit action, per axis."""
    rotation: float = 0.1
    """rad per unit action, per rotation-vector axis."""
    max_lead_translation: float = 0.05
    """Largest distance of the target ahead of the measured TCP, m, per axis."""
    max_lead_rotation: float = 0.5
    """Largest rotation of the target away from the measured TCP orientation, rad."""


class DeltaPoseTargets:
    """The commanded target pose, moved by delta-pose actions."""

    def __init__(self, scale: ActionScale | None = None, box: WorkspaceBox | None = None) -> None:
        self.scale = scale or ActionScale()
        self.box = box or WorkspaceBox()
        self._low = np.asarray(self.box.low, float)
        self._high = np.asarray(self.box.high, float)
        self._R0 = np.asarray(self.box.nominal_rotation, float).reshape(3, 3)
        self.p = np.zeros(3)
        self.R = np.eye(3)
        self.accepted = 0
        self.refused_non_finite = 0

    def reset(self, p: np.ndarray, R: np.ndarray) -> None:
        """Set the target to a pose (usually the measured one), clipped into the box."""
        np.clip(p, self._low, self._high, out=self.p)
        self.R[:] = R

    def apply(self, action: np.ndarray, p_measured: np.ndarray, R_measured: np.ndarray) -> bool:
        """Move the target by ``action[:6]`` (clipped to [-1, 1]); False if refused.

        The position is clipped to the workspace box and to ``max_lead_translation`` of the
        measured TCP; the orientation to the box's ``max_rotation`` about its nominal
        orientation and to ``max_lead_rotation`` of the measured one.
        """
        a = np.asarray(action, dtype=float)
        if a.shape[0] < 6 or not np.all(np.isfinite(a[:6])):
            self.refused_non_finite += 1
            return False
        a = np.clip(a[:6], -1.0, 1.0)
        s = self.scale
        p = self.p + s.translation * a[:3]
        np.clip(p, p_measured - s.max_lead_translation, p_measured + s.max_lead_translation, out=p)
        np.clip(p, self._low, self._high, out=self.p)
        R = pin.exp3(s.rotation * a[3:6]) @ self.R
        away = pin.log3(self._R0.T @ R)
        angle = float(np.linalg.norm(away))
        if angle > self.box.max_rotation:
            R = self._R0 @ pin.exp3(away * (self.box.max_rotation / angle))
        lead = pin.log3(R @ R_measured.T)
        angle = float(np.linalg.norm(lead))
        if angle > s.max_lead_rotation:
            R = pin.exp3(lead * (s.max_lead_rotation / angle)) @ R_measured
        self.R[:] = R
        self.accepted += 1
        return True


class CartesianSmoother:
    """ruckig over [x, y, z, rx, ry, rz], the rotation vector relative to a moving anchor."""

    def __init__(self, dt: float, limits: CartesianLimits | None = None) -> None:
        self.dt = dt
        self.limits = lim = limits or CartesianLimits()
        self._otg = ruckig.Ruckig(6, dt)
        self._inp = ruckig.InputParameter(6)
        self._out = ruckig.OutputParameter(6)
        self._inp.max_velocity = [lim.max_velocity] * 3 + [lim.max_angular_velocity] * 3
        self._inp.max_acceleration = [lim.max_acceleration] * 3 + [lim.max_angular_acceleration] * 3
        self._inp.max_jerk = [lim.max_jerk] * 3 + [lim.max_angular_jerk] * 3
        self.R_anchor = np.eye(3)
        self.p_ref = np.zeros(3)
        self.R_ref = np.eye(3)
        self.v_ref = np.zeros(6)
        """Reference twist [v; omega], world frame."""
        self.errors = 0
        self._sample = np.zeros(12)
        """ruckig's latest output: [position (3), rotation vector (3), their rates (6)]."""
        kernels.warm_up()

    def close(self) -> None:
        """Release ruckig's objects (nanobind warns about leaks at interpreter exit otherwise)."""
        self._otg = self._inp = self._out = None

    def reset(self, p: np.ndarray, R: np.ndarray) -> None:
        """Start at rest at pose (p, R)."""
        self._otg.reset()
        self.R_anchor[:] = R
        self.p_ref[:] = p
        self.R_ref[:] = R
        self.v_ref[:] = 0.0
        zero = [0.0] * 6
        state = [float(p[0]), float(p[1]), float(p[2]), 0.0, 0.0, 0.0]
        inp = self._inp
        inp.current_position = state
        inp.current_velocity = zero
        inp.current_acceleration = zero
        inp.target_position = state
        inp.target_velocity = zero
        inp.target_acceleration = zero

    def set_target(self, p: np.ndarray, R: np.ndarray) -> None:
        """Re-plan toward (p, R) from the current reference state, re-anchoring the rotation."""
        inp = self._inp
        # The current reference orientation becomes the new anchor; rotation-vector rates are
        # re-expressed in it (exact at r = 0, where the rates equal the body angular rates).
        R_old = self.R_anchor.copy()
        r_old = np.asarray(inp.current_position[3:])
        self.R_anchor[:] = R_old @ pin.exp3(r_old)
        Rt = self.R_anchor.T @ R_old
        dr = Rt @ np.asarray(inp.current_velocity[3:])
        ddr = Rt @ np.asarray(inp.current_acceleration[3:])
        pos = list(inp.current_position[:3])
        inp.current_position = pos + [0.0, 0.0, 0.0]
        inp.current_velocity = list(inp.current_velocity[:3]) + dr.tolist()
        inp.current_acceleration = list(inp.current_acceleration[:3]) + ddr.tolist()
        r_target = pin.log3(self.R_anchor.T @ R)
        # Sub-nanometre differences only make ruckig's numerics fail: treat them as none.
        r_target[np.abs(r_target) < 1e-12] = 0.0
        inp.target_position = [float(p[0]), float(p[1]), float(p[2])] + r_target.tolist()

    def step(self) -> bool:
        """Advance one tick; the reference is in p_ref, R_ref, v_ref. False on a ruckig error."""
        try:
            result = self._otg.update(self._inp, self._out)
        except ruckig.RuckigError:
            # Raised (not returned) for numerically degenerate inputs, e.g. a target 1e-16
            # away with denormal velocities: stop the reference where it is.
            self._stop_here()
            self.errors += 1
            return False
        if result != ruckig.Result.Working and result != ruckig.Result.Finished:
            self.errors += 1
            return False
        out = self._out
        sample = self._sample
        sample[:6] = out.new_position
        sample[6:] = out.new_velocity
        kernels.cartesian_reference(sample, self.R_anchor, self.p_ref, self.R_ref, self.v_ref)
        out.pass_to_input(self._inp)
        return True

    def _stop_here(self) -> None:
        inp = self._inp
        zero = [0.0] * 6
        inp.current_velocity = zero
        inp.current_acceleration = zero
        inp.target_position = list(inp.current_position)
        inp.target_velocity = zero
        inp.target_acceleration = zero
        self.v_ref[:] = 0.0

    @property
    def rotation_vector(self) -> np.ndarray:
        """Current rotation vector relative to the anchor (small by construction), rad."""
        return np.asarray(self._inp.current_position[3:])
