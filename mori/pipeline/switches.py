"""The smoothness of expert switches, from the episode logs.

``analyze_switches`` reads every ``/mori/switch`` event: the end-effector position change across
the switch step (the paper reports 0.017 m with the BC regulariser, above 0.029 m without), split
by direction; and, per checkpoint (the update count an episode started at), the ratio of policy
steps the RL expert acted.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from mori.learning.episode_log import read_log


def _stats(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0, "mean": None, "std": None, "max": None}
    a = np.asarray(xs)
    return {"n": len(xs), "mean": float(a.mean()), "std": float(a.std()), "max": float(a.max())}


def switch_jumps(switches: list[dict]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"all": [], "bc_to_rl": [], "rl_to_bc": []}
    for s in switches:
        d = float(np.linalg.norm(np.subtract(s["tcp_after"], s["tcp_before"])))
        out["all"].append(d)
        out[f"{s['from']}_to_{s['to']}"].append(d)
    return out


def analyze_switches(files: list[Path]) -> dict:
    switches: list[dict] = []
    rl, policy = defaultdict(int), defaultdict(int)
    episodes = 0
    for f in files:
        log = read_log(f)
        start = next((m for m in log["/mori/episode"] if m["kind"] == "start"), {})
        ckpt = int(start.get("updates", 0))
        switches += log["/mori/switch"]
        for step in log["/mori/step"]:
            if step["expert"] != "human":
                policy[ckpt] += 1
                rl[ckpt] += step["expert"] == "rl"
        episodes += 1
    jumps = switch_jumps(switches)
    return {
        "files": episodes,
        "switch_jump_m": {k: _stats(v) for k, v in jumps.items()},
        "rl_ratio_by_checkpoint": {str(k): rl[k] / policy[k] for k in sorted(policy)},
    }
