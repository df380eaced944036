"""The arm node against a hostile peer on its (unauthenticated, loopback) network: the sim node
in its own process, the holder and the attacker in their own Zenoh sessions. Nothing the
attacker sends may move the arm, command it, end the holder's lease, lock the holder out,
or end the node; everything it sends is counted."""

import time

import numpy as np
import pytest
import zenoh

from helpers import node_publisher, query_reply, start_sim_node, wait_until
from mori.net.codec import (
    COMMANDS,
    STATUS_COUNTERS,
    CommandMsg,
    GripperTargetMsg,
    SceneResetMsg,
    TargetMsg,
)
from mori.net.zenoh_session import free_port, open_session
from mori.node.arm_client import ZenohArm
from mori.tools.fuzz_node import Fuzzer, expected_received, fuzz_messages

NO_COUNT = ("received", "dropped", "lost_cycles")
KINDS = ("gripper", "target")


@pytest.fixture
def node():
    port = free_port()
    proc, line = start_sim_node(port=port)
    assert "serving" in line
    yield port
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture
def holder(node):
    """A client holding the lease on an enabled arm."""
    session = open_session(connect=node, require_peer_s=10)
    arm = ZenohArm(session)
    arm.wait_state(10)
    assert arm.acquire().ok and arm.command("enable").ok
    yield arm
    arm.close()
    session.close()


@pytest.fixture
def attacker(node):
    session = open_session(connect=node, require_peer_s=10)
    yield session
    session.close()


def _settled(arm, more_than: int):
    """The first status whose ``received`` exceeds ``more_than``, then one more (all counted)."""
    wait_until(lambda: arm.wait_status().counter("received") > more_than)
    return arm.wait_status()


def _counted(before, after):
    return {k: after.counter(k) - before.counter(k) for k in STATUS_COUNTERS}


def _hold(arm, p, q, seconds):
    """The holder keeps the arm tracking p, q (under hold_after_ms) for ``seconds``."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        arm.send_target(p, q)
        time.sleep(0.05)
    arm.poll()


def test_a_peer_that_copies_the_holders_id_cannot_move_command_or_take_the_arm(holder, attacker):
    arm = holder
    p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
    width0 = arm.state.gripper_width
    before = arm.wait_status()
    victim = arm.state.holder  # published in every state message
    assert victim == arm.client
    keys = arm.keys
    targets, grippers = (
        node_publisher(attacker, keys["target"]),
        node_publisher(attacker, keys["gripper"]),
    )
    goal = tuple(p0 + [0.025, 0, 0])
    rng = np.random.default_rng(0)
    for seq in (1, 2, 3, 100, 2**63, 2**64 - 1):
        for key in (bytes(16), rng.bytes(16)):  # no key, a guessed key
            targets.put(TargetMsg(victim, seq, time.time(), goal, tuple(q0)).encode(key))
            grippers.put(GripperTargetMsg(victim, seq, 0.0, 0.1).encode(key))
    sent = 24
    replies = []
    for name in ("enable", "home", "stop", "release", "recover"):
        for seq in (1, 2**64 - 1):
            cmd = CommandMsg(COMMANDS.index(name), victim, seq).encode(rng.bytes(16))
            replies.append(query_reply(attacker, f"{keys['cmd']}/{name}", cmd))
    reset = SceneResetMsg(victim, 1, 7).encode(rng.bytes(16))
    replies.append(query_reply(attacker, keys["reset"], reset))
    # acquire under the holder's id (its token is live): refused, the lease is held.
    acquire = CommandMsg(COMMANDS.index("acquire"), victim).encode()
    replies.append(query_reply(attacker, f"{keys['cmd']}/acquire", acquire))
    assert not any(r.ok for r in replies) and all(r.key == bytes(16) for r in replies)
    _hold(arm, p0, q0, 0.5)
    after = _settled(arm, before.counter("received") + sent + len(replies))
    delta = _counted(before, after)
    assert delta["forged"] == sent + len(replies) - 1
    assert delta["not_holder"] == 1  # the acquire
    assert np.linalg.norm(arm.tcp_pos - p0) < 1e-3  # the arm never moved
    assert abs(arm.state.gripper_width - width0) < 1e-3
    assert arm.state.holder == arm.client
    # The holder's own next targets are not "replays": the forged 2**64 - 1 advanced nothing.
    assert arm.command("enable").ok  # (the checks above may outlast stop_after_ms)
    for k in range(20):
        arm.send_target(p0 + [0.0005 * (k + 1), 0, 0], q0)
        time.sleep(0.02)
    time.sleep(0.3)
    arm.poll()
    assert arm.tcp_pos[0] - p0[0] == pytest.approx(0.01, abs=2e-3)
    assert _counted(before, arm.wait_status())["replayed"] == 0


def test_client_id_zero_commands_nothing_when_no_one_holds_the_lease(node, attacker):
    watcher = ZenohArm(attacker)
    watcher.wait_state(10)
    p0, width0 = watcher.tcp_pos.copy(), watcher.state.gripper_width
    assert watcher.state.holder == 0
    before = watcher.wait_status()
    keys = watcher.keys
    replies = [
        query_reply(
            attacker, f"{keys['cmd']}/{name}", CommandMsg(COMMANDS.index(name), 0, 1).encode()
        )
        for name in ("acquire", "enable", "home", "release")
    ]
    grippers = node_publisher(attacker, keys["gripper"])
    grippers.put(GripperTargetMsg(0, 1, 0.0, 0.1).encode(bytes(16)))
    time.sleep(0.5)
    after = _settled(watcher, before.counter("received") + 4)
    assert not any(r.ok for r in replies)
    delta = _counted(before, after)
    assert delta["range"] == 1 and delta["not_holder"] == 4  # acquire: id 0 names no client
    assert delta["accepted"] == 0
    assert np.linalg.norm(watcher.tcp_pos - p0) < 1e-4
    assert abs(watcher.state.gripper_width - width0) < 1e-4
    watcher.close()


def test_sniffed_gripper_and_target_messages_replayed_are_refused(holder, attacker):
    arm = holder
    p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
    # What a packet capture sees: the holder's own puts, byte for byte.
    ring = zenoh.handlers.RingChannel
    sniff = {
        k: arm.session.declare_subscriber(arm.keys[k], ring(16)) for k in ("gripper", "target")
    }
    arm.move_gripper(0.02)
    _hold(arm, p0 + [0.01, 0, 0], q0, 1.0)  # the fingers close to 2 cm
    assert arm.state.gripper_width < 0.03
    arm.move_gripper(0.08)
    _hold(arm, p0 + [0.01, 0, 0], q0, 1.0)  # open again
    assert arm.state.gripper_width > 0.07
    captured = {k: [] for k in sniff}
    for k, sub in sniff.items():
        while (sample := sub.try_recv()) is not None:
            captured[k].append(sample.payload.to_bytes())
    before = arm.wait_status()
    grippers, targets = (
        node_publisher(attacker, arm.keys["gripper"]),
        node_publisher(attacker, arm.keys["target"]),
    )
    assert arm.command("enable").ok  # (the capture may outlast stop_after_ms)
    grippers.put(captured["gripper"][0])  # "close to 2 cm", replayed
    targets.put(captured["target"][0])  # the first target, at p0 + 1 cm
    _hold(arm, p0, q0, 1.0)  # the holder moves back to p0 meanwhile
    delta = _counted(before, arm.wait_status())
    assert delta["replayed"] == 2, {k: v for k, v in delta.items() if v}
    assert arm.state.gripper_width > 0.07  # never closed again
    assert np.linalg.norm(arm.tcp_pos - p0) < 2e-3, {k: v for k, v in delta.items() if v}


def test_a_refused_message_does_not_advance_the_sequence_and_worst_values_never_end_the_node(
    holder, attacker
):
    arm = holder
    p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
    assert arm.command("enable").ok
    before = arm.wait_status()
    # The holder's own target, signed, with seq 2**64 - 1 and outside the workspace.
    arm.seq = 2**64 - 2
    arm.send_target(p0 + [0, 0, -0.6], q0)
    arm.seq = 0
    for k in range(10):
        arm.send_target(p0 + [0.001 * (k + 1), 0, 0], q0)
        time.sleep(0.02)
    _hold(arm, p0 + [0.01, 0, 0], q0, 0.3)
    delta = _counted(before, arm.wait_status())
    assert delta["range"] == 1 and delta["replayed"] == 0
    assert arm.tcp_pos[0] - p0[0] == pytest.approx(0.01, abs=2e-3)
    # The worst value in every field of every message, signed by the holder (so the node's
    # checks past the MAC see them): each sequence number stale, too far ahead, or next.
    key = arm._key
    worst_ints = (0, 2**32 - 1, 2**64 - 1)
    worst_floats = (np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324)
    pub = node_publisher(arm.session, arm.keys["target"])
    grip = node_publisher(arm.session, arm.keys["gripper"])
    sent = 0

    def seqs(stream_seq):
        return (0, 2**64 - 1, stream_seq + 1)

    for f in worst_floats:
        for seq in seqs(arm.seq):
            pub.put(TargetMsg(arm.client, seq, f, (f, f, f), (1.0, 0, 0, 0)).encode(key))
            pub.put(TargetMsg(arm.client, seq, 0.0, (0.4, 0, 0.3), (f, f, f, f)).encode(key))
            sent += 2
        arm.seq += 1
        for seq in seqs(arm._gripper_seq):
            grip.put(GripperTargetMsg(arm.client, seq, f, f).encode(key))
            sent += 1
        arm._gripper_seq += 1
    for client in (0, 2**32 - 1, arm.client):
        for seed in worst_ints:
            reset = SceneResetMsg(client, 2**64 - 1, seed).encode(key)
            assert not query_reply(arm.session, arm.keys["reset"], reset).ok
            sent += 1
        for command in range(len(COMMANDS)):  # acquire included: the lease is held
            cmd = CommandMsg(command, client, 2**64 - 1).encode(key)
            assert not query_reply(arm.session, f"{arm.keys['cmd']}/{COMMANDS[command]}", cmd).ok
            sent += 1
    _hold(arm, p0 + [0.01, 0, 0], q0, 0.3)
    after = _settled(arm, before.counter("received") + sent)
    assert after.counter("errors") == 0
    delta = _counted(before, after)
    others = sum(v for k, v in delta.items() if k not in NO_COUNT)
    assert others == delta["received"]  # every message counted once
    # The node lives, still tracks and still takes the holder's targets.
    assert arm.state.holder == arm.client
    assert arm.command("enable").ok
    arm.send_target(p0, q0)
    _hold(arm, p0, q0, 0.5)
    assert np.linalg.norm(arm.tcp_pos - p0) < 2e-3


def test_a_fuzzed_flood_is_counted_whole_and_executes_nothing(holder, attacker):
    """2500 random and mutated messages (puts that wait for the node, no loss): every one is
    counted; none is executed; the arm does not move."""
    arm = holder
    p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
    sniffed = {"target": [TargetMsg(arm.client, 1, 0.0, tuple(p0), tuple(q0)).encode(arm._key)]}
    arm.seq = 1
    messages = fuzz_messages(np.random.default_rng(3), "fr3", arm.client, sniffed, 2500)
    fuzzer = Fuzzer(attacker, "fr3")
    assert arm.command("enable").ok  # (the set-up may outlast stop_after_ms)
    before = arm.wait_status()
    holder_targets, t_hold = 0, 0.0
    for msg in messages:
        fuzzer.send(msg)
        if time.monotonic() - t_hold > 0.05:
            arm.send_target(p0, q0)
            holder_targets, t_hold = holder_targets + 1, time.monotonic()
    fuzzer.close()
    want = expected_received(messages, arm.client) + holder_targets
    after = _settled(arm, before.counter("received") + want - 1)
    delta = _counted(before, after)
    assert delta["received"] == want
    assert sum(v for k, v in delta.items() if k not in NO_COUNT) == want
    assert delta["accepted"] == holder_targets and delta["errors"] == 0
    assert fuzzer.ok_replies == 0
    assert np.linalg.norm(arm.tcp_pos - p0) < 1e-3 and arm.state.holder == arm.client
