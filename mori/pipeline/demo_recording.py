"""Recording a task's demonstrations (`mori demos record`, and a run's Stage I): by its scripted
expert, or by a simulated person teleoperating through the spacemouse channel."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError
from mori.learning.demos import ExecutionNoise, record, save_demos
from mori.tasks import make_task


def record_demos(
    task: str,
    n: int,
    out: Path,
    *,
    seed: int = 0,
    noise: float = 0.0,
    execution_noise: float = 0.0,
    env_options: dict | None = None,
    max_attempts: int | None = None,
    progress: bool = False,
) -> dict:
    """``n`` successful scripted demonstrations in at most ``max_attempts`` episodes (None: 3
    x ``n``), or an error that says how many succeeded (and no file); ``noise`` perturbs the
    expert's labels, ``execution_noise`` only what is executed (DART); ``env_options``: the
    environment's observation arguments (a vision run's cameras,
    :meth:`TrainConfig.env_options`)."""
    env = Fr3Env(make_task(task), **(env_options or {}))
    disturb = None
    if execution_noise > 0:
        disturb = ExecutionNoise(execution_noise, dims=env.action_space.shape[0] - 1)

    def make_policy(ep_seed: int):
        expert = env.task.expert(np.random.default_rng(ep_seed), noise=noise)
        return lambda e, obs: expert(e.view())

    t0 = time.perf_counter()
    from tqdm import tqdm

    try:
        with tqdm(total=n, desc="demonstrations", unit="ep", disable=not progress) as bar:
            episodes, attempts = record(
                env,
                None,
                n,
                seed=seed,
                make_policy=make_policy,
                execution_noise=disturb,
                max_attempts=max_attempts,
                on_episode=lambda: bar.update(1),
            )
        if len(episodes) < n:
            raise ConfigError(
                f"the scripted expert succeeded in only {len(episodes)} of {attempts} episodes, "
                f"{n} demonstrations wanted: allow more attempts with run.demo_attempts, or "
                "lower run.demo_execution_noise"
            )
        path = save_demos(out, episodes, env=env, name=f"mori/{task}")
    finally:
        env.close()
    return _summary(path, episodes, attempts, t0)


def _summary(path: Path, episodes: list, attempts: int, t0: float) -> dict:
    return {
        "out": str(path),
        "episodes": len(episodes),
        "attempts": attempts,
        "transitions": sum(len(e) for e in episodes),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def record_teleoperated(env, n: int, out: Path, *, seed: int = 0, progress: bool = False) -> dict:
    """``n`` successful demonstrations by the simulated person of ``env`` (an
    :class:`~mori.hil.intervention.InterventionWrapper` with one) driving whole episodes
    (``teleop``), the policy beneath idle: the actions stored are the ones the switch
    executed, the person's through the dead-band and gains."""
    person = getattr(env, "human", None)
    if person is None:
        raise ConfigError("teleoperated demonstrations need the simulated person (run.human)")
    idle = np.zeros(env.action_space.shape, np.float32)
    t0 = time.perf_counter()
    from tqdm import tqdm

    person.teleop = True
    try:
        with tqdm(total=n, desc="demonstrations (person)", unit="ep", disable=not progress) as bar:
            episodes, attempts = record(
                env, lambda e, obs: idle, n, seed=seed, on_episode=lambda: bar.update(1)
            )
    finally:
        person.teleop = False
    base = env.unwrapped
    path = save_demos(out, episodes, env=base, name=f"mori/{base.task.name}")
    return _summary(path, episodes, attempts, t0)
