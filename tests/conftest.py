import os

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every random test is deterministic."""
    return np.random.default_rng(12345)


# Offscreen rendering for the camera tests: EGL (Mesa) unless the environment chose.
os.environ.setdefault("MUJOCO_GL", "egl")
