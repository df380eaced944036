"""`mori train --role learner` and `--role actor`: the MoRI procedure split over two
processes (or machines) joined by :mod:`mori.learning.actor_learner`.

The learner records (or loads) the demonstrations, runs Stage I, then serves Stage II: it
takes in the actor's episodes, updates as the single process would (``updates_per_step`` per
received step) and publishes its parameters; its run folder holds the checkpoints, the metrics
of every received episode and ``learner.json``. The actor runs the environment with the human,
acts with the newest parameters, evaluates every ``eval_every`` steps and, once the learner's
final parameters arrive, writes the final report; its run folder holds the MCAP logs, its
metrics, the report and the plots. Both read the same configuration (preset and overrides).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError, DriverError
from mori.learning.actor_learner import ActorClient, LearnerService, source_name
from mori.learning.episode_log import EpisodeLog, episode_log_path
from mori.learning.learner import MoRILearner, stage_name, training_episode_seed
from mori.net.codec import EpisodeMsg
from mori.net.zenoh_session import free_port, open_session
from mori.pipeline import config as run_config
from mori.pipeline.config import TrainConfig
from mori.pipeline.train import (
    Metrics,
    check_buildable,
    evaluate,
    final_report,
    new_run_dir,
    plot_learning_curves,
    prepare_run_dir,
    progress_bar,
    record_evaluation,
    restore_or_pretrain,
    simulated_setup,
)
from mori.tasks import make_task

UPDATE_CHUNK = 50
"""Updates between two looks at the episode channel (and two parameter publications)."""


def _episode_metrics(msg: EpisodeMsg) -> dict:
    human = int((msg.expert == -1).sum())
    return {
        "success": msg.success,
        "length": len(msg.reward),
        "interventions": human,
        "rl_steps": int((msg.expert == 1).sum()),
        "policy_steps": len(msg.reward) - human,
    }


def _state_only(config: TrainConfig) -> None:
    if config.vision:
        raise ConfigError(
            "the actor/learner split carries state observations: train a vision run in one "
            "process (mori train without --split)"
        )


def serve_learner(
    config: TrainConfig,
    port: int,
    run_dir: Path | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    name: str = "mori",
    stop_when: Callable[[], bool] | None = None,
    drain_s: float = 600.0,
) -> dict:
    """The learner process: Stage I, then Stage II on the episodes any number of actors send;
    listens on tcp/127.0.0.1:``port`` (``run.zenoh_config`` for another machine). Once the
    budget is reached it waits (at most ``drain_s``) for the live actors' last episodes, then
    sends its final parameters. ``stop_when``, asked while no update is due, ends Stage II
    early (checkpoint saved, final parameters sent)."""
    check_buildable(config)
    _state_only(config)
    r = config.run
    run_dir = prepare_run_dir(config, run_dir, resume)
    metrics = Metrics(run_dir / "metrics.jsonl")
    ckpt_dir = run_dir / "checkpoints"
    # The task's environment gives the learner its spaces; the learner never steps it.
    env = Fr3Env(make_task(r.task))
    session = open_session(
        listen=port, config_file=Path(r.zenoh_config) if r.zenoh_config else None
    )
    service = None
    try:
        learner = MoRILearner(env, config.learner_config())
        restore_or_pretrain(learner, config, run_dir, metrics, resume=resume, progress=progress)
        service = LearnerService(learner, session, name)
        service.publish()
        bar = progress_bar(r.env_steps, min(r.env_steps, learner.counters["env_steps"]), progress)
        last_publish = time.monotonic()
        drain_deadline = None
        while True:
            received = service.poll()
            for msg in received:
                service.ingest(msg)
                learner.save(ckpt_dir)
                metrics.write_episode(
                    episode=learner.counters["episodes"] - 1,
                    env_steps=learner.counters["env_steps"],
                    updates=learner.counters["updates"],
                    **_episode_metrics(msg),
                    **learner.buffers.ratios(),
                    actor=msg.actor,
                    source=source_name(msg.actor, msg.incarnation),
                    seq=msg.seq,
                    learner=learner.last_update,
                )
                bar.update(min(len(msg.reward), max(0, r.env_steps - bar.n)))
            if service.pending > 0:
                service.update(min(service.pending, UPDATE_CHUNK))
                service.publish()
                last_publish = time.monotonic()
                continue
            if received:  # nothing due for them (a ratio below 1): say they were taken in
                service.publish()
                last_publish = time.monotonic()
            if learner.counters["env_steps"] >= r.env_steps:
                # The budget is spent: end once every live actor has sent its last episode
                # and left (a killed one's token goes with it), or after drain_s.
                now = time.monotonic()
                drain_deadline = drain_deadline or now + drain_s
                if not service.live or now > drain_deadline:
                    break
            if stop_when is not None and stop_when():
                break
            if time.monotonic() - last_publish > 1.0:
                service.publish()  # an actor that joins late gets parameters too
                last_publish = time.monotonic()
            time.sleep(0.005)
        bar.close()
        learner.save(ckpt_dir)
        service.publish(final=True)
        summary = {"run": str(run_dir), **service.stats(), "replayed": service.replayed}
        summary.pop("sources")
        summary["live_at_end"] = summary.pop("live")  # tokens still up (drain_s ran out)
        (run_dir / "learner.json").write_text(json.dumps(summary, indent=2))
        # The final parameters must reach the actor before this session closes.
        time.sleep(1.0)
        return summary
    finally:
        if service is not None:
            service.close()
        session.close()
        env.close()


def fleet_episode_seed(run_seed: int, actor: int, episode: int) -> int:
    """The scene seed of actor ``actor``'s ``episode``-th training episode: actor 1's are the
    single process's (:func:`training_episode_seed`), every other actor's its own."""
    if actor == 1:
        return training_episode_seed(run_seed, episode)
    return int(np.random.SeedSequence([run_seed, actor, episode]).generate_state(1)[0])


def run_actor(
    config: TrainConfig,
    port: int,
    run_dir: Path | None = None,
    *,
    progress: bool = True,
    name: str = "mori",
    wait_s: float = 3600.0,
    learner_alive: Callable[[], bool] | None = None,
    actor_id: int = 1,
    evaluate_policy: bool | None = None,
) -> dict:
    """An actor process: Stage II episodes with the human, sent to the learner at
    tcp/127.0.0.1:``port`` until the learner's budget is spent; beside any number of other
    actors (``actor_id`` names this one). The evaluating actor (``evaluate_policy``; by
    default actor 1) runs the periodic and final evaluations with the learner's parameters
    and writes the run's report; the others report their own episodes. ``wait_s`` bounds the
    wait for the learner's first (after its Stage I) and final parameters; ``learner_alive``
    (a learner process this one started) ends every wait as soon as it says False. Episodes
    are numbered on from the learner's count (a restarted actor gets scenes it has not run)."""
    check_buildable(config)
    _state_only(config)
    r = config.run
    evaluating = actor_id == 1 if evaluate_policy is None else evaluate_policy
    run_dir = prepare_run_dir(config, run_dir, run_dir is not None and run_dir.exists())
    metrics = Metrics(run_dir / "metrics.jsonl")
    force = config.algorithm.forced_expert
    session = open_session(
        connect=port, config_file=Path(r.zenoh_config) if r.zenoh_config else None
    )
    try:
        with simulated_setup(config, human=r.human) as env:
            learner = MoRILearner(env, config.learner_config())
            client = ActorClient(learner, session, name, actor=actor_id)
            if learner_alive is not None:
                client.learner_alive = learner_alive
            try:
                if not client.wait_for_learner(wait_s):
                    raise ConfigError(f"no learner on tcp/127.0.0.1:{port} within {wait_s} s")
                first = client.wait_params(wait_s)
                client.ensure_unique()
                bar = progress_bar(r.env_steps, min(r.env_steps, first.env_steps), progress)
                train_s, successes = 0.0, 0
                episode = int(first.stats.get("episodes", 0))
                lcfg = config.learner_config()
                # Evaluations at the learner's step counts (all actors' steps, a resumed
                # learner's included), as the single process's are.
                next_eval = (first.env_steps // r.eval_every + 1) * r.eval_every
                while client.learner_env_steps() < r.env_steps and not client.params.final:
                    t0 = time.perf_counter()
                    log = (
                        EpisodeLog(episode_log_path(run_dir / "logs", episode))
                        if r.log_episodes
                        else None
                    )
                    try:
                        result = learner.run_episode(
                            train=False,
                            deterministic=False,
                            seed=fleet_episode_seed(r.seed, actor_id, episode),
                            force_expert=force,
                            log=log,
                            on_step=lambda _: client.poll_params(),
                        )
                    finally:
                        if log is not None:
                            log.close()
                    client.send(result)
                    successes += int(result.success)
                    waited_s = 0.0
                    learned = client.learner_env_steps()
                    if learned >= r.env_steps:
                        client.leave()  # the budget is spent: the learner need not wait
                    else:
                        # At most max_update_lag updates behind the ratio: a slower learner
                        # slows its actors down instead of training on ever older parameters.
                        waited_s = client.wait_for_learner_to_catch_up(lcfg.max_update_lag, wait_s)
                    wall = time.perf_counter() - t0
                    train_s += wall
                    metrics.write_episode(
                        episode=episode,
                        env_steps=learned,
                        actor_steps=client.sent_steps,
                        success=result.success,
                        length=result.length,
                        interventions=result.interventions,
                        rl_steps=result.rl_steps,
                        policy_steps=result.policy_steps,
                        stage=stage_name(env, result.stage),
                        updates=client.params.updates,
                        # the learner's buffers, as of the parameters acted with
                        demo_ratio=client.params.stats.get("demo_ratio", 0.0),
                        auto_success_ratio=client.params.stats.get("auto_success_ratio", 0.0),
                        wall_s=wall,
                        waited_s=waited_s,
                        actor=actor_id,
                        source=client.source,
                        seq=client.seq,
                    )
                    episode += 1
                    bar.update(min(result.length, max(0, r.env_steps - bar.n)))
                    if evaluating and next_eval <= learned < r.env_steps:
                        ev = evaluate(learner, env, r.eval_episodes, force)
                        boundary = learned // r.eval_every * r.eval_every
                        record_evaluation(config, learner, metrics, run_dir, learned, boundary, ev)
                        next_eval = boundary + r.eval_every
                client.leave()
                bar.close()
                final = client.wait_params(wait_s, final=True)
                if evaluating:
                    report = final_report(
                        learner,
                        env,
                        config,
                        metrics,
                        train_s,
                        learner_stats=final.stats,
                        progress=progress,
                    )
                else:
                    report = {
                        "task": r.task,
                        "algo": r.algo,
                        "seed": r.seed,
                        "env_steps": final.stats["env_steps"],
                        "episodes": final.stats["episodes"],
                        "updates": final.stats["updates"],
                        "train_s": train_s,
                    }
                report["actor"] = {
                    "id": actor_id,
                    "source": client.source,
                    "episodes": client.seq,
                    "env_steps": client.sent_steps,
                    "successes": successes,
                }
                report["actors"] = final.stats.get("actors", {})
            finally:
                client.close()
    finally:
        session.close()
    report["params_refused"] = client.refused
    (run_dir / "report.json").write_text(json.dumps(report, indent=2))
    if evaluating:
        plot_learning_curves(metrics.read(), run_dir / "plots" / "learning_curve.png")
    return {"run": str(run_dir), **report}


LEARNER_FOLDER = "learner"
"""The learner's run folder inside a split run's folder (checkpoints, demos, its metrics)."""


def _pin(core: int | None) -> None:
    if core is not None:
        os.sched_setaffinity(0, {core})


def train_split(
    config: TrainConfig,
    run_dir: Path | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
) -> dict:
    """`mori train --role split`: Stage II's environment and updates side by side in two
    processes of this machine, one core each where there are two, in one run folder.

    This process is the actor (the environment, the human, evaluation, the report and the MCAP
    logs in ``run_dir``); it starts the learner (Stage I, the updates, the checkpoints in
    ``run_dir/learner``) as a child on a free loopback port and waits for it at the end. The
    actor runs at most ``max_update_lag`` updates ahead of the ratio. A killed run resumes
    (``--resume RUN --role split``) from the learner's last checkpoint, with a fresh actor
    that goes on from the learner's episode count; a learner that fails ends the actor.
    """
    if resume:
        if run_dir is None or not (run_dir / LEARNER_FOLDER / "config.toml").exists():
            raise ConfigError(f"{run_dir} is not a split run (no {LEARNER_FOLDER}/config.toml)")
    else:
        run_dir = run_dir or new_run_dir(config)
        run_dir.mkdir(parents=True, exist_ok=True)
        run_config.save(config, run_dir / "config.toml")
    port = free_port()
    cores = sorted(os.sched_getaffinity(0))
    learner_core, actor_core = (cores[-1], cores[0]) if len(cores) >= 2 else (None, None)
    # -P: the working directory must not shadow the installed package (a checkout's mori/).
    cmd = [sys.executable, "-P", "-m", "mori.pipeline.split_train", str(run_dir / "config.toml")]
    cmd += [str(run_dir / LEARNER_FOLDER), str(port)] + (["--resume"] if resume else [])
    if learner_core is not None:
        cmd += ["--core", str(learner_core)]  # the child pins itself: no fork-time hook
    learner_log = open(run_dir / "learner.log", "ab")
    child = subprocess.Popen(cmd, stdout=learner_log, stderr=subprocess.STDOUT)
    before = os.sched_getaffinity(0)
    try:
        _pin(actor_core)
        report = run_actor(
            config, port, run_dir, progress=progress, learner_alive=lambda: child.poll() is None
        )
        if child.wait(timeout=120) != 0:
            raise DriverError("the learner has stopped")
        return report
    except BaseException as exc:
        code = child.poll()
        if code is None:
            child.terminate()  # it saves a checkpoint after every episode: resumable
            try:
                child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        elif code != 0 and isinstance(exc, DriverError):
            raise DriverError(
                f"the learner exited with {code}; its output is in {run_dir / 'learner.log'}"
            ) from exc
        raise
    finally:
        learner_log.close()
        os.sched_setaffinity(0, before)


def _learner_main(argv: list[str] | None = None) -> int:
    """The learner child of :func:`train_split` (not a user command)."""
    parser = argparse.ArgumentParser(prog="python -m mori.pipeline.split_train")
    parser.add_argument("config", type=Path)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("port", type=int)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--core", type=int, default=None)
    args = parser.parse_args(argv)
    _pin(args.core)
    config = run_config.load(args.config)
    parent = os.getppid()
    # An actor killed outright leaves no one to send episodes: stop with a checkpoint.
    serve_learner(
        config,
        args.port,
        args.run_dir,
        resume=args.resume,
        progress=False,
        stop_when=lambda: os.getppid() != parent,
    )
    return 0


if __name__ == "__main__":
    sys.exit(_learner_main())
