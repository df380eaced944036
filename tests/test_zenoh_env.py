"""`--arm zenoh://`: the task environment on a sim node in another process, over loopback
Zenoh, against the in-process environment as the reference."""

import json

import numpy as np
import pytest

from helpers import start_sim_node
from mori.envs.fr3_env import Fr3Env
from mori.envs.zenoh_env import ZenohFr3Env, parse_arm_url
from mori.errors import ConfigError, DriverError
from mori.net.codec import DecodeError, SceneResetMsg, SceneStateMsg
from mori.net.zenoh_session import free_port
from mori.tasks import make_task
from mori.tools.cli import main

# On the franka-sim tests' worker: this module's node (a 1 kHz simulation) lives between its
# tests, when the machine lock (tests/conftest.py) does not hold it back, and would run beside
# the realtime tests.
pytestmark = pytest.mark.xdist_group("franka-sim")


@pytest.fixture(scope="module")
def drawer_node():
    """`mori node --backend sim --task drawer` on a fresh loopback port; yields the URL."""
    port = free_port()
    proc, line = start_sim_node("--task", "drawer", port=port)
    assert "serving" in line
    yield f"zenoh://127.0.0.1:{port}/fr3"
    proc.terminate()
    proc.wait(timeout=10)


def test_scene_messages_round_trip_and_refuse_bad_input():
    msg = SceneStateMsg(5, 1.25, True, (0.1, -0.2, 0.3))
    assert SceneStateMsg.decode(msg.encode()) == msg
    data = msg.encode()
    for bad in (data[:-1], data[:2] + b"\x09" + data[3:], data[:-8] + b"\x00" * 7):
        with pytest.raises(DecodeError):
            SceneStateMsg.decode(bad)
    nan = SceneStateMsg(5, 1.25, False, (float("nan"),)).encode()
    with pytest.raises(DecodeError) as err:
        SceneStateMsg.decode(nan)
    assert err.value.reason == "nonfinite"
    reset = SceneResetMsg(7, 1, 2**63 - 1)
    assert SceneResetMsg.decode(reset.encode(bytes(16))) == reset
    assert parse_arm_url("zenoh://127.0.0.1:7447/left") == ("127.0.0.1", 7447, "left")
    assert parse_arm_url("zenoh://127.0.0.1:7447")[2] == "fr3"
    for bad in ("sim2", "zenoh://127.0.0.1/fr3", "tcp://127.0.0.1:7447/fr3"):
        with pytest.raises(ConfigError):
            parse_arm_url(bad)


def _run(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    first = obs
    for a in actions:
        obs, _, terminated, truncated, info = env.step(np.asarray(a, np.float32))
        assert not terminated and not truncated and info["end"] is None
    return first, obs


def test_the_zenoh_env_is_the_in_process_env_over_the_wire(drawer_node):
    task = make_task("drawer")
    # 8 cm ahead and 4 cm down in 6 steps, fingers closing, then settling; a NaN action
    # moves nothing and closes nothing.
    nan = [np.nan] * 7
    actions = [[1, 0, -0.5, 0, 0, 0.2, -1]] * 4 + [nan] + [[0, 0, 0, 0, 0, 0, 0]] * 5
    local = Fr3Env(task)
    try:
        ref_first, ref_last = _run(local, actions, seed=3)
    finally:
        local.close()
    env = ZenohFr3Env(make_task("drawer"), drawer_node)
    try:
        assert env.observation_space == local.observation_space
        first, last = _run(env, actions, seed=3)
        assert env.observation_space.contains(first)
        # The same scene from the same seed: block pose, drawer, bar.
        np.testing.assert_allclose(first["object"], ref_first["object"], atol=2e-3)
        np.testing.assert_allclose(first["tcp_pos"], ref_first["tcp_pos"], atol=2e-3)
        # The same motion: the node runs the same controller on the same targets.
        moved = last["tcp_pos"] - first["tcp_pos"]
        np.testing.assert_allclose(moved, [0.08, 0.0, -0.04], atol=0.01)
        np.testing.assert_allclose(last["tcp_pos"], ref_last["tcp_pos"], atol=0.01)
        assert last["gripper_width"][0] < 0.005 and ref_last["gripper_width"][0] < 0.005
        assert np.all(np.isfinite(last["wrench"]))
        # The object state follows the TCP (block relative to the TCP).
        np.testing.assert_allclose(last["object"][7:10], ref_last["object"][7:10], atol=0.01)
        assert env.arm.status.counter("nonfinite") == 0
        # A second client cannot take the arm while this one holds the lease.
        with pytest.raises(DriverError, match="refused the lease"):
            ZenohFr3Env(make_task("drawer"), drawer_node, timeout_s=2.0)
        # A new episode: the scene is drawn again and the arm is home.
        again, _ = env.reset(seed=3)
        np.testing.assert_allclose(again["object"], first["object"], atol=2e-3)
        np.testing.assert_allclose(again["tcp_pos"], first["tcp_pos"], atol=2e-3)
    finally:
        env.close()


def test_mori_train_runs_on_the_arm_node(drawer_node, tmp_path, capsys):
    tiny = [
        "--set", "agent.hidden=[32, 32]", "--set", "agent.gate_hidden=[16, 16]",
        "--set", "run.demos=2", "--set", "run.env_steps=30", "--set", "run.eval_every=1000",
        "--set", "run.max_episode_steps=15", "--set", "run.final_eval_episodes=1",
        "--set", "learner.offline_iterations=20", "--set", "learner.batch_size=32",
    ]  # fmt: skip
    # The simulated human judges the in-process simulation only: refused with a reason.
    assert main(["train", "--arm", drawer_node, "--runs-dir", str(tmp_path), *tiny]) == 2
    assert "--no-human" in capsys.readouterr().err
    code = main(
        ["train", "--arm", drawer_node, "--no-human", "--runs-dir", str(tmp_path), "--json", *tiny]
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["env_steps"] >= 30 and report["episodes"] == 2
    assert report["deterministic"]["episode_length"] > 0
