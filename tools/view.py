"""`mori view`: a live Foxglove view of an arm node (`mori node`), beside it, not in its loop.

Subscribes to the node's state (``mori/arm/<name>/state``, no lease: a viewer commands
nothing) and serves, on ws://127.0.0.1:PORT, the arm drawn from its joints (``/mori/arm``), the
TCP pose and path (``/mori/tcp``) and the measured state (``/mori/arm_state``), at most
``hz`` times a second.
"""

from __future__ import annotations

import time

import zenoh

from mori.control.model import Fr3Model
from mori.envs.zenoh_env import check_arm_url
from mori.learning.episode_log import arm_scene
from mori.learning.live_view import LiveView
from mori.net.codec import ArmStateMsg, DecodeError
from mori.net.zenoh_session import open_session
from mori.node.arm_node import arm_keys


def run(
    arm: str,
    port: int = 8765,
    *,
    hz: float = 30.0,
    duration_s: float | None = None,
    zenoh_config: str = "",
    on_ready=None,
) -> dict:
    """Serve the view until ``duration_s`` (None: until interrupted); returns counts."""
    from pathlib import Path

    _host, node_port, name = check_arm_url(arm, zenoh_config)
    session = open_session(
        connect=node_port, config_file=Path(zenoh_config) if zenoh_config else None
    )
    states = session.declare_subscriber(arm_keys(name)["state"], zenoh.handlers.RingChannel(4))
    model = Fr3Model()
    counts = {"states": 0, "sent": 0, "refused": 0}
    try:
        with LiveView(port) as view:
            if on_ready is not None:
                on_ready(view)
            t_end = None if duration_s is None else time.monotonic() + duration_s
            period, next_send = 1.0 / hz, 0.0
            while t_end is None or time.monotonic() < t_end:
                newest = None
                sample = states.try_recv()
                while sample is not None:
                    try:
                        newest = ArmStateMsg.decode(sample.payload.to_bytes())
                        counts["states"] += 1
                    except DecodeError:
                        counts["refused"] += 1
                    sample = states.try_recv()
                now = time.monotonic()
                if newest is not None and now >= next_send:
                    next_send = now + period
                    t = time.time_ns()
                    view.pose(newest.tcp_pos, newest.tcp_quat, log_time_ns=t)
                    view.write("/mori/arm", arm_scene(model.arm_points(newest.q), t), log_time_ns=t)
                    view.write(
                        "/mori/arm_state",
                        {
                            "t": newest.time,
                            "mode": newest.mode,
                            "q": newest.q,
                            "dq": newest.dq,
                            "tau": newest.tau,
                            "tau_ext": newest.tau_ext,
                            "gripper_width": newest.gripper_width,
                        },
                        log_time_ns=t,
                    )
                    counts["sent"] += 1
                time.sleep(0.002)
    except KeyboardInterrupt:
        pass
    finally:
        states.undeclare()
        session.close()
    return counts
