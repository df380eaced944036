"""Helpers shared by the tests (importable as ``helpers``: pytest puts tests/ on the path)."""

import numpy as np

from mori.description import fr3


def random_arm_q(rng: np.random.Generator, margin: float = 0.1) -> np.ndarray:
    """A random arm configuration at least ``margin`` inside the joint limits."""
    return rng.uniform(fr3.Q_MIN + margin, fr3.Q_MAX - margin)


def run_episode(env, policy, seed: int) -> dict:
    """One episode of ``policy(env, obs)`` from ``env.reset(seed)``; returns the last info."""
    obs, _ = env.reset(seed=seed)
    while True:
        obs, _, term, trunc, info = env.step(policy(env, obs))
        if term or trunc:
            return info


def expert_wins(env, seeds) -> int:
    """Successes of the task's scripted expert over seeded episodes."""
    wins = 0
    for seed in seeds:
        expert = env.task.expert(np.random.default_rng(seed))
        wins += run_episode(env, lambda e, o, ex=expert: ex(e.view()), seed)["is_success"]
    return wins


def random_wins(env, seeds, rng_seed: int) -> int:
    """Successes of a uniform random policy over seeded episodes."""
    rng = np.random.default_rng(rng_seed)
    return sum(
        run_episode(env, lambda e, o: rng.uniform(-1, 1, 7).astype(np.float32), s)["is_success"]
        for s in seeds
    )
