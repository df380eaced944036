"""The shipped deployment configuration of the arm node (`configs/zenoh-arm-node.json5`):
authentication and access control, run by a sim node process on loopback (the file's endpoint
and password file replaced), with every key expression tried by an operator and a viewer."""

import json
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import start_sim_node
from mori.errors import ConfigError, DriverError
from mori.net.codec import COMMANDS, CommandMsg
from mori.net.zenoh_session import free_port, loopback_config, open_session
from mori.node.arm_client import ZenohArm
from mori.node.arm_node import arm_keys

NODE_CONFIG = Path(__file__).parent.parent / "configs" / "zenoh-arm-node.json5"
USERS = "mori-operator:op-secret\nmori-viewer:view-secret\n"


def _client_config(tmp_path: Path, port: int, user: str | None, password: str = "") -> Path:
    config = loopback_config(connect=port)
    if user is not None:
        config["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    path = tmp_path / f"client-{user}-{password}.json5"
    path.write_text(json.dumps(config))
    return path


@pytest.fixture(scope="module")
def secured_node(tmp_path_factory):
    """The node with the shipped file, on a port only the file names (not --port's)."""
    tmp = tmp_path_factory.mktemp("secured")
    users = tmp / "users.txt"
    users.write_text(USERS)
    port = free_port()
    text = NODE_CONFIG.read_text()
    assert "tcp/192.0.2.20:7447" in text and "/etc/mori/arm-users.txt" in text
    text = text.replace("tcp/192.0.2.20:7447", f"tcp/127.0.0.1:{port}")
    config = tmp / "node.json5"
    config.write_text(text.replace("/etc/mori/arm-users.txt", str(users)))
    proc, line = start_sim_node("--zenoh-config", str(config), port=free_port())
    # The node names the endpoint its file gives, not the --port default.
    assert line.strip() == f"serving mori/arm/fr3/** on tcp/127.0.0.1:{port}"
    yield port, tmp
    proc.terminate()
    proc.wait(timeout=10)


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_anonymous_and_wrong_password_sessions_are_told_they_were_refused(secured_node):
    port, tmp = secured_node
    for user, password in ((None, ""), ("mori-operator", "guessed"), ("mallory", "x")):
        with pytest.raises(DriverError, match=f"no Zenoh peer at tcp/127.0.0.1:{port}"):
            open_session(config_file=_client_config(tmp, port, user, password), require_peer_s=1)
    with pytest.raises(DriverError, match="nothing listens there"):
        open_session(connect=free_port(), require_peer_s=0.5)


def test_an_operator_commands_the_arm_and_a_viewer_can_only_watch(secured_node):
    port, tmp = secured_node
    keys = arm_keys("fr3")
    op_session = open_session(
        config_file=_client_config(tmp, port, "mori-operator", "op-secret"), require_peer_s=5
    )
    viewer_session = open_session(
        config_file=_client_config(tmp, port, "mori-viewer", "view-secret"), require_peer_s=5
    )
    viewer = ZenohArm(viewer_session)  # declares a lease token the node must never see
    operator = ZenohArm(op_session)
    try:
        # The viewer watches: state, status and scene state reach it.
        viewer.wait_state(10)
        operator.wait_state(10)
        viewer.wait_status()
        # Every command and the scene reset: no reply to the viewer (its queries are denied).
        for name in COMMANDS:
            with pytest.raises(DriverError, match="access control"):
                viewer._query(
                    f"{keys['cmd']}/{name}",
                    CommandMsg(COMMANDS.index(name), viewer.client).encode(),
                    name,
                    0.5,
                )
        before = operator.wait_status()
        for key in (keys["target"], keys["gripper"], keys["state"], keys["status"]):
            viewer_session.put(key, b"\x00" * 96)  # denied at the node: never received
        viewer_token = viewer_session.liveliness().declare_token(f"{keys['lease']}/12345")
        # The operator: acquires (the viewer's token was never seen, so the lease is free),
        # enables, moves, and its puts are received.
        reply = operator.acquire()
        assert reply.ok, reply.text
        assert operator.command("enable").ok
        p0, q0 = operator.tcp_pos.copy(), operator.state.tcp_quat
        for k in range(20):
            operator.send_target(p0 + [0.0005 * (k + 1), 0, 0], q0)
            time.sleep(0.02)
        operator.move_gripper(0.05)
        time.sleep(0.3)
        after = operator.wait_status(before.seq + 1)
        received = after.counter("received") - before.counter("received")
        assert received == 2 + 20 + 1  # acquire, enable, targets, gripper: nothing from viewer
        # Each was executed, or (a target) superseded by the next in the same control cycle,
        # when the two arrived together: the machine's scheduling, counted as ``rate``.
        delta = {k: after.counter(k) - before.counter(k) for k in ("accepted", "rate")}
        assert delta["accepted"] + delta["rate"] == received, delta
        assert delta["rate"] <= 10, delta
        operator.poll()
        assert operator.tcp_pos[0] - p0[0] == pytest.approx(0.01, abs=2e-3)
        np.testing.assert_allclose(operator.state.gripper_width, 0.05, atol=5e-3)
        # The viewer still cannot take the lease from the operator nor end it.
        with pytest.raises(DriverError):
            viewer.command("release")  # it holds no key; and its query would be denied
        assert operator.command("release").ok
        viewer_token.undeclare()
    finally:
        viewer.close()
        operator.close()
        viewer_session.close()
        op_session.close()


def test_a_bad_configuration_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="cannot read Zenoh configuration"):
        open_session(config_file=bad)
