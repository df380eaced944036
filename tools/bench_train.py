"""`mori bench train`: Stage II's throughput on a task's preset, with the simulated human."""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path


def run(*, task: str = "drawer", steps: int = 2000, overlap: bool = False, seed: int = 0) -> dict:
    """Train the task's preset to ``steps`` Stage II steps (no periodic evaluation, one final
    episode) and report Stage II's environment steps and updates per second of its episodes'
    wall time, and the measured update-to-data ratio."""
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
