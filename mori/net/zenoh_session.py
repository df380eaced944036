"""Opening Zenoh sessions: loopback-only by default, a JSON5 file for real deployments.

Defaults never scout: multicast scouting and gossip are off and every endpoint is explicit, so
a session only talks to the peers it is told about. Deployments across machines pass a Zenoh
JSON5 configuration file (see the README's "Zenoh" section for an authenticated example).
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import zenoh

from mori.errors import ConfigError, DriverError

SPACEMOUSE_PORT = 7448
"""Default loopback port the spacemouse node listens on."""
PEER_TIMEOUT_S = 5.0
"""How long a client waits to reach its peer before it says the peer is unreachable."""


def loopback_config(*, listen: int | None = None, connect: int | None = None) -> dict:
    """A peer configuration that listens and/or connects on ``tcp/127.0.0.1:PORT`` only."""
    return {
        "mode": "peer",
        "listen": {"endpoints": [] if listen is None else [f"tcp/127.0.0.1:{listen}"]},
        "connect": {"endpoints": [] if connect is None else [f"tcp/127.0.0.1:{connect}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def session_config(
    *, listen: int | None = None, connect: int | None = None, config_file: Path | None = None
) -> zenoh.Config:
    """The configuration in ``config_file`` if given, else the loopback configuration."""
    if config_file is None:
        return zenoh.Config.from_json5(json.dumps(loopback_config(listen=listen, connect=connect)))
    try:
        return zenoh.Config.from_file(str(config_file))
    except Exception as exc:  # zenoh raises its own error type for a bad file
        raise ConfigError(f"cannot read Zenoh configuration {config_file}: {exc}") from exc


def endpoints(config: zenoh.Config, which: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints a configuration names."""
    value = json.loads(config.get_json(f"{which}/endpoints"))
    if isinstance(value, dict):  # per-role endpoints: {"peer": [...], "router": [...]}
        return [e for role in value.values() for e in role]
    return list(value)


def open_session(
    *,
    listen: int | None = None,
    connect: int | None = None,
    config_file: Path | None = None,
    require_peer_s: float | None = None,
) -> zenoh.Session:
    """A Zenoh session from ``config_file`` if given, else the loopback configuration.

    ``require_peer_s``: a client's session must reach a peer within this time, else
    :class:`DriverError` naming the endpoints. Zenoh itself raises nothing when no one listens
    or when the listener refuses the session (no or wrong credentials): the session just
    stays alone.
    """
    config = session_config(listen=listen, connect=connect, config_file=config_file)
    session = zenoh.open(config)
    if require_peer_s is None:
        return session
    deadline = time.monotonic() + require_peer_s
    while not list(session.info.peers_zid()) and not list(session.info.routers_zid()):
        if time.monotonic() > deadline:
            session.close()
            where = ", ".join(endpoints(config, "connect")) or "no connect endpoint"
            raise DriverError(
                f"no Zenoh peer at {where} within {require_peer_s} s: nothing listens there, "
                "or it refused this session (authentication: a missing or wrong user/password)"
            )
        time.sleep(0.01)
    return session


def wait_for_subscriber(publisher: zenoh.Publisher, timeout_s: float = 5.0) -> bool:
    """Wait until a subscriber matches ``publisher`` (routes propagate asynchronously: a put
    before that can be lost); False on timeout."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def free_port() -> int:
    """An unused TCP port on 127.0.0.1 (for tests and benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
