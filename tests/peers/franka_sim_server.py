"""Start franka-sim's server on loopback (its command line binds 0.0.0.0 and has no host option).

Run with franka-sim's own interpreter (it pins numpy 1.26 and mujoco < 3.3):
    FR3_MJCF=... python franka_sim_server.py PORT [--gripper]
``--gripper`` also serves a Franka Hand (kinematic, on libfranka's gripper port). It prints
"ready" once it listens, and serves until SIGTERM.
"""

import signal
import sys

from franka_sim.franka_sim_server import FrankaSimServer


def main() -> None:
    port = int(sys.argv[1]) if len(sys.argv) > 1 else 1337
    server = FrankaSimServer(
        host="127.0.0.1",
        port=port,
        enable_gripper="--gripper" in sys.argv,
        enforce_comm_constraints=True,
        enforce_motion_limits=True,
    )
    signal.signal(signal.SIGTERM, lambda *_: (server.stop(), sys.exit(0)))
    print("ready", flush=True)
    try:
        server.start()
    finally:
        server.stop()


if __name__ == "__main__":
    main()
