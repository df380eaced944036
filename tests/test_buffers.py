"""Buffers: routing of Stage II, half-and-half sampling, no stitching, ratios."""

import numpy as np

from mori.learning.buffers import HUMAN, MoRIBuffers, ReplayBuffer, Transition, lagged_labels


def _t(i: float, *, intervened=False, expert=HUMAN, done=False) -> Transition:
    return Transition(
        obs=np.full(3, i, np.float32),
        action=np.full(2, i, np.float32),
        reward=float(i),
        next_obs=np.full(3, i + 0.5, np.float32),
        done=done,
        intervened=intervened,
        expert=expert,
    )


def test_transitions_are_stored_individually_never_stitched():
    buf = ReplayBuffer(10, 3, 2)
    # Two intervention segments with a gap between them: each keeps its own next_obs.
    for i in (1.0, 2.0, 7.0, 8.0):
        buf.add(_t(i, intervened=True))
    batch = buf.gather(np.arange(4))
    np.testing.assert_array_equal(batch["next_obs"][:, 0], [1.5, 2.5, 7.5, 8.5])
    np.testing.assert_array_equal(batch["obs"][:, 0], [1.0, 2.0, 7.0, 8.0])


def test_ring_overwrites_the_oldest():
    buf = ReplayBuffer(3, 3, 2)
    for i in range(5):
        buf.add(_t(float(i)))
    assert len(buf) == 3 and buf.added == 5
    assert sorted(buf.obs[:, 0]) == [2.0, 3.0, 4.0]


def test_routing_of_stage_two():
    bufs = MoRIBuffers(3, 2, demo_capacity=100, success_capacity=100, replay_capacity=100)
    bufs.add_demonstration([_t(0.0), _t(0.1)])
    assert (len(bufs.demo), len(bufs.success), len(bufs.replay)) == (2, 2, 0)
    # Relative to an empty replay buffer the ratios are undefined, not the demo count.
    assert bufs.ratios() == {"demo_ratio": None, "auto_success_ratio": None}
    # A failed episode with one intervention step.
    bufs.add_online_episode(
        [_t(1.0, expert=0), _t(1.1, intervened=True), _t(1.2, expert=1)], success=False
    )
    assert (len(bufs.demo), len(bufs.success), len(bufs.replay)) == (3, 3, 3)
    # A successful autonomous episode.
    bufs.add_online_episode([_t(2.0, expert=1), _t(2.1, expert=0, done=True)], success=True)
    assert (len(bufs.demo), len(bufs.success), len(bufs.replay)) == (3, 5, 5)
    r = bufs.ratios()
    assert r["demo_ratio"] == (2 + 1) / 5
    assert r["auto_success_ratio"] == 2 / 5
    # A successful episode in which the human held the arm still (the device at rest while
    # the switch holds): that step is what happened (D_replay), not a correction to imitate.
    bufs.add_online_episode([_t(3.0, expert=HUMAN), _t(3.1, expert=0, done=True)], success=True)
    assert (len(bufs.demo), len(bufs.success), len(bufs.replay)) == (3, 6, 7)
    assert 3.0 not in bufs.success.obs[: len(bufs.success), 0]


def test_unassisted_successes_keep_the_corrected_steps_out_of_d_success():
    assisted = [_t(1.0, expert=1), _t(1.1, intervened=True), _t(1.2, expert=0, done=True)]
    alone = [_t(2.0, expert=1), _t(2.1, expert=0, done=True)]
    counts = {}
    for keep in (True, False):
        bufs = MoRIBuffers(
            3, 2, demo_capacity=100, success_capacity=100, replay_capacity=100,
            assisted_successes=keep,
        )  # fmt: skip
        bufs.add_online_episode(assisted, success=True)
        bufs.add_online_episode(alone, success=True)
        counts[keep] = (len(bufs.demo), sorted(bufs.success.obs[: len(bufs.success), 0]))
        assert len(bufs.replay) == 5 and bufs.autonomous_success_transitions == (4 if keep else 2)
    # The paper's reading: the policy's steps around the takeover are imitated too (1.0 is the
    # step the person stepped in after); unassisted: only the correction and the lone success.
    assert counts[True] == (1, [1.0, 1.1, 1.2, 2.0, 2.1])
    assert counts[False] == (1, [1.1, 2.0, 2.1])


def test_corrections_kept_for_replay_alone_are_not_imitated():
    episode = [_t(1.0, expert=1), _t(1.1, intervened=True), _t(1.2, expert=0, done=True)]
    bufs = MoRIBuffers(
        3, 2, demo_capacity=100, success_capacity=100, replay_capacity=100,
        imitate_corrections=False,
    )  # fmt: skip
    bufs.add_demonstration([_t(-1.0)] * 2)
    bufs.add_online_episode(episode, success=True)
    assert len(bufs.replay) == 3 and len(bufs.demo) == 2
    # The success's own steps still go to D_success (assisted, the default); the correction not.
    assert sorted(bufs.success.obs[: len(bufs.success), 0]) == [-1.0, -1.0, 1.0, 1.2]
    # It is still a person's step in the demo ratio: (2 demonstration + 1 correction) / 3.
    assert bufs.ratios()["demo_ratio"] == 1.0


def test_batches_are_half_and_half():
    bufs = MoRIBuffers(3, 2, demo_capacity=100, success_capacity=100, replay_capacity=100)
    bufs.add_demonstration([_t(-1.0)] * 5)
    rng = np.random.default_rng(0)
    # Before any online data D_rl is all D_demo.
    assert np.all(bufs.sample_rl(rng, 8)["obs"][:, 0] == -1.0)
    bufs.add_online_episode([_t(5.0, expert=1)] * 5, success=True)
    rl = bufs.sample_rl(rng, 8)["obs"][:, 0]
    assert (rl == 5.0).sum() == 4 and (rl == -1.0).sum() == 4
    bc = bufs.sample_bc(rng, 1000)["obs"][:, 0]
    # First half from D_success (5 demo + 5 online), second half from D_demo.
    assert np.all(bc[500:] == -1.0)
    assert 0.35 < (bc[:500] == 5.0).mean() < 0.65


def test_state_dict_round_trip():
    bufs = MoRIBuffers(3, 2, demo_capacity=10, success_capacity=10, replay_capacity=10)
    bufs.add_demonstration([_t(0.0)])
    bufs.add_online_episode([_t(1.0, intervened=True), _t(2.0, expert=1)], success=True)
    other = MoRIBuffers(3, 2, demo_capacity=10, success_capacity=10, replay_capacity=10)
    other.load_state_dict(bufs.state_dict())
    for name in ("demo", "success", "replay"):
        a, b = getattr(bufs, name), getattr(other, name)
        assert len(a) == len(b)
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.intervened, b.intervened)
    assert other.ratios() == bufs.ratios()


def test_a_checkpoint_from_before_labels_loads_with_the_executed_action_as_label():
    buf = ReplayBuffer(8, 2, 3)
    for i in range(3):
        buf.add(
            Transition(
                np.full(2, i, np.float32),
                np.full(3, 0.1 * i, np.float32),
                0.0,
                np.zeros(2, np.float32),
                False,
                label=np.full(3, -0.5, np.float32),
            )
        )
    old = {k: v for k, v in buf.state_dict().items() if k != "label"}
    again = ReplayBuffer(8, 2, 3)
    again.load_state_dict(old)
    np.testing.assert_array_equal(again.label[:3], buf.action[:3])
    np.testing.assert_array_equal(buf.label[:3], -0.5)  # a label given is kept apart


def test_lagged_labels_pair_each_state_with_the_delayed_hands_answer_to_it():
    # A person's hand as a delayed proportional controller on a rate-controlled point:
    # u_t = K (goal - x_{t-d}), x_{t+1} = x_t + u_t. Imitating (x_t, u_t) copies an answer to an
    # older state; relabelled, each imitated pair is the law on its own state: u = K (goal - x).
    gain, delay, goal = 0.35, 2, 1.0
    xs, us = [0.0] * (delay + 1), []
    for _ in range(12):
        us.append(gain * (goal - xs[-1 - delay]))
        xs.append(xs[-1] + us[-1])
    xs = xs[delay:]  # x_0 .. x_12; the hand was at rest at 0 before x_0
    person = [
        Transition(
            obs=np.array([xs[t], 0.0, 0.0], np.float32),
            action=np.array([us[t], 0.0], np.float32),
            reward=0.0,
            next_obs=np.array([xs[t + 1], 0.0, 0.0], np.float32),
            done=False,
            intervened=True,
        )
        for t in range(len(us))
    ]
    episode = [_t(-1.0, expert=0), *person, _t(9.0, expert=1, done=True)]
    bufs = MoRIBuffers(
        3, 2, demo_capacity=100, success_capacity=100, replay_capacity=100,
        correction_lag_steps=delay,
    )  # fmt: skip
    bufs.add_online_episode(episode, success=False)
    n = len(bufs.demo)
    # The takeover's last `delay` steps have no answer inside it: left out of imitation only.
    assert n == len(person) - delay and len(bufs.replay) == len(episode)
    assert bufs.intervention_transitions == len(person)
    x, label = bufs.demo.obs[:n, 0], bufs.demo.label[:n, 0]
    np.testing.assert_allclose(label, gain * (goal - x), rtol=0, atol=1e-6)
    # The executed actions stay what they were (the critic learns from what happened).
    np.testing.assert_allclose(bufs.demo.action[:n, 0], us[:n], atol=1e-7)
    # Without the lag the same pairs break the law: the executed push overshoots the goal.
    plain = MoRIBuffers(3, 2, demo_capacity=100, success_capacity=100, replay_capacity=100)
    plain.add_online_episode(episode, success=False)
    x0, label0 = plain.demo.obs[: len(person), 0], plain.demo.label[: len(person), 0]
    assert np.max(np.abs(label0 - gain * (goal - x0))) > 0.1


def test_lagged_labels_stop_at_the_end_of_a_takeover():
    # Two takeovers; the second's answers would fall after the person let go.
    episode = [
        _t(0.0, intervened=True), _t(0.1, expert=HUMAN), _t(0.2, intervened=True),
        _t(0.3, expert=0), _t(0.4, intervened=True), _t(0.5, intervened=True), _t(0.6, expert=1),
    ]  # fmt: skip
    labels = [None if x is None else round(float(x[0]), 3) for x in lagged_labels(episode, 2)]
    # The person at rest (0.1) is the same takeover: 0.0 answers with 0.2's push.
    assert labels == [0.2, 0.1, None, 0.3, None, None, 0.6]
    assert [round(float(x[0]), 3) for x in lagged_labels(episode, 0)] == [
        0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6
    ]  # fmt: skip
