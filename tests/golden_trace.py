"""The drawer's physics and controller, tick by tick, for a fixed seed and action sequence.

``python tests/golden_trace.py`` rewrites ``tests/data/golden_drawer_trace.npz`` (only when
the physics or the controller is meant to change); ``tests/test_golden_trace.py`` checks that
the code reproduces it. The actions: the 32 steps of a learned policy whose hand presses on the
drawer's bar and slips off (``tests/data/drawer_hand_slips_off_the_bar_actions.npy``: contact,
and the torque QP's rate and velocity rows bind), then 18 seeded uniform random steps.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.tasks import make_task

PATH = Path(__file__).parent / "data" / "golden_drawer_trace.npz"
SLIP = Path(__file__).parent / "data" / "drawer_hand_slips_off_the_bar_actions.npy"
SEED = 10_010
RANDOM_STEPS = 18


def record_trace(actions: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every tick's commanded torque, and every step's state and contact and OSQP counts, for
    ``actions`` (None: the module docstring's); the actions run are returned as ``actions``."""
    env = Fr3Env(make_task("drawer"))
    ticks: list[np.ndarray] = []
    env.reset(seed=SEED)
    env.set_telemetry(lambda m: ticks.append(m["tau"]), every=1)  # after the settling ticks
    if actions is None:
        rng = np.random.default_rng(SEED)
        random = rng.uniform(-1.0, 1.0, (RANDOM_STEPS, 7)).astype(np.float32)
        actions = np.concatenate([np.load(SLIP).astype(np.float32), random])
    made, qpos, qvel, contacts, osqp_ticks = [], [], [], [], []
    for a in actions:
        made.append(a)
        stats = env.controller.qp.stats
        before = stats.solves - stats.box_optimal
        _, _, term, trunc, _ = env.step(a)
        qpos.append(env.driver.data.qpos.copy())
        qvel.append(env.driver.data.qvel.copy())
        contacts.append(env.driver.data.ncon)
        osqp_ticks.append(stats.solves - stats.box_optimal - before)  # ticks OSQP was needed
        if term or trunc:
            break
    env.close()
    return {
        "actions": np.array(made, np.float32),
        "tau": np.array(ticks, np.float64),
        "qpos": np.array(qpos),
        "qvel": np.array(qvel),
        "contacts": np.array(contacts),
        "osqp_ticks": np.array(osqp_ticks),
    }


if __name__ == "__main__":
    trace = record_trace()
    PATH.parent.mkdir(exist_ok=True)
    np.savez_compressed(PATH, **trace)
    print(f"{PATH}: {len(trace['actions'])} steps, {len(trace['tau'])} ticks", file=sys.stderr)
