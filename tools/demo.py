"""`mori demo`: the simulated FR3 tracing a square of targets and working its gripper.

A scripted demonstration of the control stack: each waypoint is streamed as an absolute target
at 10 Hz until the arm settles on it, as a policy would; the report gives, per waypoint, the
time to settle (2 mm, 0.02 rad) and the largest torque and torque step commanded.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from mori.control.controller import CartesianController
from mori.description import fr3
from mori.drivers.mujoco_driver import MujocoDriver

SETTLE_POS_M = 0.002
SETTLE_ROT_RAD = 0.02


def waypoints(p0: np.ndarray, R0: np.ndarray, size: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """A square in the horizontal plane, the last corner with a yaw of 0.3 rad."""
    offsets = [(size, 0, 0), (size, size, -size / 2), (0, size, 0), (0, 0, 0)]
    out = [(p0 + np.array(o, float), R0) for o in offsets]
    out[2] = (out[2][0], pin.exp3(np.array([0.0, 0.0, 0.3])) @ R0)
    return out


def run(*, size: float = 0.1, timeout_s: float = 3.0) -> list[dict]:
    driver = MujocoDriver()
    controller = CartesianController()
    state = driver.read()
    controller.reset(state.q, state.dq, state.time)
    p0, R0 = (x.copy() for x in controller.target)
    steps_per_target = round(0.1 / driver.dt)
    report = []
    for i, (p, R) in enumerate(waypoints(p0, R0, size)):
        driver.move_gripper(0.0 if i % 2 == 0 else fr3.GRIPPER_MAX_WIDTH)
        t_start, settled_at = driver.time, None
        tau_peak = dtau_peak = 0.0
        prev = controller.tau.copy()
        for k in range(round(timeout_s / driver.dt)):
            if k % steps_per_target == 0:
                controller.set_target(p, R)
            state = driver.read()
            tau = controller.tick(state.time, state.q, state.dq)
            tau_peak = max(tau_peak, float(np.abs(tau).max()))
            dtau_peak = max(dtau_peak, float(np.abs(tau - prev).max()))
            prev[:] = tau
            driver.write(tau)
            p_now, R_now = driver.tcp_pose()
            close = (
                np.linalg.norm(p_now - p) < SETTLE_POS_M
                and np.linalg.norm(pin.log3(R_now @ R.T)) < SETTLE_ROT_RAD
            )
            if close and settled_at is None:
                settled_at = driver.time - t_start
            elif not close:
                settled_at = None
        p_now, R_now = driver.tcp_pose()
        report.append(
            {
                "waypoint": i,
                "target_m": [round(float(v), 4) for v in p],
                "settle_s": None if settled_at is None else round(settled_at, 3),
                "pos_err_mm": round(1e3 * float(np.linalg.norm(p_now - p)), 2),
                "rot_err_rad": round(float(np.linalg.norm(pin.log3(R_now @ R.T))), 4),
                "tau_peak_Nm": round(tau_peak, 2),
                "dtau_peak_Nm": round(dtau_peak, 3),
                "gripper_width_m": round(driver.read().gripper_width, 4),
                "qp_fallbacks": controller.qp.stats.fallbacks,
            }
        )
    controller.close()
    driver.close()
    return report


def run_task(task: str, *, episodes: int = 3, seed: int = 0, noise: float = 0.0) -> list[dict]:
    """Episodes of a task's scripted expert on the simulated FR3: outcome, length, time."""
    import time

    from mori.envs.fr3_env import Fr3Env
    from mori.tasks import make_task

    env = Fr3Env(make_task(task))
    report = []
    try:
        for i in range(episodes):
            t0 = time.perf_counter()
            expert = env.task.expert(np.random.default_rng(seed + i), noise=noise)
            env.reset(seed=seed + i)
            steps = 0
            while True:
                _, _, term, trunc, info = env.step(expert(env.view()))
                steps += 1
                if term or trunc:
                    break
            report.append(
                {
                    "task": task,
                    "episode": i,
                    "success": bool(info["is_success"]),
                    "end": info["end"],
                    "steps": steps,
                    "sim_s": round(steps / 10.0, 1),
                    "wall_s": round(time.perf_counter() - t0, 2),
                    "qp_fallbacks": env.controller.qp.stats.fallbacks,
                }
            )
    finally:
        env.close()
    return report
