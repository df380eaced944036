"""Hardware-in-the-loop against the simulator: the sim node in its own process, clients in
others, over loopback Zenoh."""

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from mori.arm_client import ZenohArm
from mori.net.codec import (
    ArmStateMsg,
    CommandMsg,
    CommandReply,
    DecodeError,
    GripperTargetMsg,
    SceneResetMsg,
    SceneStateMsg,
    StatusMsg,
    TargetMsg,
)
from mori.net.zenoh_session import free_port, open_session

# The v3 wire format of the arm protocol, pinned.
GOLDEN = {
    TargetMsg(7, 3, 1.5e9, (0.4, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0)): (
        "41540300070000000300000000000000000000c00b5ad6419a9999999999d93f0000000000000000"
        "333333333333d33f000000000000f03f000000000000000000000000000000000000000000000000"
    ),
    CommandMsg(2, 7): "4143030207000000",
    CommandReply(True, 1, "ok"): "415203010" + "16f6b",
    SceneStateMsg(9, 0.5, True, (0.25, -1.0)): (
        "414f030109000000000000000000e03f0200000000000000d03f000000000000f0bf"
    ),
    SceneResetMsg(7, 42): "415a0300070000002a00000000000000",
}


def test_the_arm_codec_matches_its_golden_bytes_and_round_trips():
    for msg, hex_ in GOLDEN.items():
        assert msg.encode().hex() == hex_
        assert type(msg).decode(bytes.fromhex(hex_)) == msg
    state = ArmStateMsg(2, 7, 9, 1.25, (0.1,) * 7, (0.0,) * 7, (1.0,) * 7, (0.3, 0, 0.5),
                        (1.0, 0, 0, 0), 0.04, (0.5,) * 7)  # fmt: skip
    assert ArmStateMsg.decode(state.encode()) == state and len(state.encode()) == 312
    status = StatusMsg(1, 7, 3, 2.0, tuple(range(13)))
    assert StatusMsg.decode(status.encode()) == status and status.counter("replayed") == 4
    assert status.counter("lost_cycles") == 12 and len(status.encode()) == 128
    grip = GripperTargetMsg(7, 1, 0.02, 0.05)
    assert GripperTargetMsg.decode(grip.encode()) == grip
    target = next(iter(GOLDEN)).encode()
    for bad, reason in (
        (target[:-1], "malformed"),
        (target[:2] + b"\x09" + target[3:], "version"),
        (TargetMsg(7, 3, 0.0, (np.nan, 0, 0), (1.0, 0, 0, 0)).encode(), "nonfinite"),
        (TargetMsg(7, 3, 0.0, (0.4, 0, 0.3), (2.0, 0, 0, 0)).encode(), "nonfinite"),
    ):
        with pytest.raises(DecodeError) as err:
            TargetMsg.decode(bad)
        assert err.value.reason == reason


# Child processes run with -P: the checkout's mori/ folder in the working directory must
# not shadow the installed package (it maps folders such as tools/ into mori.*).


@pytest.fixture
def node():
    """A sim node process on a fresh loopback port; yields the port."""
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-P",
            "-m",
            "mori.tools.cli",
            "node",
            "--port",
            str(port),
            "--pacing",
            "sleep",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert "serving" in proc.stdout.readline()
    yield port
    proc.terminate()
    proc.wait(timeout=10)


def _client(port):
    session = open_session(connect=port)
    arm = ZenohArm(session)
    arm.wait_state(10)
    return session, arm


def _close(session, arm):
    arm.close()
    session.close()


def _wait(pred, timeout=3.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_a_client_tracks_a_target_line_and_a_second_client_cannot_command(node):
    session, arm = _client(node)
    other_session, other = _client(node)
    try:
        assert arm.acquire().ok and arm.command("enable").ok
        p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
        for k in range(50):  # 5 cm along x in 1 s at 50 Hz
            arm.send_target(p0 + [0.001 * (k + 1), 0, 0], q0)
            time.sleep(0.02)
        time.sleep(0.15)  # before the 200 ms hold
        arm.poll()
        np.testing.assert_allclose(arm.tcp_pos - p0, [0.05, 0, 0], atol=0.003)
        # The second client: no lease, no commands, its targets refused and counted.
        reply = other.acquire()
        assert not reply.ok and "held by" in reply.text
        assert not other.command("enable").ok
        for _ in range(5):
            other.send_target(p0, q0)
        _wait(lambda: arm.poll() and arm.status and arm.status.counter("not_holder") >= 6)
        assert arm.status.counter("accepted") == 50
        # Released, the lease passes on.
        assert arm.command("release").ok
        assert other.acquire().ok
    finally:
        _close(other_session, other)
        _close(session, arm)


def test_malformed_replayed_and_unsafe_targets_are_refused_and_counted(node):
    session, arm = _client(node)
    try:
        assert arm.acquire().ok and arm.command("enable").ok
        p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
        pub = session.declare_publisher(arm.keys["target"])
        pub.put(b"\x00" * 11)  # malformed
        pub.put(TargetMsg(arm.client, 10, 0.0, tuple(p0), (3.0, 0, 0, 0)).encode())  # bad quat
        arm.seq = 20
        arm.send_target(p0 + [0.2, 0, 0], q0)  # a 20 cm jump: step
        time.sleep(0.01)
        arm.send_target(p0 + [0, 0, -0.6], q0)  # below the workspace
        time.sleep(0.01)
        arm.send_target(p0 + [0.01, 0, 0], q0)  # fine
        time.sleep(0.01)
        pub.put(TargetMsg(arm.client, 5, 0.0, tuple(p0), tuple(q0)).encode())  # replayed
        expected = {"malformed": 1, "nonfinite": 1, "step": 1, "workspace": 1, "replayed": 1}
        _wait(
            lambda: (
                arm.poll()
                and arm.status
                and all(arm.status.counter(k) >= n for k, n in expected.items())
            )
        )
        assert arm.status.counter("accepted") == 1
        pub.undeclare()
    finally:
        _close(session, arm)


KILLED_CLIENT = textwrap.dedent(
    """
    import sys, time
    from mori.arm_client import ZenohArm
    from mori.net.zenoh_session import open_session
    arm = ZenohArm(open_session(connect=int(sys.argv[1])))
    arm.wait_state(10)
    assert arm.acquire().ok and arm.command("enable").ok
    p, q = arm.tcp_pos.copy(), arm.state.tcp_quat
    print("streaming", flush=True)
    while True:
        arm.send_target(p, q)
        time.sleep(0.02)
    """
)


def test_killing_the_client_makes_the_node_hold_then_stop_on_time(node):
    proc = subprocess.Popen(
        [sys.executable, "-P", "-c", KILLED_CLIENT, str(node)], stdout=subprocess.PIPE, text=True
    )
    session, watcher = _client(node)
    try:
        assert proc.stdout.readline().strip() == "streaming"
        _wait(lambda: watcher.poll() and watcher.mode == "tracking", timeout=5)
        proc.kill()
        t_kill = time.monotonic()
        seen = {}
        while "stopped" not in seen and time.monotonic() - t_kill < 5:
            watcher.poll()
            seen.setdefault(watcher.mode, time.monotonic() - t_kill)
            time.sleep(0.002)
        # hold_after_ms = 200 and stop_after_ms = 1000 by default (the lease loss also holds).
        assert seen["holding"] < 0.35
        assert 0.9 < seen["stopped"] < 1.3
        assert watcher.state.holder == 0  # the dead client's lease is gone
    finally:
        proc.wait()
        _close(session, watcher)
