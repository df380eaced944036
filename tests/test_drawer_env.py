"""The FR3 environment and the Place Block in Drawer task on the simulated arm."""

import math
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mori.tasks.drawer as drawer
from helpers import expert_wins, random_wins, run_episode
from mori.control.controller import ControllerConfig
from mori.control.torque_qp import TorqueQpConfig
from mori.description import fr3
from mori.envs.fr3_env import Fr3Env
from mori.learning.demos import load_demos, record, save_demos
from mori.tasks.drawer import (
    BLOCK_AREA,
    BLOCK_CENTER,
    BLOCK_HALF,
    CABINET_FRONT_X,
    DRAWER_Z,
    DrawerTask,
)


@pytest.fixture(scope="module")
def env():
    e = Fr3Env(DrawerTask())
    yield e
    e.close()


def test_scripted_expert_solves_at_least_9_of_10_seeded_episodes(env):
    # The 20-episode rate is `mori bench env --expert-episodes 20`.
    assert expert_wins(env, range(10)) >= 9


def test_the_expert_never_stands_still_or_waits_on_a_timer(env):
    # Written to be imitated: near a standstill followed by a turn, BC blends "stop" with
    # "go on" and stalls. Every step moves the TCP by at least 2 mm (0.1 of a 2 cm unit),
    # the gripper's closing and opening included.
    for seed in (0, 1):
        env.reset(seed=seed)
        expert = env.task.expert(np.random.default_rng(seed))
        moves = []
        while True:
            action = expert(env.view())
            moves.append(float(np.linalg.norm(action[:3])))
            _, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        assert info["is_success"]
        assert min(moves) >= 0.1, f"seed {seed}: a step of {min(moves):.3f} units"


@pytest.mark.parametrize("offset_mm", [-12, 12])
def test_the_handle_takes_a_hook_12_mm_off_the_experts(env, monkeypatch, offset_mm):
    # The room behind the bar is what a learned copy has to hit: the expert, told to hook
    # 12 mm short of or past its own point, still pulls the drawer open (HOOK_BEHIND's claim).
    monkeypatch.setattr(drawer, "HOOK_BEHIND", drawer.HOOK_BEHIND + offset_mm / 1000)
    for seed in (0, 1):
        env.reset(seed=seed)
        expert = env.task.expert(np.random.default_rng(seed))
        for _ in range(150):
            _, _, terminated, truncated, _ = env.step(expert(env.view()))
            if expert.phase >= 2 or terminated or truncated:
                break
        assert expert.phase >= 2, f"seed {seed}: not open, phase {expert.phase}"
        assert env.task.opening(env.driver.data) > drawer.DRAWER_OPEN - 0.02


def test_a_random_policy_does_not_solve_it(env):
    # Three full-length episodes (the 20-episode rate is `mori bench env --random-episodes`).
    assert random_wins(env, range(3), rng_seed=0) == 0


def _place(env, block_xyz, opening, yaw=0.0):
    task, m, d = env.task, env.driver.model, env.driver.data
    env.reset(seed=0)
    d.qpos[task._slide_qadr] = -opening
    a = task._block_qadr
    d.qpos[a : a + 3] = block_xyz
    d.qpos[a + 3 : a + 7] = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
    mujoco.mj_forward(m, d)
    return env.view()


def test_success_detector_on_hand_made_states(env):
    task = env.task
    inside_closed = (CABINET_FRONT_X + 0.09, 0.0, DRAWER_Z + 0.008 + BLOCK_HALF)
    assert task.success(_place(env, inside_closed, 0.0))
    # Inside but the drawer still open by 5 cm.
    assert not task.success(_place(env, (CABINET_FRONT_X - 0.05 + 0.09, 0, 0.04), 0.05))
    # Drawer closed, block on top of the cabinet.
    assert not task.success(_place(env, (0.6, 0.0, 0.16), 0.0))
    # Drawer closed, block on the floor in front of it.
    assert not task.success(_place(env, (0.4, 0.0, BLOCK_HALF), 0.0))


def test_the_expert_reads_the_stage_off_the_scene(env):
    # What the simulated human relies on: someone else did a sub-goal by another path.
    on_table = (0.62, 0.05, 0.14 + BLOCK_HALF)
    open_ = drawer.DRAWER_OPEN
    expert = env.task.expert(np.random.default_rng(0))
    expert.sync(_place(env, on_table, 0.0))
    assert expert.phase == 0  # the drawer is shut: hook the bar first
    expert.sync(_place(env, on_table, 0.05))
    assert expert.phase == 0  # half open, the hand far from the bar: hook it again
    view = _place(env, on_table, open_)
    expert.sync(view)
    assert expert.phase == 2  # open: on to the block, by "up and away" from the handle
    expert.phase = 3
    expert.sync(view)
    assert expert.phase == 3  # within a stage the expert's own events order the phases
    in_drawer = (CABINET_FRONT_X - open_ + 0.09, 0.0, DRAWER_Z + 0.008 + BLOCK_HALF)
    view = _place(env, in_drawer, open_)
    assert env.task.block_in_drawer(view.data)
    expert.sync(view)
    assert expert.phase == 7  # placed: let go, rise, close the drawer
    expert.phase = 10
    expert.sync(view)
    assert expert.phase == 10


def test_the_expert_reads_a_held_block_and_a_hooked_bar_off_the_scene(env):
    # sync reads the scene, the TCP and the finger width: set the last two by hand.
    on_table = np.array([0.62, 0.05, 0.14 + BLOCK_HALF])
    expert = env.task.expert(np.random.default_rng(0))
    view = _place(env, on_table, drawer.DRAWER_OPEN)
    above = on_table + (0.0, 0.0, 0.01)
    closed_on_it = replace(view, tcp_pos=above, gripper_width=2 * BLOCK_HALF)
    expert.sync(closed_on_it)
    assert expert.phase == 5  # in the closed fingers: carry it to the drawer
    expert.sync(replace(view, tcp_pos=above, gripper_width=0.08))
    assert expert.phase == 2  # fingers open around it: grasp it again
    far = replace(closed_on_it, tcp_pos=on_table + (0.0, 0.0, drawer.CARRY_RADIUS + 0.01))
    expert.sync(far)
    assert expert.phase == 2  # fingers closed but not on the block: it is not held

    half_open = 0.05
    view = _place(env, on_table, half_open)
    bar = env.task.bar_pos(view.data)
    behind = bar + (drawer.BAR_HALF + 0.01, 0.0, 0.0)
    in_front = bar - (drawer.BAR_HALF + 0.01, 0.0, 0.0)
    expert.sync(replace(view, tcp_pos=in_front))
    assert expert.phase == 0  # half open, the hand in front of the bar: hook it
    expert.sync(replace(view, tcp_pos=behind))
    assert expert.phase == 1  # behind the bar with the drawer moving: go on pulling
    expert.phase = 0
    shut = _place(env, on_table, 0.0)
    expert.sync(replace(shut, tcp_pos=env.task.bar_pos(shut.data) + (drawer.BAR_HALF + 0.01, 0, 0)))
    assert expert.phase == 0  # behind the bar of a shut drawer: its own hook test decides


def test_fingers_closed_on_nothing_under_the_block_open_and_grasp_again(env):
    """A state a policy handed over in (found hanging a run, 2026-12-24): the hand under the
    block's centre, in its column, fingers closed on nothing. Closing there is not holding it:
    the expert opens its fingers over the block and grasps again, and never cycles between
    "close" and "re-grasp" within one state."""
    on_table = np.array([0.62, 0.05, 0.14 + BLOCK_HALF])
    view = _place(env, on_table, drawer.DRAWER_OPEN)
    under = on_table - (0.004, 0.0, drawer.CARRY_RADIUS + 0.005)
    closed_under = replace(view, tcp_pos=under, gripper_width=0.01)
    for phase in (3, 4, 5):
        expert = env.task.expert(np.random.default_rng(0))
        expert.phase = phase
        action = expert(closed_under)
        assert expert.phase == 3 and action[-1] == 1.0  # opening, over the block
    # With the fingers open again, the same place closes on the block.
    expert(replace(closed_under, tcp_pos=on_table + (0.004, 0.0, -0.005), gripper_width=0.08))
    assert expert.phase == 4


def test_reset_randomisation_covers_the_stated_ranges(env):
    xs, ys, yaws = [], [], []
    for seed in range(60):
        env.reset(seed=seed)
        p, q = env.task.block_pose(env.driver.data)
        xs.append(p[0])
        ys.append(p[1])
        yaws.append(2 * math.atan2(q[3], q[0]))
        assert env.task.opening(env.driver.data) < 1e-3
    half = BLOCK_AREA / 2
    for values, centre in ((xs, BLOCK_CENTER[0]), (ys, BLOCK_CENTER[1])):
        v = np.array(values) - centre
        assert np.all(np.abs(v) <= half + 2e-3)  # settling may nudge it by a hair
        assert v.min() < -0.7 * half and v.max() > 0.7 * half
    assert min(yaws) < -0.6 and max(yaws) > 0.6 and np.all(np.abs(yaws) <= math.pi / 4 + 0.02)


def test_environment_is_deterministic_for_a_seed(env):
    def rollout():
        rng = np.random.default_rng(5)
        obs, _ = env.reset(seed=42)
        out = [obs["object"].copy()]
        for _ in range(15):
            obs, *_ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
            out.append(np.r_[obs["tcp_pos"], obs["object"]])
        return out

    a, b = rollout(), rollout()
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_seeded_expert_episode_is_the_same_however_loaded_the_machine(env):
    # Grasping, carrying and pushing keep the torque QP active; with OSQP's wall-time bound a
    # busy machine cut solves short and two recordings of the same seeded demo drifted apart
    # (by step 121 of 140). The lockstep simulation bounds solves by iterations only. The two
    # episodes run one after the other in one env: a reset that set OSQP up from the last
    # tick's data left them 1e-11 apart.
    assert env.controller.config.qp.time_budget_s is None
    assert env.controller.qp.solver.settings.time_limit >= 1e9  # OSQP's "no limit"

    def rollout():
        expert = env.task.expert(np.random.default_rng(0))
        obs, _ = env.reset(seed=0)
        out = []
        while True:
            obs, _, term, trunc, info = env.step(expert(env.view()))
            out.append(np.r_[obs["tcp_pos"], obs["object"], obs["gripper_width"]])
            if term or trunc:
                return np.array(out), info["is_success"]

    (a, won_a), (b, won_b) = rollout(), rollout()
    assert won_a and won_b
    np.testing.assert_array_equal(a, b)


def test_gymnasium_env_checker_passes(env):
    check_env(env, skip_render_check=True)


def test_non_finite_action_is_refused_and_never_moves_the_arm(env):
    env.reset(seed=1)
    p0 = env.view().tcp_pos.copy()
    before = env.controller.counters.refused_targets
    obs, _, term, _, info = env.step(np.full(7, np.nan, np.float32))
    assert env.controller.counters.refused_targets == before + 1
    assert np.linalg.norm(obs["tcp_pos"] - p0) < 2e-3
    assert not term and info["end"] is None


def _expert_policy(env):
    def make(seed):
        expert = env.task.expert(np.random.default_rng(seed))
        return lambda e, o: expert(e.view())

    return make


def test_demonstrations_round_trip_through_the_file_format(env, tmp_path):
    episodes, _ = record(env, None, 1, seed=3, make_policy=_expert_policy(env))
    path = save_demos(tmp_path / "d.npz", episodes, env=env, name="mori/drawer")
    meta, loaded = load_demos(path)
    assert meta["env"] == "mori/drawer" and len(loaded) == 1
    assert len(loaded[0]) == len(episodes[0])
    for a, b in zip(episodes[0], loaded[0], strict=True):
        np.testing.assert_array_equal(a.action, b.action)
        for k in a.obs:
            np.testing.assert_array_equal(a.obs[k], b.obs[k])
    assert loaded[0][-1].terminated and loaded[0][-1].reward == 1.0


def test_cameras_render_the_scene_into_the_observation():
    env = Fr3Env(DrawerTask(), cameras=("wrist", "side"))
    try:
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        for name in ("image_wrist", "image_side"):
            img = obs[name]
            assert img.shape == (128, 128, 3) and img.dtype == np.uint8
            assert img.std() > 10  # a scene, not a blank frame
        # The wrist camera moves with the hand: after a move down its frame changes.
        before = obs["image_wrist"].astype(int)
        for _ in range(5):
            obs, *_ = env.step(np.array([0, 0, -1, 0, 0, 0, 1], np.float32))
        assert np.abs(obs["image_wrist"].astype(int) - before).mean() > 2
    finally:
        env.close()


def test_learned_success_classifier_on_simulated_data(env, tmp_path):
    from mori.learning.reward import ClassifierConfig, SuccessClassifier, frames_from_rollouts

    make = _expert_policy(env)
    frames, labels = frames_from_rollouts(env, make, 4, seed=100)
    assert 20 < labels.sum() < len(labels) - 100
    clf = SuccessClassifier(ClassifierConfig(steps=800))
    assert clf.fit(frames, labels)["accuracy"] > 0.97
    clf.save(tmp_path / "clf.npz")
    clf = SuccessClassifier.load(tmp_path / "clf.npz")
    # Held-out episodes, labelled by the detector: the classifier agrees on nearly every frame.
    test_frames, test_labels = frames_from_rollouts(env, make, 2, seed=300)
    predicted = clf.prob_batch(test_frames) > 0.5
    assert np.mean(predicted == (test_labels > 0.5)) > 0.95
    assert predicted[test_labels > 0.5].mean() > 0.8
    # And it can stand in for the detector as the environment's success signal.
    learned = Fr3Env(DrawerTask(), success_classifier=clf)
    try:
        expert = learned.task.expert(np.random.default_rng(301))
        info = run_episode(learned, lambda e, o: expert(e.view()), 301)
        assert info["is_success"] and info["detector_success"]
    finally:
        learned.close()


def test_physics_is_stable_block_dropped_on_the_cabinet_and_into_the_drawer(env):
    # Dropped from 20 cm, the block neither tunnels through the top plate nor bounces away,
    # and the scene comes to rest (no exploding contacts at the 1 ms step).
    m, d = env.driver.model, env.driver.data
    for drop_xy, rest_z in (
        ((0.6, 0.0), 0.14 + BLOCK_HALF),
        ((0.44, 0.0), DRAWER_Z + 0.008 + BLOCK_HALF),
    ):
        env.reset(seed=0)
        d.qpos[env.task._slide_qadr] = -0.14 if drop_xy[0] < CABINET_FRONT_X else 0.0
        a = env.task._block_qadr
        d.qpos[a : a + 3] = (*drop_xy, rest_z + 0.2)
        d.qvel[:] = 0.0
        for _ in range(1500):
            mujoco.mj_step(m, d)
        p, _ = env.task.block_pose(d)
        assert p[2] == pytest.approx(rest_z, abs=2e-3)
        assert np.abs(d.qvel).max() < 0.05


def test_reflexes_stop_the_episode_where_the_real_arm_would_stop(env):
    # A joint faster than its velocity limit (as after a jam springs loose).
    env.reset(seed=0)
    env.driver.data.qvel[3] = 1.2 * fr3.DQ_MAX[3]
    mujoco.mj_forward(env.driver.model, env.driver.data)
    _, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert terminated and not truncated and reward == 0.0
    assert info["end"] == "safety_stop" and info["reflex"] == "joint_velocity_violation"
    # The TCP far outside the workspace box (joint 1 turned 1.2 rad: the hand swings sideways).
    env.reset(seed=0)
    env.driver.data.qpos[0] = 1.2
    mujoco.mj_forward(env.driver.model, env.driver.data)
    _, _, terminated, _, info = env.step(np.zeros(7, np.float32))
    assert terminated and info["reflex"] == "workspace_violation"
    # A normal step after a reset triggers nothing.
    env.reset(seed=0)
    _, _, terminated, _, info = env.step(np.zeros(7, np.float32))
    assert not terminated and "reflex" not in info


SLIP_ACTIONS = Path(__file__).parent / "data" / "drawer_hand_slips_off_the_bar_actions.npy"
"""32 actions of a learned MoRI policy (scene v2, seed 1 at 50k steps, evaluation seed 10010):
the hand presses on the handle's bar with its spring clipped at 60 N and slips off backward."""


def _replay_slip(controller: ControllerConfig | None) -> tuple[float, dict]:
    env = Fr3Env(DrawerTask(), controller=controller)
    env.reset(seed=10_010)
    peak = [0.0]
    tick = env.controller.tick

    def watched_tick(t, q, dq):  # every 1 ms tick's measured velocity, not only each step's
        peak[0] = max(peak[0], float(np.max(np.abs(dq) / fr3.DQ_MAX)))
        return tick(t, q, dq)

    env.controller.tick = watched_tick
    for action in np.load(SLIP_ACTIONS):
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    return peak[0], info


def test_a_hand_slipping_off_the_bar_under_full_spring_force_stays_below_the_velocity_limit():
    # Falling with the 60 N spring, the wrist's torque is saturated; at 0.5 Nm per tick the
    # QP needs tens of ticks to brake it, so its velocity rows must act well before the limit.
    peak, info = _replay_slip(None)
    assert "reflex" not in info and peak < 0.95
    # The same actions with the velocity rows of a 5 ms horizon at the full limit (the
    # controller before this was measured) trip the FR3's velocity reflex.
    late = TorqueQpConfig(time_budget_s=None, velocity_horizon_s=0.005, velocity_scale=1.0)
    _, info = _replay_slip(ControllerConfig(workspace=DrawerTask().workspace, qp=late))
    assert info.get("reflex") == "joint_velocity_violation"


def _quat(axis, angle) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float), angle)
    return q


def _then(q_world, q_body) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, q_world, q_body)
    return out


def test_block_yaw_is_the_same_on_every_face_the_cube_rests_on():
    # A cube tipped onto any face, or turned by 90 degrees, shows the same faces: the yaw the
    # expert turns the hand to must not change (its quaternion does, by up to 2).
    faces = [_quat((1, 0, 0), a) for a in (0, math.pi / 2, math.pi, -math.pi / 2)]
    faces += [_quat((0, 1, 0), a) for a in (math.pi / 2, -math.pi / 2)]
    turns = [_quat((0, 0, 1), k * math.pi / 2) for k in range(4)]
    for psi in (-0.7, -0.3, 0.0, 0.25, 0.6):
        upright = _quat((0, 0, 1), psi)
        assert drawer.square_yaw(upright) == pytest.approx(psi, abs=1e-12)
        for face in faces:
            for turn in turns:
                q = _then(upright, _then(face, turn))
                assert drawer.square_yaw(q) == pytest.approx(psi, abs=1e-9)
    # A yaw past 45 degrees is the neighbouring face's: wrapped into [-pi/4, pi/4).
    assert drawer.square_yaw(_quat((0, 0, 1), 0.9)) == pytest.approx(0.9 - math.pi / 2)


def test_object_state_is_where_things_are_not_how_the_block_is_turned(env):
    # The layout DrawerTask documents: block, opening, bar, block - TCP, bar - TCP; and nothing
    # of the block's orientation (its yaw, its quaternion): turned or tipped, the same numbers.
    env.reset(seed=4)
    data, task, view = env.driver.data, env.task, env.view()
    p, q0 = task.block_pose(data)
    bar, tcp = task.bar_pos(data), view.tcp_pos
    state = task.object_state(view)
    assert state.shape == (task.object_state_dim,) == (13,)
    np.testing.assert_allclose(state[0:3], p, atol=1e-12)
    assert state[3] == pytest.approx(task.opening(data), abs=1e-12)
    np.testing.assert_allclose(state[4:7], bar, atol=1e-12)
    np.testing.assert_allclose(state[7:10], p - tcp, atol=1e-12)
    np.testing.assert_allclose(state[10:13], bar - tcp, atol=1e-12)
    a = task._block_qadr
    for turn in (_quat((0, 0, 1), 0.6), _quat((1, 0, 0), math.pi / 2), _quat((0, 1, 0), 0.3)):
        data.qpos[a + 3 : a + 7] = _then(q0, turn)
        mujoco.mj_forward(env.driver.model, data)
        np.testing.assert_allclose(task.object_state(env.view()), state, atol=1e-9)
