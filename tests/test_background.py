"""Stage II's updates on a thread beside the environment: the ratio, pauses, failures."""

import time

import pytest
from pointmass import PointMassGrasp, demonstrations

from mori.learning.background import BackgroundUpdates
from mori.learning.learner import LearnerConfig, MoRILearner
from mori.policies.agent import MoRIConfig


def _learner(**kw) -> MoRILearner:
    cfg = LearnerConfig(
        agent=MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16)),
        batch_size=64,
        offline_iterations=20,
        **{"update_every": 10, **kw},
    )
    learner = MoRILearner(PointMassGrasp(), cfg)
    learner.add_demonstrations(demonstrations(learner, 3))
    learner.pretrain()
    return learner


def test_the_thread_makes_every_update_the_steps_are_due_and_pauses_between_scans():
    learner = _learner(updates_per_step=0.5)
    steps = 0
    with BackgroundUpdates(learner) as updates:
        assert learner.scan_chunk == 5
        for _ in range(4):
            result = learner.run_episode(train=True, inline_updates=False)
            steps += result.length
            updates.add_steps(result.length)
        with updates.paused():
            frozen = learner.counters["updates"]
            time.sleep(0.5)
            assert learner.counters["updates"] == frozen  # nothing runs while paused
        updates.drain()
        # Every due update made, in whole scans; what is left is less than one scan.
        assert learner.counters["updates"] + learner._pending_updates == pytest.approx(0.5 * steps)
        assert learner.counters["updates"] % 5 == 0 and learner._pending_updates < 5
    assert learner.counters["env_steps"] == steps and learner.counters["episodes"] == 4
    assert len(learner.buffers.replay) == steps


def test_the_environment_waits_at_an_episode_end_for_a_slow_learner_and_sees_its_failure():
    learner = _learner(max_update_lag=10, update_every=5)  # the same scan as above
    real_update = learner.update

    def slow_update(n):
        time.sleep(0.05)
        return real_update(n)

    learner.update = slow_update
    with BackgroundUpdates(learner) as updates:
        result = learner.run_episode(train=True, inline_updates=False)
        updates.add_steps(result.length)
        assert learner._pending_updates <= 10  # waited until the lag was back within bound
        assert updates.waited_s > 0

        def broken(n):
            raise ValueError("boom")

        learner.update = broken
        with pytest.raises(RuntimeError, match="update thread failed"):
            updates.add_steps(100)  # the failure reaches the environment's thread
            updates.drain()
