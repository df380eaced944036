"""Spacemouse interventions over two real Zenoh sessions on loopback."""

import dataclasses
import socket
import struct
import threading
import time

import numpy as np
import pytest
from pointmass import PointMassGrasp

from mori.drivers.spacemouse import HidSpacemouse
from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError
from mori.hil.intervention import (
    InterventionConfig,
    InterventionSwitch,
    InterventionWrapper,
    SpacemouseReceiver,
)
from mori.net.codec import (
    BUTTON_CLOSE,
    BUTTON_OPEN,
    DecodeError,
    SpacemouseMsg,
    decode_spacemouse,
    spacemouse_key,
)
from mori.net.zenoh_session import free_port, open_session, wait_for_subscriber
from mori.tasks import make_task
from mori.tools.spacemouse_node import SpacemouseNodeConfig, run_node

# Pins the v1 wire format: a change here breaks every deployed spacemouse node.
GOLDEN = SpacemouseMsg((0.5, -0.25, 1.0, 0.0, -1.0, 0.125), BUTTON_CLOSE, 0xDEADBEEF, 7, 1.5e9)
GOLDEN_HEX = (
    "534d0101efbeadde0700000000000000000000c00b5ad641"
    "0000003f000080be0000803f00000000000080bf0000003e"
)


def test_the_codec_matches_its_golden_bytes_and_refuses_bad_messages():
    assert GOLDEN.encode().hex() == GOLDEN_HEX
    assert decode_spacemouse(bytes.fromhex(GOLDEN_HEX)) == GOLDEN
    good = GOLDEN.encode()
    bad = {
        "malformed": [good[:-1], good + b"\0", b"\0\0" + good[2:]],
        "version": [good[:2] + b"\x02" + good[3:]],
        "nonfinite": [GOLDEN.__class__((np.nan, 0, 0, 0, 0, 0), 0, 1, 1, 1.0).encode()],
        "range": [
            GOLDEN.__class__((1.01, 0, 0, 0, 0, 0), 0, 1, 1, 1.0).encode(),
            good[:3] + b"\x04" + good[4:],
        ],
    }
    for reason, payloads in bad.items():
        for payload in payloads:
            with pytest.raises(DecodeError) as err:
                decode_spacemouse(payload)
            assert err.value.reason == reason


class _Link:
    """A publisher session and a receiver session on loopback, routes established."""

    def __init__(self) -> None:
        config = InterventionConfig()
        port = free_port()
        self.pub_session = open_session(listen=port)
        self.sub_session = open_session(connect=port)
        self.receiver = SpacemouseReceiver(self.sub_session, config)
        self.pub = self.pub_session.declare_publisher(spacemouse_key(config.name))
        assert wait_for_subscriber(self.pub), "no route to the subscriber"
        self.seq = 0

    def send(self, twist=(0, 0, 0, 0, 0, 0), buttons=0, *, seq=None, stamp=None, raw=None):
        if raw is None:
            self.seq = self.seq + 1 if seq is None else seq
            msg = SpacemouseMsg(
                tuple(map(float, twist)),
                buttons,
                42,
                self.seq,
                time.time() if stamp is None else stamp,
            )
            raw = msg.encode()
        self.pub.put(raw)
        return (42, self.seq)

    def close(self):
        self.receiver.close()
        self.pub.undeclare()
        self.sub_session.close()
        self.pub_session.close()


@pytest.fixture
def link():
    lk = _Link()
    yield lk
    lk.close()


def _wait_counted(receiver, key, value, timeout=2.0):
    deadline = time.monotonic() + timeout
    while receiver.counters[key] < value:
        assert time.monotonic() < deadline, f"{key} stayed at {receiver.counters[key]}"
        receiver.poll()
        time.sleep(0.001)


def test_a_stream_takes_over_within_one_policy_step_and_the_buttons_drive_the_gripper(link):
    env = InterventionWrapper(Fr3Env(make_task("drawer")), link.receiver)
    try:
        env.reset(seed=0)
        policy = np.array([0.3, 0, 0, 0, 0, 0, 1.0], np.float32)
        _, _, _, _, info = env.step(policy)
        assert not info["intervened"]
        np.testing.assert_array_equal(info["executed_action"], policy)
        # Published before the next step: that step executes it.
        _wait_counted(link.receiver, "accepted", 0)
        until = link.send((0.0, 0.6, 0.0, 0.0, 0.0, -0.02), BUTTON_CLOSE)
        link.receiver.poll(until=until)
        _, _, _, _, info = env.step(policy)
        assert info["intervened"] and info["intervention_event"] == "start"
        # The dead-band zeroes the tiny rotation; the close button commands -1.
        np.testing.assert_allclose(info["executed_action"], [0, 0.6, 0, 0, 0, 0, -1], atol=1e-6)
        np.testing.assert_array_equal(info["policy_action"], policy)
        assert info["human_input"]
        link.receiver.poll(until=link.send((0, 0, 0, 0, 0, 0), BUTTON_OPEN))
        _, _, _, _, info = env.step(policy)
        assert info["intervened"] and info["human_input"] and info["executed_action"][6] == 1.0
        # The device at rest: the switch holds the arm still for hold_s, and says this step
        # is no correction (the learner must not imitate it).
        link.receiver.poll(until=link.send())
        _, _, _, _, info = env.step(policy)
        assert info["intervened"] and not info["human_input"]
        np.testing.assert_array_equal(info["executed_action"], np.zeros(7))
    finally:
        env.close()


def test_release_after_the_hold_time_and_a_lost_stream_ends_at_once(link):
    cfg = link.receiver.config
    switch = InterventionSwitch(cfg)
    link.receiver.poll(until=link.send((0.5, 0, 0, 0, 0, 0)))
    action, event = switch.update(link.receiver, now=10.0)
    assert event == "start" and action[0] == pytest.approx(0.5)
    # Input stops (the device at rest): held for hold_s of environment time, then released.
    link.receiver.poll(until=link.send())
    for now in (10.1, 10.0 + 0.99 * cfg.hold_s):
        action, event = switch.update(link.receiver, now=now)
        assert action is not None and event == "" and not np.any(action)
    action, event = switch.update(link.receiver, now=10.0 + cfg.hold_s + 0.1)
    assert action is None and event == "end:released"
    # A publisher that vanishes mid-intervention: the intervention ends without the hold.
    link.receiver.poll(until=link.send((0, 0, -0.7, 0, 0, 0)))
    assert switch.update(link.receiver, now=20.0)[1] == "start"
    link.pub.undeclare()
    link.pub = link.pub_session.declare_publisher("mori/unused")
    time.sleep(cfg.stream_timeout_s + 0.05)
    link.receiver.poll()
    action, event = switch.update(link.receiver, now=20.01)
    assert action is None and event == "end:stream_lost"


def test_malformed_stale_out_of_range_and_replayed_messages_are_counted_never_executed(link):
    switch = InterventionSwitch(link.receiver.config)
    link.receiver.poll(until=link.send((0, 0, 0, 0, 0, 0), seq=100))
    link.send(raw=b"\x00" * 7)
    link.send(raw=SpacemouseMsg((0.9, 0, 0, 0, 0, 0), 0, 42, 101, time.time()).encode()[:-4])
    link.send((0.9, 0, 0, 0, 0, 0), seq=102, stamp=time.time() - 5.0)
    raw = bytearray(SpacemouseMsg((0.9, 0, 0, 0, 0, 0), 0, 42, 103, time.time()).encode())
    raw[24:28] = struct.pack("<f", 3.0)
    link.send(raw=bytes(raw))
    raw[24:28] = struct.pack("<f", float("nan"))
    link.send(raw=bytes(raw))
    link.send((0.9, 0, 0, 0, 0, 0), seq=100)  # a replay of an old sequence number
    for key, n in (("malformed", 2), ("stale", 1), ("range", 1), ("nonfinite", 1), ("replayed", 1)):
        _wait_counted(link.receiver, key, n)
    assert link.receiver.counters["accepted"] == 1
    action, event = switch.update(link.receiver, now=0.0)
    assert action is None and event == ""  # only the idle message got through


def test_one_message_with_a_huge_sequence_number_cannot_lock_the_person_out(link):
    """A peer publishes one idle message under the device's source id with seq 2**64 - 1;
    the person's 30 real inputs that follow still arrive and take over."""
    attacker = link.pub_session.declare_publisher(spacemouse_key(link.receiver.config.name))
    assert wait_for_subscriber(attacker)
    link.receiver.poll(until=link.send((0, 0, 0, 0, 0, 0), seq=1))
    attacker.put(SpacemouseMsg((0.0,) * 6, 0, 42, 2**64 - 1, time.time()).encode())
    _wait_counted(link.receiver, "accepted", 2)
    switch = InterventionSwitch(link.receiver.config)
    for k in range(30):
        link.receiver.poll(until=link.send((0.5, 0, 0, 0, 0, 0), seq=2 + k))
        action, _ = switch.update(link.receiver, now=0.1 * k)
        assert action is not None and action[0] == pytest.approx(0.5)
    assert link.receiver.counters["accepted"] == 32 and link.receiver.counters["replayed"] == 0
    # An exact copy of an accepted message is still a replay; a restarted publisher under the
    # same source id (its numbers from 1 again) is accepted once its old numbers leave the
    # replay window.
    link.send((0.5, 0, 0, 0, 0, 0), seq=10)
    _wait_counted(link.receiver, "replayed", 1)
    receiver = link.receiver
    receiver.replay_window_s = 0.05
    time.sleep(0.06)
    assert receiver.accept(SpacemouseMsg((0.0,) * 6, 0, 42, 1, time.time()).encode()) is not None
    attacker.undeclare()


def test_the_steps_a_person_drives_lengthen_the_episode_by_at_most_the_allowance(link):
    """The task's limit counts the policy's steps; a person's steps add one each, up to
    ``person_time_steps``; an autonomous (evaluation) episode keeps the task's limit."""
    link.receiver.config = dataclasses.replace(link.receiver.config, person_time_steps=3)
    task = make_task("drawer")
    task.max_steps = 4
    env = InterventionWrapper(Fr3Env(task), link.receiver)
    policy = np.zeros(7, np.float32)

    def episode(person_from: int | None) -> tuple[int, list[bool]]:
        env.reset(seed=0)
        driven = []
        for step in range(1, 20):
            pushing = person_from is not None and step >= person_from
            link.receiver.poll(until=link.send((0.2 * pushing, 0, 0, 0, 0, 0)))
            _, _, terminated, truncated, info = env.step(policy)
            driven.append(info["intervened"])
            if terminated or truncated:
                assert info["end"] == "time_limit"
                return step, driven
        raise AssertionError("no time limit")

    try:
        assert episode(None) == (4, [False] * 4)
        # The person drives from the 2nd step on: 3 extra steps are all there is.
        assert episode(2) == (7, [False] + [True] * 6)
        # The person comes at the last step the task allows: their steps go on to the limit.
        assert episode(4) == (7, [False] * 3 + [True] * 4)
        env.enabled = False  # evaluation: nobody intervenes, the task's limit
        assert episode(2) == (4, [False] * 4)
    finally:
        env.close()
    with pytest.raises(ConfigError, match="extra_steps"):
        InterventionWrapper(PointMassGrasp(), link.receiver)


def test_the_receiver_remembers_a_bounded_number_of_sources(link):
    receiver = link.receiver
    now = time.time()
    for source in range(20_000):
        receiver.accept(SpacemouseMsg((0.0,) * 6, 0, source, 1, now).encode(), now_unix=now)
    assert receiver.counters["accepted"] == 20_000
    assert len(receiver._sources) == receiver.MAX_SOURCES
    assert receiver.counters["evicted"] == 20_000 - receiver.MAX_SOURCES
    for seq in range(2 * receiver.MAX_SEEN):  # one source's window is bounded too
        receiver.accept(SpacemouseMsg((0.0,) * 6, 0, 7, seq + 10, now).encode(), now_unix=now)
    assert len(receiver._sources[7].seen) == receiver.MAX_SEEN


def test_the_spacemouse_node_publishes_device_reports_at_its_rate():
    """The node's real loop over a socket pair that delivers HID reports one per read."""
    port = free_port()
    node_session = open_session(listen=port)
    sub_session = open_session(connect=port)
    receiver = SpacemouseReceiver(sub_session, InterventionConfig())
    dev, host = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    mouse = HidSpacemouse(fd=dev.fileno())
    # Device frame: push forward (y = -350, away from the user) and press the left button.
    host.send(b"\x01" + struct.pack("<6h", 0, -350, 0, 0, 0, 175))
    host.send(b"\x03\x01\x00")
    result = {}
    thread = threading.Thread(
        target=lambda: result.update(
            run_node(mouse, node_session, SpacemouseNodeConfig(rate_hz=100), duration_s=1.0)
        )
    )
    thread.start()
    thread.join()
    receiver.poll()
    try:
        assert result["rate_hz"] >= 50 and result["reports"] == 2
        assert receiver.counters["accepted"] >= 40  # routes take a moment to appear
        msg = receiver.latest
        # Away from the user is base -x; device yaw +0.5 (z down) is base -0.5 about z.
        np.testing.assert_allclose(msg.twist, [-1.0, 0, 0, 0, 0, -0.5], atol=1e-6)
        assert msg.buttons == BUTTON_CLOSE
    finally:
        receiver.close()
        host.close()
        dev.close()
        sub_session.close()
        node_session.close()
