"""Smoke runs of every `mori` subcommand with tiny budgets."""

import json
from pathlib import Path

import pytest

from mori.tools.cli import build_parser, main


def _json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_help_of_every_subcommand(capsys):
    parser = build_parser()
    for argv in (
        ["--help"],
        ["demo", "--help"],
        ["bench", "--help"],
        ["demos", "record", "--help"],
        ["reward", "train", "--help"],
        ["spacemouse", "--help"],
        ["replay", "--help"],
        ["analyze", "switches", "--help"],
    ):
        with pytest.raises(SystemExit) as e:
            parser.parse_args(argv)
        assert e.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_demo_settles_on_every_waypoint(capsys):
    assert main(["demo", "--json"]) == 0
    report = _json(capsys)
    assert len(report) == 4 and all(
        r["settle_s"] is not None and r["settle_s"] < 1.5 for r in report
    )
    assert all(r["dtau_peak_Nm"] <= 0.5 for r in report)


def test_demo_of_a_task(capsys):
    assert main(["demo", "--task", "sockets", "--episodes", "1", "--json"]) == 0
    (row,) = _json(capsys)
    assert row["success"] and row["end"] == "success"


def test_bench_control_reports_its_keys(capsys):
    assert main(["bench", "control", "--json", "--sim-ticks", "300", "--duration", "0.2"]) == 0
    out = _json(capsys)
    for key in (
        "tick_us_p50",
        "tick_us_p99",
        "tick_us_max",
        "qp_us_p50",
        "qp_us_p99",
        "qp_fallbacks",
        "sim_rtf",
        "period_err_us_p99",
    ):
        assert key in out
    assert out["qp_fallbacks"] == 0 and out["sim_rtf"] > 0


def test_bench_learner_reports_its_keys(capsys):
    assert main(["bench", "learner", "--json", "--scan", "2", "--calls", "1"]) == 0
    out = _json(capsys)
    assert out["updates_per_s"] > 0 and out["act_us_p99"] > 0 and out["jit_s"] > 0
    assert out["sac_updates_per_s"] > 0 and out["cores"] >= 1
    assert out["last_metrics_finite"] and out["matmul_gflop_per_s"] > 0
    # Floor: the critic's TD step and the BC step alone, matmuls only, 2 flops per
    # multiply-add, per sample. Each of the 2 critics (46 inputs): target and online forward
    # and weight gradients 46 x 256 + 256 x 256 + 256 x 1 = 77,568 each, input gradients of
    # layers 2 and 3 65,792; the actor's a' 40 x 256 + 256 x 256 + 256 x 12 = 78,848. The BC
    # ensemble (one torso, 5 x 6 outputs): forward and weight gradients 83,456 each, input
    # gradients of layers 2 and 3 73,216. (2 x 298,496 + 78,848 + 240,128) x 2 x 256
    # = 0.4690 GFLOP; the SAC, DBC and gate steps add to it.
    assert 0.4690 < out["update_gflop"] < 3.0


def test_bench_env_record_and_reward(capsys, tmp_path):
    argv = ["bench", "env", "--json", "--steps", "5", "--repeats", "2", "--random-episodes", "1"]
    assert main(argv) == 0
    bench = _json(capsys)
    assert bench["env_steps_per_s_best"] >= bench["env_steps_per_s"] > 0
    assert bench["repeats"] == 2 and bench["random_success_rate"] == 0.0
    out = tmp_path / "demos.npz"
    assert main(["demos", "record", "--task", "drawer", "--n", "1", "--out", str(out)]) == 0
    assert _json(capsys)["episodes"] == 1
    clf = tmp_path / "clf.npz"
    assert main(["reward", "train", "--demos", str(out), "--steps", "20", "--out", str(clf)]) == 0
    assert _json(capsys)["successes"] == 1 and clf.exists()


GOLDEN_LOG = Path(__file__).parent / "data" / "golden_episode.mcap"


def test_replay_summary_and_switch_analysis_of_a_log(capsys, tmp_path):
    assert main(["replay", "--summary", str(GOLDEN_LOG), "--json"]) == 0
    summary = _json(capsys)
    assert summary["steps"] == 7 and summary["switches"] == 2 and summary["complete"]
    assert main(["analyze", "switches", str(GOLDEN_LOG), "--plots", str(tmp_path), "--json"]) == 0
    result = _json(capsys)
    assert result["switch_jump_m"]["all"]["n"] == 2
    assert (tmp_path / "golden_episode.png").exists()


def test_a_missing_spacemouse_is_a_clear_error_not_a_traceback(capsys, tmp_path):
    assert main(["spacemouse", "--device", str(tmp_path / "hidraw9"), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "cannot open the SpaceMouse" in err and "hidraw9" in err


@pytest.mark.xdist_group("franka-sim")  # with the tests that serve libfranka's port
def test_the_franka_node_without_a_robot_is_a_clear_error(capsys):
    assert main(["node", "--backend", "franka"]) == 2
    assert "needs --robot-ip" in capsys.readouterr().err
    pytest.importorskip("pylibfranka", reason="pylibfranka is not installed (mori[franka])")
    # No peer serves libfranka's port here (the franka-sim tests start theirs later, in this
    # worker): refused at once.
    argv = ["node", "--backend", "franka", "--robot-ip", "127.0.0.1", "--nice", "0"]
    assert main(argv) == 2  # the hand is reached first
    assert "cannot reach the Franka Hand at 127.0.0.1" in capsys.readouterr().err
    assert main([*argv, "--gripper", "none"]) == 2
    assert "cannot reach the FR3 at 127.0.0.1" in capsys.readouterr().err
