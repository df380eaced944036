"""`ZenohArm`: a client of the FR3 node (:mod:`mori.node.arm_node`) over Zenoh."""

from __future__ import annotations

import secrets
import time

import numpy as np
import zenoh

from mori.errors import DriverError
from mori.net.codec import (
    COMMANDS,
    MODES,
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
from mori.node.arm_node import arm_keys


class ZenohArm:
    """Holds a lease (its liveliness token and the key the node returned to ``acquire``) on
    the node and streams signed targets to it."""

    def __init__(self, session: zenoh.Session, name: str = "fr3", client: int | None = None):
        self.session = session
        self.keys = k = arm_keys(name)
        self.client = client or secrets.randbits(31) + 1
        self._token = session.liveliness().declare_token(f"{k['lease']}/{self.client}")
        ring = zenoh.handlers.RingChannel
        self._state = session.declare_subscriber(k["state"], ring(8))
        self._status = session.declare_subscriber(k["status"], ring(8))
        self._scene = session.declare_subscriber(k["scene"], ring(8))
        self._target = session.declare_publisher(k["target"])
        self._gripper = session.declare_publisher(k["gripper"])
        self._key: bytes | None = None
        """The lease key, from the node's reply to ``acquire`` (never on the wire again)."""
        self.seq = 0
        self._gripper_seq = 0
        self._command_seq = 0
        self.state: ArmStateMsg | None = None
        self.status: StatusMsg | None = None
        self.scene: SceneStateMsg | None = None
        self.refused = 0
        """Messages from the node this build could not decode (another version)."""

    @property
    def holds_lease(self) -> bool:
        return self._key is not None

    def _lease_key(self) -> bytes:
        if self._key is None:
            raise DriverError("acquire the arm's lease first (this client holds no lease key)")
        return self._key

    def _query(self, key: str, payload: bytes, what: str, timeout_s: float) -> CommandReply:
        for reply in self.session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                return CommandReply.decode(reply.ok.payload.to_bytes())
        raise DriverError(
            f"no reply to {what} from the arm node at {key} within {timeout_s} s: the node is "
            "unreachable, or its access control refused this session"
        )

    def command(self, name: str, timeout_s: float = 2.0) -> CommandReply:
        """Send a command (``acquire`` takes the lease: see :meth:`acquire`)."""
        if name not in COMMANDS:
            raise ValueError(f"unknown command {name!r}; known: {COMMANDS}")
        if name == "acquire":
            payload = CommandMsg(COMMANDS.index(name), self.client).encode()
        else:
            key = self._lease_key()
            self._command_seq += 1
            payload = CommandMsg(COMMANDS.index(name), self.client, self._command_seq).encode(key)
        reply = self._query(f"{self.keys['cmd']}/{name}", payload, repr(name), timeout_s)
        if name == "acquire" and reply.ok:
            self._key = reply.key
            self.seq = self._gripper_seq = self._command_seq = 0  # a new lease: new sequences
        if name == "release" and reply.ok:
            self._key = None
        return reply

    def reset_scene(self, seed: int, timeout_s: float = 5.0) -> CommandReply:
        """A new episode's simulated scene drawn from ``seed`` (the node stops; enable)."""
        key = self._lease_key()
        self._command_seq += 1
        payload = SceneResetMsg(self.client, self._command_seq, seed).encode(key)
        return self._query(self.keys["reset"], payload, "a scene reset", timeout_s)

    def acquire(self, timeout_s: float = 5.0) -> CommandReply:
        """Take the lease (retrying while the node has not yet seen this client's token).

        If the node says this very client holds the lease, an earlier reply (and its key) was
        lost: the client drops its token (the node ends that lease) and tries again under a
        new id.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                reply = self.command("acquire", timeout_s=1.0)
            except DriverError:
                reply = None
            if reply is not None and reply.ok:
                return reply
            if reply is not None and reply.text == f"the lease is held by {self.client}":
                self._new_identity()
            elif reply is not None and "held by" in reply.text:
                return reply
            if time.monotonic() > deadline:
                raise DriverError(f"could not acquire the arm: {reply}")
            time.sleep(0.05)

    def _new_identity(self) -> None:
        self._token.undeclare()
        self.client = secrets.randbits(31) + 1
        self._token = self.session.liveliness().declare_token(f"{self.keys['lease']}/{self.client}")

    def send_target(self, pos, quat_xyzw) -> int:
        key = self._lease_key()
        self.seq += 1
        msg = TargetMsg(
            self.client,
            self.seq,
            time.time(),
            tuple(float(v) for v in pos),
            tuple(float(v) for v in quat_xyzw),
        )
        self._target.put(msg.encode(key))
        return self.seq

    def move_gripper(self, width: float, speed: float = 0.1) -> None:
        key = self._lease_key()
        self._gripper_seq += 1
        msg = GripperTargetMsg(self.client, self._gripper_seq, width, speed)
        self._gripper.put(msg.encode(key))

    def poll(self) -> ArmStateMsg | None:
        """Drain the state, status and scene channels; returns the newest state."""
        for channel, decode, attr in (
            (self._state, ArmStateMsg.decode, "state"),
            (self._status, StatusMsg.decode, "status"),
            (self._scene, SceneStateMsg.decode, "scene"),
        ):
            sample = channel.try_recv()
            while sample is not None:
                try:
                    setattr(self, attr, decode(sample.payload.to_bytes()))
                except DecodeError:
                    self.refused += 1  # a node of another version
                sample = channel.try_recv()
        return self.state

    def wait_state(self, timeout_s: float = 5.0) -> ArmStateMsg:
        deadline = time.monotonic() + timeout_s
        while self.poll() is None:
            if time.monotonic() > deadline:
                raise DriverError(
                    f"no state from the arm node on {self.keys['state']} within {timeout_s} s: "
                    "the node is not running, unreachable, or its access control refused "
                    "this session"
                )
            time.sleep(0.005)
        return self.state

    def wait_status(self, after_seq: int | None = None, timeout_s: float = 5.0) -> StatusMsg:
        """The first status with a sequence number above ``after_seq``; by default one the
        node published after this call (two past the newest received: the next may already
        have been on its way)."""
        if after_seq is None:
            self.poll()
            after_seq = (-1 if self.status is None else self.status.seq) + 1
        deadline = time.monotonic() + timeout_s
        while self.poll() is None or self.status is None or self.status.seq <= after_seq:
            if time.monotonic() > deadline:
                raise DriverError(
                    f"no status from the arm node on {self.keys['status']} within {timeout_s} s"
                )
            time.sleep(0.005)
        return self.status

    @property
    def mode(self) -> str | None:
        return None if self.state is None else MODES[self.state.mode]

    @property
    def tcp_pos(self) -> np.ndarray:
        return np.asarray(self.state.tcp_pos)

    def close(self) -> None:
        self._token.undeclare()
        for h in (self._state, self._status, self._scene):
            h.undeclare()
        self._target.undeclare()
        self._gripper.undeclare()
