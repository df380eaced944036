"""`mori bench human`: can a simulated person teleoperate a task from start to end?

The person (``--human``: a preset of :mod:`mori.hil.human_model`) drives every step of each
episode (:attr:`~mori.hil.sim_human.SimulatedHuman.teleop`) through the same path as in
training: the hand's deflections become spacemouse messages on loopback Zenoh, the receiver
applies the dead-band and gains, the intervention switch executes them; the policy underneath
does nothing. Where a person cannot finish a task this way, no rescue in training can finish
it either, and the learner is left with its scripted demonstrations: this is the measurement
to take before blaming the learner. Each failure is counted at the furthest stage it reached
(:attr:`mori.tasks.base.Task.stages`).
"""

from __future__ import annotations

import time

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError
from mori.hil.intervention import InterventionConfig, InterventionWrapper, SpacemouseReceiver
from mori.hil.sim_human import SimulatedHuman, SimulatedHumanConfig
from mori.net.zenoh_session import free_port, open_session
from mori.tasks import make_task


def run(
    task: str = "drawer",
    human: str = "operator",
    episodes: int = 10,
    seed: int = 0,
    behaviour: dict | None = None,
    max_steps: int | None = None,
) -> dict:
    """Teleoperate ``episodes`` seeded episodes (seeds ``seed``, ``seed + 1``, ...): the
    success rate, the steps of the successful ones, and the failures by stage. A person
    slower than the scripted expert may run out of the task's time: ``max_steps`` gives
    them more (default: the task's own limit)."""
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max_steps must be >= 1, got {max_steps}")
    config = SimulatedHumanConfig(model=human, behaviour=dict(behaviour or {}))  # checked first
    port = free_port()
    person_session, env_session = open_session(listen=port), open_session(connect=port)
    intervention = InterventionConfig()
    receiver = SpacemouseReceiver(env_session, intervention)
    person = SimulatedHuman(person_session, config, intervention, seed=seed)
    fr3_task = make_task(task)
    if max_steps is not None:
        fr3_task.max_steps = max_steps
    env = InterventionWrapper(Fr3Env(fr3_task), receiver, human=person)
    stages = env.unwrapped.task.stages
    idle = np.zeros(env.action_space.shape, np.float32)
    successes, steps_to_success, failed_at = 0, [], dict.fromkeys(stages[:-1], 0)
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
            if info["is_success"]:
                successes += 1
                steps_to_success.append(steps)
            else:
                failed_at[stages[furthest]] += 1
    finally:
        env.close()
        person.close()
        receiver.close()
        env_session.close()
        person_session.close()
    return {
        "task": task,
        "human": human,
        "behaviour": dict(behaviour or {}),
        "episodes": episodes,
        "max_steps": fr3_task.max_steps,
        "success_rate": successes / max(1, episodes),
        "steps_to_success_median": float(np.median(steps_to_success)) if successes else None,
        "failed_at": failed_at,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
