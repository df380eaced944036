"""A user's own gymnasium environment: its gripper either way round, its success key, a gripper
expert that learns a single close event, and evaluations episode by episode."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from carry import CarryEnv, demonstrator
from pointmass import PointMassGrasp

from mori.errors import ConfigError
from mori.learning.buffers import HUMAN, Transition
from mori.learning.demos import record
from mori.learning.learner import LearnerConfig, MoRILearner
from mori.policies.agent import MoRIConfig
from mori.policies.gripper import CLOSE, HOLD, OPEN, GripperMap, command_to_mode

SMALL = MoRIConfig(hidden=(16,), gate_hidden=(8,))


def test_the_default_map_is_the_fr3_convention_and_either_direction_round_trips():
    c = np.random.default_rng(0).uniform(-1.5, 1.5, 10_000)
    fr3 = GripperMap.of_bounds(-1.0, 1.0)
    np.testing.assert_array_equal(fr3.mode(c), command_to_mode(c))
    carry = GripperMap.of_bounds(0.0, 2.0, close="high")
    np.testing.assert_array_equal(carry.command([OPEN, HOLD, CLOSE]), [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(
        carry.mode([0.0, 0.4, 0.6, 1.0, 1.4, 1.6, 2.0]), [0, 0, 1, 1, 1, 2, 2]
    )
    # A map given by its commands: the threshold is a fraction of the way from hold.
    odd = GripperMap(open=5.0, hold=1.0, close=0.0, threshold=0.5)
    np.testing.assert_array_equal(odd.mode([5.0, 3.1, 2.9, 1.0, 0.6, 0.4]), [0, 0, 1, 1, 1, 2])
    with pytest.raises(ValueError, match="strictly between"):
        GripperMap(open=0.0, hold=2.0, close=1.0)


def test_a_gripper_that_closes_toward_high_gets_its_modes_the_right_way_round():
    env = CarryEnv()
    learner = MoRILearner(env, LearnerConfig(agent=SMALL, gripper_close="high"))
    sp = learner.spaces
    for mode, command in ((OPEN, 0.0), (HOLD, 1.0), (CLOSE, 2.0)):
        executed = sp.denormalize(sp.compose(np.zeros(2, np.float32), mode))
        assert executed[2] == pytest.approx(command, abs=1e-6)  # exact, not snapped to an end
        assert int(sp.gripper_modes(sp.normalize(executed)[None])[0]) == mode
    explicit = MoRILearner(env, LearnerConfig(agent=SMALL, gripper_commands=(0.0, 1.0, 2.0)))
    np.testing.assert_array_equal(explicit.spaces.gripper.commands, sp.gripper.commands)
    # The FR3 convention (low closes) on this environment would call 2.0 "open".
    wrong = MoRILearner(env, LearnerConfig(agent=SMALL)).spaces
    assert int(wrong.gripper_modes(wrong.normalize(np.array([0, 0, 2.0]))[None])[0]) == OPEN
    with pytest.raises(ConfigError, match="outside the gripper"):
        MoRILearner(env, LearnerConfig(agent=SMALL, gripper_commands=(0.0, 1.0, 3.0)))
    with pytest.raises(ConfigError, match="gripper_close"):
        LearnerConfig(gripper_close="up")


def test_the_success_key_is_the_environments_own():
    env = CarryEnv()
    with pytest.raises(ConfigError, match="no 'is_success'"):
        record(env, demonstrator, 1, seed=0)  # not a silent recording of nothing
    episodes, attempts = record(env, demonstrator, 2, seed=0, success_key="solved")
    assert len(episodes) == 2 and attempts == 2 and all(e[-1].terminated for e in episodes)
    learner = MoRILearner(env, LearnerConfig(agent=SMALL, gripper_close="high"))
    assert learner.success_fn(0.0, False, {"solved": True, "is_success": False}) is False
    keyed = MoRILearner(env, LearnerConfig(agent=SMALL, gripper_close="high", success_key="solved"))
    assert keyed.success_fn(0.0, False, {"solved": True, "is_success": False}) is True


def test_evaluate_returns_each_episode():
    learner = MoRILearner(PointMassGrasp(), LearnerConfig(agent=SMALL))
    ev = learner.evaluate(3, seed=50)
    assert [r["seed"] for r in ev["results"]] == [50, 51, 52]
    assert ev["success_rate"] == np.mean([r["success"] for r in ev["results"]])
    assert ev["episode_length"] == np.mean([r["length"] for r in ev["results"]])
    assert all(r["policy_steps"] == r["length"] for r in ev["results"])  # no human here


@pytest.mark.slow
def test_the_gripper_expert_learns_a_single_close_event_with_balanced_modes():
    """20 demonstrations with one close among ~23 holds each: the close states of 40 unseen
    demonstrations, recognised by the DBC head with balanced modes and with eq. 4's plain
    mean (measured recall over 3 seeds: 0.72 against 0.57; false closes 3.8% against 2.7%)."""
    env = CarryEnv()
    train, _ = record(env, demonstrator, 20, seed=0, success_key="solved")
    held_out, _ = record(env, demonstrator, 40, seed=500, success_key="solved")
    labels = np.array([s.action[2] for e in train for s in e])
    assert (labels == 2.0).sum() == 20 and (labels == 1.0).sum() > 400  # one close each
    obs = jnp.asarray(np.stack([s.obs for e in held_out for s in e]))
    truth = np.array([s.action[2] for e in held_out for s in e])
    recall, false_close = {}, {}
    for weighting in ("balanced", "none"):
        r, f = [], []
        for seed in range(3):
            cfg = LearnerConfig(
                agent=MoRIConfig(
                    hidden=(64, 64), gate_hidden=(16, 16), gripper_class_weighting=weighting
                ),
                gripper_close="high",
                success_key="solved",
                batch_size=128,
                offline_iterations=1500,
                seed=seed,
            )
            learner = MoRILearner(env, cfg)
            learner.add_demonstrations(
                [
                    [
                        learner.transition(s.obs, s.action, s.reward, s.next_obs, s.terminated)
                        for s in e
                    ]
                    for e in train
                ]
            )
            learner.pretrain()
            mode = np.asarray(
                learner.agent.act(learner.state.params, obs, jax.random.PRNGKey(0)).gripper
            )
            r.append(np.mean(mode[truth == 2.0] == CLOSE))
            f.append(np.mean(mode[truth == 1.0] == CLOSE))
        recall[weighting], false_close[weighting] = np.mean(r), np.mean(f)
    assert recall["balanced"] > recall["none"] + 0.1
    assert false_close["balanced"] < 0.06


def test_imitation_ignores_names_observation_keys():
    """learner.imitation_ignores: the named keys' places in the flattened state (found here
    by marking the key's values) become the agent's ignored dimensions."""
    from mori.envs.fr3_env import Fr3Env
    from mori.tasks import make_task

    env = Fr3Env(make_task("drawer"))
    learner = MoRILearner(env, LearnerConfig(agent=SMALL, imitation_ignores=("tcp_vel", "wrench")))
    obs = {k: np.zeros(s.shape, s.dtype) for k, s in env.observation_space.spaces.items()}
    obs["tcp_vel"] = np.arange(1, 7, dtype=np.float32)
    obs["wrench"] = np.arange(11, 17, dtype=np.float32)
    flat = learner.spaces.state(obs)
    marked = tuple(int(i) for i in np.flatnonzero(flat))
    assert len(marked) == 12
    assert learner.agent.config.imitation_ignores == marked
    with pytest.raises(ConfigError, match="not state keys"):
        MoRILearner(env, LearnerConfig(agent=SMALL, imitation_ignores=("tcp_velocity",)))
    with pytest.raises(ConfigError, match="not state keys"):  # a Box observation has no keys
        MoRILearner(PointMassGrasp(), LearnerConfig(agent=SMALL, imitation_ignores=("x",)))
    with pytest.raises(ConfigError, match="twice"):
        LearnerConfig(imitation_ignores=("wrench", "wrench"))
    conrft = dataclasses.replace(SMALL, algorithm="conrft")
    with pytest.raises(ConfigError, match="MoRI agent"):
        MoRILearner(env, LearnerConfig(agent=conrft, imitation_ignores=("wrench",)))
    env.close()


def _step(g: float, *, intervened: bool, expert: int) -> Transition:
    a = np.array([0.1, -0.2, g], np.float32)
    z = np.zeros(5, np.float32)
    return Transition(z, a, 0.0, z, False, intervened=intervened, expert=expert)


def test_a_persons_hold_is_imitated_as_the_command_it_keeps():
    """imitated_hold = latched: a person's step that held the gripper is labelled with the last
    open or close executed before it (by the policy or the person); the executed actions, the
    arm's labels and the policy's steps are untouched; a hold before any command stays a hold."""
    learner = MoRILearner(PointMassGrasp(), LearnerConfig(agent=SMALL, imitated_hold="latched"))
    sp = learner.spaces
    episode = [
        _step(0.0, intervened=True, expert=HUMAN),  # hold, nothing latched yet
        _step(-1.0, intervened=False, expert=0),  # the policy closes
        _step(0.0, intervened=True, expert=HUMAN),  # the person holds: keeps "close"
        _step(0.0, intervened=False, expert=HUMAN),  # device at rest: latched, not imitated
        _step(1.0, intervened=True, expert=HUMAN),  # the person opens
        _step(0.0, intervened=True, expert=HUMAN),  # holds: keeps "open"
        _step(0.0, intervened=False, expert=1),  # the policy holds: its own label
    ]
    out = sp.with_latched_holds(episode)
    labels = np.stack([t.action if t.label is None else t.label for t in out])
    assert sp.gripper_modes(labels).tolist() == [HOLD, CLOSE, CLOSE, CLOSE, OPEN, OPEN, HOLD]
    for before, after in zip(episode, out, strict=True):
        np.testing.assert_array_equal(before.action, after.action)
    np.testing.assert_array_equal(labels[:, :2], np.stack([t.action[:2] for t in episode]))
    # Routed by the learner: D_demo imitates the latched commands.
    learner.add_online_episode(episode, success=False)
    demo = learner.buffers.demo
    assert sp.gripper_modes(demo.label[: demo.size]).tolist() == [HOLD, CLOSE, OPEN, OPEN]
    # With a lag, the later step's latched label is what a correction imitates: step 2 takes
    # step 3's (the device at rest, close latched), step 4 step 5's; steps 0 and 5 are the last
    # of their takeovers (the policy acts next) and are not imitated.
    lagged = MoRILearner(
        PointMassGrasp(),
        LearnerConfig(agent=SMALL, imitated_hold="latched", correction_lag_steps=1),
    )
    lagged.add_online_episode(episode, success=False)
    d = lagged.buffers.demo
    assert sp.gripper_modes(d.label[: d.size]).tolist() == [CLOSE, OPEN]
    with pytest.raises(ConfigError, match="imitated_hold"):
        LearnerConfig(imitated_hold="close")


def test_on_the_fr3_a_hold_acts_as_its_latched_command():
    """What makes the latched label faithful: on the FR3 tasks' gripper, holding after a close
    moves the fingers exactly as sending close again does."""
    from mori.envs.fr3_env import Fr3Env
    from mori.tasks import make_task

    widths = []
    for later in (0.0, -1.0):  # hold, or close again
        env = Fr3Env(make_task("drawer"))
        env.reset(seed=3)
        w = []
        for k in range(8):
            a = np.zeros(7, np.float32)
            a[6] = -1.0 if k < 2 else later
            obs, *_ = env.step(a)
            w.append(float(obs["gripper_width"][0]))
        widths.append(w)
        env.close()
    assert widths[0][-1] < widths[0][1]  # the fingers went on closing through the holds
    np.testing.assert_array_equal(widths[0], widths[1])


def test_a_batch_knows_which_of_its_pairs_are_a_persons_corrections():
    """What the BC step's Q-filter of corrections reads: ``Batch.corrected`` is 1 exactly on the
    rows that were a person's correction, however the batch's halves were drawn."""
    learner = MoRILearner(PointMassGrasp(), LearnerConfig(agent=SMALL))
    offline = [dataclasses.replace(_step(1.0, intervened=False, expert=HUMAN), reward=0.5)]
    learner.buffers.add_demonstration(offline)
    episode = [
        _step(-1.0, intervened=True, expert=HUMAN),
        _step(0.0, intervened=False, expert=HUMAN),  # device at rest: D_replay only
        _step(1.0, intervened=False, expert=0),
    ]
    learner.add_online_episode(episode, success=True)
    rng = np.random.default_rng(0)
    for sample in (learner.buffers.sample_bc, learner.buffers.sample_rl):
        d = sample(rng, 64)
        batch = learner._batch(d)
        # The correction is the only row whose executed gripper command was -1 (close).
        want = (d["action"][:, -1] == -1.0).astype(np.float32)
        assert want.any() and not want.all()
        np.testing.assert_array_equal(np.asarray(batch.corrected), want)
