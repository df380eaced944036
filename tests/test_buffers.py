"""Buffers: routing of Stage II, half-and-half sampling, no stitching, ratios."""

import numpy as np

from mori.learning.buffers import HUMAN, MoRIBuffers, ReplayBuffer, Transition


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
