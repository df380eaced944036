"""`mori bench human`: can a simulated person teleoperate a task from start to end?

The person (``--human``: a preset of :mod:`mori.hil.human_model`) drives every step of each
episode (:attr:`~mori.hil.sim_human.SimulatedHuman.teleop`) through the same path as in
training: the hand's deflections become spacemouse messages on loopback Zenoh, the receiver
applies the dead-band and gains, the intervention switch executes them; the policy underneath
does nothing. Where a person cannot finish a task this way, no rescue in training can finish
it either, and the learner is left with its scripted demonstrations: this is the measurement
to take before blaming the learner. Each failure is counted at the furthest stage it reached
(:attr:`mori.tasks.base.Task.stages`). The person and the switch are the task preset's
(``[human]``, ``[intervention]``), changed as ``mori train --set`` changes them.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError
from mori.hil.intervention import InterventionWrapper, SpacemouseReceiver
from mori.hil.sim_human import SimulatedHuman
from mori.learning.learner import failed_at
from mori.net.zenoh_session import free_port, open_session
from mori.pipeline import config as run_config
from mori.tasks import make_task


def run(
    task: str = "drawer",
    human: str = "operator",
    episodes: int = 10,
    seed: int = 0,
    overrides: list[str] | None = None,
    max_steps: int | None = None,
) -> dict:
    """Teleoperate ``episodes`` seeded episodes (seeds ``seed``, ``seed + 1``, ...): the
    success rate, the steps of the successful ones, and the failures by stage. A person
    slower than the scripted expert may run out of the task's time: ``max_steps`` gives
    them more (default: the task's own limit)."""
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max_steps must be >= 1, got {max_steps}")
    # Checked before any session opens: a bad change is an error that loses nothing.
    preset = run_config.load(run_config.preset_for(None, task))
    config = run_config.apply_overrides(preset, overrides)
    person_config = dataclasses.replace(config.human, model=human)
    port = free_port()
    person_session, env_session = open_session(listen=port), open_session(connect=port)
    receiver = SpacemouseReceiver(env_session, config.intervention)
    person = SimulatedHuman(person_session, person_config, config.intervention, seed=seed)
    fr3_task = make_task(task)
    if max_steps is not None:
        fr3_task.max_steps = max_steps
    env = InterventionWrapper(Fr3Env(fr3_task), receiver, human=person)
    idle = np.zeros(env.action_space.shape, np.float32)
    outcomes, steps_to_success = [], []  # (success, furthest stage) per episode
    t0 = time.perf_counter()
    try:
        if not person.wait_for_subscriber():
            raise RuntimeError("no route from the simulated person to the receiver on loopback")
        person.teleop = True
        for k in range(episodes):
            env.reset(seed=seed + k)
            furthest, steps = 0, 0
            while True:
                *_, terminated, truncated, info = env.step(idle)
                steps += 1
                furthest = max(furthest, int(info["stage"]))
                if terminated or truncated:
                    break
            outcomes.append((bool(info["is_success"]), furthest))
            if info["is_success"]:
                steps_to_success.append(steps)
        failures = failed_at(env, outcomes)
    finally:
        env.close()
        person.close()
        receiver.close()
        env_session.close()
        person_session.close()
    return {
        "task": task,
        "human": human,
        "behaviour": dataclasses.asdict(person_config.person),
        "hold_s": config.intervention.hold_s,
        "episodes": episodes,
        "max_steps": fr3_task.max_steps,
        "success_rate": len(steps_to_success) / max(1, episodes),
        "steps_to_success_median": (
            float(np.median(steps_to_success)) if steps_to_success else None
        ),
        "failed_at": failures,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
