"""`mori bench fleet`: one learner fed by 1, 2, 3 ... actors, each in its own process."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BENCH_DEMOS = 5
BENCH_OFFLINE_ITERATIONS = 200
"""Stage I shortened (what is measured is Stage II's intake; the networks and batch are the
preset's)."""


def _bench_config(task: str, steps: int, seed: int):
    from mori.tools.bench_train import bench_config

    config = bench_config(task, steps, seed)
    return dataclasses.replace(
        config,
        run=dataclasses.replace(config.run, demos=min(config.run.demos, BENCH_DEMOS)),
        learner=dataclasses.replace(
            config.learner,
            offline_iterations=min(config.learner.offline_iterations, BENCH_OFFLINE_ITERATIONS),
        ),
    )


def _train(args: list[str], log: Path) -> subprocess.Popen:
    # -P: a checkout's mori/ folder must not shadow the installed package.
    cmd = [sys.executable, "-P", "-m", "mori.tools.cli", "train", "--json", *args]
    with open(log, "w") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)


def _one(actors: int, config_path: Path, tmp: Path, timeout_s: float) -> dict:
    from mori.net.zenoh_session import free_port

    common = ["--learner-port", str(free_port()), "--preset", str(config_path)]
    learner = _train(
        ["--role", "learner", *common, "--runs-dir", str(tmp / "learner")], tmp / "l.log"
    )
    procs = [learner] + [
        _train(
            ["--role", "actor", "--actor-id", str(k), *common, "--runs-dir", str(tmp / f"a{k}")],
            tmp / f"a{k}.log",
        )
        for k in range(1, actors + 1)
    ]
    try:
        for p in procs:
            if p.wait(timeout=timeout_s) != 0:
                log = tmp / ("l.log" if p is learner else f"a{procs.index(p)}.log")
                raise RuntimeError(f"a fleet process failed: {log.read_text()[-2000:]}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    run = next((tmp / "learner").iterdir())
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    episodes = [m for m in records if m["kind"] == "episode"]
    learned = json.loads((run / "learner.json").read_text())
    # From the first received episode to the last: the steps and updates in between.
    span = episodes[-1]["time"] - episodes[0]["time"] if len(episodes) > 1 else float("nan")
    steps = sum(m["length"] for m in episodes[1:])
    updates = episodes[-1]["updates"] - episodes[0]["updates"]
    return {
        "actors": actors,
        "received_steps_per_s": round(steps / span, 1),
        "updates_per_s": round(updates / span, 1),
        "utd": round(learned["updates"] / max(1, learned["env_steps"]), 3),
        "span_s": round(span, 1),
        "episodes": len(episodes),
        "steps_by_actor": {k: v["steps"] for k, v in learned["actors"].items()},
    }


def run(
    *, actors: tuple[int, ...] = (1, 2, 3), task: str = "drawer", steps: int = 3000, seed: int = 0
) -> dict:
    """For each actor count: a learner and that many actors (the task's preset, the simulated
    human, Stage I shortened), every one its own process, until the learner has ``steps``
    Stage II steps; reports the learner's received steps and updates per second."""
    from mori.errors import ConfigError
    from mori.pipeline import config as run_config

    if not actors or min(actors) < 1:
        raise ConfigError("--actors: counts of at least 1")
    rows = []
    for n in actors:
        with tempfile.TemporaryDirectory(prefix="mori-bench-fleet-") as d:
            tmp = Path(d)
            path = tmp / "config.toml"
            run_config.save(_bench_config(task, steps, seed), path)
            t0 = time.perf_counter()
            row = _one(n, path, tmp, timeout_s=600 + steps)
            row["total_s"] = round(time.perf_counter() - t0, 1)
            rows.append(row)
    return {"task": task, "stage2_steps": steps, "runs": rows}
