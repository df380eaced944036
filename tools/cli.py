"""The `mori` command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
from pathlib import Path

# Offscreen rendering on a machine without a display: EGL (Mesa) unless the user chose.
# It must be set before MuJoCo is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")


OBSERVATIONS = ["state", "vision"]
"""run.obs's presets (mori.pipeline.config.OBSERVATIONS, which imports JAX: not at parse time)."""


def _print_report(report: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    for key, value in report.items():
        if isinstance(value, dict):
            value = ", ".join(
                f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in value.items()
            )
        elif isinstance(value, float):
            value = f"{value:.3f}"
        print(f"{key}: {value}")


def _cmd_demo(args: argparse.Namespace) -> int:
    from mori.tools import demo

    if args.task is not None:
        report = demo.run_task(args.task, episodes=args.episodes, seed=args.seed)
        if args.json:
            print(json.dumps(report))
        else:
            for row in report:
                print(
                    f"{row['task']} episode {row['episode']}: "
                    f"{'success' if row['success'] else 'failure'} ({row['end']}) after "
                    f"{row['steps']} steps ({row['sim_s']} s simulated, {row['wall_s']} s wall)"
                )
        return 0 if all(r["success"] for r in report) else 1
    report = demo.run(size=args.size)
    if args.json:
        print(json.dumps(report))
        return 0
    for row in report:
        print(
            f"waypoint {row['waypoint']}: target {row['target_m']} settled in "
            f"{row['settle_s']} s, error {row['pos_err_mm']} mm / {row['rot_err_rad']} rad, "
            f"peak torque {row['tau_peak_Nm']} Nm, peak step {row['dtau_peak_Nm']} Nm, "
            f"gripper {row['gripper_width_m']} m"
        )
    return 0 if all(r["settle_s"] is not None for r in report) else 1


def _cmd_demos_record(args: argparse.Namespace) -> int:
    from mori.tools import env_commands

    result = env_commands.record_demos(
        args.task,
        args.n,
        args.out,
        seed=args.seed,
        noise=args.noise,
        execution_noise=args.execution_noise,
    )
    print(json.dumps(result))
    return 0 if result["episodes"] == args.n else 1


VISION_CLASSIFIER_KEYS = ("tcp_pos", "gripper_width")


def _cmd_encoder_train(args: argparse.Namespace) -> int:
    from mori.pipeline.config import RunSection, TrainConfig, apply_overrides
    from mori.pipeline.frames import train_frame_encoder

    if args.set and any(not t.startswith("encoder.") for t in args.set):
        raise SystemExit("--set takes encoder.KEY=VALUE here")
    config = apply_overrides(TrainConfig(), args.set)
    cameras = tuple(args.cameras) if args.cameras else RunSection().cameras
    RunSection(obs="vision", cameras=cameras)  # names an unknown camera
    encoder = train_frame_encoder(
        args.task,
        cameras=cameras,
        config=config.encoder,
        episodes=args.episodes,
        probe_episodes=args.probe_episodes,
        seed=args.seed,
        progress=not args.json,
    )
    encoder.save(args.out)
    report = {"out": str(args.out), **encoder.history}
    _print_report(report, args.json)
    return 0


def _cmd_reward_train(args: argparse.Namespace) -> int:
    from mori.learning.reward import (
        ClassifierConfig,
        SuccessClassifier,
        frames_from_demos,
        frames_from_rollouts,
    )
    from mori.pipeline.config import RunSection

    if args.demos:
        frames, labels = frames_from_demos(args.demos)
    else:
        import numpy as np

        from mori.envs.fr3_env import Fr3Env
        from mori.pipeline.config import TrainConfig
        from mori.tasks import make_task

        env = Fr3Env(make_task(args.task), **TrainConfig.of_obs(args.obs).env_options())

        def make_policy(seed: int):
            expert = env.task.expert(np.random.default_rng(seed))
            return lambda e, obs: expert(e.view())

        frames, labels = frames_from_rollouts(env, make_policy, args.episodes, seed=args.seed)
        env.close()
    keys = args.keys or (
        [*VISION_CLASSIFIER_KEYS, *(f"image_{c}" for c in RunSection().cameras)]
        if args.obs == "vision"
        else ["tcp_pos", "gripper_width", "object"]
    )
    encoder = str(args.encoder) if args.encoder else ""
    clf = SuccessClassifier(
        ClassifierConfig(keys=tuple(keys), steps=args.steps, frame_encoder=encoder)
    )
    metrics = clf.fit(frames, labels)
    clf.save(args.out)
    print(
        json.dumps(
            {"out": str(args.out), "frames": len(frames), "successes": int(labels.sum()), **metrics}
        )
    )
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "control":
        from mori.tools import bench_control

        result = bench_control.run(
            sim_ticks=args.sim_ticks,
            duration_s=args.duration,
            seed=args.seed,
            always_solve=args.always_solve,
        )
    elif args.what == "env":
        from mori.tools import env_commands

        result = env_commands.bench_env(
            args.task,
            steps=args.steps,
            repeats=args.repeats,
            seed=args.seed,
            random_episodes=args.random_episodes,
            expert_episodes=args.expert_episodes,
            obs=args.obs,
        )
    elif args.what == "learner":
        from mori.tools import bench_learner

        if args.obs == "vision":
            result = bench_learner.run_vision(
                scan=args.scan, calls=args.calls, seed=args.seed, end_to_end=args.end_to_end
            )
        else:
            result = bench_learner.run(
                scan=args.scan, calls=args.calls, seed=args.seed, parts=args.parts
            )
    elif args.what == "train":
        from mori.tools import bench_train

        result = bench_train.run(
            task=args.task,
            steps=args.stage2_steps,
            overlap=args.overlap,
            split=args.split,
            seed=args.seed,
        )
    elif args.what == "fleet":
        from mori.tools import bench_fleet

        result = bench_fleet.run(
            actors=tuple(args.actors), task=args.task, steps=args.stage2_steps, seed=args.seed
        )
    elif args.what == "human":
        from mori.tools import bench_human

        result = bench_human.run(
            task=args.task,
            human=args.human,
            episodes=args.episodes,
            seed=args.seed,
            overrides=args.set,
            max_steps=args.max_steps,
        )
    elif args.what == "intervention":
        from mori.tools import bench_intervention

        result = bench_intervention.run(trials=args.trials, seed=args.seed)
    elif args.what == "node":
        if args.fuzz:
            from mori.tools import fuzz_node

            result = fuzz_node.run(
                n=args.fuzz, seed=args.seed, pacing=args.pacing, flood_s=args.flood_s
            )
        else:
            from mori.tools import bench_node

            result = bench_node.run(trials=args.trials, pacing=args.pacing, robot_ip=args.robot_ip)
    else:  # pragma: no cover - argparse restricts the choices
        raise SystemExit(f"unknown benchmark {args.what!r}")
    _print_report(result, args.json)
    return 0


def _cmd_spacemouse(args: argparse.Namespace) -> int:
    from mori.drivers.spacemouse import HidSpacemouse
    from mori.net.zenoh_session import open_session
    from mori.tools.spacemouse_node import SpacemouseNodeConfig, run_node

    config = SpacemouseNodeConfig(
        name=args.name, rate_hz=args.rate, axes=tuple(args.axes), scale=args.scale
    )
    mouse = HidSpacemouse(args.device)  # a missing device raises a DriverError that says why
    session = open_session(listen=args.port, config_file=args.zenoh_config)
    print(f"publishing {mouse.path} on mori/spacemouse/{args.name}/twist at {args.rate} Hz")
    try:
        result = run_node(mouse, session, config, duration_s=args.duration)
    except KeyboardInterrupt:
        return 0
    finally:
        mouse.close()
        session.close()
    print(json.dumps(result))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from mori.tools import log_tools

    result = log_tools.summarize(args.file) if args.summary else log_tools.replay(args.file)
    _print_report(result, args.json)
    return 0


def _cmd_analyze(args: argparse.Namespace) -> int:
    from mori.tools import log_tools

    result = log_tools.analyze_switches(args.files)
    if args.plots is not None:
        result["plots"] = [
            str(log_tools.plot_episode(f, args.plots / f"{f.stem}.png")) for f in args.files
        ]
    if args.json:
        print(json.dumps(result))
        return 0
    for name, st in result["switch_jump_m"].items():
        if st["n"]:
            print(
                f"switch jump {name}: n={st['n']} mean={st['mean']:.4f} m "
                f"std={st['std']:.4f} max={st['max']:.4f}"
            )
        else:
            print(f"switch jump {name}: no switches")
    for ckpt, ratio in result["rl_ratio_by_checkpoint"].items():
        print(f"RL-expert ratio at {ckpt} updates: {ratio:.3f}")
    for plot in result.get("plots", []):
        print(f"plot: {plot}")
    return 0


def resolve_train_config(args: argparse.Namespace):
    """Preset, then --set overrides, then the dedicated flags, then --budget."""
    import dataclasses

    from mori.pipeline import config as run_config

    preset = run_config.load(run_config.preset_for(args.preset, args.task))
    config = run_config.apply_overrides(preset, args.set)
    flags = {
        "task": args.task,
        "algo": args.algo,
        "seed": args.seed,
        "arm": args.arm,
        "env_steps": args.env_steps,
        "runs_dir": str(args.runs_dir) if args.runs_dir else None,
    }
    flags = {k: v for k, v in flags.items() if v is not None}
    if args.no_human:
        flags["human"] = False
    if flags:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, **flags))
    if args.budget is not None:
        config = config.scaled(args.budget)
    return config


def _cmd_train(args: argparse.Namespace) -> int:
    from mori.errors import ConfigError
    from mori.pipeline import train as pipeline

    if args.extend is not None and args.resume is not None:
        raise ConfigError("--extend copies a run and --resume continues one: give one of them")
    if args.role != "both" and args.extend is not None:
        raise ConfigError("--extend runs in one process (--role both)")
    if args.actor_id != 1 and args.role != "actor":
        raise ConfigError("--actor-id names an actor (--role actor)")
    if args.role == "split":
        from mori.pipeline import split_train

        resumed = args.resume is not None
        config = pipeline.load_run(args.resume) if resumed else resolve_train_config(args)
        report = split_train.train_split(
            config, args.resume, resume=resumed, progress=not args.json
        )
    elif args.role != "both":
        from mori.pipeline import split_train

        if args.resume is not None and args.role == "actor":
            raise ConfigError("--resume continues a learner; an actor starts afresh")
        resumed = args.resume is not None
        config = pipeline.load_run(args.resume) if resumed else resolve_train_config(args)
        if args.role == "learner":
            report = split_train.serve_learner(
                config,
                args.learner_port,
                args.resume,
                resume=args.resume is not None,
                progress=not args.json,
            )
        else:
            report = split_train.run_actor(
                config, args.learner_port, progress=not args.json, actor_id=args.actor_id
            )
    elif args.resume is not None:
        config = pipeline.load_run(args.resume)
        report = pipeline.train(config, args.resume, resume=True, progress=not args.json)
    elif args.extend is not None:
        if args.env_steps is None:
            raise ConfigError("--extend needs --env-steps, the new total of Stage II steps")
        config, run = pipeline.extend_run(args.extend, args.env_steps)
        report = pipeline.train(config, run, resume=True, progress=not args.json)
    else:
        report = pipeline.train(resolve_train_config(args), progress=not args.json)
    _print_report(report, args.json)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from mori.errors import ConfigError
    from mori.pipeline import train as pipeline

    if args.demos is not None and not args.fit:
        raise ConfigError("--demos goes with --fit")
    if args.fit and (args.watch or args.human or args.episodes is not None):
        raise ConfigError(
            "--fit reads the demonstrations, no episodes: no --watch, --human, --episodes"
        )
    if (args.watch or args.human) and args.expert is not None:
        raise ConfigError("--watch and --human judge the run's own policy; no --expert")
    if args.watch and args.human:
        raise ConfigError("--watch (the judge only) or --human MODEL (a person acts), not both")
    if args.stochastic and not args.watch:
        raise ConfigError("--stochastic goes with --watch (every evaluation runs both modes)")
    if args.human:
        episodes = 10 if args.episodes is None else args.episodes
        report = pipeline.assist_run(
            args.run, args.human, episodes, overrides=args.set, progress=not args.json, at=args.at
        )
        if not args.json:
            report.pop("per_episode")
        _print_report(report, args.json)
        return 0
    if args.watch:
        episodes = 10 if args.episodes is None else args.episodes
        report = pipeline.watch_run(
            args.run, episodes, overrides=args.set, deterministic=not args.stochastic, at=args.at
        )
        if not args.json:
            report.pop("episodes")
        _print_report(report, args.json)
        return 0
    if args.set:
        raise ConfigError("--set goes with --watch or --human (it changes the person)")
    if args.fit:
        report = pipeline.fit_run(args.run, args.demos, expert=args.expert, at=args.at)
        _print_report(report, args.json)
        return 0
    report = pipeline.evaluate_run(
        args.run, args.episodes, expert=args.expert, progress=not args.json, at=args.at
    )
    _print_report(report, args.json)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from mori.pipeline import train as pipeline

    _print_report(pipeline.export_run(args.run, args.out), args.json)
    return 0


def _cmd_experiments(args: argparse.Namespace) -> int:
    from mori.errors import ConfigError
    from mori.pipeline import experiments

    if args.archive is not None and args.archive.resolve() == args.out.resolve():
        raise ConfigError("--archive needs a folder other than --out")
    if args.seeds < 1 or args.first_seed < 0:
        raise ConfigError("--seeds must be at least 1 and --first-seed at least 0")
    from mori.pipeline import config as run_config

    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.task == "all":
        return _experiments_on_every_task(args, seeds)
    base = run_config.apply_overrides(
        experiments.base_config(args.preset, args.task, args.budget), args.set
    )
    result = experiments.run(
        base,
        seeds,
        args.out,
        algos=args.algos,
        jobs=args.jobs,
        train=not args.no_train,
    )
    if args.archive is not None:
        experiments.archive(result, args.archive)
        args.out = args.archive  # the tables of the archived copies, which must be the same
        result = experiments.run(base, seeds, args.out, algos=args.algos, train=False)
    if args.json:
        print(json.dumps(result["tables"]))
    else:
        print((args.out / "experiments.md").read_text())
    return 0


def _experiments_on_every_task(args: argparse.Namespace, seeds: list[int]) -> int:
    from mori.errors import ConfigError
    from mori.pipeline import experiments

    if args.preset is not None:
        raise ConfigError("--task all runs each task at its own preset: drop --preset")
    tasks = list(experiments.TASK_ALGOS)
    kwargs = {"overrides": args.set, "budget": args.budget, "algos": args.algos}
    summary = experiments.run_tasks(
        tasks, seeds, args.out, jobs=args.jobs, train=not args.no_train, **kwargs
    )
    if args.archive is not None:
        for task in tasks:
            result = json.loads((args.out / task / "experiments.json").read_text())
            experiments.archive(result, args.archive / task)
        args.out = args.archive  # the tables of the archived copies, which must be the same
        summary = experiments.run_tasks(tasks, seeds, args.out, train=False, **kwargs)
    if args.json:
        print(json.dumps({"tasks": summary["rows"], "average": summary["average"],
                          "goals": summary["goals"]}))  # fmt: skip
    else:
        print((args.out / "experiments.md").read_text())
    return 0


def _raise_priority(nice: int) -> None:
    """Run the robot's loop at a raised CPU priority where allowed: a loop starved for 20 ms
    loses 20 command cycles and the FR3 stops with communication_constraints_violation."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except (PermissionError, OSError) as exc:
        print(
            f"mori node: could not set nice {nice} ({exc}); running unprioritised", file=sys.stderr
        )


def _raise_keyboard_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def node_canopen_gripper(args: argparse.Namespace):
    """The CiA 402 gripper `mori node --gripper canopen` drives (its own CAN network)."""
    from mori.drivers.gripper import Cia402Config, Cia402Gripper
    from mori.errors import ConfigError, DriverError

    config = Cia402Config(node_id=args.can_node, counts_per_m=args.can_counts_per_m)
    try:
        return Cia402Gripper.connect(args.can_interface, args.can_channel, config)
    except DriverError as exc:
        raise ConfigError(f"{exc}; --gripper none runs the arm without it") from exc


def _cmd_view(args: argparse.Namespace) -> int:
    from mori.tools import view

    def ready(v) -> None:
        print(f"live view of {args.arm}: ws://127.0.0.1:{v.port} (Foxglove: Open connection)")
        sys.stdout.flush()

    counts = view.run(
        args.arm,
        args.port,
        hz=args.hz,
        duration_s=args.duration,
        zenoh_config=args.zenoh_config,
        on_ready=ready,
    )
    print(json.dumps(counts))
    return 0


def _cmd_node(args: argparse.Namespace) -> int:
    import zenoh

    from mori.errors import ConfigError, DriverError
    from mori.net.zenoh_session import endpoints, session_config
    from mori.node.arm_node import ArmNode, NodeConfig, SimBackend

    task = None
    if args.task is not None:
        if args.backend != "sim":
            raise ConfigError("--task serves a simulated scene: --backend sim only")
        from mori.tasks import make_task

        task = make_task(args.task)
    config = NodeConfig(name=args.name, pacing=args.pacing)
    if task is not None:
        config = dataclasses.replace(config, workspace=task.workspace)
    if args.backend == "franka":
        if not args.robot_ip:
            raise ConfigError("--backend franka needs --robot-ip")
        from mori.drivers.gripper import FrankaHandGripper
        from mori.node.franka_backend import FrankaBackend

        _raise_priority(args.nice)
        gripper = None
        if args.gripper == "franka":
            # The hand connects before the arm's torque control starts (franka-sim serves it
            # only then).
            gripper = FrankaHandGripper(args.robot_ip)
            try:
                gripper.wait_connected()
            except DriverError as exc:
                gripper.close()
                raise ConfigError(f"{exc}; --gripper none runs the arm without it") from exc
        elif args.gripper == "canopen":
            gripper = node_canopen_gripper(args)
        try:
            backend = FrankaBackend(args.robot_ip, config.workspace, gripper)
        except BaseException:
            if gripper is not None:
                gripper.close()
            raise
    else:
        backend = SimBackend(config.workspace, task)
    # SIGTERM ends the node like Ctrl-C: the robot's control and the hand's connection close.
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    zenoh_config = session_config(listen=args.port, config_file=args.zenoh_config)
    where = ", ".join(endpoints(zenoh_config, "listen")) or "no listen endpoint"
    session = zenoh.open(zenoh_config)
    node = ArmNode(backend, session, config)
    print(f"serving mori/arm/{args.name}/** on {where}", flush=True)
    try:
        result = node.run(duration_s=args.duration)
    finally:
        node.close()
        session.close()
    print(json.dumps(result), flush=True)
    return 0


TASK_NAMES = ("drawer", "sockets", "towel_box", "towel_fold")
"""The tasks of :data:`mori.tasks.TASKS` (named here: importing them loads MuJoCo)."""
TASK_HELP = ", ".join(TASK_NAMES)


LIVE_HELP = (
    "serve a live Foxglove view of every episode on ws://127.0.0.1:PORT (0: a free port; "
    "docs/logs.md)"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mori", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser(
        "demo", help="the simulated FR3 tracing a square of targets, or solving a task"
    )
    demo.add_argument("--size", type=float, default=0.1, help="side of the square, m")
    demo.add_argument(
        "--task", default=None, help=f"run a task's scripted expert instead ({TASK_HELP})"
    )
    demo.add_argument("--episodes", type=int, default=3, help="task: episodes to run")
    demo.add_argument("--seed", type=int, default=0, help="task: seed of the first episode")
    demo.add_argument("--json", action="store_true", help="print one JSON list")
    demo.set_defaults(func=_cmd_demo)

    bench = sub.add_parser("bench", help="measure a part of the stack")
    bench.add_argument(
        "what",
        choices=["control", "learner", "env", "train", "fleet", "intervention", "node", "human"],
        help="which part to measure",
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--seed", type=int, default=0, help="seed of the target stream")
    bench.add_argument(
        "--sim-ticks", type=int, default=10_000, help="control: unpaced ticks in simulated time"
    )
    bench.add_argument(
        "--duration", type=float, default=10.0, help="control: seconds of the paced 1 kHz loop"
    )
    bench.add_argument(
        "--always-solve",
        action="store_true",
        help="control: call OSQP every tick, even when the clipped torque is provably optimal",
    )
    bench.add_argument("--scan", type=int, default=10, help="learner: updates per jitted call")
    bench.add_argument("--calls", type=int, default=10, help="learner: timed calls")
    bench.add_argument(
        "--obs",
        choices=OBSERVATIONS,
        default="state",
        help="env, learner: the observation preset (run.obs)",
    )
    bench.add_argument(
        "--parts",
        action="store_true",
        help="learner: also time each head's step alone (part_ms, ms per update)",
    )
    bench.add_argument(
        "--end-to-end",
        action="store_true",
        help="learner --obs vision: also time one update that trains the CNNs (slow on a CPU)",
    )
    bench.add_argument("--task", default="drawer", help="env: the task")
    bench.add_argument("--steps", type=int, default=300, help="env: policy steps per timed run")
    bench.add_argument("--repeats", type=int, default=3, help="env: timed runs (median, best)")
    bench.add_argument(
        "--random-episodes",
        type=int,
        default=0,
        help="env: also run this many seeded episodes of a uniform random policy",
    )
    bench.add_argument(
        "--expert-episodes",
        type=int,
        default=0,
        help="env: also run this many seeded episodes of the task's scripted expert",
    )
    bench.add_argument(
        "--stage2-steps",
        type=int,
        default=2000,
        help="train, fleet: Stage II steps of the preset",
    )
    bench.add_argument(
        "--actors",
        type=int,
        nargs="+",
        default=[1, 2, 3],
        help="fleet: the actor counts to measure, one learner each",
    )
    bench.add_argument(
        "--overlap",
        action="store_true",
        help="train: the updates on their own thread (learner.overlap), not between steps",
    )
    bench.add_argument(
        "--split",
        action="store_true",
        help="train: learner and actor in two processes, one core each (--role learner|actor)",
    )
    bench.add_argument("--trials", type=int, default=20, help="intervention, node: timed trials")
    bench.add_argument(
        "--human",
        choices=["oracle", "operator", "novice"],
        default="operator",
        help="human: the simulated person who teleoperates whole episodes",
    )
    bench.add_argument("--episodes", type=int, default=10, help="human: seeded episodes")
    bench.add_argument(
        "--max-steps", type=int, default=None, help="human: the episodes' step limit (the task's)"
    )
    bench.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="human: change the task preset first, e.g. 'human.behaviour={gain = 0.3}' or "
        "intervention.hold_s=0.3",
    )
    bench.add_argument(
        "--fuzz",
        type=int,
        default=0,
        metavar="N",
        help="node: send N random and mutated messages to every input instead (0: timings)",
    )
    bench.add_argument(
        "--flood-s",
        type=float,
        default=0.0,
        help="node --fuzz: then flood the target input for this many seconds",
    )
    bench.add_argument("--pacing", choices=["spin", "sleep"], default="spin", help="node: pacing")
    bench.add_argument(
        "--robot-ip",
        default=None,
        help="node: measure --backend franka against this robot or libfranka-protocol simulator",
    )
    bench.set_defaults(func=_cmd_bench)

    from mori.net.zenoh_session import SPACEMOUSE_PORT
    from mori.tools.spacemouse_node import DEFAULT_AXES

    sm = sub.add_parser("spacemouse", help="publish a SpaceMouse over Zenoh (interventions)")
    sm.add_argument("--device", default=None, help="hidraw node (default: the first found)")
    sm.add_argument("--name", default="default", help="key: mori/spacemouse/<name>/twist")
    sm.add_argument("--rate", type=float, default=100.0, help="publish rate, Hz")
    sm.add_argument(
        "--axes",
        type=int,
        nargs=6,
        default=list(DEFAULT_AXES),
        help="base axis i = sign * device axis |k|, 1-based (default: user facing the robot)",
    )
    sm.add_argument("--scale", type=float, default=1.0, help="twist per unit deflection")
    sm.add_argument(
        "--port", type=int, default=SPACEMOUSE_PORT, help="listen on tcp/127.0.0.1:PORT"
    )
    sm.add_argument(
        "--zenoh-config", type=Path, default=None, help="a Zenoh JSON5 file instead (deployments)"
    )
    sm.add_argument("--duration", type=float, default=None, help="stop after this many s")
    sm.set_defaults(func=_cmd_spacemouse)

    from mori.pipeline.algorithms import EXPERTS
    from mori.pipeline.algorithms import NAMES as ALGOS

    tr = sub.add_parser(
        "train",
        help="the MoRI procedure on a simulated task: demos, Stage I, Stage II with the "
        "simulated human, evaluation, report (a run folder under runs/)",
    )
    tr.add_argument(
        "--preset",
        default=None,
        help="a preset in configs/ or a .toml file (default: --task's own, else drawer)",
    )
    tr.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a key")
    tr.add_argument("--task", default=None, help=f"task ({TASK_HELP}; default: the preset's)")
    tr.add_argument("--algo", default=None, choices=ALGOS, help="algorithm or baseline")
    tr.add_argument("--seed", type=int, default=None, help="seed of the whole run")
    tr.add_argument("--arm", default=None, help="sim (default) or zenoh://HOST:PORT/NAME")
    tr.add_argument(
        "--role",
        choices=["both", "split", "learner", "actor"],
        default="both",
        help="both: one process (default); split: learner and actor side by side in two "
        "processes, one core each, one run folder; learner / actor: the two halves over Zenoh",
    )
    tr.add_argument(
        "--learner-port",
        type=int,
        default=7450,
        help="learner / actor: the learner listens on tcp/127.0.0.1:PORT",
    )
    tr.add_argument(
        "--actor-id",
        type=int,
        default=1,
        help="actor: this actor's id among the learner's actors (1, the default, evaluates "
        "and writes the run's report; the others only act)",
    )
    tr.add_argument("--env-steps", type=int, default=None, help="Stage II environment steps")
    tr.add_argument(
        "--budget", type=float, default=None, help="scale demos, iterations and steps, (0, 1]"
    )
    tr.add_argument("--no-human", action="store_true", help="no simulated interventions")
    tr.add_argument("--live", type=int, default=None, metavar="PORT", help=LIVE_HELP)
    tr.add_argument("--runs-dir", type=Path, default=None, help="where run folders go")
    tr.add_argument("--resume", type=Path, default=None, help="continue this run folder")
    tr.add_argument(
        "--extend",
        type=Path,
        default=None,
        metavar="RUN",
        help="train a copy of this run folder on to --env-steps (the copy: RUN-toN)",
    )
    tr.add_argument("--json", action="store_true", help="print the report as one JSON object")
    tr.set_defaults(func=_cmd_train)

    ex = sub.add_parser(
        "export", help="a run's final policy (parameters only) with its config and report"
    )
    ex.add_argument("run", type=Path, help="a finished run folder")
    ex.add_argument("out", type=Path, help="a new folder, for `mori eval OUT`")
    ex.add_argument("--json", action="store_true", help="print one JSON object")
    ex.set_defaults(func=_cmd_export)

    ev = sub.add_parser("eval", help="success rate and the paper's ratios of a run")
    ev.add_argument("run", type=Path, help="a run folder, or one `mori export` wrote")
    ev.add_argument("--live", type=int, default=None, metavar="PORT", help=LIVE_HELP)
    ev.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per mode (default: the run's final_eval_episodes; --watch, --human: 10)",
    )
    ev.add_argument(
        "--expert",
        choices=list(EXPERTS),
        default=None,
        help="a MoRI run: evaluate one expert alone (bc, rl) or the gated mixture (default)",
    )
    ev.add_argument(
        "--watch",
        action="store_true",
        help="the policy acts alone while the simulated human only judges it: the takeovers "
        "it would have made per episode, and why (default 10 episodes)",
    )
    ev.add_argument(
        "--stochastic",
        action="store_true",
        help="--watch the stochastic policy, as it acts in training (default: deterministic)",
    )
    ev.add_argument(
        "--human",
        choices=["oracle", "operator", "novice"],
        default=None,
        help="each episode once alone and once with this simulated person stepping in: "
        "takeovers, reaction latencies, the person's share of steps, recoveries (default 10)",
    )
    ev.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="with --watch or --human: change the run's config first, e.g. human.gripper_steps=2",
    )
    ev.add_argument(
        "--fit",
        action="store_true",
        help="no episodes: the policy's deterministic action against its demonstrations' "
        "labels, rms per action dimension (Stage I's failure probe)",
    )
    ev.add_argument(
        "--demos",
        type=Path,
        default=None,
        help="with --fit: the demonstrations file (default: the run folder's demos.npz)",
    )
    ev.add_argument(
        "--at",
        type=int,
        default=None,
        metavar="STEPS",
        help="the policy the periodic evaluation at this Stage II step judged (the run's "
        "policies/step-STEPS.msgpack; run.keep_eval_policies), not the latest checkpoint",
    )
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(func=_cmd_eval)

    xp = sub.add_parser(
        "experiments", help="the paper's four comparison tables in simulation, over seeds"
    )
    xp.add_argument(
        "--task",
        default=None,
        help="task (default: the preset's); `all`: every task at its own preset, with the "
        "tables across tasks and the goals",
    )
    xp.add_argument(
        "--preset",
        default=None,
        help="a preset in configs/ or a .toml file (default: --task's own, else drawer)",
    )
    xp.add_argument("--seeds", type=int, default=3, help="N seeds per algorithm")
    xp.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="the seeds are S..S+N-1 (to add seeds to an experiment)",
    )
    xp.add_argument("--algos", nargs="+", default=None, choices=ALGOS, help="a subset")
    xp.add_argument("--budget", type=float, default=None, help="scale every run, (0, 1]")
    xp.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a key")
    xp.add_argument("--out", type=Path, default=Path("experiments"), help="output folder")
    xp.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs at a time, each in its own process on its own share of the cores",
    )
    xp.add_argument(
        "--no-train", action="store_true", help="only tabulate the runs already finished in --out"
    )
    xp.add_argument(
        "--archive",
        type=Path,
        default=None,
        metavar="DIR",
        help="copy the finished runs' config, metrics and report (no checkpoints) to DIR/runs "
        "and tabulate them there: small enough to commit, and reused by a later --out",
    )
    xp.add_argument("--json", action="store_true", help="print the tables as JSON")
    xp.set_defaults(func=_cmd_experiments)

    nd = sub.add_parser("node", help="serve the FR3 (simulated or real) over Zenoh at 1 kHz")
    nd.add_argument("--backend", choices=["sim", "franka"], default="sim", help="which arm")
    nd.add_argument("--robot-ip", default=None, help="franka: the robot's address")
    nd.add_argument(
        "--gripper",
        choices=["franka", "canopen", "none"],
        default="franka",
        help="franka: the gripper targets drive the Franka Hand, canopen: a CiA 402 gripper "
        "on a CAN bus (--can-*), none: they are ignored",
    )
    nd.add_argument("--can-interface", default="socketcan", help="canopen: python-can interface")
    nd.add_argument("--can-channel", default="can0", help="canopen: the bus's channel")
    nd.add_argument("--can-node", type=int, default=1, help="canopen: the drive's node id")
    nd.add_argument(
        "--can-counts-per-m",
        type=float,
        default=1e6,
        help="canopen: position units per metre of finger opening",
    )
    nd.add_argument(
        "--nice", type=int, default=-10, help="franka: the loop's CPU priority (where allowed)"
    )
    nd.add_argument(
        "--task",
        default=None,
        help="sim: serve this task's scene too (object state, success, reset per episode), "
        "for `--arm zenoh://...`",
    )
    nd.add_argument("--name", default="fr3", help="key: mori/arm/<name>/**")
    nd.add_argument("--port", type=int, default=7447, help="listen on tcp/127.0.0.1:PORT")
    nd.add_argument("--zenoh-config", type=Path, default=None, help="a Zenoh JSON5 file instead")
    nd.add_argument(
        "--pacing", choices=["spin", "sleep"], default="spin", help="how the 1 ms tick waits"
    )
    nd.add_argument("--duration", type=float, default=None, help="stop after this many s")
    nd.set_defaults(func=_cmd_node)

    vw = sub.add_parser("view", help="a live Foxglove view of an arm node, on 127.0.0.1")
    vw.add_argument("--arm", default="zenoh://127.0.0.1:7447/fr3", help="the node's zenoh URL")
    vw.add_argument("--port", type=int, default=8765, help="serve ws://127.0.0.1:PORT")
    vw.add_argument("--hz", type=float, default=30.0, help="messages per second at most")
    vw.add_argument("--duration", type=float, default=None, help="seconds (default: until ^C)")
    vw.add_argument(
        "--zenoh-config", default="", help="a Zenoh JSON5 file (an arm on another machine)"
    )
    vw.set_defaults(func=_cmd_view)

    rp = sub.add_parser("replay", help="re-execute a logged episode in the simulator")
    rp.add_argument("file", type=Path, help="an episode's .mcap log")
    rp.add_argument("--summary", action="store_true", help="only print what the log holds")
    rp.add_argument("--json", action="store_true", help="print one JSON object")
    rp.set_defaults(func=_cmd_replay)

    an = sub.add_parser("analyze", help="analyse episode logs")
    an_sub = an.add_subparsers(dest="analyze_command", required=True)
    sw = an_sub.add_parser(
        "switches", help="end-effector jump at expert switches, RL-expert ratio, plots"
    )
    sw.add_argument("files", type=Path, nargs="+", help="episode .mcap logs")
    sw.add_argument("--plots", type=Path, default=None, help="folder for per-episode PNGs")
    sw.add_argument("--json", action="store_true", help="print one JSON object")
    sw.set_defaults(func=_cmd_analyze)

    demos = sub.add_parser("demos", help="record demonstrations")
    demos_sub = demos.add_subparsers(dest="demos_command", required=True)
    rec = demos_sub.add_parser("record", help="record with the task's scripted expert")
    rec.add_argument("--task", default="drawer", help="task name")
    rec.add_argument("--n", type=int, default=20, help="successful episodes to record")
    rec.add_argument("--out", type=Path, required=True, help="output .npz file")
    rec.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    rec.add_argument("--noise", type=float, default=0.0, help="noise on the recorded actions")
    rec.add_argument(
        "--execution-noise",
        type=float,
        default=0.0,
        help="correlated noise on the executed actions only, clean ones recorded (DART)",
    )
    rec.set_defaults(func=_cmd_demos_record)

    enc = sub.add_parser("encoder", help="the frozen frame encoder of vision runs")
    enc_sub = enc.add_subparsers(dest="encoder_command", required=True)
    fit_enc = enc_sub.add_parser(
        "train",
        help="render a task's scripted episodes and pre-train the frame encoder on them "
        "(what a vision run does before Stage I; docs/vision.md)",
    )
    fit_enc.add_argument("--task", default="drawer", help="the task whose frames to render")
    fit_enc.add_argument("--out", type=Path, required=True, help="output file (.msgpack)")
    fit_enc.add_argument("--episodes", type=int, default=20, help="episodes to train on")
    fit_enc.add_argument(
        "--probe-episodes", type=int, default=5, help="held-out episodes the probe scores"
    )
    fit_enc.add_argument("--cameras", nargs="+", default=None, help="cameras (run.cameras)")
    fit_enc.add_argument("--seed", type=int, default=0, help="the run seed it is for")
    fit_enc.add_argument(
        "--set", action="append", metavar="encoder.KEY=VALUE", help="change [encoder]"
    )
    fit_enc.add_argument("--json", action="store_true", help="print one JSON object")
    fit_enc.set_defaults(func=_cmd_encoder_train)

    reward = sub.add_parser("reward", help="the learned success classifier")
    reward_sub = reward.add_subparsers(dest="reward_command", required=True)
    fit = reward_sub.add_parser(
        "train",
        help="train it from recorded demonstration files (--demos) or from simulated rollouts "
        "of a task's scripted expert labelled by the task's detector (--task)",
    )
    fit.add_argument("--demos", type=Path, nargs="+", help=".npz demo files")
    fit.add_argument("--task", default="drawer", help="task for simulated rollouts")
    fit.add_argument("--episodes", type=int, default=10, help="simulated rollouts")
    fit.add_argument("--seed", type=int, default=0, help="seed of the first rollout")
    fit.add_argument("--out", type=Path, required=True, help="output classifier file (.npz)")
    fit.add_argument(
        "--keys",
        nargs="+",
        default=None,
        help="observation keys to read (image_* keys go through a CNN, or --encoder); default: "
        "tcp_pos gripper_width object, or with --obs vision tcp_pos gripper_width and the cameras",
    )
    fit.add_argument(
        "--obs",
        choices=OBSERVATIONS,
        default="state",
        help="--task rollouts: the observation preset (vision: cameras, no object state)",
    )
    fit.add_argument(
        "--encoder",
        type=Path,
        default=None,
        help="a frame encoder file (`mori encoder train`): camera frames through it, frozen",
    )
    fit.add_argument("--steps", type=int, default=1500, help="training steps")
    fit.set_defaults(func=_cmd_reward_train)
    _show_defaults(parser)
    return parser


class _DefaultsFormatter(argparse.HelpFormatter):
    """Adds "(default: X)" to an option's help unless it has no default to show (None, a
    flag) or its help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not text or "default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return f"{text} (default: %(default)s)"


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Every (sub)command's help shows each option's default."""
    parser.formatter_class = _DefaultsFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _show_defaults(child)


def main(argv: list[str] | None = None) -> int:
    from mori.errors import MoriError

    args = build_parser().parse_args(argv)
    try:
        from mori.learning import live_view

        with live_view.serving(getattr(args, "live", None)) as view:
            if view is not None:
                print(
                    f"live view: ws://127.0.0.1:{view.port} (Foxglove: Open connection)",
                    file=sys.stderr,
                )
            return int(args.func(args) or 0)
    except MoriError as exc:  # a clear message, not a traceback, for what the user can fix
        print(f"mori {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
