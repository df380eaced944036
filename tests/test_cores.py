"""`mori experiments --jobs N`: each worker process keeps to its own share of the cores."""

import multiprocessing
import os
import time

import pytest

from mori.pipeline import cores


@pytest.mark.parametrize("n", range(1, 9))
def test_the_shares_cut_the_cores_evenly_and_apart(n):
    ours = [3 * c + 1 for c in range(n)]  # core numbers need not start at 0 or follow on
    for jobs in range(1, 10):
        got = cores.shares(list(reversed(ours)), jobs)
        if not 2 <= jobs <= n:
            assert got == [], (n, jobs)  # one job, or more jobs than cores: the OS shares them
            continue
        assert len(got) == jobs
        assert [c for share in got for c in share] == ours  # disjoint, in order, all of them
        sizes = {len(share) for share in got}
        assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1, got


def test_a_worker_with_no_share_left_keeps_every_core():
    before = os.sched_getaffinity(0)
    taken = multiprocessing.Value("i", 2)  # both shares claimed: a replacement worker
    cores.claim_share([(0,), (1,)], taken)
    assert os.sched_getaffinity(0) == before
    assert taken.value == 3


def test_each_pool_worker_keeps_to_its_own_share():
    ours = sorted(os.sched_getaffinity(0))
    if len(ours) < 2:
        pytest.skip("one core: nothing to share")
    wanted = cores.shares(ours, 2)
    context = multiprocessing.get_context("spawn")  # as `mori experiments` starts them
    with context.Pool(2, cores.claim_share, (wanted, context.Value("i", 0))) as pool:
        assert pool.map(abs, [-1, -2]) == [1, 2]
        workers = [p.pid for p in context.active_children() if "PoolWorker" in p.name]
        assert len(workers) == 2
        deadline = time.monotonic() + 60.0  # each worker claims its share as it starts
        while sorted(tuple(sorted(os.sched_getaffinity(pid))) for pid in workers) != wanted:
            assert time.monotonic() < deadline, [os.sched_getaffinity(pid) for pid in workers]
            time.sleep(0.05)
