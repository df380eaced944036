"""Helpers shared by the tests (importable as ``helpers``: pytest puts tests/ on the path)."""

import numpy as np

from mori.description import fr3


def random_arm_q(rng: np.random.Generator, margin: float = 0.1) -> np.ndarray:
    """A random arm configuration at least ``margin`` inside the joint limits."""
    return rng.uniform(fr3.Q_MIN + margin, fr3.Q_MAX - margin)
