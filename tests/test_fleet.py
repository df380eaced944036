"""Several actors feeding one learner over loopback Zenoh (`mori train --role learner` and
`--role actor --actor-id K`): two in-process simulations and one task on a sim arm node, one
actor killed mid-episode and restarted. Every episode an actor finished reaches the learner
once, and no actor waits for another."""

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from helpers import start_sim_node, tiny_train_args
from mori.net.zenoh_session import free_port

BUDGET = 1200
TINY = tiny_train_args(env_steps=BUDGET, eval_every=100000)


def _train(role_args: list[str], out: Path) -> subprocess.Popen:
    log = open(out, "w")
    cmd = [sys.executable, "-P", "-m", "mori.tools.cli", "train", "--json", *role_args, *TINY]
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)


def _lines(path: Path, kind: str = "episode") -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line being written
            continue
        if record.get("kind") == kind:
            out.append(record)
    return out


def _run_dir(runs: Path) -> Path | None:
    found = list(runs.glob("*/metrics.jsonl")) if runs.exists() else []
    return found[0].parent if found else None


def _wait(pred, timeout_s: float, procs: list[subprocess.Popen], what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        for p in procs:
            assert p.poll() is None, f"a process exited while waiting for {what}"
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
        time.sleep(0.05)


def test_three_actors_feed_one_learner_one_killed_mid_episode_and_restarted(tmp_path):
    port = free_port()
    at = ["--learner-port", str(port)]
    node_port = free_port()
    node, line = start_sim_node("--task", "drawer", port=node_port)
    assert "serving" in line
    node_url = f"zenoh://127.0.0.1:{node_port}/fr3"
    procs: list[subprocess.Popen] = [node]
    try:
        learner = _train(
            ["--role", "learner", *at, "--runs-dir", str(tmp_path / "learner")],
            tmp_path / "learner.out",
        )
        procs.append(learner)
        # Actor 3 drives the task on the arm node (its own simulation in another process;
        # no simulated human there); actor 2 runs in-process and is killed mid-episode.
        a3 = _train(
            ["--role", "actor", "--actor-id", "3", *at, "--arm", node_url, "--no-human",
             "--runs-dir", str(tmp_path / "a3")],
            tmp_path / "a3.out",
        )  # fmt: skip
        a2 = _train(
            ["--role", "actor", "--actor-id", "2", *at, "--runs-dir", str(tmp_path / "a2")],
            tmp_path / "a2.out",
        )
        procs += [a3, a2]

        def a2_mid_episode() -> bool:
            run = _run_dir(tmp_path / "a2")
            if run is None:
                return False
            done = len(_lines(run / "metrics.jsonl"))
            # an episode's log is opened when it starts: one more log than finished episodes
            return done >= 1 and len(list((run / "logs").glob("*.mcap"))) > done

        _wait(a2_mid_episode, 240, procs, "actor 2 in its second episode")
        os.kill(a2.pid, signal.SIGKILL)
        a2.wait(timeout=30)
        procs.remove(a2)
        killed_run = _run_dir(tmp_path / "a2")
        # Restarted with the same id, and actor 1 (the evaluating one) joins.
        a2b = _train(
            ["--role", "actor", "--actor-id", "2", *at, "--runs-dir", str(tmp_path / "a2b")],
            tmp_path / "a2b.out",
        )
        a1 = _train(
            ["--role", "actor", "--actor-id", "1", *at, "--runs-dir", str(tmp_path / "a1")],
            tmp_path / "a1.out",
        )
        procs += [a2b, a1]
        for p in (a1, a2b, a3, learner):
            assert p.wait(timeout=400) == 0, (tmp_path / "learner.out").read_text()[-2000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()

    learner_run = _run_dir(tmp_path / "learner")
    learned = json.loads((learner_run / "learner.json").read_text())
    taken = _lines(learner_run / "metrics.jsonl")
    # Every (incarnation, seq) taken in once, each incarnation's episodes 1..n in order.
    keys = [(m["source"], m["seq"]) for m in taken]
    assert len(keys) == len(set(keys))
    by_source: dict[str, list[int]] = {}
    for m in taken:
        by_source.setdefault(m["source"], []).append(m["seq"])
    assert all(seqs == list(range(1, len(seqs) + 1)) for seqs in by_source.values())
    assert Counter(m["actor"] for m in taken).keys() == {1, 2, 3}
    # Actor 2 is two incarnations: the restarted one's episodes were not taken for replays.
    sources_of = {a: {m["source"] for m in taken if m["actor"] == a} for a in (1, 2, 3)}
    assert [len(sources_of[a]) for a in (1, 2, 3)] == [1, 2, 1]
    assert learned["replayed"] == 0
    assert learned["actors"]["2"]["incarnations"] == 2
    # What each actor says it finished is what the learner took in from it; the killed actor
    # may have sent one episode whose line it did not live to write.
    for runs, killed in ((tmp_path / "a1", False), (tmp_path / "a2b", False),
                         (tmp_path / "a3", False), (killed_run.parent, True)):  # fmt: skip
        run = killed_run if killed else _run_dir(runs)
        own = {(m["source"], m["seq"]) for m in _lines(run / "metrics.jsonl")}
        assert own and own <= set(keys)
        source = next(iter(own))[0]
        extra = len(by_source[source]) - len(own)
        assert extra in ((0, 1) if killed else (0,))
    # The learner learned from exactly the steps it took in, at 1 update a step.
    steps = sum(m["length"] for m in taken)
    assert learned["env_steps"] == steps == learned["replay"] >= BUDGET
    assert learned["updates"] == steps and learned["episodes"] == len(taken)
    assert sum(a["steps"] for a in learned["actors"].values()) == steps
    # No actor waited for the killed one: actor 3 went on while actor 2 was down.
    restarted = _lines(_run_dir(tmp_path / "a2b") / "metrics.jsonl")[0]["source"]
    order = [m["source"] for m in taken]
    (killed,) = sources_of[2] - {restarted}
    killed_at = max(i for i, s in enumerate(order) if s == killed)
    restarted_at = order.index(restarted)
    assert killed_at < restarted_at
    assert any(m["actor"] == 3 for m in taken[killed_at + 1 : restarted_at])
    # Actor 1 evaluated and reported the run; the others reported their own episodes.
    report1 = json.loads((_run_dir(tmp_path / "a1") / "report.json").read_text())
    report3 = json.loads((_run_dir(tmp_path / "a3") / "report.json").read_text())
    assert "deterministic" in report1 and "deterministic" not in report3
    assert report1["updates"] == learned["updates"] and report1["actors"] == learned["actors"]
    assert report3["actor"]["env_steps"] == learned["actors"]["3"]["steps"]
