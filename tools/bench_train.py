"""`mori bench train`: Stage II's throughput on a task's preset, with the simulated human."""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path


def bench_config(task: str, steps: int, seed: int):
    """The task's preset to ``steps`` Stage II steps, no periodic evaluation, one final
    episode."""
    from mori.pipeline import config as run_config

    config = run_config.load(run_config.preset_path(task))
    return dataclasses.replace(
        config,
        run=dataclasses.replace(
            config.run,
            env_steps=steps,
            eval_every=10 * steps + 1,
            final_eval_episodes=1,
            seed=seed,
        ),
    )


def run(
    *,
    task: str = "drawer",
    steps: int = 2000,
    overlap: bool = False,
    split: bool = False,
    seed: int = 0,
) -> dict:
    """Train the task's preset to ``steps`` Stage II steps (no periodic evaluation, one final
    episode) and report Stage II's environment steps and updates per second of its episodes'
    wall time, and the measured update-to-data ratio."""
    if split:
        return run_split(task=task, steps=steps, seed=seed)
    from mori.pipeline.train import train

    config = bench_config(task, steps, seed)
    config = dataclasses.replace(
        config, learner=dataclasses.replace(config.learner, overlap=overlap)
    )
    with tempfile.TemporaryDirectory(prefix="mori-bench-train-") as tmp:
        run_dir = Path(tmp) / "run"
        t0 = time.perf_counter()
        report = train(config, run_dir, progress=False)
        total_s = time.perf_counter() - t0
        lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    stage1_s = sum(m["wall_s"] for m in lines if m["kind"] == "stage1")
    stage2_s = report["train_s"] - stage1_s
    return {
        "task": task,
        "overlap": overlap,
        "stage2_steps": report["env_steps"],
        "stage2_s": round(stage2_s, 1),
        "stage2_steps_per_s": round(report["env_steps"] / stage2_s, 1),
        "updates_per_s": round(report["updates"] / stage2_s, 1),
        "utd": round(report["updates"] / max(1, report["env_steps"]), 3),
        "episodes": report["episodes"],
        "stage1_s": round(stage1_s, 1),
        "total_s": round(total_s, 1),
    }


def run_split(*, task: str = "drawer", steps: int = 2000, seed: int = 0) -> dict:
    """The same Stage II with the learner and the actor in two processes, one core each
    (``mori train --role split``): the actor's steps per second of its episodes' wall time
    (its waits for a slower learner included) and the update ratio it acted under (the
    learner's updates in the newest parameters it had at each episode's end, per step)."""
    from mori.pipeline.split_train import train_split

    with tempfile.TemporaryDirectory(prefix="mori-bench-split-") as tmp:
        config = bench_config(task, steps, seed)
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, runs_dir=tmp))
        t0 = time.perf_counter()
        report = train_split(config, progress=False)
        total_s = time.perf_counter() - t0
        run = Path(report["run"])
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        learned = json.loads((run / "learner" / "learner.json").read_text())
    episodes = [m for m in lines if m["kind"] == "episode"]
    stage2_s = report["train_s"]
    acted = episodes[-1]["updates"] if episodes else 0
    return {
        "task": task,
        "mode": "split",
        "stage2_steps": report["env_steps"],
        "stage2_s": round(stage2_s, 1),
        "stage2_steps_per_s": round(report["env_steps"] / stage2_s, 1),
        "updates_per_s": round(acted / stage2_s, 1),
        "utd": round(acted / max(1, report["env_steps"]), 3),
        "updates_total": learned["updates"],
        "actor_waited_s": round(sum(m.get("waited_s", 0.0) for m in episodes), 1),
        "episodes": report["episodes"],
        "total_s": round(total_s, 1),
    }
