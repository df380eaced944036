"""`mori bench intervention`: how long a spacemouse command takes to reach the arm.

Two Zenoh sessions on loopback. First the transport alone: publish a message, busy-poll the
receiver until it is accepted. Then the whole path at the policy's real rate: a publisher thread
streams an idle device and, at random moments, starts deflecting it; the environment
steps at 10 Hz of wall time; the latency is from the first deflected message's publication to
the start of the step that executes it (at most one policy period plus the transport). The
person starts moving at a random moment; the idle stream runs at ~500 Hz so the onset is
stamped within 2 ms.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.hil.intervention import InterventionConfig, InterventionWrapper, SpacemouseReceiver
from mori.net.codec import SpacemouseMsg, spacemouse_key
from mori.net.zenoh_session import free_port, open_session, wait_for_subscriber
from mori.tasks import make_task


def _pct(xs, q) -> float:
    return round(float(np.percentile(np.asarray(xs) * 1e3, q)), 3)


def run(trials: int = 20, transport_messages: int = 1000, seed: int = 0) -> dict:
    port = free_port()
    pub_session, sub_session = open_session(listen=port), open_session(connect=port)
    config = InterventionConfig()
    receiver = SpacemouseReceiver(sub_session, config)
    pub = pub_session.declare_publisher(spacemouse_key(config.name))
    if not wait_for_subscriber(pub):
        raise RuntimeError("no route from the publisher to the receiver on loopback")
    seq = 0

    def send(twist) -> float:
        nonlocal seq
        seq += 1
        t = time.monotonic()
        pub.put(SpacemouseMsg(twist, 0, 7, seq, time.time()).encode())
        return t

    transport = []
    for _ in range(transport_messages):
        t0 = send((0.0,) * 6)
        receiver.poll(until=(7, seq), timeout_s=1.0)
        transport.append(time.monotonic() - t0)

    rng = np.random.default_rng(seed)
    active = threading.Event()
    stop = threading.Event()

    def stream() -> None:
        # A person starts moving at a random moment, not in step with the policy.
        deflected = (0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
        onset_rng = np.random.default_rng(seed + 1)
        start_at = None
        while not stop.is_set():
            if active.is_set() and start_at is None:
                start_at = time.monotonic() + onset_rng.uniform(0.0, 0.1)
            if not active.is_set():
                start_at = None
            moving = start_at is not None and time.monotonic() >= start_at
            if moving and not onsets_pending:
                onsets_pending.append(send(deflected))
            else:
                send(deflected if moving else (0.0,) * 6)
            time.sleep(0.002)

    onsets_pending: list[float] = []
    env = InterventionWrapper(Fr3Env(make_task("drawer")), receiver)
    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    latencies, step_s = [], []
    try:
        env.reset(seed=seed)
        period = 0.1
        next_t = time.monotonic()
        idle = np.zeros(7, np.float32)
        while len(latencies) < trials:
            idle_now = not active.is_set() and not env.switch.active and not onsets_pending
            if idle_now and rng.random() < 0.3:
                active.set()
            next_t += period
            t_step = time.monotonic()
            _, _, term, trunc, info = env.step(idle)
            step_s.append(time.monotonic() - t_step)
            if info["intervention_event"] == "start":
                latencies.append(t_step - onsets_pending[0])
                active.clear()
            elif info["intervention_event"].startswith("end"):
                onsets_pending.clear()
            if term or trunc:
                env.reset(seed=seed)
                next_t = time.monotonic()
            time.sleep(max(0.0, next_t - time.monotonic()))
    finally:
        stop.set()
        thread.join()
        env.close()
        receiver.close()
        pub.undeclare()
        sub_session.close()
        pub_session.close()
    return {
        "transport_ms_p50": _pct(transport, 50),
        "transport_ms_p99": _pct(transport, 99),
        "takeover_ms_p50": _pct(latencies, 50),
        "takeover_ms_max": _pct(latencies, 100),
        "policy_period_ms": 100.0,
        "env_step_ms_p50": _pct(step_s, 50),
        "trials": len(latencies),
        "rejected": sum(v for k, v in receiver.counters.items() if k not in ("accepted", "late")),
    }
