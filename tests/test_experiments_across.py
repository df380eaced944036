"""`mori experiments --task all`: the tables across the four tasks and the paper's goals,
computed from run reports whose numbers the test sets (and so knows the answers to)."""

import json

import pytest

from mori.pipeline import experiments
from mori.pipeline.train import Metrics
from mori.tools.cli import main


def _report(
    tmp_path, name: str, det: float, demo: float, evals: list[tuple[int, float]], failed=None
) -> dict:
    run = tmp_path / name
    run.mkdir()
    metrics = Metrics(run / "metrics.jsonl")
    for steps, success in evals:
        metrics.write("eval", env_steps=steps, success_rate=success)
    return {
        "run": str(run),
        "deterministic": {"success_rate": det, "episode_length": 100.0, "rl_ratio": 0.5}
        | ({} if failed is None else {"failed_at": failed}),
        "stochastic": {"success_rate": det - 0.1},
        "train_s": 60.0,
        "demo_ratio": demo,
        "auto_success_ratio": 0.5,
        "interventions": 10,
        "env_steps": 100,
    }


def test_the_goals_are_judged_on_the_numbers_of_each_task(tmp_path):
    # drawer: MoRI 0.97 and 0.85 (mean 0.91: met), converges at 10k and 20k (mean 15k) where
    # ConRFT converges at 30k on its one seed of two; sockets: MoRI 0.8, never at 95%, ConRFT 0.97
    # at 5k; BC only on the drawer.
    m0 = _report(tmp_path, "m0", 0.97, 0.2, [(5000, 0.5), (10000, 0.96)], {"block held": 1})
    m1 = _report(tmp_path, "m1", 0.85, 0.4, [(20000, 0.95)], {"start": 1, "block held": 2})
    results = {
        "drawer": {"seeds": [0, 1], "runs": {
            "mori": [m0, m1],
            "conrft": [_report(tmp_path, "c0", 0.96, 0.5, [(30000, 0.96)]),
                       _report(tmp_path, "c1", 0.6, 0.7, [(30000, 0.6)])],
            "bc": [_report(tmp_path, "b0", 0.99, 0.9, [])],
        }},
        "sockets": {"seeds": [0], "runs": {
            "mori": [_report(tmp_path, "m2", 0.8, 0.1, [(5000, 0.8)])],
            "conrft": [_report(tmp_path, "c2", 0.97, 0.05, [(5000, 0.97)])],
        }},
    }  # fmt: skip
    summary = experiments.across(results)
    drawer = summary["rows"]["mori"]["drawer"]
    assert drawer["success (det)"]["mean"] == pytest.approx(0.91)
    assert drawer["steps to 95%"] == {"mean": 15000.0, "std": 5000.0, "n": 2}
    assert summary["rows"]["conrft"]["drawer"]["steps to 95%"]["n"] == 1
    assert summary["average"]["mori"]["success (det)"]["mean"] == pytest.approx((0.91 + 0.8) / 2)
    # the average of steps to 95% leaves out the task where no MoRI run got there
    assert summary["average"]["mori"]["steps to 95%"] == {"mean": 15000.0, "std": 0.0, "n": 1}
    met = {g["goal"]: g["met"] for g in summary["goals"]}
    assert met["MoRI >= 90% deterministic success on drawer"] is True
    assert met["MoRI >= 90% deterministic success on sockets"] is False
    assert met["MoRI >= 95% deterministic success on average"] is False
    assert met["fewer steps to 95% than ConRFT on drawer"] is True  # 15k < 30k
    assert met["fewer steps to 95% than ConRFT on sockets"] is False  # MoRI never got there
    assert met["a lower demo ratio than ConRFT on drawer"] is True  # 0.3 < 0.6
    assert met["a lower demo ratio than ConRFT on sockets"] is False  # 0.1 > 0.05
    # against BC on the drawer only, where both ran: 0.91 < 0.99; RL never ran
    assert met["MoRI ahead of bc alone on the average"] is False
    assert met["MoRI ahead of rl alone on the average"] is None
    text = experiments.markdown_across(summary)
    assert "| mori | 0.91 ± 0.06 | 0.8 ± 0 | 0.855 ± 0.055 |" in text
    assert "| bc | 0.99 ± 0 | not run |" in text
    assert (
        "| fewer steps to 95% than ConRFT on sockets | **no** | MoRI never, ConRFT 5000 |" in text
    )
    # The failure probe summed over seeds; a report from before it says nothing ("-").
    assert summary["rows"]["mori"]["drawer"]["failed_at"] == {"block held": 3, "start": 1}
    assert summary["rows"]["mori"]["sockets"]["failed_at"] is None
    assert "| mori | block held 3, start 1 | - |" in text
    assert "| bc | - | not run |" in text


def test_a_task_named_alone_starts_from_its_own_preset():
    assert experiments.base_config(None, "sockets", None).run.env_steps == 30000
    assert experiments.base_config(None, "towel_fold", None).run.env_steps == 40000
    assert experiments.base_config("drawer", "sockets", None).run.env_steps == 20000
    assert experiments.base_config(None, None, None).run.task == "drawer"
    # every task `--task all` runs has a preset of its own
    for task in experiments.TASK_ALGOS:
        assert experiments.base_config(None, task, None).run.task == task


def test_every_task_with_a_preset_named_is_refused(tmp_path, capsys):
    argv = ["experiments", "--task", "all", "--preset", "drawer", "--out", str(tmp_path)]
    assert main(argv) == 2
    assert "own preset" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_every_task_tabulated_from_nothing_says_not_run(tmp_path, capsys):
    assert (
        main(["experiments", "--task", "all", "--no-train", "--out", str(tmp_path), "--json"]) == 0
    )
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["tasks"] == {} and all(g["met"] is None for g in out["goals"])
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == sorted(
        experiments.TASK_ALGOS
    )
