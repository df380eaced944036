"""`mori bench node`: the sim node's 1 kHz loop and its target-to-motion latency over Zenoh.

The node runs in its own process for a fixed time; a client in this process acquires it,
then ``trials`` times sends a 1 cm step target and times until a published state shows the TCP
0.5 mm on its way (includes the ruckig ramp-up: the reference starts at zero velocity), and
counts the state messages it receives. The node reports its own tick rate and period jitter.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

from mori.net.codec import REFUSALS
from mori.net.zenoh_session import free_port, open_session
from mori.node.arm_client import ZenohArm


def spawn_node(
    port: int, *args: str, pacing: str = "sleep", stderr=None
) -> tuple[subprocess.Popen, str]:
    """``mori node`` in its own process listening on ``tcp/127.0.0.1:port`` (the simulated arm
    unless ``args`` say otherwise); returns the process and the first line it printed (it
    prints "serving ..." once it listens)."""
    # -P: a mori/ folder in the working directory (a checkout) must not shadow the package.
    cmd = [sys.executable, "-P", "-m", "mori.tools.cli", "node", "--port", str(port)]
    cmd += ["--pacing", pacing, *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    return proc, proc.stdout.readline()


def run(trials: int = 10, pacing: str = "spin", robot_ip: str | None = None) -> dict:
    """``robot_ip``: measure ``--backend franka`` against that robot (or a libfranka-protocol
    simulator such as franka-sim) instead of the simulated arm."""
    duration_s = 8.0 + 0.8 * trials
    port = free_port()
    backend = () if robot_ip is None else ("--backend", "franka", "--robot-ip", robot_ip)
    proc, _ = spawn_node(port, "--duration", str(duration_s), *backend, pacing=pacing)
    session = open_session(connect=port)
    arm = ZenohArm(session)
    latencies, states = [], 0
    try:
        arm.wait_state(10)
        arm.acquire()
        arm.command("enable")
        t_states = time.monotonic()
        seq0 = arm.state.seq
        for k in range(trials):
            arm.poll()
            p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
            goal = p0 + [0.01 * (1 if k % 2 == 0 else -1), 0, 0]
            t0 = time.monotonic()
            arm.send_target(goal, q0)
            while np.linalg.norm(arm.tcp_pos - p0) < 5e-4 and time.monotonic() - t0 < 2:
                arm.poll()
                time.sleep(0.0002)
            latencies.append(time.monotonic() - t0)
            for _ in range(10):  # keep the target alive while it settles, under hold_after
                time.sleep(0.05)
                arm.send_target(goal, q0)
        arm.poll()
        states = arm.state.seq - seq0
        state_hz = states / (time.monotonic() - t_states)
    finally:
        arm.close()
        session.close()
    out, _ = proc.communicate(timeout=duration_s + 30)
    node = json.loads(out.strip().splitlines()[-1])
    lat = np.asarray(latencies) * 1e3
    return {
        "pacing": pacing,
        "node_rate_hz": round(node["rate_hz"], 1),
        "node_period_ms_p50": round(node["period_ms_p50"], 3),
        "node_period_ms_p99": round(node["period_ms_p99"], 3),
        "state_hz": round(state_hz, 1),
        "target_to_motion_ms_p50": round(float(np.percentile(lat, 50)), 1),
        "target_to_motion_ms_max": round(float(lat.max()), 1),
        "accepted": node["counters"]["accepted"],
        "received": node["counters"]["received"],
        "refused": {k: v for k, v in node["counters"].items() if v and k in REFUSALS},
        "mode_at_end": node["mode"],
    }
