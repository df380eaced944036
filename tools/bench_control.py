"""`mori bench control`: the cost of a 1 kHz control tick and the pacing of a real-time loop.

Two parts, both on the simulated FR3 with targets streamed at 10 Hz (a seeded random walk of
delta-pose actions, as a policy would send):

1. unpaced, in simulated time: per-tick cost of the whole controller tick (model update,
   watchdog, ruckig, impedance, QP, safety) and of the QP alone, QP fallbacks, and sim_rtf,
   simulated seconds per wall second of the sim + controller loop;
2. paced at 1 kHz in wall time for ``duration_s``: the start-time error of each tick.
"""

from __future__ import annotations

import time

import numpy as np

from mori.control.controller import CartesianController, ControllerConfig
from mori.control.loop import RateLoop, realtime_section
from mori.control.torque_qp import TorqueQpConfig
from mori.drivers.mujoco_driver import MujocoDriver


def _percentiles(values_us: np.ndarray, prefix: str) -> dict[str, float]:
    return {
        f"{prefix}_p50": round(float(np.percentile(values_us, 50)), 2),
        f"{prefix}_p99": round(float(np.percentile(values_us, 99)), 2),
        f"{prefix}_max": round(float(values_us.max()), 2),
    }


def run(
    *, sim_ticks: int = 10_000, duration_s: float = 10.0, seed: int = 0, always_solve: bool = False
) -> dict:
    """Run both parts; returns the JSON-able result."""
    rng = np.random.default_rng(seed)
    driver = MujocoDriver()
    controller = CartesianController(ControllerConfig(qp=TorqueQpConfig(always_solve=always_solve)))
    state = driver.read()
    controller.reset(state.q, state.dq, state.time)
    decimation = round(0.1 / driver.dt)

    def action() -> np.ndarray:
        # A bounded random walk: mostly small moves, sometimes a full-scale one.
        a = rng.normal(0.0, 0.4, 6)
        return np.clip(a, -1.0, 1.0)

    tick_ns = np.zeros(sim_ticks, dtype=np.int64)
    qp_s = np.zeros(sim_ticks)
    clock = time.perf_counter_ns
    with realtime_section():
        wall0 = time.perf_counter()
        sim0 = driver.time
        for k in range(sim_ticks):
            if k % decimation == 0:
                controller.apply_action(action())
            state = driver.read()
            t0 = clock()
            tau = controller.tick(state.time, state.q, state.dq)
            tick_ns[k] = clock() - t0
            qp_s[k] = controller.qp_time_s
            driver.write(tau)
        wall = time.perf_counter() - wall0
        sim_rtf = (driver.time - sim0) / wall

        loop = RateLoop(driver.dt, history=max(1, round(duration_s / driver.dt)) + 10)
        n_paced = round(duration_s / driver.dt)
        loop.start()
        for k in range(n_paced):
            loop.wait()
            if k % decimation == 0:
                controller.apply_action(action())
            state = driver.read()
            driver.write(controller.tick(state.time, state.q, state.dq))
    period_err = loop.period_errors_us()
    result = {
        **_percentiles(tick_ns / 1e3, "tick_us"),
        **{k: v for k, v in _percentiles(qp_s * 1e6, "qp_us").items() if not k.endswith("max")},
        "qp_fallbacks": controller.qp.stats.fallbacks,
        "qp_box_optimal_ratio": round(
            controller.qp.stats.box_optimal / max(1, controller.qp.stats.solves), 3
        ),
        "qp_always_solve": always_solve,
        "qp_fallback_reasons": dict(controller.qp.stats.fallback_reasons),
        "sim_rtf": round(sim_rtf, 2),
        "period_err_us_p50": round(float(np.percentile(period_err, 50)), 2),
        "period_err_us_p99": round(float(np.percentile(period_err, 99)), 2),
        "period_err_us_max": round(float(period_err.max()), 2),
        "paced_overruns": loop.stats.overruns,
        "paced_missed_deadlines": loop.stats.missed_deadlines,
        "sim_ticks": sim_ticks,
        "paced_ticks": n_paced,
        "refused_targets": controller.counters.refused_targets,
        "refused_torques": driver.refused_torques,
    }
    controller.close()
    driver.close()
    return result
