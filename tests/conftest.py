import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every random test is deterministic."""
    return np.random.default_rng(12345)
