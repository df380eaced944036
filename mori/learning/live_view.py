"""A live Foxglove view of a running arm: a WebSocket server (``foxglove-sdk``) on 127.0.0.1.

It serves the episode logs' topics with the same schemas and JSON messages
(:mod:`mori.learning.episode_log`): the TCP pose (its path in the 3D panel), the arm drawn
from its joint positions, each step's acting expert with w_bc, w_rl, sigma_bc and sigma_rl,
the interventions as they start and end, the decimated controller telemetry with the
commanded target, and camera frames where there are any. Open it in Foxglove with "Open
connection", ``ws://127.0.0.1:PORT`` (docs/logs.md).

A message is handed to the SDK's own thread and sent to every subscribed client; a client too
slow to keep up loses its oldest messages, the run never waits for it.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator

import numpy as np

from mori.errors import ConfigError
from mori.learning.episode_log import SCHEMAS, encode_message, pose_message, schema_of

LOOPBACK = ("127.0.0.1", "::1", "localhost")


class LiveView:
    """The live view's server and its channels (one per topic, made on first use)."""

    def __init__(self, port: int = 8765, *, host: str = "127.0.0.1", name: str = "mori"):
        import foxglove

        if host not in LOOPBACK:
            raise ConfigError(
                f"the live view listens on loopback only, not {host!r} (reach it from another "
                "machine through an SSH tunnel)"
            )
        if not 0 <= port < 65536:
            raise ConfigError(f"--live: a TCP port, got {port}")
        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._channels: dict[str, object] = {}
        for topic in SCHEMAS:
            self._channel(topic)
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=port, context=self._context
            )
        except Exception as exc:  # the SDK raises its own error for a port in use
            raise ConfigError(f"the live view cannot listen on {host}:{port}: {exc}") from exc
        self.port = self._server.port

    def _channel(self, topic: str):
        channel = self._channels.get(topic)
        if channel is None:
            name, schema = schema_of(topic)
            fg = self._foxglove
            data = json.dumps(schema).encode()
            channel = fg.Channel(
                topic,
                schema=fg.Schema(name=name, encoding="jsonschema", data=data),
                message_encoding="json",
                context=self._context,
            )
            self._channels[topic] = channel
        return channel

    def write(self, topic: str, message: dict, *, log_time_ns: int | None = None) -> None:
        self.write_encoded(topic, encode_message(message), log_time_ns)

    def write_encoded(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self._channel(topic).log(payload, log_time=t)

    def pose(self, p: np.ndarray, quat_xyzw: np.ndarray, *, log_time_ns: int | None = None):
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self.write("/mori/tcp", pose_message(p, quat_xyzw, t), log_time_ns=t)

    def close(self) -> None:
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Tee:
    """Every message to an episode's MCAP log and to the live view, encoded once; closing it
    closes the log only (the view outlives the episode)."""

    def __init__(self, log, live: LiveView) -> None:
        self.log, self.live = log, live

    def write(self, topic: str, message: dict, *, log_time_ns: int | None = None) -> None:
        t = time.time_ns() if log_time_ns is None else log_time_ns
        payload = encode_message(message)
        self.log.write_encoded(topic, payload, t)
        self.live.write_encoded(topic, payload, t)

    def pose(self, p, quat_xyzw, *, log_time_ns: int | None = None) -> None:
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self.write("/mori/tcp", pose_message(p, quat_xyzw, t), log_time_ns=t)

    def close(self) -> None:
        self.log.close()


_CURRENT: LiveView | None = None


def current() -> LiveView | None:
    """The process's live view (:func:`serving`), which every learner made while it is open
    sends its episodes to; None without one."""
    return _CURRENT


@contextlib.contextmanager
def serving(port: int | None) -> Iterator[LiveView | None]:
    """A live view on ``port`` for the duration (`--live PORT`); nothing for None."""
    global _CURRENT
    if port is None:
        yield None
        return
    if _CURRENT is not None:
        raise ConfigError("a live view is already open in this process")
    view = LiveView(port)
    _CURRENT = view
    try:
        yield view
    finally:
        _CURRENT = None
        view.close()
