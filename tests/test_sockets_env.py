"""Insert Two Sockets: the expert, the detector, the 1 mm clearance, randomisation."""

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from helpers import expert_wins, random_wins
from mori.envs.fr3_env import Fr3Env
from mori.learning.demos import ExecutionNoise
from mori.tasks.sockets import (
    BODY_HALF,
    HOLDERS,
    PIN_LENGTH,
    PLUGS,
    POSITION_ERROR,
    SOCKETS,
    TOP_Z,
    SocketsTask,
)


@pytest.fixture(scope="module")
def env():
    e = Fr3Env(SocketsTask())
    yield e
    e.close()


def test_scripted_expert_solves_at_least_9_of_10_seeded_episodes(env):
    # The 20-episode rate is `mori bench env --expert-episodes 20`.
    assert expert_wins(env, range(10)) >= 9


def test_a_random_policy_does_not_solve_it(env):
    # Three full-length episodes (the 20-episode rate is `mori bench env --random-episodes`).
    assert random_wins(env, range(3), rng_seed=1) == 0


def _drop(env, name, dx, dy, height=0.004):
    """Put plug ``name`` over its socket offset by (dx, dy), pins ``height`` above the face,
    the arm out of the way, and let it fall for 0.5 s."""
    task, m, d = env.task, env.driver.model, env.driver.data
    env.reset(seed=0)
    sx, sy = SOCKETS[name]
    a = task._qadr[name]
    d.qpos[a : a + 3] = (sx + dx, sy + dy, TOP_Z + BODY_HALF[2] + PIN_LENGTH + height)
    d.qpos[a + 3 : a + 7] = (1, 0, 0, 0)
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    for _ in range(500):
        mujoco.mj_step(m, d)
    return task.plug_pos(d, name)


@pytest.mark.parametrize("name", list(PLUGS))
def test_the_clearance_admits_aligned_pins_and_stops_misaligned_ones(env, name):
    # Aligned within the 1 mm clearance: the plug drops in and seats.
    p = _drop(env, name, 0.0006, -0.0004)
    assert p[2] == pytest.approx(TOP_Z + BODY_HALF[2], abs=1.5e-3)
    # Seated centred, a side push moves the pins by the clearance (1 mm) and no more.
    _drop(env, name, 0.0, 0.0)
    m, d = env.driver.model, env.driver.data
    body, pin = m.body(name).id, m.geom(f"{name}_pin0").id
    start = d.geom_xpos[pin].copy()
    shift = 0.0
    d.xfrc_applied[body, :3] = (-3.0, 0.0, -1.0)
    for _ in range(300):
        mujoco.mj_step(m, d)
        shift = max(shift, abs(d.geom_xpos[pin][0] - start[0]))
    d.xfrc_applied[body] = 0.0
    assert shift < 0.0015  # the walls hold: no more than the 1 mm clearance (+ contact softness)
    # 6 mm off, no pin over its hole: the pins land on the face, no tunnelling through it.
    p = _drop(env, name, 0.006, 0.0)
    assert p[2] > TOP_Z + BODY_HALF[2] + PIN_LENGTH - 1e-3


def test_success_detector_on_hand_made_states(env):
    task, m, d = env.task, env.driver.model, env.driver.data
    env.reset(seed=0)

    def place(offsets):
        for name, (dx, dy, dz) in offsets.items():
            sx, sy = SOCKETS[name]
            a = task._qadr[name]
            d.qpos[a : a + 3] = (sx + dx, sy + dy, TOP_Z + BODY_HALF[2] + dz)
        mujoco.mj_forward(m, d)
        return task.success(env.view())

    assert place({"plug2": (0, 0, 0), "plug3": (0.0005, 0, 0.0005)})
    assert not place({"plug2": (0, 0, 0), "plug3": (0, 0, 0.005)})  # one not to depth
    assert not place({"plug2": (0.004, 0, 0), "plug3": (0, 0, 0)})  # one beside its socket


def test_the_observation_gives_each_plug_relative_to_the_hand_and_to_its_socket(env):
    task, m, d = env.task, env.driver.model, env.driver.data
    obs, _ = env.reset(seed=3)
    first, second = list(PLUGS)
    a = task._qadr[first]
    sx, sy = SOCKETS[first]
    d.qpos[a : a + 3] = (sx + 0.0007, sy - 0.03, 0.2)  # 0.7 mm off in x, 3 cm off in y
    mujoco.mj_forward(m, d)
    view = env.view()
    obj = task.object_state(view)
    assert obj.shape == (task.object_state_dim,) == (16,)
    tcp = view.tcp_pos
    for k, name in enumerate((first, second)):
        body = d.body(name).xpos  # the plug's frame as MuJoCo places it, not task.plug_pos
        np.testing.assert_allclose(obj[8 * k : 8 * k + 3], body, atol=1e-9)
        np.testing.assert_allclose(obj[8 * k + 3 : 8 * k + 6], body - tcp, atol=1e-9)
    # The misalignment keeps its sign and size near the socket and saturates at 1 cm.
    np.testing.assert_allclose(obj[6:8], (0.0007, -0.01), atol=1e-9)
    # The second, still in its holder 32 cm to the socket's +y: x as it is, y saturated.
    assert obj[14:16] == pytest.approx((d.body(second).xpos[0] - SOCKETS[second][0], 0.01))
    assert obs["object"].shape == (16,)


def test_reset_randomisation_covers_the_stated_ranges(env):
    offsets = []
    for seed in range(40):
        env.reset(seed=seed)
        for name in PLUGS:
            p = env.task.plug_pos(env.driver.data, name)
            hx, hy = HOLDERS[name]
            offsets.append(math.hypot(p[0] - hx, p[1] - hy))
            assert p[2] == pytest.approx(TOP_Z + BODY_HALF[2], abs=1e-3)  # resting, upright
    offsets = np.array(offsets)
    assert offsets.max() <= POSITION_ERROR + 5e-4 and offsets.max() > 0.8 * POSITION_ERROR


def test_the_expert_reads_the_stage_off_the_scene(env):
    # What the simulated human relies on: someone else did a sub-goal by another path. sync
    # reads the scene, the TCP and the finger width: the last two are set by hand.
    task, m, d = env.task, env.driver.model, env.driver.data
    env.reset(seed=0)
    first, second = list(PLUGS)
    a = task._qadr[first]
    d.qpos[a : a + 3] = (*SOCKETS[first], TOP_Z + BODY_HALF[2])
    mujoco.mj_forward(m, d)
    view = env.view()
    assert task.seated(d, first)
    expert = task.expert(np.random.default_rng(0))
    expert.phase = 8
    expert.sync(view)
    assert (expert.plug, expert.phase) == (0, 8)  # letting go of the plug it just seated
    expert.phase = 4
    expert.sync(view)
    assert (expert.plug, expert.phase) == (1, 0)  # the first one is in: on to the second
    plug = task.plug_pos(d, second)
    open_hand = 0.08
    high = (plug[0] + 0.005, plug[1], expert.LIFT_Z + 0.02)
    high_over = replace(view, tcp_pos=np.array(high), gripper_width=open_hand)
    expert.sync(high_over)
    assert expert.phase == 0  # above the expert's waypoint: go there first
    in_column = replace(view, tcp_pos=plug + (0.005, 0.0, 0.05), gripper_width=open_hand)
    expert.sync(in_column)
    assert expert.phase == 1  # come down over the plug another way: descend onto it
    grasp = plug + (0.0, 0.0, 0.004)
    held = replace(view, tcp_pos=grasp, gripper_width=2 * BODY_HALF[1])
    expert.sync(held)
    assert expert.phase == 3  # in the closed fingers: lift it, with the grasp measured
    np.testing.assert_allclose(expert.offset, grasp - plug)
    expert.phase = 6
    expert.sync(held)
    assert expert.phase == 6  # within a stage the expert's own events order the phases
    expert.sync(replace(view, tcp_pos=grasp + (0.05, 0.0, 0.05), gripper_width=open_hand))
    assert expert.phase == 0  # let go of it away from the plug: over it and grasp again


@pytest.mark.parametrize("noise", [0.0, 0.15])
def test_over_the_socket_the_expert_always_presses_down(env, noise):
    # An expert that held a hover while it aligned, then pressed within 0.6 mm, taught a BC fit
    # that averaged "hold" and "press" into standing still aligned over the holes
    # (docs/results.md, "The sockets' late collapse"). Its labels there must all point down:
    # every step with an unseated plug in the fingers, within 2 mm of its socket in the plane
    # and 0.5-30 mm above seated, with and without the demonstrations' DART noise.
    task, labels = env.task, []
    seeds = range(3) if noise == 0 else range(4)
    for seed in seeds:
        expert = task.expert(np.random.default_rng(seed))
        disturb = ExecutionNoise(noise, 6)
        disturb.reset(seed)
        env.reset(seed=seed)
        for _ in range(task.max_steps):
            view = env.view()
            action = expert(view)
            for name in PLUGS:
                p, (sx, sy) = task.plug_pos(view.data, name), SOCKETS[name]
                height = p[2] - (TOP_Z + BODY_HALF[2])
                near = math.hypot(p[0] - sx, p[1] - sy) < 0.002 and 0.0005 < height < 0.03
                if near and task.holds(view, name) and not task.seated(view.data, name):
                    labels.append(action[2])
            executed = disturb(action, env.action_space) if noise else action
            *_, term, trunc, _ = env.step(executed)
            if term or trunc:
                break
    labels = np.array(labels)
    # Clean, each insertion crosses the region in about three steps; noisy episodes may fail.
    assert labels.size >= (4 * len(seeds) if noise == 0 else 4), labels.size
    assert labels.max() < -0.02, np.sort(labels)[-5:]
