"""The MoRI procedure end to end on a simulated task: what `mori train` and `mori eval` run.

A run folder holds ``config.toml`` (the resolved configuration), ``demos.npz``,
``checkpoints/`` (after Stage I and after every Stage II episode), ``logs/`` (one MCAP file per
Stage II episode), ``metrics.jsonl`` (one JSON line per event: stage1, episode, eval, final),
``report.json`` and ``plots/``. A killed run resumes from its last checkpoint and loses at most
the episode that was running.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager, nullcontext
from pathlib import Path

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.envs.zenoh_env import ZenohFr3Env, check_arm_url
from mori.errors import ConfigError
from mori.hil.intervention import InterventionWrapper, SpacemouseReceiver
from mori.hil.sim_human import SimulatedHuman
from mori.learning.background import BackgroundUpdates
from mori.learning.checkpoint import POLICY, NoCheckpointError
from mori.learning.episode_log import EpisodeLog, episode_log_path
from mori.learning.learner import (
    EVAL_SEED,
    MoRILearner,
    evaluation_act_key,
    failed_at,
    stage_name,
)
from mori.net.zenoh_session import PEER_TIMEOUT_S, free_port, open_session
from mori.pipeline import config as run_config
from mori.pipeline.algorithms import ALGORITHMS, EXPERTS
from mori.pipeline.config import ENCODER_FILE, TrainConfig
from mori.pipeline.plots import pyplot, save_figure
from mori.tasks import TASKS, make_task

CONVERGED = 0.95
"""Evaluation success rate at which a run counts as converged (steps-to-converge)."""


def check_buildable(config: TrainConfig) -> None:
    r = config.run
    if r.task not in TASKS:
        raise ConfigError(f"unknown task {r.task!r}; known: {', '.join(TASKS)}")
    if r.arm != "sim":
        check_arm_url(r.arm, r.zenoh_config)  # a bad address fails here, before any work
        if config.vision:
            raise ConfigError(
                "run.obs = vision needs camera frames the arm node does not publish yet: "
                "vision runs are simulation-only (--arm sim)"
            )
        if r.human and r.spacemouse_port == 0 and not r.zenoh_config:
            raise ConfigError(
                f"--arm {r.arm}: the simulated human judges the in-process simulation; with "
                "an arm node use --no-human or a spacemouse (run.spacemouse_port)"
            )


@contextmanager
def simulated_setup(config: TrainConfig, *, human: bool) -> Iterator[InterventionWrapper]:
    """The task's environment behind the intervention channel, and (if ``human``) the
    simulated person publishing into it, over two Zenoh sessions on loopback."""
    r = config.run
    external = r.spacemouse_port != 0 or r.zenoh_config != ""
    port = r.spacemouse_port if r.spacemouse_port else free_port()
    # The simulated person's session plays the spacemouse node's part (it listens).
    human_session = None if external else open_session(listen=port)
    # A real spacemouse node (or a deployment's Zenoh file) must answer: a run that cannot reach
    # it would train with no human and say nothing.
    env_session = open_session(
        connect=port,
        config_file=Path(r.zenoh_config) if r.zenoh_config else None,
        require_peer_s=PEER_TIMEOUT_S if external else None,
    )
    receiver = SpacemouseReceiver(env_session, config.intervention)
    person = None
    if human and not external:
        person = SimulatedHuman(
            human_session, config.human, config.intervention, seed=config.run.seed
        )
        if not person.wait_for_subscriber():
            raise ConfigError("the simulated human found no route to the environment")
    task = make_task(config.run.task)
    if config.run.max_episode_steps is not None:
        task.max_steps = config.run.max_episode_steps
    try:
        base = (
            Fr3Env(task, **config.env_options())
            if r.arm == "sim"
            # A deployment's one Zenoh file names every peer: the spacemouse's session
            # reaches the arm node too.
            else ZenohFr3Env(task, r.arm, session=env_session if r.zenoh_config else None)
        )
    except BaseException:
        for handle in (person, receiver, env_session, human_session):
            if handle is not None:
                handle.close()
        raise
    env = InterventionWrapper(base, receiver, human=person)
    try:
        yield env
    finally:
        env.close()
        if person is not None:
            person.close()
        receiver.close()
        env_session.close()
        if human_session is not None:
            human_session.close()


@contextmanager
def restored_setup(
    config: TrainConfig, run_dir: Path, *, human: bool, at: int | None = None
) -> Iterator[tuple[InterventionWrapper, MoRILearner, Path]]:
    """A finished run's policy in its task: :func:`simulated_setup`, a learner of the run's
    config and :func:`restore_for_eval`'s policy in it; yields the environment, the learner and
    the file or folder read."""
    run_dir = Path(run_dir)
    with simulated_setup(config, human=human) as env:
        learner = MoRILearner(env, config.learner_config(run_dir))
        yield env, learner, restore_for_eval(learner, run_dir, at)


class Metrics:
    """Appends one JSON line per record (flushed: a killed run keeps what it wrote)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def write(self, kind: str, **values) -> dict:
        record = {"kind": kind, "time": time.time(), **values}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        return record

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a kill
                continue
        return out

    def write_episode(
        self,
        *,
        episode: int,
        env_steps: int,
        success: bool,
        length: int,
        interventions: int,
        rl_steps: int,
        policy_steps: int,
        updates: int,
        demo_ratio: float | None,
        auto_success_ratio: float | None,
        **extra,
    ) -> dict:
        """One Stage II episode's record, the same fields whichever process ran it (the single
        process, the split actor or the split learner); ``extra`` adds what only that process
        knows (wall time, update rate, the learner's losses, takeovers by reason)."""
        return self.write(
            "episode",
            episode=episode,
            env_steps=env_steps,
            success=bool(success),
            length=length,
            interventions=interventions,
            rl_steps=rl_steps,
            policy_steps=policy_steps,
            updates=updates,
            demo_ratio=demo_ratio,
            auto_success_ratio=auto_success_ratio,
            **extra,
        )


def new_run_dir(config: TrainConfig) -> Path:
    r = config.run
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(r.runs_dir) / f"{stamp}-{r.task}-{r.algo}-s{r.seed}"
    base.parent.mkdir(parents=True, exist_ok=True)
    path, k = base, 1
    while True:
        try:
            path.mkdir()  # atomic: two runs started in the same second get two folders
            return path
        except FileExistsError:
            path, k = Path(f"{base}-{k}"), k + 1


def evaluate(
    learner: MoRILearner,
    env: InterventionWrapper,
    episodes: int,
    force_expert: int | None,
    *,
    deterministic: bool = True,
    progress: bool = False,
    desc: str = "evaluation",
) -> dict:
    env.enabled = False  # evaluation is autonomous
    try:
        with progress_bar(episodes, 0, progress, desc=desc, unit="ep") as bar:
            return learner.evaluate(
                episodes,
                deterministic=deterministic,
                force_expert=force_expert,
                on_episode=lambda: bar.update(1),
            )
    finally:
        env.enabled = True


def steps_to_success(history: list[dict], success: float) -> int | None:
    """Stage II steps at the first periodic evaluation with at least this success, or None."""
    evals = (m for m in history if m["kind"] == "eval")
    return next((m["env_steps"] for m in evals if m["success_rate"] >= success), None)


def _last_eval_boundary(history: list[dict], eval_every: int) -> int:
    """The Stage II step count whose periodic evaluation was recorded last (0: none yet).
    Records from before ``boundary`` was written are placed by their step count."""
    evals = [m for m in history if m["kind"] == "eval"]
    if not evals:
        return 0
    last = evals[-1]
    return int(last.get("boundary", last["env_steps"] // eval_every * eval_every))


def _train_seconds(history: list[dict]) -> float:
    """Wall time spent pre-training a vision run's frame encoder, in Stage I and in Stage II
    episodes, over every (resumed) session."""
    kinds = ("encoder", "stage1", "episode")
    return sum(m.get("wall_s", 0.0) for m in history if m["kind"] in kinds)


def progress_bar(
    total: int, initial: int, enabled: bool, *, desc: str | None = None, unit: str = "step"
):
    from tqdm import tqdm

    return tqdm(
        total=total, initial=initial, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True
    )


def train(
    config: TrainConfig,
    run_dir: Path | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    max_episodes: int | None = None,
) -> dict:
    """Run (or with ``resume`` continue) the whole procedure; returns the final report.
    ``max_episodes`` stops Stage II early (tests of the resume path)."""
    check_buildable(config)
    r = config.run
    if resume and (run_dir is None or not (run_dir / "config.toml").exists()):
        raise ConfigError(f"--resume needs a run folder with a config.toml, got {run_dir}")
    force = config.algorithm.forced_expert
    with simulated_setup(config, human=r.human) as env, ExitStack() as stack:
        # The folder only once the task, the arm and the human are there: a run that cannot
        # start leaves nothing behind.
        run_dir = prepare_run_dir(config, run_dir, resume)
        metrics = Metrics(run_dir / "metrics.jsonl")
        ckpt_dir = run_dir / "checkpoints"
        ensure_frame_encoder(config, run_dir, metrics, progress=progress)
        learner = MoRILearner(env, config.learner_config(run_dir))
        history = metrics.read()
        train_s = _train_seconds(history) + restore_or_pretrain(
            learner, config, run_dir, metrics, resume=resume, progress=progress
        )
        # Stage II's updates on their own thread, beside the environment (LearnerConfig.overlap).
        updates = (
            stack.enter_context(BackgroundUpdates(learner)) if learner.config.overlap else None
        )
        paused = updates.paused if updates is not None else nullcontext
        bar = progress_bar(r.env_steps, min(r.env_steps, learner.counters["env_steps"]), progress)
        # The next evaluation is the one after the last that was recorded: one a kill
        # interrupted is made on resume (its boundary is already passed).
        next_eval = _last_eval_boundary(history, r.eval_every) + r.eval_every

        def evaluate_if_due() -> None:
            nonlocal next_eval
            if learner.counters["env_steps"] < next_eval:
                return
            with paused():  # one set of parameters for the whole evaluation
                ev = evaluate(learner, env, r.eval_episodes, force)
            record_evaluation(
                config, learner, metrics, run_dir, learner.counters["env_steps"], next_eval, ev
            )
            bar.write(
                f"eval at {learner.counters['env_steps']} steps: success "
                f"{ev['success_rate']:.2f}, length {ev['episode_length']:.0f}"
            )
            next_eval += r.eval_every

        if env.human is not None:
            # A resumed run's person has been on duty all along (attention, engagement).
            env.human.resume(learner.counters["episodes"], learner.counters["env_steps"])
        if learner.counters["episodes"] > 0:
            evaluate_if_due()
        episodes_now = 0
        recent: list[bool] = [bool(m["success"]) for m in history if m["kind"] == "episode"]
        while learner.counters["env_steps"] < r.env_steps:
            if max_episodes is not None and episodes_now >= max_episodes:
                bar.close()
                return {"stopped": True, "run": str(run_dir), **learner.counters}
            ep = learner.counters["episodes"]
            t0 = time.perf_counter()
            updates0 = learner.counters["updates"]
            log = EpisodeLog(episode_log_path(run_dir / "logs", ep)) if r.log_episodes else None
            person = env.human  # the simulated human, None on a real spacemouse
            before = person.stats() if person is not None else None
            try:
                result = learner.run_episode(
                    train=True, force_expert=force, log=log, inline_updates=updates is None
                )
            finally:
                if log is not None:
                    log.close()
            if updates is not None:
                updates.add_steps(result.length)  # waits while the learner is far behind
            wall = time.perf_counter() - t0
            train_s += wall
            with paused():  # a consistent checkpoint: no update half-way
                learner.save(ckpt_dir)
            episodes_now += 1
            recent.append(result.success)
            ratios = learner.buffers.ratios()
            ups = (learner.counters["updates"] - updates0) / wall
            metrics.write_episode(
                episode=ep,
                env_steps=learner.counters["env_steps"],
                success=result.success,
                length=result.length,
                interventions=result.interventions,
                rl_steps=result.rl_steps,
                policy_steps=result.policy_steps,
                stage=stage_name(env, result.stage),
                updates=learner.counters["updates"],
                **ratios,
                updates_per_s=ups,
                wall_s=wall,
                learner=learner.last_update,
                # Why the simulated human took over in this episode and what else they did.
                **(episode_of_person(person, before) if person is not None else {"takeovers": {}}),
            )
            bar.update(min(result.length, r.env_steps - bar.n))
            bar.set_postfix(
                success=f"{np.mean(recent[-10:]):.2f}",
                human_steps=result.interventions,
                ups=f"{ups:.0f}",
            )
            evaluate_if_due()
        bar.close()
        if updates is not None:
            t0 = time.perf_counter()
            updates.drain()  # the updates still due, so the ratio holds to the end
            train_s += time.perf_counter() - t0
            updates.close()
        report = final_report(learner, env, config, metrics, train_s, progress=progress)
    (run_dir / "report.json").write_text(json.dumps(report, indent=2))
    plot_learning_curves(metrics.read(), run_dir / "plots" / "learning_curve.png")
    return {"run": str(run_dir), **report}


def record_evaluation(
    config: TrainConfig,
    learner: MoRILearner,
    metrics: Metrics,
    run_dir: Path,
    env_steps: int,
    boundary: int,
    ev: dict,
) -> None:
    """A periodic evaluation's record (made at ``env_steps``, due at ``boundary``), and first
    the policy it judged (``run.keep_eval_policies``): a kill between the two leaves no record
    naming a policy that is not there, and a resumed run evaluates that boundary again."""
    if config.run.keep_eval_policies:
        learner.save_policy(eval_policy_path(run_dir, boundary))
    metrics.write("eval", env_steps=env_steps, boundary=boundary, **ev)


def episode_of_person(person: SimulatedHuman, before: dict) -> dict:
    """What the simulated person did in the episode since ``before`` (their ``stats()``): the
    takeovers by reason, how they ended (a failed sub-goal done, given up...), failures missed
    or let be, the reaction latencies."""
    now = person.stats()
    return {
        "takeovers": {k: v - before["reasons"][k] for k, v in now["reasons"].items()},
        "person": {
            "missed": now["missed"] - before["missed"],
            "declined": now["declined"] - before["declined"],
            "releases": {k: v - before["releases"][k] for k, v in now["releases"].items()},
            "steps_driven": now["steps_driven"] - before["steps_driven"],
            "latencies_s": person.latencies_s[before["noticed"] :],
        },
    }


def prepare_run_dir(config: TrainConfig, run_dir: Path | None, resume: bool) -> Path:
    """The run folder: an existing one to resume, or a new one with the resolved config."""
    if resume:
        if run_dir is None or not (run_dir / "config.toml").exists():
            raise ConfigError(f"--resume needs a run folder with a config.toml, got {run_dir}")
        return run_dir
    run_dir = run_dir or new_run_dir(config)
    run_dir.mkdir(parents=True, exist_ok=True)
    run_config.save(config, run_dir / "config.toml")
    return run_dir


def restore_or_pretrain(
    learner: MoRILearner,
    config: TrainConfig,
    run_dir: Path,
    metrics: Metrics,
    *,
    resume: bool,
    progress: bool = False,
) -> float:
    """With ``resume``, the run's last checkpoint; otherwise (or if the run was killed before
    Stage I finished) the demonstrations and Stage I, checkpointed. Returns Stage I's seconds
    (0 when restored)."""
    ckpt_dir = run_dir / "checkpoints"
    if resume:
        try:
            learner.restore(ckpt_dir)
            return 0.0
        except NoCheckpointError:
            pass  # killed before Stage I's checkpoint: start it again
    demos = run_dir / "demos.npz"
    if not demos.exists():
        _record_demos(config, demos, progress=progress)
    learner.add_demonstration_file(demos)
    t0 = time.perf_counter()
    n = learner.config.stage1_iterations
    with progress_bar(n, 0, progress, desc="Stage I", unit="it") as bar:
        stage1 = learner.pretrain(on_progress=bar.update)
    wall = time.perf_counter() - t0
    learner.save(ckpt_dir)
    metrics.write(
        "stage1",
        wall_s=wall,
        iterations=learner.counters["offline_updates"],
        demo_transitions=len(learner.buffers.demo),
        **{k: v for k, v in stage1.items() if k in ("bc_loss", "critic_loss")},
    )
    return wall


def ensure_frame_encoder(
    config: TrainConfig, run_dir: Path, metrics: Metrics, *, progress: bool = False
) -> Path | None:
    """A vision run's frame encoder (:mod:`mori.pipeline.frames`'s recipe), pre-trained into
    the run folder before Stage I unless it is there already (a resumed run) or
    ``learner.frame_encoder`` names one; None for a state run."""
    if not config.vision:
        return None
    if config.learner.frame_encoder:
        return Path(config.learner.frame_encoder)
    path = Path(run_dir) / ENCODER_FILE
    if path.exists():
        return path
    from mori.pipeline.frames import train_frame_encoder

    t0 = time.perf_counter()
    encoder = train_frame_encoder(
        config.run.task,
        cameras=config.run.cameras,
        config=config.encoder,
        episodes=config.run.encoder_episodes,
        probe_episodes=max(1, config.run.encoder_episodes // 4),
        seed=config.run.seed,
        progress=progress,
    )
    encoder.save(path)
    metrics.write("encoder", wall_s=time.perf_counter() - t0, **encoder.history)
    return path


def _record_demos(config: TrainConfig, out: Path, *, progress: bool = False) -> dict | None:
    """D_demo for a new run: ``run.demos_file`` if given, else the task's scripted expert (or
    with ``run.demonstrator = "person"`` the simulated person, teleoperating) in the in-process
    simulation (also for ``--arm zenoh://``: the node simulates the same
    scene; on a real arm, record demonstrations with the spacemouse and give the file)."""
    if config.run.demos_file:
        src = Path(config.run.demos_file)
        if not src.exists():
            raise ConfigError(f"run.demos_file {src} does not exist")
        from mori.learning.demos import load_demos

        load_demos(src)  # a bad file is named as the user gave it, not as the run's copy
        shutil.copyfile(src, out)
        return None
    if config.run.demonstrator == "person":
        from mori.pipeline.demo_recording import record_teleoperated

        if config.run.arm != "sim" or config.run.spacemouse_port or config.run.zenoh_config:
            raise ConfigError(
                "run.demonstrator = 'person' is the simulated person in the in-process "
                "simulation; on a real arm record with the spacemouse and give run.demos_file"
            )
        with simulated_setup(config, human=True) as env:
            result = record_teleoperated(
                env, config.run.demos, out, seed=config.run.seed, progress=progress
            )
        if result["episodes"] < config.run.demos:
            raise ConfigError(
                f"the person finished only {result['episodes']} of {result['attempts']} "
                f"teleoperated episodes, {config.run.demos} wanted"
            )
        return result
    from mori.pipeline.demo_recording import record_demos

    return record_demos(
        config.run.task,
        config.run.demos,
        out,
        seed=config.run.seed,
        noise=config.run.demo_noise,
        execution_noise=config.run.demo_execution_noise,
        env_options=config.env_options(),
        max_attempts=config.run.demo_attempts or None,
        progress=progress,
    )


def final_report(
    learner,
    env,
    config: TrainConfig,
    metrics: Metrics,
    train_s: float,
    *,
    learner_stats: dict | None = None,
    progress: bool = False,
) -> dict:
    """Final evaluations and the paper's metrics. ``learner_stats`` (an actor's report):
    counters and buffer ratios as the learner process reported them."""
    r = config.run
    force = config.algorithm.forced_expert
    stats = learner_stats or {**learner.counters, **learner.buffers.ratios()}
    det = evaluate(
        learner, env, r.final_eval_episodes, force, progress=progress, desc="final (deterministic)"
    )
    sto = evaluate(
        learner, env, r.final_eval_episodes, force, deterministic=False, progress=progress,
        desc="final (stochastic)",
    )  # fmt: skip
    history = metrics.read()
    converged = steps_to_success(history, CONVERGED)
    episodes = [m for m in history if m["kind"] == "episode"]
    report = {
        "task": r.task,
        "algo": r.algo,
        "seed": r.seed,
        "env_steps": stats["env_steps"],
        "episodes": stats["episodes"],
        "updates": stats["updates"],
        "train_s": train_s,
        "deterministic": det,
        "stochastic": sto,
        "demo_ratio": stats["demo_ratio"],
        "auto_success_ratio": stats["auto_success_ratio"],
        "interventions": sum(m["interventions"] for m in episodes),
        "steps_to_converge": converged,
    }
    metrics.write("final", **report)
    return report


def plot_learning_curves(history: list[dict], out: Path) -> Path:
    plt = pyplot()
    episodes = [m for m in history if m["kind"] == "episode"]
    evals = [m for m in history if m["kind"] == "eval"]
    fig, (a, b) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    if evals:
        a.plot(
            [m["env_steps"] for m in evals],
            [m["success_rate"] for m in evals],
            "o-",
            label="evaluations (deterministic)",
        )
    if episodes:
        steps = [m["env_steps"] for m in episodes]
        wins = np.array([float(m["success"]) for m in episodes])
        running = [wins[max(0, i - 4) : i + 1].mean() for i in range(len(wins))]
        a.plot(steps, running, alpha=0.5, label="training episodes (5-episode mean)")
        b.plot(
            steps,
            [m["interventions"] / m["length"] for m in episodes],
            label="human share of the episode's steps",
        )
        # The paper's demo ratio: (demonstration + intervention transitions) / |D_replay|; the
        # offline demonstrations are not in D_replay, so it can exceed 1 early on.
        b.plot(steps, [m["demo_ratio"] for m in episodes], label="demo ratio")
        b.legend(fontsize=8)
    if evals or episodes:
        a.legend(fontsize=8)
    a.set_ylabel("success rate")
    a.set_ylim(-0.05, 1.05)
    b.set_xlabel("environment steps (Stage II)")
    b.set_ylabel("share / ratio")
    return save_figure(fig, out)


def extend_run(run_dir: Path, env_steps: int) -> tuple[TrainConfig, Path]:
    """A copy of a run, beside it, that goes on to ``env_steps`` Stage II steps from the run's
    last checkpoint (buffers, counters, RNG, logs and metrics as they were; the run itself is
    left as it is). Nothing in training depends on the total, so the result is the longer run,
    except that its history keeps the shorter run's final evaluation."""
    run_dir = Path(run_dir)
    config = load_run(run_dir)
    if env_steps <= config.run.env_steps:
        raise ConfigError(
            f"--extend needs more Stage II steps than the run's {config.run.env_steps}, "
            f"got {env_steps}"
        )
    if not (run_dir / "checkpoints").is_dir():
        raise ConfigError(f"{run_dir} has no checkpoints to go on from")
    target = run_dir.with_name(f"{run_dir.name}-to{env_steps}")
    if target.exists():
        raise ConfigError(f"{target} exists: continue it with --resume")
    shutil.copytree(run_dir, target, ignore=shutil.ignore_patterns("report.json", "plots"))
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, env_steps=env_steps))
    run_config.save(config, target / "config.toml")
    return config, target


def load_run(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / "config.toml"
    if not path.exists():
        raise ConfigError(f"{run_dir} is not a run folder (no config.toml)")
    return run_config.load(path)


def _policy_to_read(run_dir: Path, expert: str | None) -> tuple[TrainConfig, int | None]:
    """(the run's config, the expert to force or None for its own policy) for `mori eval`:
    ``expert`` (a key of EXPERTS) reads one of a gated run's experts alone."""
    config = load_run(run_dir)
    check_buildable(config)
    force = config.algorithm.forced_expert
    if expert is not None:
        if expert not in EXPERTS:
            raise ConfigError(f"unknown expert {expert!r}; known: {', '.join(EXPERTS)}")
        if not config.algorithm.gated:
            gated = ", ".join(a.name for a in ALGORITHMS.values() if a.gated)
            raise ConfigError(f"--expert needs a gated run ({gated}), not {config.run.algo}")
        force = EXPERTS[expert]
    return config, force


def evaluate_run(
    run_dir: Path,
    episodes: int | None = None,
    *,
    progress: bool = False,
    expert: str | None = None,
    at: int | None = None,
) -> dict:
    """`mori eval RUN`: the paper's metrics of a run's latest checkpoint (with ``at``, of the
    policy its periodic evaluation at that step judged); ``expert`` (a key of EXPERTS)
    evaluates one of a gated run's experts on its own instead of the run's policy."""
    config, force = _policy_to_read(run_dir, expert)
    n = config.run.final_eval_episodes if episodes is None else episodes
    if n < 1:
        raise ConfigError(f"--episodes must be at least 1, got {n}")
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, human=False))
    with restored_setup(config, run_dir, human=False, at=at) as (env, learner, ckpt):
        if at is not None:  # a kept evaluation's policy: its counts are in its record
            trained = _eval_counts(Path(run_dir), at)
        elif ckpt.name == POLICY:  # an exported run: its counts are in its own report
            trained = _exported_counts(Path(run_dir))
        else:
            trained = {"env_steps": learner.counters["env_steps"], **learner.buffers.ratios()}
        train_s = _train_seconds(Metrics(Path(run_dir) / "metrics.jsonl").read())
        det = evaluate(learner, env, n, force, progress=progress, desc="deterministic")
        sto = evaluate(
            learner, env, n, force, deterministic=False, progress=progress, desc="stochastic"
        )
    return {
        "run": str(run_dir),
        "checkpoint": read_name(ckpt),
        "algo": config.run.algo,
        "expert": expert or ("gate" if config.algorithm.gated else config.run.algo),
        "env_steps": trained["env_steps"],
        "train_s": train_s,
        "deterministic": det,
        "stochastic": sto,
        **{k: v for k, v in trained.items() if k != "env_steps"},
    }


def fit_run(
    run_dir: Path, demos: Path | None = None, *, expert: str | None = None, at: int | None = None
) -> dict:
    """`mori eval RUN --fit`: the run's deterministic policy (or one ``expert`` of a gated run)
    against the labels of its own demonstrations (``demos.npz`` in the run folder, or the file
    ``demos``), per action dimension (:mod:`mori.learning.demo_fit`)."""
    from mori.learning.demo_fit import demo_fit
    from mori.learning.demos import check_demos_fit, load_demos

    run_dir = Path(run_dir)
    config, force = _policy_to_read(run_dir, expert)
    path = Path(demos) if demos is not None else run_dir / "demos.npz"
    if not path.is_file():
        raise ConfigError(f"{path} does not exist: give the run's demonstrations with --demos")
    _, episodes = load_demos(path)
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, human=False))
    with restored_setup(config, run_dir, human=False, at=at) as (env, learner, ckpt):
        check_demos_fit(path, episodes, env)
        fit = demo_fit(learner, episodes, force)
    return {
        "run": str(run_dir),
        "checkpoint": read_name(ckpt),
        "demos": str(path),
        "episodes": len(episodes),
        "expert": expert or ("gate" if config.algorithm.gated else config.run.algo),
        **fit.as_dict(),
    }


EVAL_POLICIES = "policies"
"""The run folder's parameters of each periodic evaluation (``run.keep_eval_policies``)."""


def eval_policy_path(run_dir: Path, boundary: int) -> Path:
    """Where a run keeps the parameters its periodic evaluation at Stage II step ``boundary``
    (a multiple of ``run.eval_every``) judged."""
    return Path(run_dir) / EVAL_POLICIES / f"step-{boundary:09d}.msgpack"


def kept_eval_steps(run_dir: Path) -> list[int]:
    """The boundaries of the periodic evaluations whose parameters the run kept."""
    names = (p.stem.removeprefix("step-") for p in (Path(run_dir) / EVAL_POLICIES).glob("step-*"))
    return sorted(int(n) for n in names if n.isdigit())


def read_name(path: Path) -> str:
    """How a report names what :func:`restore_for_eval` read: a checkpoint's folder, the
    exported policy, or ``policies/step-N.msgpack``."""
    return f"{EVAL_POLICIES}/{path.name}" if path.parent.name == EVAL_POLICIES else path.name


def restore_for_eval(learner: MoRILearner, run_dir: Path, at: int | None = None) -> Path:
    """The policy to evaluate: the run's latest checkpoint, or the parameters `mori export`
    kept where the folder has no checkpoints, or with ``at`` those of the periodic evaluation
    at that Stage II step; returns the file or folder read."""
    run_dir = Path(run_dir)
    if at is not None:
        path = eval_policy_path(run_dir, at)
        if not path.is_file():
            kept = ", ".join(map(str, kept_eval_steps(run_dir))) or "none"
            raise ConfigError(
                f"{run_dir} kept no policy of an evaluation at step {at} (kept: {kept}; "
                "run.keep_eval_policies)"
            )
        return learner.restore_policy(path)
    kept = run_dir / POLICY
    if (run_dir / "checkpoints").exists() or not kept.exists():
        return learner.restore(run_dir / "checkpoints")
    return learner.restore_policy(kept)


EXPORTED = ("config.toml", "metrics.jsonl", "report.json")
"""What `mori export` keeps of a run beside its policy: how it was trained and how it did."""


def _eval_counts(run_dir: Path, at: int) -> dict:
    """The step count of the periodic evaluation at boundary ``at`` (from metrics.jsonl; the
    buffers' ratios of that moment are not kept)."""
    history = Metrics(run_dir / "metrics.jsonl").read()
    evals = [m for m in history if m["kind"] == "eval" and m.get("boundary") == at]
    return {"env_steps": evals[-1]["env_steps"] if evals else at}


def _exported_counts(run_dir: Path) -> dict:
    """The training counts of an exported run (its buffers are not kept): from its report."""
    report = json.loads((run_dir / "report.json").read_text())
    keys = ("env_steps", "demo_ratio", "auto_success_ratio")
    return {k: report.get(k) for k in keys}


def export_run(run_dir: Path, out: Path) -> dict:
    """`mori export RUN OUT`: the run's final parameters (``policy.msgpack``, no optimiser
    state or buffers) with its config, metrics and report: a folder small enough to keep in a
    repository that `mori eval OUT` evaluates as it would the run."""
    run_dir, out = Path(run_dir), Path(out)
    config = load_run(run_dir)
    check_buildable(config)
    for name in EXPORTED:
        if not (run_dir / name).is_file():
            raise ConfigError(f"{run_dir} has no {name}: export a finished run")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out} exists and is not empty")
    with simulated_setup(config, human=False) as env:
        learner = MoRILearner(env, config.learner_config(run_dir))
        ckpt = learner.restore(run_dir / "checkpoints")
        out.mkdir(parents=True, exist_ok=True)
        policy = learner.save_policy(out / POLICY)
    for name in EXPORTED:
        shutil.copyfile(run_dir / name, out / name)
    if (run_dir / ENCODER_FILE).is_file():  # a vision run's policy reads frames through it
        shutil.copyfile(run_dir / ENCODER_FILE, out / ENCODER_FILE)
    return {
        "run": str(run_dir),
        "checkpoint": read_name(ckpt),
        "out": str(out),
        "policy_bytes": policy.stat().st_size,
        "env_steps": learner.counters["env_steps"],
    }


def assist_run(
    run_dir: Path,
    model: str,
    episodes: int = 10,
    *,
    overrides: list[str] | None = None,
    progress: bool = False,
    at: int | None = None,
) -> dict:
    """`mori eval RUN --human MODEL`: the run's deterministic policy on the evaluation's
    episodes, once alone and once with a simulated person of ``model`` stepping in: per
    episode, success alone and assisted, takeovers, reaction latencies, the share of steps the
    person drove and how each takeover ended ("recovered"/"early": the sub-goal the policy
    failed at got done). The person is fresh: episode 0 of their budget, no time on duty."""
    if episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {episodes}")
    config = run_config.apply_overrides(load_run(run_dir), overrides)
    config = dataclasses.replace(config, human=dataclasses.replace(config.human, model=model))
    check_buildable(config)
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, human=True))
    force = config.algorithm.forced_expert
    rows, alone_results, assisted_results = [], [], []
    with restored_setup(config, run_dir, human=True, at=at) as (env, learner, ckpt):
        person = env.human
        bar = progress_bar(2 * episodes, 0, progress, desc=f"alone / with {model}", unit="ep")
        for i in range(episodes):
            env.enabled = False
            alone = learner.run_episode(
                train=False, deterministic=True, seed=EVAL_SEED + i, force_expert=force
            )
            bar.update(1)
            env.enabled = True
            before = person.stats()
            r = learner.run_episode(
                train=False, deterministic=True, seed=EVAL_SEED + i, force_expert=force
            )
            bar.update(1)
            after = person.stats()
            alone_results.append((alone.success, alone.stage))
            assisted_results.append((r.success, r.stage))
            rows.append(
                {
                    "success_alone": bool(alone.success),
                    "success": bool(r.success),
                    "stage_alone": stage_name(env, alone.stage),
                    "stage": stage_name(env, r.stage),
                    "length": r.length,
                    "human_steps": r.interventions,
                    "takeovers": after["takeovers"] - before["takeovers"],
                    "missed": after["missed"] - before["missed"],
                    "declined": after["declined"] - before["declined"],
                    "releases": {
                        k: v - before["releases"][k] for k, v in after["releases"].items()
                    },
                }
            )
        bar.close()
        stats = person.stats()
        # Where each failed episode stopped, alone and with the person: what the help added.
        failed_alone = failed_at(env, alone_results)
        failed_assisted = failed_at(env, assisted_results)
    ends = {k: sum(r["releases"][k] for r in rows) for k in rows[0]["releases"]}
    n_ends = sum(ends.values())
    steps = sum(r["length"] for r in rows)
    return {
        "run": str(run_dir),
        "checkpoint": read_name(ckpt),
        "human": model,
        "episodes": episodes,
        "success_alone": float(np.mean([r["success_alone"] for r in rows])),
        "success_assisted": float(np.mean([r["success"] for r in rows])),
        "rescued": sum(r["success"] and not r["success_alone"] for r in rows),
        "failed_at_alone": failed_alone,
        "failed_at_assisted": failed_assisted,
        "takeovers_per_episode": stats["takeovers"] / episodes,
        "reasons": stats["reasons"],
        "human_share": sum(r["human_steps"] for r in rows) / max(1, steps),
        "latency_s": stats["latency_s"],
        "missed": stats["missed"],
        "declined": stats["declined"],
        "releases": ends,
        "recovered_share": (ends["recovered"] + ends["early"]) / n_ends if n_ends else None,
        "behaviour": dataclasses.asdict(config.human.person),
        "hand_vs_expert": stats["hand_vs_expert"],
        "per_episode": rows,
    }


def watch_run(
    run_dir: Path,
    episodes: int = 10,
    *,
    overrides: list[str] | None = None,
    deterministic: bool = True,
    at: int | None = None,
) -> dict:
    """`mori eval RUN --watch`: the run's policy (deterministic, or stochastic as it acts in
    training) acts alone while the simulated human only judges it; per episode, the takeovers
    it would have made and why. ``overrides`` (``--set`` texts) change the run's config first,
    e.g. a human threshold to measure."""
    if episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {episodes}")
    config = run_config.apply_overrides(load_run(run_dir), overrides)
    check_buildable(config)
    config = dataclasses.replace(config, run=dataclasses.replace(config.run, human=True))
    rows = []
    with restored_setup(config, run_dir, human=True, at=at) as (env, learner, ckpt):
        person = env.human
        person.watch_only = True
        for i in range(episodes):
            before = dict(person.reasons)
            # The evaluation's episode seeds and sampling keys, so the successes match `mori eval`.
            with learner.judging(evaluation_act_key(EVAL_SEED + i)):
                r = learner.run_episode(
                    train=False,
                    deterministic=deterministic,
                    seed=EVAL_SEED + i,
                    force_expert=config.algorithm.forced_expert,
                )
            would = {k: v - before[k] for k, v in person.reasons.items() if v > before[k]}
            rows.append({"success": bool(r.success), "length": r.length, "would_take_over": would})

    def per_episode(subset: list[dict]) -> dict:
        reasons = {k: sum(r["would_take_over"].get(k, 0) for r in subset) for k in person.reasons}
        n = max(1, len(subset))
        return {"episodes": len(subset), "total": sum(reasons.values()) / n} | {
            k: v / n for k, v in reasons.items() if v
        }

    return {
        "run": str(run_dir),
        "checkpoint": read_name(ckpt),
        "deterministic": deterministic,
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "would_take_over_per_episode": per_episode(rows),
        "in_successes": per_episode([r for r in rows if r["success"]]),
        "in_failures": per_episode([r for r in rows if not r["success"]]),
        "human": dataclasses.asdict(config.human),
        "episodes": rows,
    }
