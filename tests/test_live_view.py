"""`--live PORT`: a Foxglove WebSocket view of a running episode, read by a real WebSocket
client speaking Foxglove's protocol (subscribe, decode the binary frames, check the values
against the simulated arm's state)."""

import json
import struct
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError
from mori.learning import live_view
from mori.learning.episode_log import SCHEMAS
from mori.learning.learner import LearnerConfig, MoRILearner
from mori.policies.agent import MoRIConfig
from mori.tasks import make_task

MESSAGE_DATA = 0x01  # Foxglove WebSocket: opcode, u32 subscription, u64 time, payload


class FoxgloveClient:
    """Subscribes to every advertised topic; collects (topic, message) in a thread."""

    def __init__(self, port: int):
        self._connection = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
        self.ws = self._connection.__enter__()
        self.channels: dict[int, dict] = {}
        while not self.channels:
            msg = json.loads(self.ws.recv(timeout=5))
            if msg["op"] == "advertise":
                self.channels = {c["id"]: c for c in msg["channels"]}
        self.topic_of = {}
        subs = []
        for sub_id, (cid, c) in enumerate(sorted(self.channels.items()), start=1):
            subs.append({"id": sub_id, "channelId": cid})
            self.topic_of[sub_id] = c["topic"]
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        self.received: list[tuple[str, dict]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                frame = self.ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                sub_id, _t = struct.unpack_from("<IQ", frame, 1)
                self.received.append((self.topic_of[sub_id], json.loads(frame[13:])))

    def messages(self, topic: str) -> list[dict]:
        return [m for t, m in self.received if t == topic]

    def close(self):
        self._stop.set()
        self._thread.join()
        self._connection.__exit__(None, None, None)


def test_a_foxglove_client_sees_the_episode_as_the_arm_runs_it():
    env = Fr3Env(make_task("drawer"))
    env.task.max_steps = 12
    cfg = LearnerConfig(
        agent=MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16)), seed=3, control_log_every=50
    )
    seen = []
    try:
        with live_view.serving(0) as view:
            learner = MoRILearner(env, cfg)  # made while the view is open: it sends there
            assert learner.live is view
            client = FoxgloveClient(view.port)
            assert {c["topic"] for c in client.channels.values()} == set(SCHEMAS)
            time.sleep(0.3)  # the subscription reaches the server

            def takeover(obs, proposed):  # a person at steps 3..5
                return np.zeros_like(proposed) if 3 <= len(seen) <= 5 else None

            result = learner.run_episode(
                train=False, seed=1, intervene=takeover, on_step=lambda d: seen.append(d)
            )
            q_end, tcp_end = env.joint_positions(), env.driver.tcp_pose()[0]
            deadline = time.monotonic() + 5
            while len(client.messages("/mori/step")) < result.length:
                assert time.monotonic() < deadline, "the client did not get every step"
                time.sleep(0.02)
            time.sleep(0.2)
            client.close()
    finally:
        env.close()
    steps = client.messages("/mori/step")
    assert [s["step"] for s in steps] == list(range(result.length))
    for s, d in zip(steps, seen, strict=True):
        np.testing.assert_allclose(s["tcp_pos"], d["obs"]["tcp_pos"], atol=1e-6)
        w = np.asarray(d["act"].weights)
        assert s["w_bc"] == pytest.approx(float(w[0])) and s["w_rl"] == pytest.approx(float(w[1]))
        assert s["sigma_bc"] == pytest.approx(float(d["act"].sigma_bc))
    assert [s["expert"] for s in steps[3:6]] == ["human"] * 3
    assert [(m["kind"], m["step"]) for m in client.messages("/mori/intervention")] == [
        ("start", 3),
        ("end", 6),
    ]
    # The arm as it stands at the end: its joints, and the drawing's TCP (Pinocchio's forward
    # kinematics of those joints) where MuJoCo's TCP is.
    np.testing.assert_allclose(steps[-1]["q"], q_end, atol=1e-9)
    arm = client.messages("/mori/arm")[-1]["entities"][0]
    tip = arm["lines"][0]["points"][-1]
    np.testing.assert_allclose([tip["x"], tip["y"], tip["z"]], tcp_end, atol=1e-3)
    assert len(arm["spheres"]) == 8 and arm["frame_id"] == "fr3_link0"
    # (the observation's TCP: float32, from the Pinocchio model of the measured joints)
    pose = client.messages("/mori/tcp")[-1]["pose"]["position"]
    np.testing.assert_allclose([pose["x"], pose["y"], pose["z"]], tcp_end, atol=1e-4)
    # The commanded target in the controller's telemetry: 100 ticks a step, one in 50.
    control = client.messages("/mori/control")
    assert len(control) == 2 * result.length and len(control[0]["p_ref"]) == 3
    assert [m["kind"] for m in client.messages("/mori/episode")] == ["start", "end"]


def test_the_live_view_listens_on_loopback_only():
    with pytest.raises(ConfigError, match="loopback"):
        live_view.LiveView(0, host="0.0.0.0")
    with live_view.serving(0), pytest.raises(ConfigError, match="already"):
        with live_view.serving(0):
            pass


def test_mori_view_draws_an_arm_node_as_its_state_says(tmp_path):
    """`mori view` beside a sim node (`mori node --backend sim`): what the client decodes is
    the node's own published state, and the drawn arm ends at the node's TCP."""
    import subprocess
    import sys

    import zenoh

    from helpers import start_sim_node
    from mori.net.codec import ArmStateMsg
    from mori.net.zenoh_session import free_port, open_session
    from mori.node.arm_node import arm_keys

    node_port, view_port = free_port(), free_port()
    node, line = start_sim_node("--task", "drawer", port=node_port)
    viewer = None
    try:
        assert "serving" in line
        viewer = subprocess.Popen(
            [sys.executable, "-P", "-m", "mori.tools.cli", "view", "--arm",
             f"zenoh://127.0.0.1:{node_port}/fr3", "--port", str(view_port), "--duration", "60"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        assert f"ws://127.0.0.1:{view_port}" in viewer.stdout.readline()
        client = FoxgloveClient(view_port)
        # The node's state as another subscriber gets it, for reference.
        session = open_session(connect=node_port)
        states = session.declare_subscriber(arm_keys("fr3")["state"], zenoh.handlers.RingChannel(4))
        deadline = time.monotonic() + 20
        while len(client.messages("/mori/arm_state")) < 5:
            assert time.monotonic() < deadline, "no arm state reached the client"
            time.sleep(0.05)
        sample = None
        while sample is None:
            sample = states.try_recv()
            time.sleep(0.01)
        reference = ArmStateMsg.decode(sample.payload.to_bytes())
        client.close()
        states.undeclare()
        session.close()
    finally:
        for p in (viewer, node):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
    # The arm stands still (no client holds the node): every state the view sent is the node's.
    state = client.messages("/mori/arm_state")[-1]
    np.testing.assert_allclose(state["q"], reference.q, atol=1e-6)
    arm = client.messages("/mori/arm")[-1]["entities"][0]
    tip = arm["lines"][0]["points"][-1]
    np.testing.assert_allclose([tip["x"], tip["y"], tip["z"]], reference.tcp_pos, atol=1e-3)
    pose = client.messages("/mori/tcp")[-1]["pose"]["position"]
    np.testing.assert_allclose([pose["x"], pose["y"], pose["z"]], reference.tcp_pos, atol=1e-9)
