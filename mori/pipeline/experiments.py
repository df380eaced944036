"""`mori experiments`: the paper's four comparisons, in simulation, over seeds.

Every (algorithm, seed) pair is one `mori train` run (same preset, same budget); the tables
give mean and standard deviation over seeds of the final deterministic and stochastic success,
episode length, training time, demo ratio, auto-success ratio, RL-expert ratio, the share of
Stage II steps the human drove, the environment steps to the first periodic evaluation at
>= 90% and >= 95% success (resolution: ``run.eval_every``), and the end-effector jump across
expert switches from the runs' MCAP logs.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import signal
import sys
from pathlib import Path

import numpy as np
from scipy.stats import fisher_exact

from mori.errors import ConfigError
from mori.pipeline import config as run_config
from mori.pipeline import cores
from mori.pipeline import train as pipeline
from mori.pipeline.config import TrainConfig
from mori.pipeline.plots import pyplot, save_figure
from mori.pipeline.switches import analyze_switches

TABLES = {
    "MoRI vs ConRFT": ["mori", "conrft"],
    "MoRI vs its sub-experts": ["mori", "bc", "rl"],
    "Without BC regularisation": ["mori", "mori-noreg"],
    "DQN vs DBC gripper": ["mori", "mori-dqn"],
}


def human_share(report: dict) -> float:
    """The share of Stage II steps the human drove."""
    return report["interventions"] / max(report["env_steps"], 1)


COLUMNS = [
    ("success (det)", lambda r: r["deterministic"]["success_rate"]),
    ("success (stoch)", lambda r: r["stochastic"]["success_rate"]),
    ("episode length", lambda r: r["deterministic"]["episode_length"]),
    ("train time (s)", lambda r: r["train_s"]),
    ("demo ratio", lambda r: r["demo_ratio"]),
    ("auto-success ratio", lambda r: r["auto_success_ratio"]),
    ("RL-expert ratio", lambda r: r["deterministic"]["rl_ratio"]),
    ("human share", human_share),
    ("steps to 90%", lambda r: steps_to(r, 0.9)),
    ("steps to 95%", lambda r: steps_to(r, pipeline.CONVERGED)),
    ("switch jump (m)", lambda r: r.get("switch_jump_mean_m")),
]


def steps_to(report: dict, success: float) -> int | None:
    """Stage II steps of a run at its first evaluation with at least this success, or None."""
    return pipeline.steps_to_success(_history(report["run"]), success)


def _history(run_folder: str) -> list[dict]:
    return pipeline.Metrics(Path(run_folder) / "metrics.jsonl").read()


def planned(base: TrainConfig, algo: str, seed: int, out: Path) -> TrainConfig:
    """The config of one (algorithm, seed) run: the base with only these three changed."""
    run = dataclasses.replace(base.run, algo=algo, seed=seed, runs_dir=str(out / "runs"))
    return dataclasses.replace(base, run=run)


def find_run(config: TrainConfig) -> Path | None:
    """An earlier run folder of this config (the newest), finished or killed: the same
    :func:`run_config.identity`, wherever the folder lives."""
    r = config.run
    found = []
    for folder in sorted(Path(r.runs_dir).glob(f"*-{r.task}-{r.algo}-s{r.seed}*")):
        try:
            loaded = pipeline.load_run(folder)
        except (ConfigError, ValueError):  # an unreadable config (TOML errors are ValueErrors)
            continue
        if run_config.identity(loaded) == run_config.identity(config):
            found.append(folder)  # an archived or moved run is the same run
    return found[-1] if found else None


def _finished(config: TrainConfig) -> bool:
    folder = find_run(config)
    return folder is not None and (folder / "report.json").exists()


def run_one(config: TrainConfig) -> dict:
    """One run's report: read from its folder if it finished, resumed if it was killed, else
    trained from scratch. Top level so that a worker process can import it."""
    folder = find_run(config)
    if folder is not None and (folder / "report.json").exists():
        report = {"run": str(folder), **json.loads((folder / "report.json").read_text())}
    elif folder is not None:
        report = pipeline.train(config, folder, resume=True, progress=False)
    else:
        report = pipeline.train(config, progress=False)
    steps, success = eval_curve(report["run"])
    report["evaluations"] = [[int(n), float(x)] for n, x in zip(steps, success, strict=True)]
    logs = sorted(Path(report["run"]).glob("logs/*.mcap"))
    if logs:
        jumps = analyze_switches(logs)["switch_jump_m"]["all"]
        report["switch_jump_mean_m"] = jumps["mean"]
    return report


def _exit_on_sigterm(signum, frame) -> None:
    sys.exit(128 + signum)


def run(
    base: TrainConfig,
    seeds: list[int],
    out: Path,
    *,
    algos: list[str] | None = None,
    jobs: int = 1,
    train: bool = True,
) -> dict:
    """Every (algorithm, seed) run, ``jobs`` at a time in separate processes; runs already in
    ``out/runs`` with the same config are reused (finished) or resumed (killed), so a killed
    or extended experiment loses at most one episode per run. Without ``train`` only the
    finished runs are tabulated; the rest are left out (a row with none says "not run")."""
    if jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {jobs}")
    wanted = algos or sorted({a for t in TABLES.values() for a in t})
    # seed by seed: an experiment cut short still compares the algorithms on the same seeds
    configs = [planned(base, a, s, out) for s in seeds for a in wanted]
    if not train:
        configs = [c for c in configs if _finished(c)]
    if jobs > 1:
        # spawn, not fork: a forked JAX runtime deadlocks. A Pool, not an executor: leaving its
        # block on an error or a signal terminates the workers instead of waiting for them
        # (their runs resume); SIGTERM is made an exit so that it leaves the block too.
        context = multiprocessing.get_context("spawn")
        # Each worker keeps to its own share of the cores (one each on a 2-core machine).
        core_shares = cores.shares(list(os.sched_getaffinity(0)), jobs)  # it sorts them
        claimed = context.Value("i", 0)
        previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
        try:
            with context.Pool(jobs, cores.claim_share, (core_shares, claimed)) as pool:
                results = pool.map(run_one, configs, chunksize=1)
                pool.close()  # done: let the workers exit (leaving the block kills them)
                pool.join()
        finally:
            signal.signal(signal.SIGTERM, previous)
    else:
        results = [run_one(c) for c in configs]
    reports: dict[str, list[dict]] = {}
    for config, report in zip(configs, results, strict=True):
        reports.setdefault(config.run.algo, []).append(report)
    result = {
        "task": base.run.task,
        "seeds": seeds,
        "tables": tables(reports),
        "pooled": pooled(reports),
        "runs": reports,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiments.json").write_text(json.dumps(result, indent=2))
    (out / "experiments.md").write_text(markdown(result))
    plot_curves(reports, out / "curves.png")
    return result


ARCHIVED = ("config.toml", "metrics.jsonl")
"""What the tables and curves read of a run folder, besides its report."""


def archive(result: dict, dest: Path) -> list[Path]:
    """Copies of what the tables need of every run in ``result`` (its config, metrics and
    report, with the switch jump measured from its MCAP logs), in ``dest/runs``: kilobytes, not
    the checkpoints and logs, so that an experiment can be kept in the repository, tabulated
    again anywhere with ``--out dest --no-train``, and carried on elsewhere by copying
    ``dest/runs`` into the new ``--out``'s runs (finished runs are reused)."""
    copied = []
    for reports in result["runs"].values():
        for report in reports:
            source = Path(report["run"])
            target = Path(dest) / "runs" / source.name
            target.mkdir(parents=True, exist_ok=True)
            for name in ARCHIVED:
                shutil.copyfile(source / name, target / name)
            kept = {k: v for k, v in report.items() if k != "run"}
            (target / "report.json").write_text(json.dumps(kept, indent=2))
            copied.append(target)
    return copied


def eval_curve(run_folder: str) -> tuple[np.ndarray, np.ndarray]:
    """(environment steps, deterministic success) of a run's periodic evaluations."""
    evals = [m for m in _history(run_folder) if m["kind"] == "eval"]
    return (
        np.array([m["env_steps"] for m in evals], dtype=float),
        np.array([m["success_rate"] for m in evals], dtype=float),
    )


def plot_curves(reports: dict[str, list[dict]], out: Path) -> Path:
    """One panel per table: mean evaluation success over seeds against environment steps,
    shaded one standard deviation. Seeds are aligned on the evaluation index (every run of
    an experiment evaluates on the same schedule)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(TABLES), figsize=(4 * len(TABLES), 3.4), sharey=True)
    for ax, (title, algos) in zip(axes, TABLES.items(), strict=True):
        for algo in algos:
            curves = [eval_curve(r["run"]) for r in reports.get(algo, [])]
            curves = [c for c in curves if len(c[0])]
            if not curves:
                continue
            n = min(len(c[0]) for c in curves)
            steps = curves[0][0][:n]
            success = np.stack([c[1][:n] for c in curves])
            mean, std = success.mean(0), success.std(0)
            ax.plot(steps, mean, "o-", label=f"{algo} ({len(curves)} seeds)")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("environment steps (Stage II)")
        ax.set_ylim(-0.05, 1.05)
        if ax.lines:
            ax.legend(fontsize=7)
    axes[0].set_ylabel("evaluation success (deterministic)")
    return save_figure(fig, out)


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
                rows[algo] = "not run"
                continue
            rows[algo] = {name: _mean_std([f(r) for r in reports[algo]]) for name, f in COLUMNS}
            rows[algo]["runs"] = len(reports[algo])
        out[title] = rows
    return out


def final_successes(report: dict) -> tuple[int, int]:
    """(successes, episodes) of a run's final deterministic evaluation."""
    n = report["deterministic"].get("episodes")
    if n is None:  # a report written before the count was kept: its run's config has it
        n = pipeline.load_run(Path(report["run"])).run.final_eval_episodes
    return round(report["deterministic"]["success_rate"] * n), n


def pooled(reports: dict[str, list[dict]]) -> dict:
    """Per table, each algorithm's final deterministic successes summed over its seeds and,
    against the table's first algorithm (MoRI), the two-sided Fisher exact p-value. Pooling
    takes every episode as one draw of the same policy: it ignores the spread between seeds
    (the tables' std), so it overstates the evidence when seeds differ much."""
    counts = {a: np.sum([final_successes(r) for r in rs], axis=0) for a, rs in reports.items()}
    out = {}
    for title, (base, *others) in TABLES.items():
        rows = {}
        for algo in (base, *others):
            if algo not in counts:
                continue
            k, n = (int(x) for x in counts[algo])
            rows[algo] = {"successes": k, "episodes": n}
            if algo != base and base in counts:
                kb, nb = (int(x) for x in counts[base])
                rows[algo]["p_vs_first"] = float(fisher_exact([[k, n - k], [kb, nb - kb]])[1])
        out[title] = rows
    return out


def _pooled_line(rows: dict) -> str:
    parts = []
    for algo, row in rows.items():
        text = f"{algo} {row['successes']}/{row['episodes']}"
        if "p_vs_first" in row:
            text += f" (p = {row['p_vs_first']:.2g})"
        parts.append(text)
    line = "Final deterministic successes pooled over seeds: " + ", ".join(parts)
    if any("p_vs_first" in row for row in rows.values()):
        line += " (two-sided Fisher exact test against the first; pooling ignores the spread "
        line += "between seeds)"
    return line + "."


def markdown(result: dict) -> str:
    lines = [f"# MoRI experiments on `{result['task']}` (seeds {result['seeds']})", ""]
    for title, rows in result["tables"].items():
        header = "| algo | runs | " + " | ".join(n for n, _ in COLUMNS) + " |"
        lines += [f"## {title}", "", header, "|---" * (len(COLUMNS) + 2) + "|"]
        for algo, row in rows.items():
            if isinstance(row, str):
                lines.append(f"| {algo} | 0 | {row} |" + " |" * (len(COLUMNS) - 1))
                continue
            cells = [_cell(row[name], row["runs"]) for name, _ in COLUMNS]
            lines.append(f"| {algo} | {row['runs']} | " + " | ".join(cells) + " |")
        lines.append("")
        if result.get("pooled", {}).get(title):
            lines += [_pooled_line(result["pooled"][title]), ""]
    lines += [
        "## Runs",
        "",
        "| algo | seed | success (det / stoch) | evaluations (success at Stage II steps) "
        "| failed deterministic episodes by the furthest stage reached "
        "| demo ratio | human share | train time (s) | folder |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for algo, reports in result["runs"].items():
        for r in reports:
            evals = " / ".join(f"{x:.1f}@{n / 1000:.0f}k" for n, x in r.get("evaluations", []))
            demo = "-" if r["demo_ratio"] is None else f"{r['demo_ratio']:.2f}"
            failed = _failed_text(r["deterministic"].get("failed_at"))
            lines.append(
                f"| {algo} | {r['seed']} | {r['deterministic']['success_rate']:.2f} / "
                f"{r['stochastic']['success_rate']:.2f} | {evals or '-'} | {failed} | {demo} "
                f"| {human_share(r):.2f} | {r['train_s']:.0f} | {Path(r['run']).name} |"
            )
    lines.append("")
    return "\n".join(lines)


def _failed_text(probe: dict[str, int] | None) -> str:
    """A failure probe's counts by stage; "-" for a report from before the probe."""
    if probe is None:
        return "-"
    return ", ".join(f"{stage} {n}" for stage, n in probe.items()) or "none"


def _number(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def _cell(stat: dict | None, runs: int) -> str:
    """mean ± std; a column some runs have no value for (never reached 95%, no switches)
    says over how many of the runs it is taken."""
    if stat is None:
        return f"n/a (0/{runs})"
    text = f"{_number(stat['mean'])} ± {_number(stat['std'])}"
    return text if stat["n"] == runs else f"{text} ({stat['n']}/{runs})"


def base_config(preset: str | None, task: str | None, budget: float | None) -> TrainConfig:
    config = run_config.load(run_config.preset_for(preset, task))
    if task is not None:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, task=task))
    return config.scaled(budget) if budget is not None else config


# -- every task --------------------------------------------------------------------------------

TASK_ALGOS = {
    "drawer": ["mori", "bc", "rl", "conrft", "mori-noreg", "mori-dqn"],
    "sockets": ["mori", "bc", "rl", "conrft", "mori-noreg", "mori-dqn"],
    "towel_box": ["mori", "bc", "rl", "conrft"],
    "towel_fold": ["mori", "bc", "rl", "conrft"],
}
"""What `--task all` runs on each task: the paper's four algorithms everywhere, the two
ablations on the drawer and the sockets (the paper's Tables 3 and 4 are on two tasks)."""

ACROSS = ("success (det)", "success (stoch)", "episode length", "steps to 95%", "demo ratio",
          "human share", "RL-expert ratio", "train time (s)")  # fmt: skip
"""The columns of the table across tasks."""


def run_tasks(
    tasks: list[str],
    seeds: list[int],
    out: Path,
    *,
    overrides: list[str] | None = None,
    budget: float | None = None,
    algos: list[str] | None = None,
    jobs: int = 1,
    train: bool = True,
) -> dict:
    """:func:`run` on each task at its own preset (with ``overrides`` and ``budget``), into
    ``out/<task>``; then the tables across tasks and the goals, in ``out/experiments.md``."""
    results = {}
    for task in tasks:
        if task not in TASK_ALGOS:
            raise ConfigError(f"unknown task {task!r}; known: {', '.join(TASK_ALGOS)}")
        base = run_config.apply_overrides(base_config(None, task, budget), overrides)
        wanted = [a for a in TASK_ALGOS[task] if algos is None or a in algos]
        results[task] = run(base, seeds, out / task, algos=wanted, jobs=jobs, train=train)
    summary = across(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiments.json").write_text(json.dumps(summary, indent=2))
    (out / "experiments.md").write_text(markdown_across(summary))
    return summary


def across(results: dict[str, dict]) -> dict:
    """Per algorithm and task the mean over seeds of each :data:`ACROSS` column, each
    algorithm's average over the tasks it ran on (a task where no run has a value, such as
    steps to 95% never reached, is left out of that average and counted), and the goals."""
    rows: dict[str, dict] = {}
    by_name = dict(COLUMNS)
    for task, result in results.items():
        for algo, reports in result["runs"].items():
            row = rows.setdefault(algo, {})
            row[task] = {name: _mean_std([by_name[name](r) for r in reports]) for name in ACROSS}
            row[task]["runs"] = len(reports)
            row[task]["failed_at"] = failed_at(reports)
    average = {
        algo: {
            name: _mean_std([cells[name]["mean"] for cells in per_task.values() if cells[name]])
            for name in ACROSS
        }
        for algo, per_task in rows.items()
    }
    tasks = list(results)
    return {
        "tasks": tasks,
        "seeds": next(iter(results.values()))["seeds"] if results else [],
        "rows": rows,
        "average": average,
        "goals": goals(rows, average, tasks),
    }


def failed_at(reports: list[dict]) -> dict[str, int] | None:
    """The final deterministic evaluations' failed episodes by the furthest stage they reached,
    summed over the runs that counted them (None: none did)."""
    counts: dict[str, int] = {}
    found = False
    for r in reports:
        probe = r["deterministic"].get("failed_at")
        if probe is not None:
            found = True
            for stage, n in probe.items():
                counts[stage] = counts.get(stage, 0) + n
    return counts if found else None


def _mean_of(rows: dict, algo: str, task: str, name: str) -> float | None:
    cell = rows.get(algo, {}).get(task, {}).get(name)
    return None if cell is None else cell["mean"]


def goals(rows: dict, average: dict, tasks: list[str]) -> list[dict]:
    """The goals of the paper's claim, each ``met`` True, False or None (not measured: an
    algorithm it needs was not run), with what was measured. MoRI never reaching 95% fails the
    steps goal; ConRFT never reaching it, MoRI having, meets it."""
    out = []

    def goal(text: str, met: bool | None, measured: str) -> None:
        out.append({"goal": text, "met": met, "measured": measured})

    for task in tasks:
        success = _mean_of(rows, "mori", task, "success (det)")
        goal(
            f"MoRI >= 90% deterministic success on {task}",
            None if success is None else success >= 0.9,
            "not run" if success is None else f"{success:.3f}",
        )
    mori_avg = (average.get("mori") or {}).get("success (det)")
    goal(
        "MoRI >= 95% deterministic success on average",
        None if mori_avg is None else mori_avg["mean"] >= 0.95,
        "not run" if mori_avg is None else f"{mori_avg['mean']:.3f} over {mori_avg['n']} tasks",
    )
    for task in tasks:
        ran = all(task in rows.get(a, {}) for a in ("mori", "conrft"))
        ours, theirs = (_mean_of(rows, a, task, "steps to 95%") for a in ("mori", "conrft"))
        if not ran:
            met = None
        elif ours is None or theirs is None:
            met = ours is not None  # only one converged (or neither: not met)
        else:
            met = ours < theirs
        measured = f"MoRI {_text(ours)}, ConRFT {_text(theirs)}" if ran else "not run"
        goal(f"fewer steps to 95% than ConRFT on {task}", met, measured)
        ours, theirs = (_mean_of(rows, a, task, "demo ratio") for a in ("mori", "conrft"))
        met = None if ours is None or theirs is None else ours < theirs
        measured = f"MoRI {_text(ours, '-')}, ConRFT {_text(theirs, '-')}" if ran else "not run"
        goal(f"a lower demo ratio than ConRFT on {task}", met, measured)
    for expert in ("bc", "rl"):  # over the tasks both ran on
        pairs = [
            (ours, theirs)
            for t in tasks
            if (ours := _mean_of(rows, "mori", t, "success (det)")) is not None
            and (theirs := _mean_of(rows, expert, t, "success (det)")) is not None
        ]
        ours, theirs = (float(np.mean(x)) for x in zip(*pairs, strict=True)) if pairs else (0, 0)
        goal(
            f"MoRI ahead of {expert} alone on the average",
            ours > theirs if pairs else None,
            f"MoRI {ours:.3f}, {expert} {theirs:.3f} over {len(pairs)} tasks"
            if pairs
            else "not run",
        )
    return out


def _text(x: float | None, missing: str = "never") -> str:
    return missing if x is None else _number(x)


def markdown_across(summary: dict) -> str:
    tasks = summary["tasks"]
    lines = [f"# MoRI experiments on {len(tasks)} tasks (seeds {summary['seeds']})", ""]
    lines += [
        "Each task's own tables are in its folder; here the mean ± std over seeds per task and "
        "each algorithm's average over the tasks it ran on.",
        "",
    ]
    for name in ACROSS:
        lines += [f"## {name}", "", "| algo | " + " | ".join(tasks) + " | average |"]
        lines.append("|---" * (len(tasks) + 2) + "|")
        for algo, per_task in summary["rows"].items():
            cells = [
                _cell(per_task[t][name], per_task[t]["runs"]) if t in per_task else "not run"
                for t in tasks
            ]
            avg = summary["average"][algo][name]
            cells.append(_cell(avg, len(per_task)))
            lines.append(f"| {algo} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [
        "## Where the failed episodes stopped",
        "",
        "The final deterministic evaluations' failures, summed over seeds, by the furthest of the "
        "task's stages each reached.",
        "",
        "| algo | " + " | ".join(tasks) + " |",
        "|---" * (len(tasks) + 1) + "|",
    ]
    for algo, per_task in summary["rows"].items():
        cells = []
        for t in tasks:
            cells.append(_failed_text(per_task[t]["failed_at"]) if t in per_task else "not run")
        lines.append(f"| {algo} | " + " | ".join(cells) + " |")
    lines.append("")
    lines += ["## Goals", "", "| goal | met | measured |", "|---|---|---|"]
    marks = {True: "yes", False: "**no**", None: "not measured"}
    for g in summary["goals"]:
        lines.append(f"| {g['goal']} | {marks[g['met']]} | {g['measured']} |")
    lines.append("")
    return "\n".join(lines)
