"""Buffers: routing of Stage II, half-and-half sampling, no stitching, ratios."""

import numpy as np
import pytest

from mori.errors import ConfigError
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


# -- camera frames: stored once, shared by the buffers --

FRAME = (2, 8, 8, 3)


def _frames_episode(rng, n: int, start: float = 0.0, **kw) -> list[Transition]:
    """``n`` consecutive steps whose observations are ``n + 1`` random frames: step i sees
    frame i and, next, frame i + 1 (the same array content the next step sees)."""
    frames = rng.integers(0, 256, (n + 1, *FRAME), dtype=np.uint8)
    steps = []
    for i in range(n):
        t = _t(start + i, **kw)
        steps.append(
            Transition(
                **{**t.__dict__, "images": frames[i].copy(), "next_images": frames[i + 1].copy()}
            )
        )
    return steps


def test_each_observations_frames_are_stored_once_whatever_buffers_hold_them(rng):
    bufs = MoRIBuffers(
        3, 2, demo_capacity=50, success_capacity=50, replay_capacity=50, image_shape=FRAME
    )
    demo = _frames_episode(rng, 6)
    bufs.add_demonstration(demo)
    # A successful online episode, corrected throughout: every step in all three buffers.
    online = _frames_episode(rng, 5, start=10.0, intervened=True)
    bufs.add_online_episode(online, success=True)
    assert (len(bufs.demo), len(bufs.success), len(bufs.replay)) == (11, 11, 5)
    # 7 + 6 observations, each kept once (per-row storage kept 2 x (11 + 11 + 5) = 54).
    assert len(bufs.frames) == 13
    # Every row gives back its own step's frames, whichever buffer it is read from.
    for buf, steps in (
        (bufs.demo, demo + online),
        (bufs.success, demo + online),
        (bufs.replay, online),
    ):
        batch = buf.gather(np.arange(len(buf)))
        np.testing.assert_array_equal(batch["images"], np.stack([t.images for t in steps]))
        np.testing.assert_array_equal(
            batch["next_images"], np.stack([t.next_images for t in steps])
        )
    # A step whose frames are not the previous step's next frames is stored as it is.
    jump = _frames_episode(rng, 2, start=20.0, expert=0)
    jump[1] = Transition(
        **{**jump[1].__dict__, "images": rng.integers(0, 256, FRAME, dtype=np.uint8)}
    )
    bufs.add_online_episode(jump, success=False)
    assert len(bufs.frames) == 13 + 4
    np.testing.assert_array_equal(bufs.replay.gather(np.array([6]))["images"][0], jump[1].images)


def test_frames_of_overwritten_rows_are_freed_and_their_slots_reused(rng):
    bufs = MoRIBuffers(
        3, 2, demo_capacity=50, success_capacity=50, replay_capacity=20, image_shape=FRAME
    )
    demo = _frames_episode(rng, 4)
    bufs.add_demonstration(demo)
    for k in range(30):  # 300 failed policy steps through a 20-row D_replay
        last = _frames_episode(rng, 10, start=100.0 + k, expert=1)
        bufs.add_online_episode(last, success=False)
    # What is held: the demonstration's 5 observations and D_replay's last two episodes' 22.
    assert len(bufs.frames) == 5 + 22
    # Freed slots are reused: no slot beyond the most ever held at once (those 27 and the
    # next episode's 11, stored before it overwrites anything); without reuse, 335 slots.
    used = np.concatenate([b.frame_ids[: len(b)] for b in (bufs.demo, bufs.success, bufs.replay)])
    assert used.max() < 5 + 22 + 11
    np.testing.assert_array_equal(
        bufs.replay.gather(np.array([19]))["next_images"][0], last[-1].next_images
    )
    np.testing.assert_array_equal(bufs.demo.gather(np.array([0]))["images"][0], demo[0].images)


def test_frames_round_trip_through_a_checkpoint_once_each(rng):
    bufs = MoRIBuffers(
        3, 2, demo_capacity=50, success_capacity=50, replay_capacity=8, image_shape=FRAME
    )
    bufs.add_demonstration(_frames_episode(rng, 4))
    for k in range(3):
        bufs.add_online_episode(
            _frames_episode(
                rng, 5, start=10.0 * k, intervened=k == 1, expert=0 if k != 1 else HUMAN
            ),
            success=k == 2,
        )
    d = bufs.state_dict()
    assert len(d["frames"]) == len(bufs.frames)
    again = MoRIBuffers(
        3, 2, demo_capacity=50, success_capacity=50, replay_capacity=8, image_shape=FRAME
    )
    again.load_state_dict(d)
    assert len(again.frames) == len(bufs.frames)
    for name in ("demo", "success", "replay"):
        a, b = getattr(bufs, name), getattr(again, name)
        idx = np.arange(len(a))
        for key in ("images", "next_images", "obs"):
            np.testing.assert_array_equal(a.gather(idx)[key], b.gather(idx)[key])
    # The loaded ring goes on: its overwritten rows free the frames no other buffer holds.
    # D_replay's 8 rows: the last 3 steps of the corrected episode (also in D_demo and
    # D_success) and the 5 of the success (also in D_success): nothing is freed.
    assert len(bufs.frames) == 5 + 6 + 6
    again.add_online_episode(_frames_episode(rng, 8, start=50.0, expert=0), success=False)
    assert len(again.frames) == 17 + 9
    # A second failure overwrites the first: its 9 frames go.
    again.add_online_episode(_frames_episode(rng, 8, start=60.0, expert=0), success=False)
    assert len(again.frames) == 17 + 9


def test_a_checkpoint_with_per_row_images_still_loads(rng):
    """Checkpoints from before the frame store held each row's frames in the row."""
    steps = _frames_episode(rng, 3)
    legacy = MoRIBuffers(
        3, 2, demo_capacity=10, success_capacity=10, replay_capacity=10
    ).state_dict()
    for name in ("demo", "success"):
        n = len(steps)
        legacy[f"{name}/meta"] = np.array([n, n, n, 10])
        for key, value in ReplayBuffer(10, 3, 2).state_dict().items():
            if key != "meta":
                legacy[f"{name}/{key}"] = np.zeros((n, *value.shape[1:]), value.dtype)
        legacy[f"{name}/images"] = np.stack([t.images for t in steps])
        legacy[f"{name}/next_images"] = np.stack([t.next_images for t in steps])
    legacy["replay/images"] = legacy["replay/next_images"] = np.zeros((0, *FRAME), np.uint8)
    bufs = MoRIBuffers(
        3, 2, demo_capacity=10, success_capacity=10, replay_capacity=10, image_shape=FRAME
    )
    bufs.load_state_dict(legacy)
    np.testing.assert_array_equal(
        bufs.demo.gather(np.arange(3))["next_images"], legacy["demo/next_images"]
    )
    assert len(bufs.frames) == 12  # kept as they were: 2 per row


def test_a_bad_frame_checkpoint_is_refused_and_changes_nothing(rng):
    bufs = MoRIBuffers(
        3, 2, demo_capacity=10, success_capacity=10, replay_capacity=10, image_shape=FRAME
    )
    bufs.add_demonstration(_frames_episode(rng, 3))
    d = bufs.state_dict()
    before = bufs.demo.gather(np.arange(3))["images"]
    bad_ids = {**d, "demo/frame_ids": d["demo/frame_ids"] + 100}
    bad_shape = {**d, "frames": d["frames"][:, :1]}
    no_frames = {k: v for k, v in d.items() if k != "frames"}
    for bad, match in ((bad_ids, "outside"), (bad_shape, "frames are"), (no_frames, "no frames")):
        with pytest.raises(ConfigError, match=match):
            bufs.load_state_dict(bad)
        np.testing.assert_array_equal(bufs.demo.gather(np.arange(3))["images"], before)
    held = len(bufs.frames)
    with pytest.raises(ConfigError, match="has none"):  # refused whole: nothing stored
        bufs.add_online_episode([*_frames_episode(rng, 2), _t(1.0)], success=False)
    assert len(bufs.frames) == held and len(bufs.replay) == 0


def test_a_lone_buffer_keeps_its_own_frames_and_checkpoints_them(rng):
    buf = ReplayBuffer(4, 3, 2, image_shape=FRAME)
    steps = _frames_episode(rng, 6)
    for t in steps:
        buf.add(t)
    assert len(buf.frames) == 8  # a lone buffer stores each row's two as given
    again = ReplayBuffer(4, 3, 2, image_shape=FRAME)
    again.load_state_dict(buf.state_dict())
    ring = [steps[i] for i in (4, 5, 2, 3)]  # rows 0 and 1 overwritten by steps 4 and 5
    for key in ("images", "next_images"):
        expected = np.stack([getattr(t, key) for t in ring])
        np.testing.assert_array_equal(buf.gather(np.arange(4))[key], expected)
        np.testing.assert_array_equal(again.gather(np.arange(4))[key], expected)


def test_a_frame_store_refuses_what_it_does_not_hold():
    from mori.learning.frame_store import FrameStore

    store = FrameStore(FRAME, chunk=2)
    a = store.put(np.zeros(FRAME, np.uint8))
    with pytest.raises(ConfigError, match="uint8"):
        store.put(np.zeros(FRAME, np.float32))
    with pytest.raises(ConfigError, match="more often"):
        store.release([a, a])  # held once
    assert len(store) == 1  # the refused release changed nothing
    store.release([a])
    with pytest.raises(ConfigError, match="does not hold"):
        store.retain([a])  # freed
    b, c, d = (store.put(np.full(FRAME, v, np.uint8)) for v in (1, 2, 3))
    assert a in (b, c, d) and store.nbytes == 2 * 2 * int(np.prod(FRAME))  # reused, 2 chunks
    np.testing.assert_array_equal(store.gather([d, b])[:, 0, 0, 0, 0], [3, 1])
    with pytest.raises(ConfigError, match="uint8"):  # refused before the store is emptied
        store.load(np.zeros((2, *FRAME), np.float32))
    assert len(store) == 3
    np.testing.assert_array_equal(store.gather([d, b])[:, 0, 0, 0, 0], [3, 1])
