"""The learner end to end on the point-mass task, and an exact resume from a checkpoint."""

import jax
import numpy as np
import pytest
from pointmass import PointMassGrasp, demonstrations

from mori.errors import ConfigError
from mori.learning.checkpoint import AVERAGE, CheckpointError, latest_checkpoint
from mori.learning.learner import LearnerConfig, MoRILearner, evaluation_act_key, scan_lengths
from mori.policies.agent import MoRIConfig

SMALL = MoRIConfig(hidden=(64, 64), gate_hidden=(32, 32), discount=0.95)


def _learner(seed=0, offline_iterations=1000, update_every=20, **settings) -> MoRILearner:
    cfg = LearnerConfig(
        agent=SMALL,
        batch_size=128,
        offline_iterations=offline_iterations,
        update_every=update_every,
        seed=seed,
        **settings,
    )
    learner = MoRILearner(PointMassGrasp(), cfg)
    learner.add_demonstrations(demonstrations(learner, 20, seed=seed))
    return learner


@pytest.mark.slow
def test_mori_reaches_its_golden_score_and_beats_bc_alone():
    learner = _learner()
    learner.pretrain()
    bc_alone = learner.evaluate(50, force_expert=0)["success_rate"]
    learner.finetune(1500)
    mori = learner.evaluate(50)
    # Golden score of this seeded run: 0.72 (BC alone after Stage I: 0.70) since evaluations
    # sample from their own keys and leave training's stream alone (458ddbe); 0.76 (0.70)
    # from the fixed bootstrap, single-use keys and balanced gripper modes (611833e..) to then,
    # and 0.76 with eq. 6's BC term on the sampled action; 0.68 (0.54) before.
    # With the observation normaliser off, the run before scored 0.82 (BC alone 0.76): this
    # task's observation is already unit-scaled, and the normaliser serves the FR3's mixed
    # units (m, N, quaternions).
    assert mori["success_rate"] >= 0.6
    assert mori["success_rate"] > bc_alone
    assert 0.0 < mori["rl_ratio"] < 1.0  # the gate uses both experts
    ratios = learner.buffers.ratios()
    assert 0 < ratios["auto_success_ratio"] <= 1


def test_resume_is_exact(tmp_path):
    a = _learner(seed=3, offline_iterations=20)
    a.pretrain()
    a.finetune(60)
    a.save(tmp_path / "ckpt")
    a.finetune(60)
    b = _learner(seed=3, offline_iterations=20)
    b.restore(tmp_path / "ckpt")
    b.finetune(60)
    assert a.counters == b.counters
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(a.buffers.replay.obs, b.buffers.replay.obs)


def test_any_count_of_updates_compiles_a_few_scans_and_makes_the_same_updates():
    """``update(n)`` runs n updates as scans of a few fixed lengths (each compiles once): the
    same updates, in the same order, as one at a time over the same batches."""
    assert scan_lengths(37, 20) == [20, 16, 1] and scan_lengths(7, 20) == [4, 2, 1]
    assert all(sum(scan_lengths(n, 20)) == n for n in range(200))
    a, b = (_learner(seed=5, offline_iterations=10, update_every=2) for _ in range(2))
    for learner in (a, b):
        learner.pretrain()
        learner.finetune(30)  # a replay buffer to sample from
    assert a.scan_chunk == 2
    a.update(5)  # scans of 2, 2 and 1
    bc, rl = b._stacked(b.buffers.sample_bc, 5), b._stacked(b.buffers.sample_rl, 5)
    for i in range(5):
        one = jax.tree.map(lambda x, i=i: x[i : i + 1], (bc, rl))
        b.state, _ = b.agent.online_scan(b.state, *one)
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # The lengths 2 and 1 are compiled now; no count of updates needs another program (the
    # agent is shared by learners of one configuration, so count what is added).
    compiled = a.agent.online_scan._cache_size()
    for n in range(1, 9):
        a.update(n)
    assert a.agent.online_scan._cache_size() == compiled


def test_a_crash_while_saving_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    a = _learner(seed=4, offline_iterations=10)
    a.pretrain()
    first = a.save(tmp_path)
    a.pretrain(10)

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError):
        a.save(tmp_path)
    assert latest_checkpoint(tmp_path) == first
    b = _learner(seed=4, offline_iterations=10)
    b.restore(tmp_path)
    assert b.counters["offline_updates"] == 10


def test_a_stochastic_evaluation_samples_the_same_episodes_whatever_came_before():
    learner = _learner(seed=5, offline_iterations=20)
    learner.pretrain()

    def actions(key=None):
        if key is None:
            r = learner.run_episode(train=False, deterministic=False, seed=7)
        else:
            with learner.judging(key):
                r = learner.run_episode(train=False, deterministic=False, seed=7)
        return np.stack([t.action for t in r.transitions])

    own = learner._act_key
    first = learner.evaluate(3, deterministic=False)
    np.testing.assert_array_equal(jax.random.key_data(learner._act_key), jax.random.key_data(own))
    actions()  # the learner's own stream moves on, as training's does
    assert not np.array_equal(jax.random.key_data(learner._act_key), jax.random.key_data(own))
    assert learner.evaluate(3, deterministic=False)["results"] == first["results"]
    # The sampling matters: one key gives one episode, another key another.
    key = evaluation_act_key(7)
    np.testing.assert_array_equal(actions(key), actions(key))
    assert not np.array_equal(actions(key), actions(evaluation_act_key(8)))


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_evaluations_and_kept_policies_judge_the_running_average_of_the_parameters(tmp_path):
    rate = 0.05
    a = _learner(seed=6, offline_iterations=10, update_every=2, policy_average=rate)
    a.pretrain()
    a.finetune(60)  # a replay buffer to sample from; its updates start the average
    assert a.average is not None
    # The equation, re-derived: after n more updates the average moves 1 - (1 - rate)^n of
    # the way to the newest parameters.
    before = _leaves(a.average)
    a.update(3)
    w = 1 - (1 - rate) ** 3
    for avg, old, new in zip(_leaves(a.average), before, _leaves(a.state.params), strict=True):
        if np.issubdtype(new.dtype, np.floating):
            np.testing.assert_allclose(avg, old + w * (new - old), rtol=1e-5, atol=1e-7)
    pairs = zip(_leaves(a.average), _leaves(a.state.params), strict=True)
    assert any(not np.allclose(x, y) for x, y in pairs)  # not the newest parameters
    # A kept policy holds the average, and an evaluation acts with it: the same episodes as
    # a learner that acts with that file's parameters.
    policy = a.save_policy(tmp_path / "policy.msgpack")
    judged = a.evaluate(3)
    b = _learner(seed=6, offline_iterations=10, update_every=2)
    b.restore_policy(policy)
    assert b.evaluate(3)["results"] == judged["results"]
    for x, y in zip(_leaves(b.state.params), _leaves(a.average), strict=True):
        np.testing.assert_array_equal(x, y)
    # Training acts with the newest parameters, not the average.
    obs, _ = a.env.reset(seed=1)
    state = a.spaces.state(obs)
    newest = a.agent.act(a.state.params, state, a._act_key, deterministic=True)
    averaged = a.agent.act(a.average, state, a._act_key, deterministic=True)
    assert not np.allclose(np.asarray(newest.action), np.asarray(averaged.action), atol=1e-4)
    _, _, out = a.policy_action(obs, deterministic=True)
    np.testing.assert_allclose(np.asarray(out.action), np.asarray(newest.action), atol=1e-6)


def test_the_running_average_resumes_and_a_checkpoint_without_it_is_refused(tmp_path):
    a = _learner(seed=7, offline_iterations=10, update_every=2, policy_average=0.05)
    a.pretrain()
    a.finetune(60)
    path = a.save(tmp_path / "ckpt")
    b = _learner(seed=7, offline_iterations=10, update_every=2, policy_average=0.05)
    b.restore(tmp_path / "ckpt")
    for x, y in zip(_leaves(b.average), _leaves(a.average), strict=True):
        np.testing.assert_array_equal(x, y)
    (path / AVERAGE).unlink()
    with pytest.raises(CheckpointError, match="average"):
        _learner(seed=7, offline_iterations=10).restore(tmp_path / "ckpt")
    with pytest.raises(ConfigError, match="policy_average"):
        LearnerConfig(policy_average=1.0)
