"""`mori experiments`: the paper's four comparisons, in simulation, over seeds.

Every (algorithm, seed) pair is one `mori train` run (same preset, same budget); the tables
give mean and standard deviation over seeds of the final deterministic and stochastic success,
episode length, training time, demo ratio, auto-success ratio, RL-expert ratio, the
environment steps to the first evaluation at >= 95% success, and, for the regularisation table,
the end-effector jump across expert switches from the runs' MCAP logs.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from mori import pipeline, run_config
from mori.run_config import NOT_BUILT, TrainConfig
from mori.tools.log_tools import analyze_switches

TABLES = {
    "MoRI vs ConRFT": ["mori", "conrft"],
    "MoRI vs its sub-experts": ["mori", "bc", "rl"],
    "Without BC regularisation": ["mori", "mori-noreg"],
    "DQN vs DBC gripper": ["mori", "mori-dqn"],
}
COLUMNS = [
    ("success (det)", lambda r: r["deterministic"]["success_rate"]),
    ("success (stoch)", lambda r: r["stochastic"]["success_rate"]),
    ("episode length", lambda r: r["deterministic"]["episode_length"]),
    ("train time (s)", lambda r: r["train_s"]),
    ("demo ratio", lambda r: r["demo_ratio"]),
    ("auto-success ratio", lambda r: r["auto_success_ratio"]),
    ("RL-expert ratio", lambda r: r["deterministic"]["rl_ratio"]),
    ("steps to 95%", lambda r: r["steps_to_converge"]),
    ("switch jump (m)", lambda r: r.get("switch_jump_mean_m")),
]


def run(base: TrainConfig, seeds: list[int], out: Path, *, algos: list[str] | None = None) -> dict:
    wanted = algos or sorted({a for t in TABLES.values() for a in t})
    reports: dict[str, list[dict]] = {}
    for algo in wanted:
        if algo in NOT_BUILT:
            continue
        for seed in seeds:
            config = dataclasses.replace(
                base,
                run=dataclasses.replace(base.run, algo=algo, seed=seed, runs_dir=str(out / "runs")),
            )
            report = pipeline.train(config, progress=False)
            logs = sorted(Path(report["run"]).glob("logs/*.mcap"))
            if logs:
                jumps = analyze_switches(logs)["switch_jump_m"]["all"]
                report["switch_jump_mean_m"] = jumps["mean"]
            reports.setdefault(algo, []).append(report)
    result = {"task": base.run.task, "seeds": seeds, "tables": tables(reports), "runs": reports}
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiments.json").write_text(json.dumps(result, indent=2))
    (out / "experiments.md").write_text(markdown(result))
    return result


def _mean_std(values: list) -> dict | None:
    xs = [v for v in values if v is not None]
    if not xs:
        return None
    return {"mean": float(np.mean(xs)), "std": float(np.std(xs)), "n": len(xs)}


def tables(reports: dict[str, list[dict]]) -> dict:
    out = {}
    for title, algos in TABLES.items():
        rows = {}
        for algo in algos:
            if algo not in reports:
                rows[algo] = NOT_BUILT.get(algo, "not run")
                continue
            rows[algo] = {name: _mean_std([f(r) for r in reports[algo]]) for name, f in COLUMNS}
        out[title] = rows
    return out


def markdown(result: dict) -> str:
    lines = [f"# MoRI experiments on `{result['task']}` (seeds {result['seeds']})", ""]
    for title, rows in result["tables"].items():
        lines += [f"## {title}", "", "| algo | " + " | ".join(n for n, _ in COLUMNS) + " |"]
        lines.append("|---" * (len(COLUMNS) + 1) + "|")
        for algo, row in rows.items():
            if isinstance(row, str):
                lines.append(f"| {algo} | {row} |" + " |" * (len(COLUMNS) - 1))
                continue
            cells = []
            for name, _ in COLUMNS:
                c = row[name]
                cells.append("n/a" if c is None else f"{c['mean']:.3g} ± {c['std']:.2g}")
            lines.append(f"| {algo} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def base_config(preset: str, task: str | None, budget: float | None) -> TrainConfig:
    config = run_config.load(run_config.preset_path(preset))
    if task is not None:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, task=task))
    return config.scaled(budget) if budget is not None else config
