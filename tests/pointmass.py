"""A tiny fast task for the learner: drive a point to a goal, close the gripper on it.

Observation (5,): position (2), goal relative to the position (2), gripper state (+1 open,
-1 closed). Action (3,) in
[-1, 1]: a planar step of up to ``STEP`` per axis (the point cannot move while the gripper is
closed) and a gripper command (>= 0.5 open, <= -0.5 close, else hold). Holding the gripper
closed within ``RADIUS`` of the goal for ``HOLD_STEPS`` steps succeeds (reward 1, terminal);
a grasp elsewhere must be opened again. 40 steps. The demonstrator uses all three gripper
modes: open while moving, close on arrival, hold while the grasp settles.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np

from mori.learning.buffers import Transition

STEP = 0.1
RADIUS = 0.05
HORIZON = 40
HOLD_STEPS = 2


class PointMassGrasp(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (5,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self._pos = np.zeros(2)
        self._goal = np.zeros(2)
        self._closed = False
        self._held = 0
        self._t = 0

    def _obs(self) -> np.ndarray:
        grip = -1.0 if self._closed else 1.0
        return np.array([*self._pos, *(self._goal - self._pos), grip], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        r = self.np_random
        self._pos = r.uniform(-1.0, 1.0, 2)
        self._goal = r.uniform(-1.0, 1.0, 2)
        while np.linalg.norm(self._goal - self._pos) < 0.5:
            self._goal = r.uniform(-1.0, 1.0, 2)
        self._closed = False
        self._held = 0
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        self._t += 1
        if not self._closed:
            self._pos = np.clip(self._pos + STEP * a[:2], -1.5, 1.5)
        if a[2] <= -0.5 and not self._closed:
            self._closed, self._held = True, 0
        elif a[2] >= 0.5:
            self._closed = False
        elif self._closed:
            self._held += 1
        on_goal = bool(np.linalg.norm(self._pos - self._goal) < RADIUS)
        success = self._closed and on_goal and self._held >= HOLD_STEPS
        truncated = self._t >= HORIZON and not success
        return self._obs(), float(success), success, truncated, {"is_success": success}


def scripted_action(obs: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """The demonstrator: head for the goal (noisy), close on arrival, reopen after a miss."""
    delta, grip = obs[2:4], obs[4]
    dist = float(np.linalg.norm(delta))
    if grip < 0:  # closed: hold on the goal, reopen after a miss
        return np.array([0.0, 0.0, 0.0 if dist < RADIUS else 1.0], np.float32)
    if dist < 0.7 * RADIUS:
        return np.array([0.0, 0.0, -1.0], np.float32)
    move = np.clip(delta / STEP, -1.0, 1.0) + rng.normal(0.0, noise, 2)
    return np.array([*np.clip(move, -1.0, 1.0), 1.0], np.float32)


def demonstrations(learner, n: int, *, seed: int = 0, noise: float = 0.3) -> list[list[Transition]]:
    """``n`` successful scripted episodes, as transitions of ``learner``'s format."""
    env = PointMassGrasp()
    rng = np.random.default_rng(seed)
    episodes = []
    k = 0
    while len(episodes) < n:
        obs, _ = env.reset(seed=seed + k)
        k += 1
        episode = []
        while True:
            a = scripted_action(obs, rng, noise)
            nxt, r, term, trunc, info = env.step(a)
            episode.append(learner.transition(obs, a, r, nxt, term))
            obs = nxt
            if term or trunc:
                break
        if info["is_success"]:
            episodes.append(episode)
    return episodes
