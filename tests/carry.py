"""A third-party-style pick-and-carry task: one close event per demonstration.

Unlike the FR3 tasks, its gripper dimension takes 0 = open, 1 = hold, 2 = close (it grows
toward closing), and it reports success under ``info["solved"]``, not ``is_success``.

Observation (7,): hand position (2), object relative to the hand (2), goal relative to the
object (2), fingers closed (+1) or open (-1). Action (3,): a planar step of up to ``STEP`` per
axis in [-1, 1], and the gripper command in [0, 2] (< 0.5 open, > 1.5 close, else hold). Closing
within ``RADIUS`` of the object grasps it and it moves with the hand; the object within
``RADIUS`` of the goal while held succeeds. The demonstrator holds while it moves, closes once
on arrival, and holds while it carries: a single close among ~25 holds.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np

STEP = 0.1
RADIUS = 0.06
HORIZON = 50


class CarryEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-4.0, 4.0, (7,), np.float32)
        self.action_space = gym.spaces.Box(
            np.array([-1.0, -1.0, 0.0], np.float32), np.array([1.0, 1.0, 2.0], np.float32)
        )
        self._hand = self._obj = self._goal = np.zeros(2)
        self._closed = self._held = False
        self._t = 0

    def _obs(self) -> np.ndarray:
        return np.array(
            [*self._hand, *(self._obj - self._hand), *(self._goal - self._obj)]
            + [1.0 if self._closed else -1.0],
            np.float32,
        )

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        r = self.np_random
        self._hand, self._obj, self._goal = (r.uniform(-1.0, 1.0, 2) for _ in range(3))
        while np.linalg.norm(self._obj - self._hand) < 0.4:
            self._obj = r.uniform(-1.0, 1.0, 2)
        while np.linalg.norm(self._goal - self._obj) < 0.4:
            self._goal = r.uniform(-1.0, 1.0, 2)
        self._closed = self._held = False
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        a = np.asarray(action, np.float64)
        self._t += 1
        if a[2] > 1.5 and not self._closed:
            self._closed = True
            self._held = bool(np.linalg.norm(self._obj - self._hand) < RADIUS)
        elif a[2] < 0.5:
            self._closed = self._held = False
        self._hand = np.clip(self._hand + STEP * np.clip(a[:2], -1.0, 1.0), -1.5, 1.5)
        if self._held:
            self._obj = self._hand.copy()
        solved = self._held and bool(np.linalg.norm(self._goal - self._obj) < RADIUS)
        truncated = self._t >= HORIZON and not solved
        return self._obs(), float(solved), solved, truncated, {"solved": solved}


def demonstrator_arm(obs: np.ndarray) -> np.ndarray:
    """The demonstrator's planar step: to the object, then (fingers closed) to the goal."""
    delta = obs[4:6] if obs[6] > 0 else obs[2:4]
    return np.clip(delta / STEP, -1.0, 1.0).astype(np.float32)


def demonstrator(_env, obs: np.ndarray) -> np.ndarray:
    """Hold while moving, close once within 0.7 RADIUS of the object, hold while carrying."""
    arrived = obs[6] < 0 and np.linalg.norm(obs[2:4]) < 0.7 * RADIUS
    return np.array(
        [*(np.zeros(2) if arrived else demonstrator_arm(obs)), 2.0 if arrived else 1.0], np.float32
    )
