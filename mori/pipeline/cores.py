"""An equal share of the cores for each of `mori experiments --jobs N`'s worker processes.

Two training runs left to share both cores of a 2-core machine each spread XLA's threads over
both and wait on each other's; given one core each, both run as they would alone on it. A
worker takes its share before it first uses JAX, whose CPU backend sizes its thread pool by the
cores the process may run on. This module imports nothing heavy, so that a worker process that
starts by importing it has not yet started JAX.
"""

from __future__ import annotations

import itertools
import os


def shares(cores: list[int], jobs: int) -> list[tuple[int, ...]]:
    """``cores`` cut into ``jobs`` disjoint runs of consecutive cores whose sizes differ by at
    most one, or none where there are fewer cores than jobs (then every process may run on
    every core, and the OS shares them)."""
    if jobs < 2 or jobs > len(cores):
        return []
    cores = sorted(cores)
    bounds = [len(cores) * k // jobs for k in range(jobs + 1)]
    return [tuple(cores[a:b]) for a, b in itertools.pairwise(bounds)]


def claim_share(shares: list[tuple[int, ...]], claimed) -> None:
    """A worker pool's initializer: take the next unclaimed share and keep to it. ``claimed``
    is a shared counter (``multiprocessing.Value``). A worker the pool starts in place of one
    that died finds every share taken and keeps all the cores."""
    with claimed.get_lock():
        index = claimed.value
        claimed.value += 1
    if index < len(shares):
        os.sched_setaffinity(0, shares[index])
