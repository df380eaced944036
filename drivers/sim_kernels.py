"""Compiled per-step work of the simulated FR3 (numba): the torque write, the finger servos'
slew and the state read, one call each, allocating nothing (see :mod:`mori.control.kernels`
for why a call per step, not a numpy call per array)."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def write_torque(tau: np.ndarray, arm_ctrl: np.ndarray) -> bool:
    """Copy ``tau`` into the arm's controls; zeros instead (False) if tau . tau is not finite."""
    s = 0.0
    for j in range(tau.shape[0]):
        s += tau[j] * tau[j]
    ok = math.isfinite(s)
    for j in range(arm_ctrl.shape[0]):
        arm_ctrl[j] = tau[j] if ok else 0.0
    return ok


@numba.njit(cache=True)
def slew_fingers(ctrl: np.ndarray, actuators: np.ndarray, step: float, target: float) -> None:
    """Move each finger servo's set point toward ``target`` by at most ``step``."""
    for a in actuators:
        c = ctrl[a]
        ctrl[a] = c + min(step, max(-step, target - c))


@numba.njit(cache=True)
def read_arm(
    qpos: np.ndarray,
    qvel: np.ndarray,
    arm_ctrl: np.ndarray,
    gravcomp: np.ndarray,
    qadr: np.ndarray,
    vadr: np.ndarray,
    finger_qadr: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    tau_J: np.ndarray,
) -> float:
    """q, dq and tau_J = command + gravity of the arm joints; returns the finger width."""
    for j in range(q.shape[0]):
        q[j] = qpos[qadr[j]]
        dq[j] = qvel[vadr[j]]
        tau_J[j] = arm_ctrl[j] + gravcomp[vadr[j]]
    return qpos[finger_qadr[0]] + qpos[finger_qadr[1]]


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, not in the first step."""
    z7, i7, i2 = np.zeros(7), np.arange(7), np.arange(2)
    write_torque(z7, np.zeros(7))
    slew_fingers(np.zeros(2), i2, 0.1, 0.0)
    read_arm(z7, z7, z7, z7, i7, i7, i2, np.zeros(7), np.zeros(7), np.zeros(7))
