import os
import tempfile

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every random test is deterministic."""
    return np.random.default_rng(12345)


# Offscreen rendering for the camera tests: EGL (Mesa) unless the environment chose.
os.environ.setdefault("MUJOCO_GL", "egl")


def pytest_configure(config) -> None:
    # One XLA compilation cache for the whole run, shared by the xdist workers (they inherit
    # the controller's environment): many tests jit the same update functions, and compiling
    # them is most of what those tests cost on two cores. It starts empty every run.
    if "MORI_TEST_JAX_CACHE" not in os.environ:
        os.environ["MORI_TEST_JAX_CACHE"] = tempfile.mkdtemp(prefix="mori-jax-cache-")
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["MORI_TEST_JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
