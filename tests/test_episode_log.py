"""MCAP episode logs: round trip, a pinned golden file, crash safety, and the switch analysis."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mori.learning.episode_log import SCHEMAS, EpisodeLog, EpisodeRecorder, _plain, read_log
from mori.tools.log_tools import analyze_switches, plot_episode, replay, summarize

GOLDEN = Path(__file__).parent / "data" / "golden_episode.mcap"


def _obs(p):
    return {
        "tcp_pos": np.asarray(p, float),
        "tcp_quat": np.array([1.0, 0, 0, 0]),
        "gripper_width": np.array([0.08]),
        "object": np.array([0.5, 0.0]),
    }


def _record(expert, intervened=False, **kw):
    base = {
        "t": 0.0,
        "action": np.zeros(7),
        "proposal": np.zeros(7),
        "expert": expert,
        "w_bc": 0.6,
        "w_rl": 0.4,
        "sigma_bc": 0.01,
        "sigma_rl": 0.02,
        "q_bc": 1.0,
        "q_rl": 1.5,
        "reward": 0.0,
        "intervened": intervened,
    }
    return {**base, **kw}


# A hand-made episode: bc, bc, rl (switch, 3 cm), human, human (intervention), rl, bc (switch).
EXPERTS = ["bc", "bc", "rl", "human", "human", "rl", "bc"]
PATH = [[0.4, 0, 0.3], [0.41, 0, 0.3], [0.42, 0, 0.3], [0.45, 0, 0.3], [0.46, 0, 0.3],
        [0.47, 0, 0.3], [0.48, 0, 0.3], [0.48, 0.01, 0.3]]  # fmt: skip


def write_episode(path: Path, *, fixed_time=False) -> EpisodeRecorder:
    with EpisodeLog(path) as log:
        rec = EpisodeRecorder(log)
        rec.start(task="drawer", seed=3, updates=100)
        for i, e in enumerate(EXPERTS):
            rec.step(
                _obs(PATH[i]),
                _obs(PATH[i + 1]),
                _record(e, intervened=e == "human", t=0.1 * i),
            )
        rec.end(success=True, end="success")
    return rec


def test_what_is_logged_is_what_is_read_back_on_every_topic(tmp_path):
    rec = write_episode(tmp_path / "ep.mcap")
    log = read_log(tmp_path / "ep.mcap")
    assert set(log) == set(SCHEMAS)
    steps = log["/mori/step"]
    assert [s["expert"] for s in steps] == EXPERTS
    np.testing.assert_allclose([s["tcp_pos"] for s in steps], PATH[:-1])
    assert steps[2]["q_rl"] == 1.5 and steps[3]["intervened"]
    read_back = [{k: v for k, v in m.items() if k != "v"} for m in log["/mori/switch"]]
    assert json.dumps(read_back) == json.dumps(_plain(rec.switches))
    assert [(s["from"], s["to"], s["step"]) for s in rec.switches] == [
        ("bc", "rl", 2),
        ("rl", "bc", 6),
    ]
    assert [(m["kind"], m["step"]) for m in log["/mori/intervention"]] == [
        ("start", 3),
        ("end", 5),
    ]
    poses = log["/mori/tcp"]
    assert len(poses) == len(EXPERTS) and poses[0]["frame_id"] == "fr3_link0"
    assert poses[-1]["pose"]["position"] == dict(zip("xyz", PATH[-1], strict=True))
    assert [m["kind"] for m in log["/mori/episode"]] == ["start", "end"]
    summary = summarize(tmp_path / "ep.mcap")
    assert summary["interventions"] == 1 and summary["switches"] == 2 and summary["success"]


def test_camera_frames_and_the_arm_are_logged_for_foxglove(tmp_path):
    """With cameras, every camera_every-th step's frame as a foxglove.CompressedImage (a JPEG
    that decodes back to the frame); with the arm's points, the arm as a SceneUpdate."""
    import base64
    import io

    from PIL import Image

    rng = np.random.default_rng(0)
    # a smooth frame (JPEG is lossy on noise): a gradient and a square
    frame = np.zeros((32, 48, 3), np.uint8)
    frame[..., 0] = np.linspace(0, 255, 48, dtype=np.uint8)[None, :]
    frame[8:20, 10:30, 1] = 200
    points = rng.normal(size=(9, 3))
    with EpisodeLog(tmp_path / "cam.mcap") as log:
        rec = EpisodeRecorder(log, camera_every=2)
        for i in range(5):
            obs = {**_obs(PATH[i]), "image_wrist": frame}
            rec.step(obs, _obs(PATH[i + 1]), _record("bc"), arm_points=points)
    log = read_log(tmp_path / "cam.mcap")
    images = log["/mori/camera/wrist"]
    assert len(images) == 3  # steps 0, 2, 4
    assert images[0]["format"] == "jpeg" and images[0]["frame_id"] == "wrist"
    decoded = np.asarray(Image.open(io.BytesIO(base64.b64decode(images[0]["data"]))))
    assert decoded.shape == frame.shape
    assert np.abs(decoded.astype(int) - frame).mean() < 10.0  # lossy (chroma subsampled)
    arm = log["/mori/arm"]
    assert len(arm) == 5
    line = arm[-1]["entities"][0]["lines"][0]["points"]
    np.testing.assert_allclose([[p["x"], p["y"], p["z"]] for p in line], points)
    from mcap.reader import make_reader

    with open(tmp_path / "cam.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names["/mori/camera/wrist"] == "foxglove.CompressedImage"
    assert names["/mori/arm"] == "foxglove.SceneUpdate"


def test_the_golden_file_pins_the_format(tmp_path):
    """The committed file was written by this code at format v1; it must read the same. (Topics
    added since, /mori/arm, /mori/arm_state and the cameras', are not in it: an addition, not
    a change.)"""
    write_episode(tmp_path / "new.mcap")
    golden, new = read_log(GOLDEN), read_log(tmp_path / "new.mcap")
    old_topics = [t for t in SCHEMAS if t not in ("/mori/arm", "/mori/arm_state")]
    for topic in old_topics:
        a, b = golden[topic], new[topic]
        if topic == "/mori/tcp":  # wall-clock stamps differ
            a = [m["pose"] for m in a]
            b = [m["pose"] for m in b]
        assert a == b, topic
    from mcap.reader import make_reader

    with open(GOLDEN, "rb") as f:
        summary = make_reader(f).get_summary()
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names == {t: SCHEMAS[t][0] for t in old_topics}


WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from mori.learning.episode_log import EpisodeLog
    log = EpisodeLog(sys.argv[1])  # the default flush deadline
    i = 0
    while True:
        log.write("/mori/step", {"step": i, "sent": time.monotonic()})
        print(i, time.monotonic(), flush=True)
        i += 1
        # Steps at 60 Hz, and every 10th a 0.3 s pause, as the learner's updates make.
        time.sleep(0.3 if i % 10 == 0 else 1 / 60)
    """
)


def test_a_killed_writer_loses_at_most_the_last_half_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-P", "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True
    )
    sent = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            i, t = line.split()
            sent.append((int(i), float(t)))
            if len(sent) > 5 and sent[-1][1] - sent[5][1] > 2.5:
                break
    finally:
        kill_time = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    steps = [m["step"] for m in read_log(path)["/mori/step"]]
    must_have = [i for i, t in sent if t < kill_time - 0.5]  # the documented bound
    assert must_have and set(must_have) <= set(steps)
    assert steps == list(range(len(steps)))  # in order, nothing invented


def test_analyze_switches_matches_a_direct_computation(tmp_path):
    files = []
    for k in range(2):
        write_episode(tmp_path / f"ep{k}.mcap")
        files.append(tmp_path / f"ep{k}.mcap")
    result = analyze_switches(files)
    # Directly from PATH: bc->rl at step 2 moves 0.03 m, rl->bc at step 6 moves 0.01 m.
    j = result["switch_jump_m"]
    assert j["bc_to_rl"]["mean"] == pytest.approx(0.03) and j["bc_to_rl"]["n"] == 2
    assert j["rl_to_bc"]["mean"] == pytest.approx(0.01) and j["rl_to_bc"]["n"] == 2
    assert j["all"]["max"] == pytest.approx(0.03) and j["all"]["mean"] == pytest.approx(0.02)
    assert result["rl_ratio_by_checkpoint"] == {"100": pytest.approx(2 / 5)}
    png = plot_episode(files[0], tmp_path / "plots" / "ep0.png")
    assert png.read_bytes()[:4] == b"\x89PNG"
    json.dumps(result)


def test_a_logged_learner_episode_on_the_fr3_analyses_like_the_episode_in_memory(tmp_path):
    """A seeded (untrained, stochastic) MoRI episode on the drawer task: the log's switch
    analysis equals a direct computation from the steps seen in memory."""
    from mori.envs.fr3_env import Fr3Env
    from mori.learning.learner import LearnerConfig, MoRILearner
    from mori.policies.agent import MoRIConfig
    from mori.tasks import make_task

    env = Fr3Env(make_task("drawer"))
    step0, last = env.step, {}

    def step(action):  # the episode's final observation, which no step is seen from
        out = step0(action)
        last["tcp"] = out[0]["tcp_pos"].astype(float)
        return out

    env.step = step
    # An untrained gate may never switch on a seed (its initial weights put every state on one
    # side), and which seeds do moves with the observation's size: the first of a few seeded
    # learners whose episode switches experts (at c8dacae, seed 1).
    try:
        for seed in (1, 2, 3, 4):
            cfg = LearnerConfig(
                agent=MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16)),
                seed=seed,
                control_log_every=50,
            )
            learner = MoRILearner(env, cfg)
            seen: list[dict] = []
            path = tmp_path / f"ep-{seed}.mcap"
            with EpisodeLog(path) as log:
                result = learner.run_episode(train=False, seed=2, on_step=seen.append, log=log)
            if len({d["expert"] for d in seen}) > 1:
                break
    finally:
        env.close()
    tcp = [d["obs"]["tcp_pos"].astype(float) for d in seen] + [last["tcp"]]
    experts = [d["expert"] for d in seen]
    direct = []
    for k in range(1, len(seen)):
        if experts[k] != experts[k - 1]:
            direct.append(float(np.linalg.norm(tcp[k + 1] - tcp[k])))
    assert direct, "none of the seeded episodes switched experts"
    analysed = analyze_switches([path])
    assert analysed["switch_jump_m"]["all"]["n"] == len(direct)
    assert analysed["switch_jump_m"]["all"]["mean"] == pytest.approx(np.mean(direct), rel=1e-6)
    assert analysed["switch_jump_m"]["all"]["max"] == pytest.approx(max(direct), rel=1e-6)
    ratio = result.rl_steps / result.policy_steps
    assert analysed["rl_ratio_by_checkpoint"] == {"0": pytest.approx(ratio)}
    log = read_log(path)
    assert len(log["/mori/step"]) == result.length
    # 100 ticks per policy step, one telemetry message every 50.
    assert len(log["/mori/control"]) == 2 * result.length
    assert log["/mori/episode"][0]["task"] == "drawer"
    # Re-executing the logged actions from the logged start reproduces the logged path.
    replayed = replay(path)
    assert replayed["initial_qpos_err"] == 0.0
    assert replayed["max_tcp_deviation_m"] < 1e-6
    assert replayed["steps"] == result.length


def test_every_message_reaches_the_disk_within_half_a_second(tmp_path):
    """The flush schedule itself: each message's wait from ``write`` to the first flush after
    it, with messages 0.48 s apart (a poll-driven flush let such a message wait ~0.75 s)."""
    log = EpisodeLog(tmp_path / "timed.mcap")
    flushes: list[float] = []
    flush = log._writer.flush

    def timed_flush():
        flush()
        flushes.append(time.monotonic())

    log._writer.flush = timed_flush
    written = []
    for i in range(8):
        written.append(time.monotonic())
        log.write("/mori/step", {"step": i})
        time.sleep(0.48)
    log.close()
    waits = [min(f for f in flushes if f >= t) - t for t in written]
    assert max(waits) <= 0.5, waits
