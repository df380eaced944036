"""`mori train` / `mori eval`: configuration checks, and a tiny run that is killed and resumed."""

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import flax.serialization
import jax
import numpy as np
import pytest
import tomli_w

from mori.errors import ConfigError
from mori.hil.sim_human import RELEASES
from mori.learning.checkpoint import latest_checkpoint
from mori.learning.episode_log import read_log
from mori.pipeline import config as run_config
from mori.pipeline import experiments
from mori.pipeline.train import restored_setup
from mori.tasks.drawer import DrawerTask
from mori.tools.cli import build_parser, main, resolve_train_config


def test_presets_load_and_unknown_keys_are_errors_that_name_the_key(tmp_path):
    for name in ("drawer", "sockets", "towel_box", "towel_fold"):
        config = run_config.load(run_config.preset_path(name))
        assert config.run.task == name
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent]\ndiscount = 0.9\nhiden = [64]\n")
    with pytest.raises(ConfigError, match=r"agent\.hiden"):
        run_config.load(bad)
    bad.write_text("[trainer]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"\[trainer\]"):
        run_config.load(bad)
    bad.write_text("[run]\nseed = 'one'\n")
    with pytest.raises(ConfigError, match=r"run\.seed must be an integer"):
        run_config.load(bad)
    with pytest.raises(ConfigError, match="no preset"):
        run_config.preset_path("nonexistent")


def test_overrides_apply_together_and_a_resolved_config_round_trips(tmp_path):
    args = build_parser().parse_args(
        [
            "train",
            "--set",
            "agent.hidden=[64, 64]",
            "--set",
            "intervention.max_age_s=none",
            "--set",
            "run.task=sockets",
            "--seed",
            "7",
            "--budget",
            "0.5",
        ]
    )
    config = resolve_train_config(args)
    assert config.agent.hidden == (64, 64) and config.intervention.max_age_s is None
    assert config.run.task == "sockets" and config.run.seed == 7
    preset = run_config.load(run_config.preset_path("drawer"))  # the default, then --set
    assert config.run.env_steps == round(preset.run.env_steps * 0.5)
    assert config.learner.offline_iterations == round(preset.learner.offline_iterations * 0.5)
    run_config.save(config, tmp_path / "c.toml")
    assert run_config.load(tmp_path / "c.toml") == config
    assert config.learner_config().seed == 7
    with pytest.raises(ConfigError, match="--set needs"):
        run_config.parse_override("discount=0.9")
    # Settings that must agree, in either order (the drawer's demonstrations are noisy); of
    # two values for one key the later wins; a bad key names its own --set.
    both = ["run.demonstrator=person", "run.demo_execution_noise=0", "run.demos=3", "run.demos=4"]
    for texts in (both, both[1::-1] + both[2:]):
        config = run_config.apply_overrides(preset, texts)
        assert config.run.demonstrator == "person" and config.run.demo_execution_noise == 0
        assert config.run.demos == 4
    with pytest.raises(ConfigError, match="demo_execution_noise"):
        run_config.apply_overrides(preset, both[:1])
    with pytest.raises(ConfigError, match=r"--set run\.demonstrater=person"):
        run_config.apply_overrides(preset, ["run.demos=2", "run.demonstrater=person"])


def test_a_malformed_or_remote_arm_address_is_refused_before_any_work(capsys, tmp_path):
    assert main(["train", "--arm", "zenoh:/fr3", "--runs-dir", str(tmp_path)]) == 2
    assert "zenoh://HOST:PORT/NAME" in capsys.readouterr().err
    assert main(["train", "--arm", "zenoh://192.0.2.1:7447/fr3", "--no-human",
                 "--runs-dir", str(tmp_path)]) == 2  # fmt: skip
    assert "authentication" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


TINY = [
    "--set", "agent.hidden=[32, 32]",
    "--set", "agent.gate_hidden=[16, 16]",
    "--set", "run.demos=2",
    "--set", "run.env_steps=100",
    "--set", "run.eval_every=60",
    "--set", "run.max_episode_steps=50",
    "--set", "run.eval_episodes=1",
    "--set", "run.final_eval_episodes=1",
    "--set", "learner.offline_iterations=20",
    "--set", "conrft.offline_iterations=30",  # ConRFT's own Stage I (20,000 as released)
    "--set", "learner.batch_size=32",
]  # fmt: skip


@pytest.mark.slow
def test_a_killed_run_resumes_from_its_last_episode_and_evaluates(tmp_path, capsys):
    runs = tmp_path / "runs"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-P",
            "-m",
            "mori.tools.cli",
            "train",
            *TINY,
            "--set",
            "learner.overlap=true",  # killed with the update thread running
            "--set",
            "run.env_steps=150",  # three episodes: a late look still finds one running
            "--runs-dir",
            str(runs),
            "--json",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 300
        metrics = None
        while time.monotonic() < deadline and proc.poll() is None:
            # The second episode has begun: its log exists (opened right after the first
            # episode's record, with no evaluation between them).
            found = list(runs.glob("*/logs/episode-00001.mcap"))
            if found:
                metrics = found[0].parent.parent / "metrics.jsonl"
                break
            time.sleep(0.05)
        assert metrics is not None, "the second episode never began"
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)  # mid-way through the second episode
        proc.wait()
    run = metrics.parent
    assert main(["train", "--resume", str(run), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["env_steps"] >= 100 and report["episodes"] >= 2
    lines = [json.loads(x) for x in metrics.read_text().splitlines()]
    episodes = [m["episode"] for m in lines if m["kind"] == "episode"]
    # The killed episode was run again, not counted twice; nothing was skipped.
    assert episodes == list(range(report["episodes"]))
    assert [m["kind"] for m in lines].count("stage1") == 1
    logs = {p.name for p in (run / "logs").glob("*.mcap")}
    assert logs == {f"episode-{k:05d}.mcap" for k in episodes}
    # The killed episode's log is kept beside the one its re-run wrote.
    killed = [p.name for p in (run / "logs" / "killed").iterdir()]
    assert len(killed) == 1 and killed[0] in logs
    assert (run / "plots" / "learning_curve.png").exists() and (run / "report.json").exists()
    assert 0.0 <= report["demo_ratio"] and 0.0 <= report["deterministic"]["success_rate"] <= 1.0
    assert main(["eval", str(run), "--episodes", "1", "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert evaluated["env_steps"] == report["env_steps"]
    assert set(evaluated["deterministic"]) >= {"success_rate", "episode_length", "rl_ratio"}
    # The failure probe: each failed episode counted at the furthest sub-goal it reached.
    det = evaluated["deterministic"]
    failed = [r["stage"] for r in det["results"] if not r["success"]]
    assert det["failed_at"] == {
        name: failed.count(k) for k, name in enumerate(DrawerTask.stages) if k in failed
    }
    # Exported, the parameters alone: evaluated the same, episode for episode, where no run is.
    kept = tmp_path / "kept"
    assert main(["export", str(run), str(kept), "--json"]) == 0
    exported = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    state = next((run / "checkpoints").glob("ckpt-*/state.msgpack")).stat().st_size
    assert exported["policy_bytes"] == (kept / "policy.msgpack").stat().st_size < state / 2
    assert sorted(p.name for p in kept.iterdir()) == [
        "config.toml", "metrics.jsonl", "policy.msgpack", "report.json"
    ]  # fmt: skip
    assert main(["eval", str(kept), "--episodes", "1", "--json"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    timed = ("eval_s",)  # the one field that is the machine's, not the policy's
    assert {k: v for k, v in again["deterministic"].items() if k not in timed} == {
        k: v for k, v in evaluated["deterministic"].items() if k not in timed
    }
    assert again["env_steps"] == report["env_steps"] and again["checkpoint"] == "policy.msgpack"
    assert main(["eval", str(kept), "--watch", "--episodes", "1", "--json"]) == 0  # judged too
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"]
    assert main(["export", str(run), str(kept)]) == 2  # never over a kept policy
    assert "not empty" in capsys.readouterr().err
    (kept / "policy.msgpack").write_bytes(b"\x93garbage")
    assert main(["eval", str(kept), "--episodes", "1"]) == 2
    assert "policy.msgpack" in capsys.readouterr().err
    # Each expert alone: every policy step is that expert's.
    for expert, rl_ratio in (("bc", 0.0), ("rl", 1.0)):
        assert main(["eval", str(run), "--episodes", "1", "--expert", expert, "--json"]) == 0
        alone = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert alone["expert"] == expert and alone["deterministic"]["rl_ratio"] == rl_ratio
    # Watched: the policy acts alone while the human only judges it, a threshold changed.
    watch = ["eval", str(run), "--watch", "--episodes", "1", "--set", "human.gripper_steps=2"]
    assert main([*watch, "--json"]) == 0
    watched = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert watched["human"]["gripper_steps"] == 2 and len(watched["episodes"]) == 1
    would = watched["would_take_over_per_episode"]
    assert would["episodes"] == 1 and would["total"] == sum(
        watched["episodes"][0]["would_take_over"].values()
    )
    assert main(watch[:2] + watch[5:]) == 2  # --set without --watch
    assert "goes with --watch" in capsys.readouterr().err
    # Assisted: the same episode alone and with a novice stepping in, their number changed.
    assist = ["eval", str(run), "--human", "novice", "--episodes", "1", "--json"]
    assert main([*assist, "--set", "human.behaviour={reaction_mean_s = 0.5}"]) == 0
    helped = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert helped["human"] == "novice" and helped["behaviour"]["reaction_mean_s"] == 0.5
    assert helped["behaviour"]["gain"] == 0.3  # the rest of the novice preset
    (episode,) = helped["per_episode"]
    ended = sum(helped["releases"].values())  # a takeover may last to the episode's end
    assert helped["takeovers_per_episode"] == episode["takeovers"] in (ended, ended + 1)
    assert 0.0 <= helped["human_share"] <= 1.0
    # Where the episode stopped, alone and helped, and the failures by stage agree with it.
    for mode, key in (("alone", "stage_alone"), ("assisted", "stage")):
        success = episode["success_alone" if mode == "alone" else "success"]
        assert episode[key] in DrawerTask.stages
        assert (episode[key] == DrawerTask.stages[-1]) == success
        assert helped[f"failed_at_{mode}"] == ({} if success else {episode[key]: 1})
    assert main([*assist, "--watch"]) == 2
    assert "not both" in capsys.readouterr().err
    # Extended: a copy goes on from the last checkpoint to the new total; the run is untouched.
    finished = (run / "report.json").read_text()
    assert main(["train", "--extend", str(run), "--env-steps", "100", "--json"]) == 2
    assert "more Stage II steps" in capsys.readouterr().err
    assert main(["train", "--extend", str(run), "--resume", str(run), "--env-steps", "160"]) == 2
    assert "give one of them" in capsys.readouterr().err
    assert main(["train", "--extend", str(run), "--env-steps", "160", "--json"]) == 0
    longer = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert longer["run"] == f"{run}-to160" and (run / "report.json").read_text() == finished
    assert longer["env_steps"] >= 160 and longer["episodes"] > report["episodes"]
    assert longer["updates"] > report["updates"]
    lines = [json.loads(x) for x in (run.parent / f"{run.name}-to160" / "metrics.jsonl").open()]
    assert [m["episode"] for m in lines if m["kind"] == "episode"] == list(
        range(longer["episodes"])
    )
    assert [m["kind"] for m in lines].count("stage1") == 1
    # Each episode row carries its latest update's losses and gate statistics.
    last = [m for m in lines if m["kind"] == "episode"][-1]["learner"]
    assert {"critic_loss", "bc_loss", "gate_loss", "w_rl", "sigma_bc", "sigma_rl"} <= set(last)
    assert 0.0 <= last["w_rl"] <= 1.0
    # ... and why the simulated human took over in it (every reason counted, none negative).
    rows = [m for m in lines if m["kind"] == "episode"]
    assert all(
        set(m["takeovers"]) == {"stuck", "drift", "gripper", "tilt", "workspace"} for m in rows
    )
    assert all(min(m["takeovers"].values()) >= 0 for m in rows)
    # The human drives only after taking over in that episode (both are reset per episode).
    assert any(m["interventions"] > 0 for m in rows)
    assert all(sum(m["takeovers"].values()) > 0 for m in rows if m["interventions"] > 0)
    # Each row names the furthest stage its episode reached, and how the person's takeovers
    # ended: as many endings as takeovers, or one fewer when the episode ended on a takeover.
    assert all(m["stage"] in DrawerTask.stages for m in rows)
    assert all((m["stage"] == DrawerTask.stages[-1]) == m["success"] for m in rows)
    for m in rows:
        ended, taken = sum(m["person"]["releases"].values()), sum(m["takeovers"].values())
        assert set(m["person"]["releases"]) == set(RELEASES) and ended in (taken, taken - 1)
        assert (m["person"]["steps_driven"] > 0) == (taken > 0)
    # The MCAP logs name the reason of each takeover they record. A takeover within the switch's
    # hold_s after a release continues the intervention without a new start, so the logs may
    # hold fewer than were counted, never more.
    # (The killed episode left a log but no row: only episodes with a row are compared.)
    counted, episodes = Counter(), set()
    for m in (json.loads(x) for x in (run / "metrics.jsonl").open()):
        if m["kind"] == "episode":
            counted.update(m["takeovers"])
            episodes.add(m["episode"])
    logged = Counter(
        m["reason"]
        for f in sorted((run / "logs").glob("episode-*.mcap"))
        if int(f.stem.split("-")[1]) in episodes
        for m in read_log(f)["/mori/intervention"]
        if m["kind"] == "start"
    )
    assert logged and set(logged) <= {"stuck", "drift", "gripper", "tilt", "workspace"}
    assert all(logged[k] <= counted[k] for k in logged)
    # Damaged files of a run: one line that names the file and says what is wrong, exit 2.
    ckpt = latest_checkpoint(run / "checkpoints").relative_to(run)
    nan_state = flax.serialization.msgpack_serialize(
        jax.tree.map(
            lambda x: (
                np.full(np.shape(x), np.nan, np.asarray(x).dtype)
                if np.issubdtype(np.asarray(x).dtype, np.floating)
                else np.asarray(x)
            ),
            flax.serialization.msgpack_restore((run / ckpt / "state.msgpack").read_bytes()),
        )
    )
    for file, content, message in [
        (ckpt / "state.msgpack", os.urandom(4096), "not a readable parameter file"),
        (ckpt / "state.msgpack", nan_state, "non-finite"),
        (ckpt / "buffers.npz", b"PK\x03\x04cut", "cannot be read"),
        (ckpt / "meta.json", b"{garbage", "not readable JSON"),
        ("config.toml", b'[run]\ntask = "\xff\xfe"\n', "not UTF-8"),
    ]:
        damaged = tmp_path / "damaged"
        shutil.rmtree(damaged, ignore_errors=True)
        shutil.copytree(run, damaged)
        (damaged / file).write_bytes(content)
        assert main(["eval", str(damaged), "--episodes", "1"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(damaged / file) in err and message in err


@pytest.mark.slow
def test_experiments_write_the_four_tables(tmp_path, capsys):
    out = tmp_path / "xp"
    argv = ["experiments", "--algos", "conrft", "--seeds", "1", "--out", str(out), *TINY]
    assert main([*argv, "--json"]) == 0
    tables = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(tables) == {
        "MoRI vs ConRFT",
        "MoRI vs its sub-experts",
        "Without BC regularisation",
        "DQN vs DBC gripper",
    }
    # The one-policy ConRFT baseline ran end to end (mori-dqn differs from mori by a flag,
    # tested in test_agent.py).
    row = tables["MoRI vs ConRFT"]["conrft"]
    assert row["success (det)"]["n"] == 1 and 0 <= row["success (det)"]["mean"] <= 1
    assert row["demo ratio"]["mean"] > 0
    assert tables["MoRI vs its sub-experts"]["mori"] == "not run"
    markdown = (out / "experiments.md").read_text()
    assert "| conrft |" in markdown
    # One row per run, with its periodic evaluations: one, at the end of the first episode
    # (<= 50 steps) to pass 60 of the 100 steps.
    (run,) = json.loads((out / "experiments.json").read_text())["runs"]["conrft"]
    ((steps, success),) = run["evaluations"]
    assert 60 <= steps < 110 and 0 <= success <= 1
    metrics = Path(run["run"]) / "metrics.jsonl"
    (stage1,) = [
        m for m in map(json.loads, metrics.read_text().splitlines()) if m["kind"] == "stage1"
    ]
    assert stage1["iterations"] == 30  # conrft.offline_iterations, not the learner's
    assert f"| conrft | 0 | {run['deterministic']['success_rate']:.2f} / " in markdown
    assert (out / "curves.png").stat().st_size > 0
    # Run again, in a worker process: the finished run is read back from its folder, not
    # trained a second time; a different config is a different run, never a reused one.
    folders = sorted((out / "runs").iterdir())
    assert len(folders) == 1
    assert main([*argv, "--jobs", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == tables
    assert sorted((out / "runs").iterdir()) == folders
    config = run_config.load(folders[0] / "config.toml")
    assert experiments.find_run(config) == folders[0]
    # Tabulating only: a config with no finished run is "not run", nothing is trained.
    assert main([*argv, "--algos", "conrft", "mori", "--no-train", "--json"]) == 0
    only = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert only["MoRI vs ConRFT"] == {**tables["MoRI vs ConRFT"], "mori": "not run"}
    assert sorted((out / "runs").iterdir()) == folders
    # --first-seed 1: seed 1 alone, which has no run.
    assert main([*argv, "--first-seed", "1", "--no-train", "--json"]) == 0
    only = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert only["MoRI vs ConRFT"]["conrft"] == "not run"
    assert main([*argv, "--first-seed", "-1", "--no-train"]) == 2
    assert "--first-seed" in capsys.readouterr().err
    other = dataclasses.replace(config, run=dataclasses.replace(config.run, eval_every=70))
    assert experiments.find_run(other) is None
    # ConRFT's own keys make a different ConRFT run.
    other = dataclasses.replace(config, conrft=dataclasses.replace(config.conrft, k_max=3.0))
    assert experiments.find_run(other) is None
    # Archived: kilobytes per run (no checkpoints or logs) that tabulate to the same tables,
    # there and wherever they are copied.
    assert main([*argv, "--no-train", "--archive", str(out)]) == 2
    assert "other than --out" in capsys.readouterr().err
    kept = tmp_path / "kept"
    assert main([*argv, "--no-train", "--archive", str(kept), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == tables
    (copy,) = (kept / "runs").iterdir()
    assert copy.name == folders[0].name
    assert sorted(p.name for p in copy.iterdir()) == ["config.toml", "metrics.jsonl", "report.json"]
    # The switch jump, measured from the MCAP logs the copy lacks, travels in its report.
    assert "switch_jump_mean_m" in json.loads((copy / "report.json").read_text())
    moved = kept.rename(tmp_path / "moved")
    argv_moved = [str(moved) if a == str(out) else a for a in argv]
    assert main([*argv_moved, "--no-train", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == tables


def test_a_run_is_its_config_less_its_folder_and_the_keys_its_algorithm_never_reads(tmp_path):
    config = run_config.load(run_config.preset_path("drawer"))
    moved = dataclasses.replace(config, run=dataclasses.replace(config.run, runs_dir="/else"))
    baseline_tweak = dataclasses.replace(
        config, conrft=dataclasses.replace(config.conrft, k_max=2.0, calql_alpha=5.0)
    )
    assert run_config.identity(moved) == run_config.identity(config)
    assert run_config.identity(baseline_tweak) == run_config.identity(config)  # algo mori
    gate_tweak = dataclasses.replace(
        config, agent=dataclasses.replace(config.agent, gate_entropy=0.5)
    )
    assert run_config.identity(gate_tweak) != run_config.identity(config)
    conrft = dataclasses.replace(config, run=dataclasses.replace(config.run, algo="conrft"))
    conrft_tweak = dataclasses.replace(conrft, conrft=dataclasses.replace(conrft.conrft, k_max=2.0))
    assert run_config.identity(conrft_tweak) != run_config.identity(conrft)
    # A run saved when ConRFT's keys were in [agent] loads with them in [conrft].
    old = run_config.to_dict(conrft)
    old["agent"] |= {"conrft_k_max": 2.0, "calql_alpha": 5.0}
    del old["conrft"]
    saved = tmp_path / "config.toml"
    saved.write_text(tomli_w.dumps(old))
    loaded = run_config.load(saved)
    assert (loaded.conrft.k_max, loaded.conrft.calql_alpha) == (2.0, 5.0)
    # ConRFT pre-trains for its own Stage I length (the released pretrain_steps), the others
    # for the learner's; a ConRFT run saved before it had one pre-trained for the learner's.
    stage1 = config.learner.offline_iterations
    assert config.learner_config().stage1_iterations == stage1  # algo mori
    assert conrft.learner_config().stage1_iterations == 20_000 != stage1
    assert conrft.scaled(0.1).learner_config().stage1_iterations == 2000
    before = run_config.to_dict(conrft)
    del before["conrft"]["offline_iterations"]
    saved.write_text(tomli_w.dumps(before))
    assert run_config.load(saved).learner_config().stage1_iterations == stage1


def test_eval_of_one_expert_needs_a_gated_run_and_a_known_expert(tmp_path):
    from mori.pipeline.train import evaluate_run, fit_run

    config = run_config.load(run_config.preset_path("drawer"))
    for algo, expert, message in (("conrft", "bc", "gated run"), ("mori", "dqn", "unknown")):
        run = tmp_path / algo
        run.mkdir()
        cfg = dataclasses.replace(config, run=dataclasses.replace(config.run, algo=algo))
        run_config.save(cfg, run / "config.toml")
        with pytest.raises(ConfigError, match=message):
            evaluate_run(run, 1, expert=expert)
    # --fit reads the run's demonstrations: a run folder without them names the flag to give.
    with pytest.raises(ConfigError, match="--demos"):
        fit_run(tmp_path / "mori")
    with pytest.raises(ConfigError, match="gated run"):
        fit_run(tmp_path / "conrft", expert="bc")
    assert main(["eval", str(tmp_path / "mori"), "--demos", "d.npz"]) == 2
    assert main(["eval", str(tmp_path / "mori"), "--fit", "--episodes", "3"]) == 2


def test_final_successes_pool_over_seeds_with_a_fisher_test_against_mori():
    def report(rate: float) -> dict:
        return {"deterministic": {"success_rate": rate, "episodes": 20}}

    reports = {
        "mori": [report(0.9), report(0.85), report(1.0)],
        "bc": [report(0.7), report(0.75), report(0.8)],
    }
    pooled = experiments.pooled(reports)
    table = pooled["MoRI vs its sub-experts"]
    assert table["mori"] == {"successes": 55, "episodes": 60}
    assert table["bc"]["successes"] == 45 and table["bc"]["episodes"] == 60
    assert pooled["MoRI vs ConRFT"] == {"mori": table["mori"]}  # ConRFT not run

    # Re-derived: with both margins fixed (60 episodes each, 100 successes in all), the
    # probability of x BC successes is hypergeometric; the two-sided p sums every table at
    # most as likely as the one seen.
    def p_of(x: int) -> float:
        return math.comb(60, x) * math.comb(60, 100 - x) / math.comb(120, 100)

    seen = p_of(45)
    expected = sum(p_of(x) for x in range(40, 61) if p_of(x) <= seen * (1 + 1e-9))
    assert table["bc"]["p_vs_first"] == pytest.approx(expected, rel=1e-9)
    assert 0.01 < expected < 0.05
    # The line goes under its table, and only where there are pooled counts.
    title = "MoRI vs its sub-experts"
    result = {"task": "drawer", "seeds": [0], "tables": {title: {"mori": "not run"}}, "runs": {}}
    assert "pooled over seeds" not in experiments.markdown(result)
    text = experiments.markdown({**result, "pooled": {title: table}})
    line = next(x for x in text.splitlines() if "pooled over seeds" in x)
    assert line.startswith("Final deterministic successes pooled over seeds: mori 55/60, bc 45/60")
    assert text.index(f"## {title}") < text.index(line)


@pytest.mark.slow
def test_a_periodic_evaluation_a_kill_interrupted_is_made_on_resume(tmp_path):
    from mori.pipeline.train import train

    # An evaluation every 20 steps: the first episode (up to 50 steps) crosses a boundary.
    argv = ["train", *TINY, "--set", "run.eval_every=20"]
    config = resolve_train_config(build_parser().parse_args(argv))
    run = tmp_path / "run"
    train(config, run, progress=False, max_episodes=1)

    def evals():
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        return [m for m in lines if m["kind"] == "eval"]

    (first,) = evals()
    assert first["boundary"] == 20 and first["env_steps"] >= 20
    # Killed during that evaluation: the checkpoint after the episode is there, the record not.
    kept = [x for x in (run / "metrics.jsonl").read_text().splitlines() if '"eval"' not in x]
    (run / "metrics.jsonl").write_text("\n".join(kept) + "\n")
    stopped = train(config, run, resume=True, progress=False, max_episodes=0)
    (again,) = evals()
    assert again["boundary"] == 20 and again["env_steps"] == first["env_steps"]
    assert stopped["env_steps"] == first["env_steps"]  # no episode ran before it
    assert again["success_rate"] == first["success_rate"]  # the same checkpoint, same seeds


@pytest.mark.slow
def test_each_periodic_evaluation_keeps_its_policy_and_eval_at_re_evaluates_it(tmp_path, capsys):
    from mori.pipeline.train import eval_policy_path, evaluate_run, kept_eval_steps, train

    argv = ["train", *TINY, "--set", "run.eval_every=40", "--set", "run.env_steps=120"]
    config = resolve_train_config(build_parser().parse_args(argv))
    run = tmp_path / "run"
    train(config, run, progress=False)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    evals = {m["boundary"]: m for m in lines if m["kind"] == "eval"}
    assert len(evals) >= 2 and kept_eval_steps(run) == sorted(evals)

    def params(step):
        raw = flax.serialization.msgpack_restore(eval_policy_path(run, step).read_bytes())
        return np.concatenate([np.ravel(x) for x in jax.tree.leaves(raw)])

    first, last = sorted(evals)[0], sorted(evals)[-1]
    assert not np.array_equal(params(first), params(last))  # Stage II moved the policy
    for step in (first, last):
        again = evaluate_run(run, episodes=1, at=step)
        assert again["checkpoint"] == f"policies/step-{step:09d}.msgpack"
        assert again["env_steps"] == evals[step]["env_steps"]
        # The same parameters on the same scene: the periodic evaluation's episode, step for
        # step (its length, return and the gate's RL steps).
        (recorded,) = evals[step]["results"]
        (replayed,) = again["deterministic"]["results"]
        assert replayed == recorded
    assert main(["eval", str(run), "--at", "7", "--json"]) == 2
    assert f"kept: {', '.join(map(str, sorted(evals)))}" in capsys.readouterr().err


def test_runs_started_in_the_same_second_get_their_own_folders(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from mori.pipeline.train import new_run_dir

    config = run_config.load(run_config.preset_path("drawer"))
    config = dataclasses.replace(
        config, run=dataclasses.replace(config.run, runs_dir=str(tmp_path))
    )
    with ThreadPoolExecutor(4) as pool:
        folders = list(pool.map(lambda _: new_run_dir(config), range(8)))
    assert len(set(folders)) == 8 and all(f.is_dir() for f in folders)


KEPT = sorted((Path(__file__).resolve().parents[1] / "kept").glob("*/policy.msgpack"))


@pytest.mark.parametrize("policy", KEPT, ids=[p.parent.name for p in KEPT])
def test_a_kept_policy_loads_into_this_version_and_acts(policy):
    """The policies kept in the repository (kept/) still fit today's agent: a change to the
    networks that would orphan them fails here, not on a user's `mori eval`."""
    kept = policy.parent
    config = run_config.load(kept / "config.toml")
    with restored_setup(config, kept, human=False) as (env, learner, read):
        assert read == policy
        obs, _ = env.reset(seed=10_000)
        for deterministic in (True,) * 20 + (False,) * 20:
            action, expert, _ = learner.policy_action(obs, deterministic=deterministic)
            assert np.all(np.isfinite(action)) and env.action_space.contains(action)
            assert expert in (0, 1)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
