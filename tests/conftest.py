import fcntl
import os
import sys
import tempfile
from pathlib import Path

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
    config.addinivalue_line(
        "markers", "realtime: runs alone (no other test on the machine): it holds a 1 kHz loop"
    )
    if "MORI_TEST_LOCK_DIR" not in os.environ:
        os.environ["MORI_TEST_LOCK_DIR"] = tempfile.mkdtemp(prefix="mori-test-locks-")
    if "MORI_TEST_JAX_CACHE" not in os.environ:
        os.environ["MORI_TEST_JAX_CACHE"] = tempfile.mkdtemp(prefix="mori-jax-cache-")
    # JAX reads these variables at import (nothing has imported it yet), in this process, the
    # workers and the processes the tests start (trainers, actors, learners, nodes) alike.
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["MORI_TEST_JAX_CACHE"]
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    # XLA's backend unoptimised: the tests' networks are small and their programs many, so
    # compiling is most of their cost, and LLVM's optimisation most of compiling (a tiny
    # `mori train`: 20.4 s of compiles at the default level, 8.8 s at 0). The programs compute
    # the same operations; only their speed differs, and no test times them.
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=0".strip()
    if "jax" in sys.modules:  # too late for the variables: this process would not see them
        raise RuntimeError("tests/conftest.py must configure JAX before it is imported")


def _locks():
    lock_dir = Path(os.environ["MORI_TEST_LOCK_DIR"])
    return open(lock_dir / "gate", "a"), open(lock_dir / "machine", "a")


@pytest.fixture(scope="module")
def machine_alone():
    """The whole machine for a module of ``realtime`` tests (see ``_machine_share``)."""
    gate, machine = _locks()
    with gate, machine:
        fcntl.flock(gate, fcntl.LOCK_EX)  # no shared test starts from now on
        fcntl.flock(machine, fcntl.LOCK_EX)  # and the running ones have ended
        try:
            yield
        finally:
            fcntl.flock(machine, fcntl.LOCK_UN)
            fcntl.flock(gate, fcntl.LOCK_UN)


@pytest.fixture(autouse=True)
def _machine_share(request):
    """A readers-writer lock across the xdist workers: ``realtime`` tests run alone.

    On two cores a JAX test beside the 1 kHz node and the simulated robot can cost the node its
    cycles, and 20 lost cycles in a row are the robot's communication reflex. Other tests share
    the machine; a realtime module takes it whole, once (waiting for the running tests to end
    costs a core, so not once per test). The gate keeps a waiting realtime module from being
    overtaken by the next shared test.
    """
    if request.node.get_closest_marker("realtime") is not None:
        request.getfixturevalue("machine_alone")
        yield
        return
    gate, machine = _locks()
    with gate, machine:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(machine, fcntl.LOCK_SH)
        fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(machine, fcntl.LOCK_UN)
