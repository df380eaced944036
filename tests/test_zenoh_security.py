"""The shipped deployment configuration of the arm node: authentication and access control,
exercised on loopback (its endpoint and password file replaced for the test)."""

import json
import time
from pathlib import Path

import zenoh

from mori.net.zenoh_session import free_port, loopback_config

NODE_CONFIG = Path(__file__).parent.parent / "configs" / "zenoh-arm-node.json5"


def _client(port: int, user: str, password: str) -> zenoh.Session:
    config = loopback_config(connect=port)
    config["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def test_only_authenticated_operators_can_put_targets(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("mori-operator:op-secret\nmori-viewer:view-secret\n")
    port = free_port()
    config = zenoh.Config.from_file(str(NODE_CONFIG))
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
    node = zenoh.open(config)
    targets = node.declare_subscriber("mori/arm/fr3/target", zenoh.handlers.RingChannel(16))
    sessions = {
        "operator": _client(port, "mori-operator", "op-secret"),
        "viewer": _client(port, "mori-viewer", "view-secret"),
        "intruder": _client(port, "mori-operator", "guessed"),
    }
    try:
        deadline = time.monotonic() + 5
        while len(list(node.info.peers_zid())) < 2:  # the intruder never gets in
            assert time.monotonic() < deadline, "the authenticated peers did not connect"
            time.sleep(0.02)
        time.sleep(0.3)  # declarations propagate after the link is up
        for name, session in sessions.items():
            session.put("mori/arm/fr3/target", name.encode())
        received, deadline = [], time.monotonic() + 1.0
        while time.monotonic() < deadline:
            sample = targets.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            received.append(sample.payload.to_bytes().decode())
        assert received == ["operator"]
        assert len(list(node.info.peers_zid())) == 2
    finally:
        for session in sessions.values():
            session.close()
        node.close()
