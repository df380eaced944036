"""MCAP episode logs: every policy step, expert switch and intervention, crash-safe.

One file per episode, written with the official ``mcap`` library by a writer thread (callers
only enqueue), flushed to disk on a ``flush_s`` deadline (a chunk per flush), so a killed run
loses at most the last 0.5 s of an episode; :func:`read_log` reads a truncated file up to the cut.

Topics (JSON messages, JSON-schema schemas, ``"v": 1`` in every message):

- ``/mori/episode``: ``kind`` "start" (task, seed, checkpoint, initial qpos/qvel) and "end"
  (success, steps, end reason);
- ``/mori/step``: per policy step ``step``, ``t`` (environment time, s), ``tcp_pos``,
  ``tcp_quat`` (xyzw), ``gripper_width``, ``object``, ``action`` (executed, env units),
  ``proposal`` (the policy's), ``expert`` ("bc", "rl" or "human"), ``w_bc``, ``w_rl``,
  ``sigma_bc``, ``sigma_rl``, ``q_bc``, ``q_rl`` (the critic's clipped double-Q of each
  expert's action), ``reward``, ``intervened``, ``q`` (the joint positions after the step,
  where the environment gives them; null otherwise);
- ``/mori/switch``: ``from``, ``to``, ``step``, ``tcp_before``, ``tcp_after``: the policy's
  acting expert changed between two consecutive autonomous steps; positions around the step the
  new expert acted;
- ``/mori/intervention``: ``kind`` "start" or "end", ``reason`` (at a start, the simulated
  human's: stuck, drift, gripper, tilt or workspace, empty for a real one; at an end, released
  or stream_lost), ``step``, ``tcp_pos``;
- ``/mori/control``: decimated 1 kHz telemetry ``t``, ``p_ref``, ``p_meas``, ``tau``, ``qp``;
- ``/mori/tcp``: the TCP pose as ``foxglove.PoseInFrame`` (frame ``fr3_link0``), so Foxglove
  draws the arm's path;
- ``/mori/arm``: where the environment gives them (``arm_points``), the arm as
  ``foxglove.SceneUpdate``: a line from the base through the joint origins (the Pinocchio
  model's, at the measured joints) to the TCP, a sphere at each joint;
- ``/mori/arm_state``: an arm node's measured state (`mori view` only): ``t`` (node clock),
  ``mode``, ``q``, ``dq``, ``tau``, ``tau_ext``, ``gripper_width``;
- ``/mori/camera/<name>``: with cameras, every ``camera_every``-th step's frame as
  ``foxglove.CompressedImage`` (JPEG, base64 in the JSON).

A live view (:mod:`mori.learning.live_view`) serves the same topics and schemas over Foxglove's
WebSocket protocol, so a recording and a running arm look alike.
"""

from __future__ import annotations

import base64
import io
import json
import queue
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from mori.errors import ConfigError

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first bytes of every MCAP file."""

FORMAT_VERSION = 1
BASE_FRAME = "fr3_link0"

_VEC = {"type": "array", "items": {"type": "number"}}
_NUM = {"type": "number"}
SCHEMAS: dict[str, tuple[str, dict]] = {
    "/mori/episode": (
        "mori.Episode",
        {"type": "object", "properties": {"kind": {"type": "string"}}},
    ),
    "/mori/step": (
        "mori.Step",
        {
            "type": "object",
            "properties": {
                "step": {"type": "integer"},
                "t": _NUM,
                "tcp_pos": _VEC,
                "tcp_quat": _VEC,
                "gripper_width": _NUM,
                "object": _VEC,
                "action": _VEC,
                "proposal": _VEC,
                "expert": {"type": "string", "enum": ["bc", "rl", "human"]},
                **{k: _NUM for k in ("w_bc", "w_rl", "sigma_bc", "sigma_rl", "q_bc", "q_rl")},
                "reward": _NUM,
                "intervened": {"type": "boolean"},
                "q": {"type": ["array", "null"], "items": {"type": "number"}},
            },
        },
    ),
    "/mori/switch": (
        "mori.Switch",
        {
            "type": "object",
            "properties": {
                "from": {"type": "string"},
                "to": {"type": "string"},
                "step": {"type": "integer"},
                "tcp_before": _VEC,
                "tcp_after": _VEC,
            },
        },
    ),
    "/mori/intervention": (
        "mori.Intervention",
        {
            "type": "object",
            "properties": {
                "kind": {"type": "string"},
                "reason": {"type": "string"},
                "step": {"type": "integer"},
                "tcp_pos": _VEC,
            },
        },
    ),
    "/mori/control": (
        "mori.Control",
        {
            "type": "object",
            "properties": {"t": _NUM, "p_ref": _VEC, "p_meas": _VEC, "tau": _VEC, "qp": {}},
        },
    ),
    "/mori/tcp": (
        "foxglove.PoseInFrame",
        {
            "type": "object",
            "properties": {
                "timestamp": {
                    "type": "object",
                    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
                },
                "frame_id": {"type": "string"},
                "pose": {
                    "type": "object",
                    "properties": {
                        "position": {
                            "type": "object",
                            "properties": {"x": _NUM, "y": _NUM, "z": _NUM},
                        },
                        "orientation": {
                            "type": "object",
                            "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
                        },
                    },
                },
            },
        },
    ),
    "/mori/arm_state": (
        "mori.ArmState",
        {
            "type": "object",
            "properties": {
                "t": _NUM,
                "mode": {"type": "integer"},
                "q": _VEC,
                "dq": _VEC,
                "tau": _VEC,
                "tau_ext": _VEC,
                "gripper_width": _NUM,
            },
        },
    ),
    "/mori/arm": (
        "foxglove.SceneUpdate",
        {
            "type": "object",
            "properties": {
                "deletions": {"type": "array"},
                "entities": {"type": "array", "items": {"type": "object"}},
            },
        },
    ),
}
CAMERA_TOPIC = "/mori/camera/"
CAMERA_SCHEMA = (
    "foxglove.CompressedImage",
    {
        "type": "object",
        "properties": {
            "timestamp": {"type": "object"},
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
)


def schema_of(topic: str) -> tuple[str, dict]:
    """(schema name, JSON schema) of a log topic; a :class:`KeyError` for an unknown one."""
    if topic.startswith(CAMERA_TOPIC) and len(topic) > len(CAMERA_TOPIC):
        return CAMERA_SCHEMA
    if topic not in SCHEMAS:
        raise KeyError(f"unknown topic {topic!r}; known: {sorted(SCHEMAS)}, {CAMERA_TOPIC}<name>")
    return SCHEMAS[topic]


def encode_message(message: dict) -> bytes:
    """A log message as its JSON bytes (the format version added)."""
    return json.dumps({"v": FORMAT_VERSION, **_plain(message)}).encode()


def _stamp(t: int) -> dict:
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


def pose_message(p: np.ndarray, quat_xyzw: np.ndarray, t: int) -> dict:
    """The TCP pose as a ``foxglove.PoseInFrame`` in the arm's base frame."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    return {
        "timestamp": _stamp(t),
        "frame_id": BASE_FRAME,
        "pose": {
            "position": dict(zip("xyz", (float(v) for v in p), strict=True)),
            "orientation": {"x": x, "y": y, "z": z, "w": w},
        },
    }


def _point(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


_IDENTITY = {"position": _point((0, 0, 0)), "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}
ARM_COLOR = {"r": 0.85, "g": 0.85, "b": 0.88, "a": 1.0}
JOINT_COLOR = {"r": 0.2, "g": 0.2, "b": 0.22, "a": 1.0}


def arm_scene(points: np.ndarray, t: int) -> dict:
    """The arm drawn through ``points`` (joint origins then the TCP, (N, 3), base frame) as a
    ``foxglove.SceneUpdate`` replacing the entity ``fr3``."""
    spheres = [
        {"pose": {**_IDENTITY, "position": _point(p)}, "size": _point((0.09, 0.09, 0.09)),
         "color": JOINT_COLOR}
        for p in points[:-1]
    ]  # fmt: skip
    line = {
        "type": 0,  # LINE_STRIP
        "pose": _IDENTITY,
        "thickness": 0.07,
        "scale_invariant": False,
        "points": [_point(p) for p in points],
        "color": ARM_COLOR,
        "colors": [],
        "indices": [],
    }
    entity = {
        "timestamp": _stamp(t),
        "frame_id": BASE_FRAME,
        "id": "fr3",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": spheres,
        "cylinders": [],
        "lines": [line],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    return {"deletions": [], "entities": [entity]}


def jpeg_image(name: str, frame: np.ndarray, t: int, quality: int = 80) -> dict:
    """An (H, W, 3) uint8 camera frame as a ``foxglove.CompressedImage`` (JPEG)."""
    from PIL import Image  # matplotlib's dependency; only camera runs need it

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame, np.uint8)).save(buf, "JPEG", quality=quality)
    return {
        "timestamp": _stamp(t),
        "frame_id": name,
        "data": base64.b64encode(buf.getvalue()).decode(),
        "format": "jpeg",
    }


def _plain(value: Any) -> Any:
    """JSON-ready: arrays to lists, numpy scalars to Python numbers."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def episode_log_path(logs: Path, episode: int) -> Path:
    """``logs/episode-<episode>.mcap``, free: a file already there (the log of a killed run's
    episode, which a resumed run plays again) is kept as ``logs/killed/episode-<episode>.mcap``
    (``-<k>`` added for a second kill)."""
    path = Path(logs) / f"episode-{episode:05d}.mcap"
    if path.exists():
        killed = path.parent / "killed"
        killed.mkdir(parents=True, exist_ok=True)
        target, k = killed / path.name, 1
        while target.exists():
            target, k = killed / f"{path.stem}-{k}{path.suffix}", k + 1
        path.rename(target)
    return path


class EpisodeLog:
    """Writes one episode's MCAP file from a background thread.

    The file is flushed on a ``flush_s`` deadline, whether or not messages arrive: a kill loses
    at most the messages of the last ``flush_s`` plus the time a flush takes. The default 0.4 s
    keeps that within the documented 0.5 s with room for the flush and thread scheduling.
    """

    def __init__(self, path: Path, *, flush_s: float = 0.4, chunk_size: int = 256 * 1024):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="mori", library=f"mori episode log v{FORMAT_VERSION}")
        self._channels: dict[str, int] = {}
        """Topic -> channel id; the writer thread's once it runs."""
        for topic in SCHEMAS:
            self._register(topic)
        self._topics = set(SCHEMAS)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._flush_s = flush_s
        self._seq = 0
        self.written = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def _register(self, topic: str) -> int:
        """The topic's channel in the file (in __init__, or in the writer thread)."""
        name, schema = schema_of(topic)
        sid = self._writer.register_schema(
            name=name, encoding="jsonschema", data=json.dumps(schema).encode()
        )
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=sid
        )
        return self._channels[topic]

    def write(self, topic: str, message: dict, *, log_time_ns: int | None = None) -> None:
        """Enqueue one message (cheap: JSON encoding happens here, compression in the thread).
        An unknown topic is a :class:`KeyError`, and nothing is written."""
        self.write_encoded(topic, encode_message(message), log_time_ns)

    def write_encoded(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """:meth:`write` of a message already encoded (:func:`encode_message`)."""
        if topic not in self._topics:
            schema_of(topic)
            self._topics.add(topic)
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self._queue.put((topic, t, payload))

    def pose(self, p: np.ndarray, quat_xyzw: np.ndarray, *, log_time_ns: int | None = None):
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self.write("/mori/tcp", pose_message(p, quat_xyzw, t), log_time_ns=t)

    def _run(self) -> None:
        # Flush on a deadline, not on a poll: a message waits at most flush_s to reach the disk.
        next_flush = time.monotonic() + self._flush_s
        while True:
            try:
                item = self._queue.get(timeout=max(0.0, next_flush - time.monotonic()))
            except queue.Empty:
                item = ()
            if item is None:
                break
            if item:
                topic, t, payload = item
                channel = self._channels.get(topic)
                if channel is None:
                    channel = self._register(topic)
                self._writer.add_message(
                    channel_id=channel, log_time=t, publish_time=t, data=payload, sequence=self._seq
                )
                self._seq += 1
                self.written += 1
            if time.monotonic() >= next_flush:
                self._writer.flush()
                next_flush = time.monotonic() + self._flush_s
        self._writer.finish()
        self._file.close()

    def close(self) -> None:
        """Write everything queued, the summary and the footer."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()

    def __enter__(self) -> EpisodeLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def iter_log(path: Path) -> Iterator[tuple[str, int, dict]]:
    """(topic, log_time_ns, message) in file order; stops quietly where a file was cut. A
    missing file or one that is not MCAP is a :class:`ConfigError` naming it."""
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise ConfigError(f"cannot read episode log {path}: {exc.strerror or exc}") from exc
    with f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ConfigError(f"{path} is not an MCAP episode log")
        f.seek(0)
        reader = NonSeekingReader(f, record_size_limit=None)
        try:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                yield channel.topic, message.log_time, json.loads(message.data)
        except (McapError, EOFError, ValueError, OSError, struct.error, zstandard.ZstdError):
            return  # a truncated tail: everything in complete chunks was read


def read_log(path: Path) -> dict[str, list[dict]]:
    """Every message by topic (a truncated file reads up to its last complete chunk)."""
    out: dict[str, list[dict]] = {topic: [] for topic in SCHEMAS}
    for topic, _t, message in iter_log(path):
        out.setdefault(topic, []).append(message)
    return out


EXPERT_NAMES = {-1: "human", 0: "bc", 1: "rl"}


class EpisodeRecorder:
    """Turns the steps of one episode into log messages: steps, switches, interventions, the
    arm and the camera frames. ``log`` is anything with :class:`EpisodeLog`'s ``write`` and
    ``pose`` (a live view, or both: :class:`mori.learning.live_view.Tee`)."""

    def __init__(self, log, *, camera_every: int = 5) -> None:
        self.log = log
        self.camera_every = camera_every
        self.steps = 0
        self._last_expert: str | None = None
        self._intervening = False
        self.switches: list[dict] = []

    def start(self, **meta: Any) -> None:
        self.log.write("/mori/episode", {"kind": "start", **meta})

    def step(
        self,
        obs: dict,
        next_obs: dict,
        record: dict,
        event: str = "",
        arm_points: np.ndarray | None = None,
    ) -> None:
        """``record``: the step's fields (see the module docstring) except the pose ones;
        ``arm_points``: the arm after the step, (N, 3) from its base to the TCP, if known."""
        tcp, quat = _pose(obs)
        tcp_next, quat_next = _pose(next_obs)
        step = self.steps
        intervened = bool(record["intervened"])
        if not event and intervened != self._intervening:
            event = "start" if intervened else "end:released"
        if event:
            kind, _, reason = event.partition(":")
            self.log.write(
                "/mori/intervention",
                {"kind": kind, "reason": reason, "step": step, "tcp_pos": tcp},
            )
            self._intervening = kind == "start"
        expert = record["expert"]
        if expert != "human":
            if self._last_expert is not None and expert != self._last_expert:
                switch = {
                    "from": self._last_expert,
                    "to": expert,
                    "step": step,
                    "tcp_before": tcp,
                    "tcp_after": tcp_next,
                }
                self.switches.append(switch)
                self.log.write("/mori/switch", switch)
            self._last_expert = expert
        else:
            self._last_expert = None  # switches count between consecutive autonomous steps
        extra = {}
        if isinstance(obs, dict):
            extra = {
                "gripper_width": float(np.asarray(obs.get("gripper_width", [0.0]))[0]),
                "object": np.asarray(obs.get("object", []), float),
            }
        self.log.write(
            "/mori/step", {"step": step, "tcp_pos": tcp, "tcp_quat": quat, **extra, **record}
        )
        t = time.time_ns()
        self.log.pose(tcp_next, quat_next, log_time_ns=t)
        if arm_points is not None:
            self.log.write("/mori/arm", arm_scene(arm_points, t), log_time_ns=t)
        if isinstance(obs, dict) and self.camera_every and step % self.camera_every == 0:
            for key, frame in obs.items():
                if key.startswith("image_"):
                    name = key[len("image_") :]
                    self.log.write(CAMERA_TOPIC + name, jpeg_image(name, frame, t), log_time_ns=t)
        self.steps += 1

    def end(self, **summary: Any) -> None:
        self.log.write("/mori/episode", {"kind": "end", "steps": self.steps, **summary})


def _pose(obs) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(obs, dict) and "tcp_pos" in obs:
        return np.asarray(obs["tcp_pos"], float), np.asarray(obs["tcp_quat"], float)
    return np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])


def initial_state(env) -> dict:
    """The simulator state right after reset (for replay), if the environment has one."""
    driver = getattr(env.unwrapped, "driver", None)
    data = getattr(driver, "data", None)
    if data is None:
        return {}
    task = getattr(env.unwrapped, "task", None)
    return {
        "task": getattr(task, "name", ""),
        "qpos": np.asarray(data.qpos).copy(),
        "qvel": np.asarray(data.qvel).copy(),
    }
