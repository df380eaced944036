"""The learner end to end on the point-mass task, and an exact resume from a checkpoint."""

import jax
import numpy as np
import pytest
from pointmass import PointMassGrasp, demonstrations

from mori.learning.checkpoint import latest_checkpoint
from mori.learning.learner import LearnerConfig, MoRILearner, evaluation_act_key, scan_lengths
from mori.policies.agent import MoRIConfig

SMALL = MoRIConfig(hidden=(64, 64), gate_hidden=(32, 32), discount=0.95)


def _learner(seed=0, offline_iterations=1000, update_every=20) -> MoRILearner:
    cfg = LearnerConfig(
        agent=SMALL,
        batch_size=128,
        offline_iterations=offline_iterations,
        update_every=update_every,
        seed=seed,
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
            with learner.sampling_from(key):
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
