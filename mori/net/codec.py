"""The binary wire format of mori's Zenoh messages: little-endian, versioned, fixed size
(the scene state: a fixed head and a counted array).

Every message starts with a 2-byte magic and a 1-byte version; a decoder refuses any other
size, magic or version, and any non-finite or out-of-range value, with a :class:`DecodeError`
whose ``reason`` is the counter the receiver increments.

The arm node's messages (state, target, gripper target, status, command, scene state, scene
reset) follow at the end of this module; their layouts are the ``struct`` formats next to each
class.

Spacemouse twist, key ``mori/spacemouse/<name>/twist``, version 1, 48 bytes::

    offset  type     field
    0       u16      magic 0x4D53 ("SM" little-endian)
    2       u8       version (1)
    3       u8       buttons: bit 0 = close the gripper, bit 1 = open it
    4       u32      source: a random id per publisher run (a new id restarts ``seq``)
    8       u64      seq: +1 per message of this source
    16      f64      stamp: the publisher's Unix time, s
    24      6 x f32  twist [vx, vy, vz, wx, wy, wz] in the robot base frame, each in [-1, 1]
"""

from __future__ import annotations

import hmac
import json
import math
import struct
from dataclasses import dataclass

import numpy as np


class DecodeError(ValueError):
    """A message that must not be used; ``reason`` names why (a counter name)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


SPACEMOUSE_MAGIC = 0x4D53
SPACEMOUSE_VERSION = 1
_SPACEMOUSE = struct.Struct("<HBBIQd6f")
SPACEMOUSE_SIZE = _SPACEMOUSE.size
BUTTON_CLOSE = 1
BUTTON_OPEN = 2


def spacemouse_key(name: str = "default") -> str:
    return f"mori/spacemouse/{name}/twist"


@dataclass(frozen=True)
class SpacemouseMsg:
    twist: tuple[float, float, float, float, float, float]
    buttons: int
    source: int
    seq: int
    stamp: float

    def encode(self) -> bytes:
        return _SPACEMOUSE.pack(
            SPACEMOUSE_MAGIC,
            SPACEMOUSE_VERSION,
            self.buttons,
            self.source,
            self.seq,
            self.stamp,
            *self.twist,
        )

    @property
    def twist_array(self) -> np.ndarray:
        return np.array(self.twist, dtype=np.float64)


def decode_spacemouse(data: bytes) -> SpacemouseMsg:
    if len(data) != SPACEMOUSE_SIZE:
        raise DecodeError("malformed", f"{len(data)} bytes, expected {SPACEMOUSE_SIZE}")
    magic, version, buttons, source, seq, stamp, *twist = _SPACEMOUSE.unpack(data)
    if magic != SPACEMOUSE_MAGIC:
        raise DecodeError("malformed", f"magic {magic:#06x}")
    if version != SPACEMOUSE_VERSION:
        raise DecodeError("version", f"version {version}, this build reads {SPACEMOUSE_VERSION}")
    if not (math.isfinite(stamp) and all(math.isfinite(v) for v in twist)):
        raise DecodeError("nonfinite", "a non-finite stamp or twist")
    # f32 rounding of a value published as exactly 1.0 stays 1.0; allow nothing beyond it.
    if any(abs(v) > 1.0 for v in twist):
        raise DecodeError("range", f"twist {twist} outside [-1, 1]")
    if buttons & ~(BUTTON_CLOSE | BUTTON_OPEN):
        raise DecodeError("range", f"unknown button bits {buttons:#04x}")
    return SpacemouseMsg(tuple(twist), buttons, source, seq, stamp)


# -- the arm node protocol (see mori/node/arm_node.py for the key expressions) --

ARM_VERSION = 4
"""2: the state carries the estimated external torque; scene state and scene reset added.
3: the status counts the robot's cycles the loop missed (``lost_cycles``).
4: the lease is a secret key: the reply to ``acquire`` carries it, and every target, gripper
target, command and scene reset of the holder carries a sequence number and a MAC under it;
the status counts every message received and saturates."""
STATE_MAGIC, TARGET_MAGIC, GRIPPER_MAGIC, STATUS_MAGIC, COMMAND_MAGIC = (
    0x5341,  # "AS"
    0x5441,  # "AT"
    0x4741,  # "AG"
    0x5541,  # "AU"
    0x4341,  # "AC"
)
SCENE_MAGIC, RESET_MAGIC = 0x4F41, 0x5A41  # "AO", "AZ"
MODES = ("idle", "ready", "tracking", "holding", "stopped", "fault")
COMMANDS = ("acquire", "release", "enable", "stop", "recover", "home")
STATUS_COUNTERS = (
    "received",
    "accepted",
    "tokens",
    "malformed",
    "version",
    "nonfinite",
    "range",
    "replayed",
    "not_holder",
    "forged",
    "not_enabled",
    "step",
    "lead",
    "workspace",
    "rate",
    "dropped",
    "errors",
    "lost_cycles",
)
"""``received``: every message delivered to one of the node's inputs (targets, gripper
targets, commands, scene resets, lease tokens); each is counted once more: ``accepted``
(executed), ``tokens`` (a lease token's appearance or end, recorded) or the reason it was
refused. ``forged``: a message under the holder's id whose MAC is wrong. ``dropped``:
sequence numbers the holder skipped (lost on the way). ``errors``: a message whose handling
raised (the node goes on). Every counter saturates at 2**64 - 1."""
COUNTER_MAX = 2**64 - 1
NOT_REFUSALS = ("received", "accepted", "tokens", "dropped", "lost_cycles")
REFUSALS = tuple(k for k in STATUS_COUNTERS if k not in NOT_REFUSALS)
"""The counters of messages refused, one per reason."""

LEASE_KEY_SIZE = 16
"""Bytes of the lease key the node draws per ``acquire`` (``secrets.token_bytes``)."""
MAC_SIZE = 16
"""Bytes of HMAC-SHA256 (truncated) that end every signed message."""
NO_KEY = bytes(LEASE_KEY_SIZE)


def sign(key: bytes, body: bytes) -> bytes:
    """``body`` followed by its MAC under ``key`` (HMAC-SHA256, first ``MAC_SIZE`` bytes)."""
    return body + hmac.digest(key, body, "sha256")[:MAC_SIZE]


def authentic(key: bytes, data: bytes) -> bool:
    """Whether ``data`` ends with the MAC of the rest under ``key`` (constant-time compare)."""
    if len(data) <= MAC_SIZE:
        return False
    mac = hmac.digest(key, data[:-MAC_SIZE], "sha256")[:MAC_SIZE]
    return hmac.compare_digest(mac, data[-MAC_SIZE:])


_STATE = struct.Struct("<HBBIQd7d7d7d3d4dd7d")
_TARGET = struct.Struct(f"<HBBIQd3d4d{MAC_SIZE}x")
_GRIPPER = struct.Struct(f"<HBBIQdd{MAC_SIZE}x")
_STATUS = struct.Struct(f"<HBBIQd{len(STATUS_COUNTERS)}Q")
_COMMAND = struct.Struct(f"<HBBIQ{MAC_SIZE}x")
_SCENE_HEAD = struct.Struct("<HBBIdH")
_RESET = struct.Struct(f"<HBBIQQ{MAC_SIZE}x")
SCENE_MAX_VALUES = 1024


def _body(st: struct.Struct, *fields) -> bytes:
    """A signed message's bytes before its MAC (the struct's trailing pad is the MAC)."""
    return st.pack(*fields)[:-MAC_SIZE]


def _check(data: bytes, st: struct.Struct, magic: int, name: str) -> tuple:
    if len(data) != st.size:
        raise DecodeError("malformed", f"{name}: {len(data)} bytes, expected {st.size}")
    fields = st.unpack(data)
    if fields[0] != magic:
        raise DecodeError("malformed", f"{name}: magic {fields[0]:#06x}")
    if fields[1] != ARM_VERSION:
        raise DecodeError("version", f"{name}: version {fields[1]}, this build reads {ARM_VERSION}")
    return fields


def _finite(values, name: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise DecodeError("nonfinite", f"{name}: a non-finite value")


@dataclass(frozen=True)
class ArmStateMsg:
    """Node -> clients: the measured arm at ``time`` (node clock, s)."""

    mode: int
    holder: int
    """Client id holding the lease, 0 if none."""
    seq: int
    time: float
    q: tuple[float, ...]
    dq: tuple[float, ...]
    tau: tuple[float, ...]
    """Commanded torque without gravity, Nm."""
    tcp_pos: tuple[float, float, float]
    tcp_quat: tuple[float, float, float, float]
    """xyzw."""
    gripper_width: float
    tau_ext: tuple[float, ...] = (0.0,) * 7
    """Estimated external joint torque, Nm (the real FR3's tau_ext_hat_filtered)."""

    def encode(self) -> bytes:
        return _STATE.pack(
            STATE_MAGIC,
            ARM_VERSION,
            self.mode,
            self.holder,
            self.seq,
            self.time,
            *self.q,
            *self.dq,
            *self.tau,
            *self.tcp_pos,
            *self.tcp_quat,
            self.gripper_width,
            *self.tau_ext,
        )

    @staticmethod
    def decode(data: bytes) -> ArmStateMsg:
        f = _check(data, _STATE, STATE_MAGIC, "state")
        _finite(f[5:], "state")
        return ArmStateMsg(
            f[2], f[3], f[4], f[5], f[6:13], f[13:20], f[20:27], f[27:30], f[30:34], f[34],
            f[35:42],
        )  # fmt: skip


@dataclass(frozen=True)
class TargetMsg:
    """Client -> node: an absolute TCP target pose (base frame), latest wins; signed with the
    lease key."""

    client: int
    seq: int
    stamp: float
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    """xyzw, unit norm."""

    def encode(self, key: bytes) -> bytes:
        return sign(
            key,
            _body(_TARGET, TARGET_MAGIC, ARM_VERSION, 0, self.client, self.seq, self.stamp,
                  *self.pos, *self.quat),
        )  # fmt: skip

    @staticmethod
    def decode(data: bytes) -> TargetMsg:
        f = _check(data, _TARGET, TARGET_MAGIC, "target")
        _finite(f[5:], "target")
        quat = f[9:13]
        if abs(math.sqrt(sum(v * v for v in quat)) - 1.0) > 1e-3:
            raise DecodeError("nonfinite", f"target: quaternion {quat} is not unit")
        return TargetMsg(f[3], f[4], f[5], f[6:9], quat)


@dataclass(frozen=True)
class GripperTargetMsg:
    """Client -> node: a gripper width to move to; signed with the lease key."""

    client: int
    seq: int
    width: float
    """m."""
    speed: float
    """m/s."""

    def encode(self, key: bytes) -> bytes:
        body = _body(
            _GRIPPER, GRIPPER_MAGIC, ARM_VERSION, 0, self.client, self.seq, self.width, self.speed
        )
        return sign(key, body)

    @staticmethod
    def decode(data: bytes) -> GripperTargetMsg:
        f = _check(data, _GRIPPER, GRIPPER_MAGIC, "gripper")
        _finite(f[5:], "gripper")
        if not (0.0 <= f[5] <= 0.1 and 0.0 < f[6] <= 0.2):
            raise DecodeError("range", f"gripper: width {f[5]} m, speed {f[6]} m/s")
        return GripperTargetMsg(f[3], f[4], f[5], f[6])


@dataclass(frozen=True)
class StatusMsg:
    mode: int
    holder: int
    seq: int
    time: float
    counters: tuple[int, ...]
    """In the order of STATUS_COUNTERS."""

    def encode(self) -> bytes:
        counters = (min(max(int(v), 0), COUNTER_MAX) for v in self.counters)
        return _STATUS.pack(
            STATUS_MAGIC, ARM_VERSION, self.mode, self.holder, self.seq, self.time, *counters
        )

    @staticmethod
    def decode(data: bytes) -> StatusMsg:
        f = _check(data, _STATUS, STATUS_MAGIC, "status")
        return StatusMsg(f[2], f[3], f[4], f[5], tuple(f[6:]))

    def counter(self, name: str) -> int:
        return self.counters[STATUS_COUNTERS.index(name)]


@dataclass(frozen=True)
class CommandMsg:
    """A command query's payload; the node answers with a :class:`CommandReply`. Every
    command but ``acquire`` is signed with the lease key; ``acquire`` (there is no key yet)
    carries a zero MAC."""

    command: int
    client: int
    seq: int = 0
    """+1 per command or scene reset of this lease (one sequence for both)."""

    def encode(self, key: bytes = NO_KEY) -> bytes:
        body = _body(_COMMAND, COMMAND_MAGIC, ARM_VERSION, self.command, self.client, self.seq)
        return sign(key, body) if key != NO_KEY else body + bytes(MAC_SIZE)

    @staticmethod
    def decode(data: bytes) -> CommandMsg:
        f = _check(data, _COMMAND, COMMAND_MAGIC, "command")
        if f[2] >= len(COMMANDS):
            raise DecodeError("range", f"command: unknown command {f[2]}")
        return CommandMsg(f[2], f[3], f[4])


REPLY_MAGIC = 0x5241  # "AR"
_REPLY = struct.Struct(f"<HBBB{LEASE_KEY_SIZE}s")


@dataclass(frozen=True)
class CommandReply:
    """The node's reply to a command: accepted or not, the mode after it, why (UTF-8, at
    most 255 bytes) and, in the reply to a successful ``acquire`` only, the lease key (a
    query's reply goes to the querier alone; zeros otherwise)."""

    ok: bool
    mode: int
    text: str = ""
    key: bytes = NO_KEY

    def __repr__(self) -> str:  # never print the key
        return f"CommandReply(ok={self.ok}, mode={self.mode}, text={self.text!r})"

    def encode(self) -> bytes:
        body = self.text.encode()[:255]
        if len(self.key) != LEASE_KEY_SIZE:
            raise ValueError(f"a lease key has {LEASE_KEY_SIZE} bytes, got {len(self.key)}")
        return _REPLY.pack(REPLY_MAGIC, ARM_VERSION, int(self.ok), self.mode, self.key) + body

    @staticmethod
    def decode(data: bytes) -> CommandReply:
        if len(data) < _REPLY.size or len(data) > _REPLY.size + 255:
            raise DecodeError("malformed", f"reply: {len(data)} bytes")
        magic, version, ok, mode, key = _REPLY.unpack_from(data)
        if magic != REPLY_MAGIC:
            raise DecodeError("malformed", f"reply: magic {magic:#06x}")
        if version != ARM_VERSION:
            raise DecodeError("version", f"reply: version {version}")
        return CommandReply(bool(ok), mode, data[_REPLY.size :].decode(errors="replace"), key)


@dataclass(frozen=True)
class SceneStateMsg:
    """Node -> clients: the task's object state (:meth:`mori.tasks.base.Task.object_state`)
    and its success detector, at ``time`` (node clock, s). The simulated node publishes it
    from its scene; on the real arm a perception process would."""

    seq: int
    time: float
    success: bool
    values: tuple[float, ...]

    def encode(self) -> bytes:
        n = len(self.values)
        if n > SCENE_MAX_VALUES:
            raise ValueError(f"scene state: {n} values, at most {SCENE_MAX_VALUES}")
        head = _SCENE_HEAD.pack(SCENE_MAGIC, ARM_VERSION, int(self.success), self.seq, self.time, n)
        return head + struct.pack(f"<{n}d", *self.values)

    @staticmethod
    def decode(data: bytes) -> SceneStateMsg:
        if len(data) < _SCENE_HEAD.size:
            raise DecodeError("malformed", f"scene: {len(data)} bytes")
        magic, version, success, seq, t, n = _SCENE_HEAD.unpack_from(data)
        if magic != SCENE_MAGIC:
            raise DecodeError("malformed", f"scene: magic {magic:#06x}")
        if version != ARM_VERSION:
            raise DecodeError("version", f"scene: version {version}, reads {ARM_VERSION}")
        if len(data) != _SCENE_HEAD.size + 8 * n or success > 1:
            raise DecodeError("malformed", f"scene: {len(data)} bytes for {n} values")
        values = struct.unpack_from(f"<{n}d", data, _SCENE_HEAD.size)
        _finite((t, *values), "scene")
        return SceneStateMsg(seq, t, bool(success), values)


@dataclass(frozen=True)
class SceneResetMsg:
    """Client -> node (a query): put the simulated scene in a new episode's state, drawn from
    ``seed`` exactly as :meth:`mori.envs.fr3_env.Fr3Env.reset` draws it; answered by a
    :class:`CommandReply`."""

    client: int
    seq: int
    """In the lease's command sequence (:attr:`CommandMsg.seq`)."""
    seed: int

    def encode(self, key: bytes) -> bytes:
        return sign(
            key, _body(_RESET, RESET_MAGIC, ARM_VERSION, 0, self.client, self.seq, self.seed)
        )

    @staticmethod
    def decode(data: bytes) -> SceneResetMsg:
        f = _check(data, _RESET, RESET_MAGIC, "reset")
        return SceneResetMsg(f[3], f[4], f[5])


# -- actor <-> learner (see mori/learning/actor_learner.py for the key expressions) --

LEARNER_VERSION = 3
"""2: an episode no longer carries the policy's proposals (no learner reads them); 3: an
episode names its actor's incarnation (a restarted actor numbers its episodes from 1 again)."""
EPISODE_MAGIC, PARAMS_MAGIC = 0x454C, 0x504C  # "LE", "LP"
_EPISODE_HEAD = struct.Struct("<HBBIQIIHH")
_PARAMS_HEAD = struct.Struct("<HBBQQI")
PARAMS_FINAL = 0x01


@dataclass(frozen=True)
class EpisodeMsg:
    """Actor -> learner: one finished episode, every step as the learner stores it.

    Layout: a head (magic, version, success, actor id u32, incarnation u64, seq u32, steps T,
    obs_dim O, action_dim A)
    then, little-endian and in this order: obs (T, O) f32, next_obs (T, O) f32, action (T, A)
    f32, reward (T,) f32, done (T,) u8, intervened (T,) u8, expert (T,) i8.
    """

    actor: int
    seq: int
    """Numbers an incarnation's episodes from 1: (actor, incarnation, seq) is unique."""
    success: bool
    obs: np.ndarray
    next_obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    done: np.ndarray
    intervened: np.ndarray
    expert: np.ndarray
    incarnation: int = 0
    """A random id of the actor process's life: a restarted actor's episodes are new ones,
    not replays of the episodes it sent before."""

    _FLOATS = ("obs", "next_obs", "action", "reward")
    _BYTES = (("done", "<u1"), ("intervened", "<u1"), ("expert", "<i1"))

    def encode(self) -> bytes:
        t, o = self.obs.shape
        a = self.action.shape[1]
        head = _EPISODE_HEAD.pack(
            EPISODE_MAGIC,
            LEARNER_VERSION,
            int(self.success),
            self.actor,
            self.incarnation,
            self.seq,
            t,
            o,
            a,
        )
        parts = [np.ascontiguousarray(getattr(self, k), "<f4").tobytes() for k in self._FLOATS]
        parts += [np.ascontiguousarray(getattr(self, k), dt).tobytes() for k, dt in self._BYTES]
        return head + b"".join(parts)

    @staticmethod
    def decode(data: bytes, obs_dim: int, action_dim: int) -> EpisodeMsg:
        """Refuses another version, a wrong size, other dimensions, non-finite values and
        expert codes other than -1 (human), 0 (BC) and 1 (RL)."""
        if len(data) < _EPISODE_HEAD.size:
            raise DecodeError("malformed", f"episode: {len(data)} bytes")
        magic, version, success, actor, incarnation, seq, t, o, a = _EPISODE_HEAD.unpack_from(data)
        if magic != EPISODE_MAGIC or success > 1:
            raise DecodeError("malformed", f"episode: magic {magic:#06x}")
        if version != LEARNER_VERSION:
            raise DecodeError("version", f"episode: version {version}, reads {LEARNER_VERSION}")
        if (o, a) != (obs_dim, action_dim) or t == 0:
            raise DecodeError(
                "malformed", f"episode: {t} steps of ({o}, {a}), expected ({obs_dim}, {action_dim})"
            )
        shapes = {"obs": (t, o), "next_obs": (t, o), "action": (t, a)}
        size = _EPISODE_HEAD.size + 4 * t * (2 * o + a + 1) + len(EpisodeMsg._BYTES) * t
        if len(data) != size:
            raise DecodeError("malformed", f"episode: {len(data)} bytes, expected {size}")
        fields, off = {}, _EPISODE_HEAD.size
        for k in EpisodeMsg._FLOATS:
            shape = shapes.get(k, (t,))
            n = int(np.prod(shape))
            fields[k] = np.frombuffer(data, "<f4", n, off).reshape(shape).astype(np.float32)
            off += 4 * n
        for k, dt in EpisodeMsg._BYTES:
            fields[k] = np.frombuffer(data, dt, t, off).copy()
            off += t
        if not all(np.all(np.isfinite(fields[k])) for k in EpisodeMsg._FLOATS):
            raise DecodeError("nonfinite", "episode: a non-finite value")
        if np.any(np.abs(fields["action"]) > 1.0 + 1e-6) or not np.all(
            np.isin(fields["expert"], (-1, 0, 1))
        ):
            raise DecodeError("range", "episode: an action outside [-1, 1] or an unknown expert")
        for k in ("done", "intervened"):
            fields[k] = fields[k].astype(bool)
        fields["expert"] = fields["expert"].astype(np.int8)
        return EpisodeMsg(actor, seq, bool(success), **fields, incarnation=incarnation)


@dataclass(frozen=True)
class ParamsMsg:
    """Learner -> actors: the agent's parameters (flax ``to_bytes`` of the parameter tree)
    after ``updates`` updates and ``env_steps`` received steps; ``final`` after the last.

    Layout: a head (magic, version, flags, updates u64, env_steps u64, stats length u32), the
    learner's statistics as UTF-8 JSON (buffer sizes and ratios), then the parameter bytes.
    """

    updates: int
    env_steps: int
    final: bool
    stats: dict
    blob: bytes

    def encode(self) -> bytes:
        flags = PARAMS_FINAL if self.final else 0
        stats = json.dumps(self.stats).encode()
        head = _PARAMS_HEAD.pack(
            PARAMS_MAGIC, LEARNER_VERSION, flags, self.updates, self.env_steps, len(stats)
        )
        return head + stats + self.blob

    @staticmethod
    def decode(data: bytes) -> ParamsMsg:
        if len(data) <= _PARAMS_HEAD.size:
            raise DecodeError("malformed", f"params: {len(data)} bytes")
        magic, version, flags, updates, steps, n = _PARAMS_HEAD.unpack_from(data)
        if magic != PARAMS_MAGIC or flags & ~PARAMS_FINAL:
            raise DecodeError("malformed", f"params: magic {magic:#06x}")
        if version != LEARNER_VERSION:
            raise DecodeError("version", f"params: version {version}, reads {LEARNER_VERSION}")
        start = _PARAMS_HEAD.size
        if len(data) <= start + n:
            raise DecodeError("malformed", f"params: {len(data)} bytes, stats of {n}")
        try:
            stats = json.loads(data[start : start + n].decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DecodeError("malformed", f"params: stats are not JSON ({exc})") from exc
        if not isinstance(stats, dict):
            raise DecodeError("malformed", "params: stats are not an object")
        return ParamsMsg(updates, steps, bool(flags & PARAMS_FINAL), stats, data[start + n :])
