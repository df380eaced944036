"""`mori bench train`: Stage II's throughput on a task's preset, with the simulated human."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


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
    from mori.pipeline import config as run_config
    from mori.pipeline.train import train

    config = run_config.load(run_config.preset_path(task))
    config = dataclasses.replace(
        config,
        run=dataclasses.replace(
            config.run,
            env_steps=steps,
            eval_every=10 * steps + 1,
            final_eval_episodes=1,
            seed=seed,
        ),
        learner=dataclasses.replace(config.learner, overlap=overlap),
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


def _pinned(core: int | None):
    """A preexec_fn that pins the child to one core (None: leave it)."""
    if core is None:
        return None
    return lambda: os.sched_setaffinity(0, {core})


def run_split(*, task: str = "drawer", steps: int = 2000, seed: int = 0) -> dict:
    """The same Stage II with the learner and the actor in two processes (``mori train --role
    learner|actor``), each pinned to its own core where there are two: the actor's steps per
    second of its episodes' wall time (its waits for a slower learner included) and the update
    ratio it acted under (the learner's updates in the last parameters it acted with, per step).
    """
    from mori.net.zenoh_session import free_port

    port = free_port()
    cores = sorted(os.sched_getaffinity(0))
    learner_core, actor_core = (cores[1], cores[0]) if len(cores) >= 2 else (None, None)
    overrides = [
        f"run.env_steps={steps}",
        f"run.eval_every={10 * steps + 1}",
        "run.final_eval_episodes=1",
        f"run.seed={seed}",
    ]
    base = [sys.executable, "-m", "mori.tools.cli", "train", "--preset", task, "--json"]
    base += ["--learner-port", str(port)] + [a for o in overrides for a in ("--set", o)]
    with tempfile.TemporaryDirectory(prefix="mori-bench-split-") as tmp:
        t0 = time.perf_counter()
        learner = subprocess.Popen(
            [*base, "--role", "learner", "--runs-dir", "learner"],
            cwd=tmp,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            preexec_fn=_pinned(learner_core),
        )
        try:
            actor = subprocess.run(
                [*base, "--role", "actor", "--runs-dir", "actor"],
                cwd=tmp,
                capture_output=True,
                text=True,
                preexec_fn=_pinned(actor_core),
                timeout=3600,
            )
            learner_out, _ = learner.communicate(timeout=600)
        finally:
            if learner.poll() is None:
                learner.kill()
                learner.wait()
        total_s = time.perf_counter() - t0
        if actor.returncode != 0 or learner.returncode != 0:
            raise RuntimeError(
                f"split run failed (actor {actor.returncode}, learner {learner.returncode}): "
                f"{actor.stderr[-2000:]}"
            )
        report = json.loads(actor.stdout)
        learner_summary = json.loads(learner_out)
        lines = [
            json.loads(x)
            for x in (Path(tmp) / report["run"] / "metrics.jsonl").read_text().splitlines()
        ]
    episodes = [m for m in lines if m["kind"] == "episode"]
    stage2_s = report["train_s"]
    acted = episodes[-1]["updates"] if episodes else 0
    return {
        "task": task,
        "mode": "split",
        "cores": {"learner": learner_core, "actor": actor_core},
        "stage2_steps": report["env_steps"],
        "stage2_s": round(stage2_s, 1),
        "stage2_steps_per_s": round(report["env_steps"] / stage2_s, 1),
        "updates_per_s": round(acted / stage2_s, 1),
        "utd": round(acted / max(1, report["env_steps"]), 3),
        "updates_total": learner_summary["updates"],
        "actor_waited_s": round(episodes[-1].get("waited_s", 0.0), 1) if episodes else 0.0,
        "episodes": report["episodes"],
        "total_s": round(total_s, 1),
    }
