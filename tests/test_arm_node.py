"""Hardware-in-the-loop against the simulator: the sim node in its own process, clients in
others, over loopback Zenoh."""

import hashlib
import hmac
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from helpers import node_publisher, query_reply, start_sim_node, wait_until
from mori.errors import DriverError
from mori.net.codec import (
    COMMANDS,
    STATUS_COUNTERS,
    ArmStateMsg,
    CommandMsg,
    CommandReply,
    DecodeError,
    GripperTargetMsg,
    SceneResetMsg,
    SceneStateMsg,
    StatusMsg,
    TargetMsg,
    authentic,
)
from mori.net.zenoh_session import free_port, open_session
from mori.node.arm_client import ZenohArm

KEY = bytes(range(16))
# The v4 wire format of the arm protocol, pinned: each signed message's bytes before its MAC;
# the MAC is HMAC-SHA256 under the lease key, first 16 bytes (checked with hmac here).
SIGNED = {
    TargetMsg(7, 3, 1.5e9, (0.4, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0)): (
        "41540400070000000300000000000000000000c00b5ad6419a9999999999d93f0000000000000000"
        "333333333333d33f000000000000f03f000000000000000000000000000000000000000000000000"
    ),
    CommandMsg(2, 7, 5): "41430402070000000500000000000000",
    SceneResetMsg(7, 4, 42): "415a04000700000004000000000000002a00000000000000",
    GripperTargetMsg(7, 1, 0.02, 0.05): (
        "414704000700000001000000000000007b14ae47e17a943f9a9999999999a93f"
    ),
}
UNSIGNED = {
    CommandMsg(0, 7): "41430400070000000000000000000000" + "00" * 16,  # acquire: no key yet
    CommandReply(True, 1, "ok", KEY): "4152040101" + KEY.hex() + "6f6b",
    SceneStateMsg(9, 0.5, True, (0.25, -1.0)): (
        "414f040109000000000000000000e03f0200000000000000d03f000000000000f0bf"
    ),
}


def test_the_arm_codec_matches_its_golden_bytes_signs_and_round_trips():
    for msg, body in SIGNED.items():
        body = bytes.fromhex(body)
        data = msg.encode(KEY)
        assert data[:-16].hex() == body.hex()
        assert data[-16:] == hmac.new(KEY, body, hashlib.sha256).digest()[:16]
        assert type(msg).decode(data) == msg and authentic(KEY, data)
        assert not authentic(bytes(16), data)  # another key
        flipped = bytearray(data)
        flipped[len(body) // 2] ^= 1
        assert not authentic(KEY, bytes(flipped))
    for msg, hex_ in UNSIGNED.items():
        assert msg.encode().hex() == hex_
        assert type(msg).decode(bytes.fromhex(hex_)) == msg
    assert CommandReply.decode(bytes.fromhex(UNSIGNED[CommandReply(True, 1, "ok", KEY)])).key == KEY
    assert "key" not in repr(CommandReply(True, 1, "ok", KEY))  # a key never reaches a log
    state = ArmStateMsg(2, 7, 9, 1.25, (0.1,) * 7, (0.0,) * 7, (1.0,) * 7, (0.3, 0, 0.5),
                        (1.0, 0, 0, 0), 0.04, (0.5,) * 7)  # fmt: skip
    assert ArmStateMsg.decode(state.encode()) == state and len(state.encode()) == 312
    n = len(STATUS_COUNTERS)
    status = StatusMsg(1, 7, 3, 2.0, tuple(range(n)))
    assert StatusMsg.decode(status.encode()) == status and len(status.encode()) == 24 + 8 * n
    assert STATUS_COUNTERS == (  # their order on the wire
        "received", "accepted", "tokens", "malformed", "version", "nonfinite", "range",
        "replayed", "not_holder", "forged", "not_enabled", "step", "lead", "workspace", "rate",
        "dropped", "errors", "lost_cycles",
    )  # fmt: skip
    assert status.counter("replayed") == 7 and status.counter("lost_cycles") == 17
    # Counters saturate: no value can make the status unencodable.
    worst = StatusMsg(1, 7, 3, 2.0, (2**70, -5) + (0,) * (n - 2)).encode()
    assert StatusMsg.decode(worst).counters[:2] == (2**64 - 1, 0)
    target = next(iter(SIGNED)).encode(KEY)
    for bad, reason in (
        (target[:-1], "malformed"),
        (target[:2] + b"\x09" + target[3:], "version"),
        (TargetMsg(7, 3, 0.0, (np.nan, 0, 0), (1.0, 0, 0, 0)).encode(KEY), "nonfinite"),
        (TargetMsg(7, 3, 0.0, (0.4, 0, 0.3), (2.0, 0, 0, 0)).encode(KEY), "nonfinite"),
    ):
        with pytest.raises(DecodeError) as err:
            TargetMsg.decode(bad)
        assert err.value.reason == reason


@pytest.fixture
def node():
    """A sim node process on a fresh loopback port; yields the port."""
    port = free_port()
    proc, first_line = start_sim_node(port=port)
    assert f"serving mori/arm/fr3/** on tcp/127.0.0.1:{port}" in first_line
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


def _status_after(arm, **counts):
    """The first status that shows at least ``counts`` (name=value)."""
    wait_until(
        lambda: (
            arm.poll() is not None
            and arm.status is not None
            and all(arm.status.counter(k) >= n for k, n in counts.items())
        )
    )
    return arm.status


def test_a_client_tracks_a_target_line_and_a_second_client_cannot_command(node):
    session, arm = _client(node)
    other_session, other = _client(node)
    try:
        assert arm.acquire().ok and arm.command("enable").ok
        p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
        before = arm.wait_status()
        for k in range(50):  # 5 cm along x in 1 s at 50 Hz
            arm.send_target(p0 + [0.001 * (k + 1), 0, 0], q0)
            time.sleep(0.02)
        time.sleep(0.15)  # before the 200 ms hold
        arm.poll()
        np.testing.assert_allclose(arm.tcp_pos - p0, [0.05, 0, 0], atol=0.003)
        # The second client: no lease, no key, no commands; what it sends anyway is refused.
        reply = other.acquire()
        assert not reply.ok and "held by" in reply.text
        with pytest.raises(DriverError, match="acquire"):
            other.command("enable")  # the client itself refuses: it holds no lease key
        enable = CommandMsg(COMMANDS.index("enable"), other.client, 1).encode(bytes(16))
        assert not query_reply(other_session, f"{arm.keys['cmd']}/enable", enable).ok
        pub = node_publisher(other_session, arm.keys["target"])
        for k in range(5):
            pub.put(TargetMsg(other.client, k + 1, 0.0, tuple(p0), tuple(q0)).encode(bytes(16)))
        after = _status_after(arm, not_holder=before.counter("not_holder") + 7)
        assert after.counter("accepted") - before.counter("accepted") == 50
        # Released, the lease passes on.
        assert arm.command("release").ok and not arm.holds_lease
        assert other.acquire().ok and other.holds_lease
    finally:
        _close(other_session, other)
        _close(session, arm)


def test_malformed_replayed_and_unsafe_targets_are_refused_and_counted(node):
    session, arm = _client(node)
    try:
        assert arm.acquire().ok and arm.command("enable").ok
        p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
        before = arm.wait_status()
        key = arm._key  # the holder's own messages, signed, built by hand
        pub = node_publisher(session, arm.keys["target"])
        pub.put(b"\x00" * 11)  # malformed
        pub.put(TargetMsg(arm.client, 10, 0.0, tuple(p0), (3.0, 0, 0, 0)).encode(key))  # quat
        arm.seq = 20
        arm.send_target(p0 + [0.2, 0, 0], q0)  # a 20 cm jump: step
        time.sleep(0.01)
        arm.send_target(p0 + [0, 0, -0.6], q0)  # below the workspace
        time.sleep(0.01)
        arm.send_target(p0 + [0.01, 0, 0], q0)  # fine
        time.sleep(0.01)
        pub.put(TargetMsg(arm.client, 5, 0.0, tuple(p0), tuple(q0)).encode(key))  # replayed
        expected = {"malformed": 1, "nonfinite": 1, "step": 1, "workspace": 1, "replayed": 1}
        after = _status_after(arm, **{k: before.counter(k) + n for k, n in expected.items()})
        assert after.counter("accepted") - before.counter("accepted") == 1
        assert after.counter("dropped") - before.counter("dropped") == 20  # seq 1-20 never sent
        pub.undeclare()
    finally:
        _close(session, arm)


KILLED_CLIENT = textwrap.dedent(
    """
    import sys, time
    from mori.node.arm_client import ZenohArm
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
        wait_until(lambda: watcher.poll() and watcher.mode == "tracking", timeout=5)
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


def test_the_loop_collects_its_garbage_without_a_full_collection_of_the_heap():
    """A full collection of a big heap mid-loop is a stall (78-81 ms in the node's loop with
    its start-up objects, a communication reflex on the FR3): the node freezes what it started
    with and collects only what the loop made, each ``COLLECT_EVERY_TICKS``."""
    import gc

    from mori.control.trajectory import WorkspaceBox
    from mori.node.arm_node import ArmNode, SimBackend

    heap = [{"i": i} for i in range(300_000)]  # a process's start-up objects, tracked
    session = open_session(listen=free_port())
    backend = SimBackend(WorkspaceBox())
    node = ArmNode(backend, session)
    tick, made = backend.tick, []

    def tick_making_a_cycle():
        cycle = []
        cycle.append(cycle)  # garbage only the collector frees
        made.append(1)
        return tick()

    backend.tick = tick_making_a_cycle
    durations, freed = [], []

    def timed(phase, info):  # the loop's collections: the collector's schedule is off there
        if gc.isenabled():
            return
        if phase == "start":
            durations.append(time.perf_counter())
        else:
            durations[-1] = time.perf_counter() - durations[-1]
            freed.append(info["collected"])

    try:
        # The heap alone, as the collector's own schedule would meet it mid-loop.
        t = time.perf_counter()
        gc.collect()
        full_s = time.perf_counter() - t
        gc.callbacks.append(timed)
        try:
            node.run(duration_s=2.5)
        finally:
            gc.callbacks.remove(timed)
    finally:
        node.close()
        session.close()
    del heap  # alive through the loop, as a process's start-up objects are
    assert gc.isenabled()  # on again after the loop
    assert len(durations) == -(-node.ticks // ArmNode.COLLECT_EVERY_TICKS)
    # Each collection in the loop is a small part of the full one (0.04-0.15 ms against
    # 78-81 ms measured in the node; this 300,000-object heap with the node's imports: 60-61 ms
    # on the 2-core development VM) and of the 20 ms a reflex needs.
    assert max(durations) < min(0.2 * full_s, 5e-3), (durations, full_s)
    assert sum(freed) >= len(made) - ArmNode.COLLECT_EVERY_TICKS  # the loop's cycles freed
