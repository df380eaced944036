"""Actor and learner in two processes over loopback Zenoh: the wire format of episodes and
parameters, and `mori train --role learner` / `--role actor` end to end."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import tiny_train_args
from mori.learning.actor_learner import episode_message, episode_transitions
from mori.learning.buffers import HUMAN, Transition
from mori.learning.learner import EpisodeResult
from mori.net.codec import DecodeError, EpisodeMsg, ParamsMsg
from mori.net.zenoh_session import free_port
from mori.pipeline.train import kept_eval_steps
from mori.tools.cli import main

OBS, ACT = 5, 3


def _episode(steps=4) -> EpisodeResult:
    rng = np.random.default_rng(0)
    ts = [
        Transition(
            obs=rng.normal(size=OBS).astype(np.float32),
            action=rng.uniform(-1, 1, ACT).astype(np.float32),
            reward=float(i == steps - 1),
            next_obs=rng.normal(size=OBS).astype(np.float32),
            done=i == steps - 1,
            intervened=i == 1,
            expert=HUMAN if i in (1, 2) else i % 2,
        )
        for i in range(steps)
    ]
    return EpisodeResult(ts, True, steps, 1.0, 2, 0, 2)


def test_an_episode_crosses_the_wire_intact_and_bad_ones_are_refused():
    result = _episode()
    data = episode_message(7, 3, result, incarnation=2**64 - 5).encode()
    # head 28 bytes; 4 steps of (2 x 5 + 3 + 1) f32 and 4 x 3 flag bytes
    assert len(data) == 28 + 4 * 4 * 14 + 12
    msg = EpisodeMsg.decode(data, OBS, ACT)
    assert (msg.actor, msg.incarnation, msg.seq, msg.success) == (7, 2**64 - 5, 3, True)
    for a, b in zip(episode_transitions(msg), result.transitions, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.next_obs, b.next_obs)
        np.testing.assert_array_equal(a.action, b.action)
        fields = ("reward", "done", "intervened", "expert")
        assert [getattr(a, f) for f in fields] == [getattr(b, f) for f in fields]
    bad_action = episode_message(7, 3, result)
    bad_action.action[0, 0] = 1.5
    nan = episode_message(7, 3, result)
    nan.obs[2, 1] = np.nan
    for raw, dims, reason in (
        (data[:-1], (OBS, ACT), "malformed"),
        (data, (OBS + 1, ACT), "malformed"),
        (data[:2] + b"\x07" + data[3:], (OBS, ACT), "version"),
        (nan.encode(), (OBS, ACT), "nonfinite"),
        (bad_action.encode(), (OBS, ACT), "range"),
    ):
        with pytest.raises(DecodeError) as err:
            EpisodeMsg.decode(raw, *dims)
        assert err.value.reason == reason
    params = ParamsMsg(120, 300, True, {"demo_ratio": 0.5}, b"\x01\x02")
    assert ParamsMsg.decode(params.encode()) == params
    with pytest.raises(DecodeError):
        ParamsMsg.decode(params.encode()[:-2])


LAG = 5
TINY = tiny_train_args(env_steps=60, lag=LAG)


def test_the_learner_trains_on_the_episodes_of_an_actor_in_another_process(tmp_path, capsys):
    port = free_port()
    learner = subprocess.Popen(
        [sys.executable, "-P", "-m", "mori.tools.cli", "train", "--role", "learner",
         "--learner-port", str(port), "--runs-dir", str(tmp_path / "learner"), "--json", *TINY],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )  # fmt: skip
    try:
        code = main(
            ["train", "--role", "actor", "--learner-port", str(port),
             "--runs-dir", str(tmp_path / "actor"), "--json", *TINY]
        )  # fmt: skip
        out, _ = learner.communicate(timeout=120)
    finally:
        if learner.poll() is None:
            learner.kill()
            learner.wait()
    assert code == 0 and learner.returncode == 0
    actor_report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    learned = json.loads(out.strip().splitlines()[-1])
    actor_dir = next((tmp_path / "actor").iterdir())
    episodes = [
        json.loads(line)
        for line in (actor_dir / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "episode"
    ]
    sent = sum(m["length"] for m in episodes)
    # Every step the actor ran reached the learner, and was learned from at 1 update a step.
    assert sent >= 60 and learned["env_steps"] == sent == learned["replay"]
    assert learned["updates"] == sent and learned["episodes"] == len(episodes)
    # The actor never ran ahead of the ratio by more than the lag: after each episode but the
    # last (after which it acts no more) it waited for parameters carrying at least (its
    # steps - lag) updates.
    for m in episodes[:-1]:
        assert m["updates"] >= m["env_steps"] - LAG
    assert learned["refused"] == {"malformed": 0, "version": 0, "nonfinite": 0, "range": 0}
    # The human's corrections joined D_demo on the learner's side.
    interventions = sum(m["interventions"] for m in episodes)
    assert interventions > 0
    # The actor evaluated the learner's final parameters: its report carries the learner's
    # final counters and ratios.
    assert actor_report["updates"] == learned["updates"]
    assert actor_report["demo_ratio"] == pytest.approx(learned["demo_ratio"])
    assert (actor_dir / "report.json").exists() and list((actor_dir / "logs").glob("*.mcap"))
    learner_dir = next((tmp_path / "learner").iterdir())
    assert (learner_dir / "learner.json").exists() and list((learner_dir / "checkpoints").iterdir())


def test_a_split_run_is_one_command_one_folder_and_resumes(tmp_path, capsys):
    runs = tmp_path / "runs"
    evaluating = tiny_train_args(env_steps=60, eval_every=40, lag=LAG)
    argv = ["train", "--role", "split", "--runs-dir", str(runs), "--json", *evaluating]
    argv += ["--set", "run.eval_episodes=1"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    run = Path(report["run"])
    learner_dir = run / "learner"
    learned = json.loads((learner_dir / "learner.json").read_text())
    episodes = [
        json.loads(line)
        for line in (run / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "episode"
    ]
    # One folder: the actor's report, logs and metrics; the learner's checkpoints inside it.
    assert (run / "report.json").exists() and list((run / "logs").glob("*.mcap"))
    assert list((learner_dir / "checkpoints").iterdir())
    assert learned["env_steps"] == sum(m["length"] for m in episodes) == report["env_steps"]
    assert learned["updates"] == learned["env_steps"] == report["updates"]
    # Resumed to a longer budget: the learner goes on from its checkpoint, the fresh actor
    # from the learner's episode count (new scenes, new log files).
    config = (run / "config.toml").read_text().replace("env_steps = 60", "env_steps = 120")
    (run / "config.toml").write_text(config)
    (learner_dir / "config.toml").write_text(config)
    assert main(["train", "--role", "split", "--resume", str(run), "--json"]) == 0
    learned = json.loads((learner_dir / "learner.json").read_text())
    episodes = [
        json.loads(line)
        for line in (run / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "episode"
    ]
    numbers = [m["episode"] for m in episodes]
    assert numbers == sorted(set(numbers)) and learned["env_steps"] >= 120
    assert learned["episodes"] == len(episodes)
    # The actor's periodic evaluations kept the parameters they judged, one file each.
    evals = [
        json.loads(line)
        for line in (run / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "eval"
    ]
    assert evals and kept_eval_steps(run) == [m["boundary"] for m in evals]


def test_an_actor_whose_learner_died_stops_at_once(tmp_path):
    from mori.errors import DriverError
    from mori.pipeline import config as run_config
    from mori.pipeline import split_train

    config = run_config.apply_overrides(
        run_config.load(run_config.preset_path("drawer")), TINY[1::2]
    )
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="stopped"):
        # wait_s bounds the test: an actor ignoring learner_alive fails it, not hangs it.
        split_train.run_actor(
            config, port, tmp_path / "actor", progress=False, wait_s=20, learner_alive=lambda: False
        )
    assert time.monotonic() - t0 < 30


def test_a_split_run_whose_learner_fails_says_where_its_output_is(tmp_path, monkeypatch):
    from mori.errors import DriverError
    from mori.pipeline import config as run_config
    from mori.pipeline import split_train

    config = run_config.apply_overrides(
        run_config.load(run_config.preset_path("drawer")), TINY[1::2]
    )
    # The child gets a module that does not exist: it exits at once with an error.
    real_popen = split_train.subprocess.Popen

    def broken(cmd, **kw):
        return real_popen([cmd[0], "-P", "-m", "mori.no_such_module"], **kw)

    monkeypatch.setattr(split_train.subprocess, "Popen", broken)
    with pytest.raises(DriverError, match=r"learner\.log"):
        split_train.train_split(config, tmp_path / "run", progress=False)
    assert "No module named" in (tmp_path / "run" / "learner.log").read_text()


def test_a_learner_told_to_stop_saves_and_returns_without_an_actor(tmp_path):
    from mori.learning.checkpoint import latest_checkpoint
    from mori.pipeline import config as run_config
    from mori.pipeline import split_train

    config = run_config.apply_overrides(
        run_config.load(run_config.preset_path("drawer")), TINY[1::2]
    )
    summary = split_train.serve_learner(
        config, free_port(), tmp_path / "learner", progress=False, stop_when=lambda: True
    )
    assert summary["env_steps"] == 0 and summary["offline_updates"] == 20
    assert latest_checkpoint(tmp_path / "learner" / "checkpoints") is not None


def test_the_learner_knows_each_actor_by_incarnation_and_refuses_a_second_of_one_id():
    """In one process over loopback: a restarted actor's episodes (a new incarnation, seq from
    1 again) are new, a replayed message is not, and a second live actor 1 is refused."""
    import threading

    from pointmass import PointMassGrasp

    from mori.errors import DriverError
    from mori.learning.actor_learner import ActorClient, LearnerService
    from mori.learning.learner import LearnerConfig, MoRILearner
    from mori.net.zenoh_session import open_session
    from mori.policies.agent import MoRIConfig

    cfg = LearnerConfig(agent=MoRIConfig(hidden=(16, 16), gate_hidden=(8, 8)), batch_size=8)
    port = free_port()
    learner_session = open_session(listen=port)
    sessions = [open_session(connect=port) for _ in range(3)]
    service = LearnerService(MoRILearner(PointMassGrasp(), cfg), learner_session, "t")
    stop = threading.Event()
    taken: list = []

    def serve():  # what serve_learner does, without the updates
        while not stop.is_set():
            taken.extend(service.poll())
            service.publish()
            time.sleep(0.03)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    clients = []
    try:
        first = ActorClient(MoRILearner(PointMassGrasp(), cfg), sessions[0], "t", actor=1)
        clients.append(first)
        assert first.wait_for_learner(10)
        first.wait_params(10)
        first.ensure_unique()
        second = ActorClient(MoRILearner(PointMassGrasp(), cfg), sessions[1], "t", actor=1)
        clients.append(second)
        second.wait_params(10)
        with pytest.raises(DriverError, match="already feeds"):
            second.ensure_unique(timeout_s=1.0)
        second.close()
        clients.remove(second)
        # Episodes of two incarnations of actor 2, both numbered from 1; one sent twice.
        a = ActorClient(MoRILearner(PointMassGrasp(), cfg), sessions[2], "t", actor=2)
        clients.append(a)
        assert a.wait_for_learner(10)
        a.send(_episode())
        a._episodes.put(episode_message(2, 1, _episode(), a.incarnation).encode())  # replay
        a.leave()
        b_inc = a.incarnation ^ 1
        b_msg = episode_message(2, 1, _episode(), b_inc)
        a._episodes.put(b_msg.encode())
        deadline = time.monotonic() + 10
        while len(taken) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        stop.set()
        server.join()
        for c in clients:
            c.close()
        service.close()
        for s in (*sessions, learner_session):
            s.close()
    assert sorted((m.actor, m.incarnation, m.seq) for m in taken) == sorted(
        [(2, a.incarnation, 1), (2, b_inc, 1)]
    )
    assert service.replayed == 1
