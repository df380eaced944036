"""`mori replay` and `mori analyze switches`: what the episode logs say (the switch statistics
themselves are :mod:`mori.pipeline.switches`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mori.errors import ConfigError
from mori.learning.episode_log import read_log
from mori.pipeline.plots import pyplot, save_figure
from mori.pipeline.switches import analyze_switches, switch_jumps

__all__ = ["analyze_switches", "plot_episode", "replay", "summarize", "switch_jumps"]


def plot_episode(file: Path, out: Path) -> Path:
    """Q and sigma (the ensemble spread, eq. 5-6) of each expert over one episode, switches and
    interventions marked; the title names the episode and its outcome."""
    plt = pyplot()
    log = read_log(file)
    steps = log["/mori/step"]
    if not steps:
        raise ConfigError(f"{file} has no steps")
    end = next((m for m in log["/mori/episode"] if m.get("kind") == "end"), {})
    outcome = {True: "success", False: "failure"}.get(end.get("success"), "unfinished")
    k = [s["step"] for s in steps]
    fig, (ax_q, ax_s) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    ax_q.plot(k, [s["q_bc"] for s in steps], label="Q(s, a_bc)")
    ax_q.plot(k, [s["q_rl"] for s in steps], label="Q(s, a_rl)")
    ax_s.plot(k, [s["sigma_bc"] for s in steps], label="sigma_bc")
    ax_s.plot(k, [s["sigma_rl"] for s in steps], label="sigma_rl")
    for ax in (ax_q, ax_s):
        for sw in log["/mori/switch"]:
            ax.axvline(sw["step"], color="k", lw=0.6, ls="--")
        human = [s["step"] for s in steps if s["intervened"]]
        if human:
            ax.scatter(human, np.full(len(human), ax.get_ylim()[0]), marker="|", c="r", s=30)
        ax.legend(loc="upper right", fontsize=8)
    ax_q.set_ylabel("Q")
    # sigma_bc (~1e-2) and sigma_rl (~1) differ by orders of magnitude: a log axis shows both.
    ax_s.set_yscale("log")
    ax_s.set_ylabel("sigma (log)")
    ax_s.set_xlabel("policy step (dashed: expert switch, red: intervention)")
    fig.suptitle(f"{Path(file).name}: {outcome}, {len(steps)} steps", fontsize=10)
    return save_figure(fig, out)


def summarize(file: Path) -> dict:
    log = read_log(file)
    start = next((m for m in log["/mori/episode"] if m["kind"] == "start"), {})
    end = next((m for m in log["/mori/episode"] if m["kind"] == "end"), None)
    steps = log["/mori/step"]
    return {
        "file": str(file),
        "task": start.get("task"),
        "seed": start.get("seed"),
        "steps": len(steps),
        "complete": end is not None,
        "success": None if end is None else end.get("success"),
        "interventions": sum(m["kind"] == "start" for m in log["/mori/intervention"]),
        "switches": len(log["/mori/switch"]),
        "rl_steps": sum(s["expert"] == "rl" for s in steps),
        "human_steps": sum(s["intervened"] for s in steps),
    }


def replay(file: Path) -> dict:
    """Re-execute the logged actions from the logged initial state in the simulator; report
    how far the replayed TCP path departs from the logged one."""
    from mori.envs.fr3_env import Fr3Env
    from mori.tasks import make_task

    log = read_log(file)
    start = next((m for m in log["/mori/episode"] if m["kind"] == "start"), None)
    if start is None or not start.get("task"):
        raise ConfigError(f"{file} has no simulated episode start to replay from")
    env = Fr3Env(make_task(start["task"]))
    try:
        obs, _ = env.reset(seed=start["seed"])
        qpos_err = float(np.max(np.abs(env.driver.data.qpos - np.asarray(start["qpos"]))))
        steps = log["/mori/step"]
        worst, info = 0.0, {}
        for i, s in enumerate(steps):
            worst = max(worst, float(np.linalg.norm(obs["tcp_pos"] - np.asarray(s["tcp_pos"]))))
            obs, _, term, trunc, info = env.step(np.asarray(s["action"], np.float32))
            if (term or trunc) and i < len(steps) - 1:
                break
        return {
            **summarize(file),
            "initial_qpos_err": qpos_err,
            "max_tcp_deviation_m": worst,
            "replayed_success": bool(info.get("is_success", False)),
        }
    finally:
        env.close()
