"""`mori bench node --fuzz N`: random and mutated messages at every input of a sim node.

A node process runs the simulated arm; a holder client acquires the lease, enables the arm and
keeps it tracking its own hold target (so anything that got through would move it); its real
targets and gripper targets are recorded byte for byte as a packet capture would see them.
Then ``n`` messages go to every input the node has, from a session that never held the lease: random
bytes, structurally valid messages with random or extreme fields under random and the
holder's client ids and random keys, the sniffed messages replayed, bit-flipped, truncated and
with fields rewritten, commands at their own and at other keys, and liveliness tokens under
malformed and extreme client ids. Puts use blocking congestion control, so every message
reaches the node and the count can be checked against what was sent.

Reported: what was sent per input, what the node counted as received and by reason, how many
were executed (the node's ``accepted`` beyond the holder's own), and the largest TCP motion
and commanded torque seen while the fuzz ran.
"""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from mori.net.codec import (
    ARM_VERSION,
    COMMAND_MAGIC,
    COMMANDS,
    GRIPPER_MAGIC,
    MAC_SIZE,
    REFUSALS,
    RESET_MAGIC,
    STATUS_COUNTERS,
    TARGET_MAGIC,
    sign,
)
from mori.net.zenoh_session import free_port, open_session, wait_for_subscriber
from mori.node.arm_client import ZenohArm
from mori.node.arm_node import arm_keys
from mori.tools.bench_node import spawn_node

EXTREME_FLOATS = (0.0, -0.0, 1.0, -1.0, 0.4, 1e308, -1e308, 5e-324, np.inf, -np.inf, np.nan)
EXTREME_INTS = (0, 1, 2, 2**31, 2**32 - 1, 2**63, 2**64 - 2, 2**64 - 1)
INPUTS = ("target", "gripper", "cmd", "reset", "lease")


@dataclass(frozen=True)
class FuzzMessage:
    input: str
    """target, gripper, cmd, reset or lease."""
    key: str
    """The key expression it is sent to (for a lease: the token's key)."""
    payload: bytes


def _int(rng: np.random.Generator, bits: int, holder: int) -> int:
    choice = rng.integers(4)
    if choice == 0:
        return holder & (2**bits - 1)
    if choice == 1:
        return int(EXTREME_INTS[rng.integers(len(EXTREME_INTS))]) & (2**bits - 1)
    return (
        int(rng.integers(0, 2**bits - 1, dtype=np.uint64))
        if bits == 64
        else int(rng.integers(0, 2**bits - 1))
    )


def _float(rng: np.random.Generator) -> float:
    if rng.random() < 0.5:
        return float(EXTREME_FLOATS[rng.integers(len(EXTREME_FLOATS))])
    return float(rng.normal(0.3, 0.3))


def _structured(rng: np.random.Generator, which: str, holder: int) -> bytes:
    """A message of the right size and layout with random or extreme fields and a key the
    sender made up (or none)."""
    version = ARM_VERSION if rng.random() < 0.9 else int(rng.integers(256))
    key = rng.bytes(16) if rng.random() < 0.7 else bytes(16)
    client, seq = _int(rng, 32, holder), _int(rng, 64, holder)
    if which == "target":
        floats = [_float(rng) for _ in range(8)]
        if rng.random() < 0.5:  # a unit quaternion, so the decoder passes it to the node
            floats[4:] = [1.0, 0.0, 0.0, 0.0]
        body = struct.pack("<HBBIQd3d4d", TARGET_MAGIC, version, 0, client, seq, *floats)
    elif which == "gripper":
        body = struct.pack(
            "<HBBIQdd", GRIPPER_MAGIC, version, 0, client, seq, _float(rng), _float(rng)
        )
    elif which == "cmd":
        command = int(rng.integers(len(COMMANDS) + 2))
        body = struct.pack("<HBBIQ", COMMAND_MAGIC, version, command, client, seq)
    else:
        body = struct.pack("<HBBIQQ", RESET_MAGIC, version, 0, client, seq, _int(rng, 64, holder))
    return sign(key, body) if rng.random() < 0.8 else body + bytes(MAC_SIZE)


def _mutated(rng: np.random.Generator, original: bytes) -> bytes:
    """A sniffed message replayed as it was or changed: a bit flipped, cut, extended, or its
    sequence number rewritten (the MAC left as it was)."""
    data = bytearray(original)
    choice = rng.integers(5)
    if choice == 0:
        return bytes(data)  # an exact replay
    if choice == 1:
        bit = int(rng.integers(8 * len(data)))
        data[bit // 8] ^= 1 << (bit % 8)
    elif choice == 2:
        return bytes(data[: int(rng.integers(len(data)))])
    elif choice == 3:
        return bytes(data) + rng.bytes(int(rng.integers(1, 16)))
    else:
        data[8:16] = struct.pack("<Q", _int(rng, 64, 0))
    return bytes(data)


def fuzz_messages(
    rng: np.random.Generator, name: str, holder: int, sniffed: dict[str, list[bytes]], n: int
) -> list[FuzzMessage]:
    """``n`` messages spread over every input of the node ``name``."""
    keys = arm_keys(name)
    inputs = INPUTS
    out = []
    for _ in range(n):
        which = inputs[rng.choice(len(inputs), p=(0.35, 0.2, 0.2, 0.1, 0.15))]
        if which == "lease":
            chunk = rng.choice(["0", "-1", "4294967296", "99999999999999999999", "abc", "٣",
                                str(holder), str(int(rng.integers(1, 2**31)))])  # fmt: skip
            out.append(FuzzMessage(which, f"{keys['lease']}/{chunk}", b""))
            continue
        kind = rng.integers(3)
        if kind == 0 or (kind == 2 and not sniffed.get(which)):
            payload = rng.bytes(int(rng.integers(0, 160)))
        elif kind == 1:
            payload = _structured(rng, which, holder)
        else:
            options = sniffed[which]
            payload = _mutated(rng, options[rng.integers(len(options))])
        if which == "cmd":
            # Its own key, another command's, an unknown one, or a wildcard over all.
            key = f"{keys['cmd']}/{rng.choice([*COMMANDS, 'reboot', '*'])}"
        else:
            key = {"target": keys["target"], "gripper": keys["gripper"], "reset": keys["reset"]}[
                which
            ]
        out.append(FuzzMessage(which, key, payload))
    return out


class Fuzzer:
    """Sends fuzz messages from its own session (it never holds the lease)."""

    QUERY_WINDOW = 8

    def __init__(self, session: zenoh.Session, name: str) -> None:
        self.session = session
        keys = arm_keys(name)
        block = zenoh.CongestionControl.BLOCK
        self._pubs = {
            k: session.declare_publisher(keys[k], congestion_control=block)
            for k in ("target", "gripper")
        }
        for pub in self._pubs.values():
            if not wait_for_subscriber(pub):
                raise RuntimeError("the node's subscribers did not appear")
        self._queries: list = []
        self.replies = 0
        self.ok_replies = 0

    def send(self, msg: FuzzMessage) -> None:
        if msg.input in self._pubs:
            self._pubs[msg.input].put(msg.payload)
        elif msg.input == "lease":
            token = self.session.liveliness().declare_token(msg.key)
            token.undeclare()
        else:
            self._queries.append(self.session.get(msg.key, payload=msg.payload, timeout=5.0))
            if len(self._queries) >= self.QUERY_WINDOW:
                self.drain()

    def drain(self) -> None:
        """Wait for the replies to the queries sent so far."""
        from mori.net.codec import CommandReply

        for handler in self._queries:
            for reply in handler:
                self.replies += 1
                if reply.ok is not None and CommandReply.decode(reply.ok.payload.to_bytes()).ok:
                    self.ok_replies += 1
        self._queries.clear()

    def close(self) -> None:
        self.drain()
        for pub in self._pubs.values():
            pub.undeclare()


def expected_received(messages: list[FuzzMessage], holder: int, name: str = "fr3") -> int:
    """What the node should count as received: one per put and query, two per lease token
    (its appearance and its end), none for a token under the holder's id (Zenoh reports a
    key's liveliness once, however many sessions declare it)."""
    lease = arm_keys(name)["lease"]
    return sum(
        (0 if m.key == f"{lease}/{holder}" else 2) if m.input == "lease" else 1 for m in messages
    )


def _flood(arm: ZenohArm, attacker: zenoh.Session, seconds: float) -> dict:
    """Garbage puts at the target key as fast as one thread can send them (Zenoh's default
    congestion control: what the sender's queue cannot take is dropped there) while the holder
    keeps tracking at 20 Hz; what the node counted and how many holder targets it applied."""
    import threading

    pub = attacker.declare_publisher(arm.keys["target"])
    wait_for_subscriber(pub)
    p, q = arm.tcp_pos.copy(), arm.state.tcp_quat
    before = arm.wait_status()
    stop, puts = threading.Event(), [0]

    def attack() -> None:
        junk = bytes(96)
        while not stop.is_set():
            pub.put(junk)
            puts[0] += 1

    thread = threading.Thread(target=attack)
    t0 = time.monotonic()
    thread.start()
    sent = 0
    while time.monotonic() - t0 < seconds:
        arm.send_target(p, q)
        sent += 1
        time.sleep(0.05)
    stop.set()
    thread.join()
    pub.undeclare()
    time.sleep(0.5)
    after = arm.wait_status()
    received = after.counter("received") - before.counter("received") - sent
    return {
        "flood_s": seconds,
        "flood_puts": puts[0],
        "flood_received": received,
        "flood_counted_malformed": after.counter("malformed") - before.counter("malformed"),
        "holder_targets_sent": sent,
        "holder_targets_applied": after.counter("accepted") - before.counter("accepted"),
    }


def run(n: int = 10_000, seed: int = 0, pacing: str = "sleep", flood_s: float = 0.0) -> dict:
    port = free_port()
    proc, _ = spawn_node(port, pacing=pacing)
    holder_session = open_session(connect=port, require_peer_s=10)
    attacker = open_session(connect=port, require_peer_s=10)
    arm = ZenohArm(holder_session)
    rng = np.random.default_rng(seed)
    try:
        arm.wait_state(10)
        if not (arm.acquire().ok and arm.command("enable").ok):
            raise RuntimeError("the holder could not take the arm")
        p_hold, q_hold = arm.tcp_pos.copy(), arm.state.tcp_quat
        # A packet capture's view of the holder's traffic: subscribers in the holder's own
        # session get its puts byte for byte (another peer would not: peers do not relay).
        subs = {
            k: holder_session.declare_subscriber(arm.keys[k], zenoh.handlers.RingChannel(64))
            for k in ("target", "gripper")
        }
        time.sleep(0.3)
        for k in range(10):  # the holder's real traffic, sniffed
            arm.send_target(p_hold, q_hold)
            if k % 5 == 0:
                arm.move_gripper(0.08)
            time.sleep(0.02)
        time.sleep(0.1)
        sniffed: dict[str, list[bytes]] = {}
        for k, sub in subs.items():
            while (sample := sub.try_recv()) is not None:
                sniffed.setdefault(k, []).append(sample.payload.to_bytes())
        messages = fuzz_messages(rng, "fr3", arm.client, sniffed, n)
        fuzzer = Fuzzer(attacker, "fr3")
        if not arm.command("enable").ok:  # the quiet while sniffing may have stopped it
            raise RuntimeError("the holder could not enable the arm again")
        before = arm.wait_status()  # one published after the enable
        holder_targets, tau_before = 0, float(np.max(np.abs(arm.state.tau)))
        motion, tau_max, t_hold = 0.0, 0.0, 0.0
        t0 = time.monotonic()
        for msg in messages:
            fuzzer.send(msg)
            now = time.monotonic()
            if now - t_hold > 0.05:  # the holder keeps the arm tracking its hold target
                arm.send_target(p_hold, q_hold)
                holder_targets += 1
                t_hold = now
                if arm.poll() is not None:
                    motion = max(motion, float(np.linalg.norm(arm.tcp_pos - p_hold)))
                    tau_max = max(tau_max, float(np.max(np.abs(arm.state.tau))))
        fuzzer.close()
        elapsed = time.monotonic() - t0
        want = before.counter("received") + expected_received(messages, arm.client) + holder_targets
        deadline = time.monotonic() + 30
        after = arm.wait_status(before.seq)
        while after.counter("received") < want and time.monotonic() < deadline:
            after = arm.wait_status(after.seq)
            motion = max(motion, float(np.linalg.norm(arm.tcp_pos - p_hold)))
        after = arm.wait_status(after.seq)  # the pending holder target applied
        delta = {k: after.counter(k) - before.counter(k) for k in STATUS_COUNTERS}
        refused = {k: v for k, v in delta.items() if v and k in REFUSALS}
        received = delta["received"] - holder_targets
        sent = expected_received(messages, arm.client)
        result = {
            "messages": n,
            "seed": seed,
            "sent_per_input": {i: sum(m.input == i for m in messages) for i in INPUTS},
            "fuzz_s": round(elapsed, 2),
            "received": received,
            "expected": sent,
            "counted_fraction": round(
                (sum(refused.values()) + delta["accepted"] + delta["tokens"] - holder_targets)
                / sent,
                6,
            ),
            "refused": refused,
            "executed": delta["accepted"] - holder_targets,
            "ok_replies": fuzzer.ok_replies,
            "sniffed": {k: len(v) for k, v in sniffed.items()},
            "holder_targets": holder_targets,
            "max_tcp_motion_mm": round(1e3 * motion, 3),
            "max_abs_tau_nm": round(tau_max, 3),
            "abs_tau_before_nm": round(tau_before, 3),
            "node_mode_at_end": after.mode,
            "lease_holder_unchanged": after.holder == arm.client,
        }
        if flood_s > 0:
            result.update(_flood(arm, attacker, flood_s))
    finally:
        arm.close()
        for s in (attacker, holder_session):
            s.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    node = json.loads(out.strip().splitlines()[-1])  # its loop over the whole run
    result["node_rate_hz"] = round(node["rate_hz"], 1)
    result["node_period_ms_p99"] = round(node["period_ms_p99"], 3)
    return result
