"""towel_fold's scripted expert under DART noise: success, when, and the furthest stage, with a
longer time limit."""

import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.learning.demos import ExecutionNoise
from mori.tasks import make_task

noise = float(sys.argv[1])
n = int(sys.argv[2])
limit = int(sys.argv[3])
first = int(sys.argv[4]) if len(sys.argv) > 4 else 0
task = make_task("towel_fold")
type(task).max_steps = limit
env = Fr3Env(task)
disturb = ExecutionNoise(noise, dims=env.action_space.shape[0] - 1)
rows = []
for s in range(first, first + n):
    obs, _ = env.reset(seed=s)
    disturb.reset(s)
    ex = task.expert(np.random.default_rng(s), noise=0.0)
    stage, steps = 0, 0
    for _ in range(limit):
        steps += 1
        a = ex(env.view())
        a = disturb(a, env.action_space) if noise > 0 else a
        obs, r, term, trunc, info = env.step(a)
        stage = max(stage, task.progress(env.view()))
        if term or trunc:
            break
    f = task.fold_measures(env.driver.data)
    rows.append(
        dict(
            seed=s,
            success=bool(info.get("is_success")),
            steps=steps,
            stage=stage,
            moves=len(ex.moves),
            phase=ex.phase,
            **{kk: round(v, 3) for kk, v in f.items()},
        )
    )
    print(json.dumps(rows[-1]), flush=True)
print(
    "success",
    sum(r["success"] for r in rows),
    "of",
    n,
    "under 400:",
    sum(r["success"] and r["steps"] <= 400 for r in rows),
)
