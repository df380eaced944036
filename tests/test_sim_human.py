"""The simulated human rescues a policy that does nothing, through Zenoh, on the FR3 tasks,
and leaves a policy that does the task alone."""

import contextlib
import json
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from mori.envs.fr3_env import Fr3Env
from mori.hil.intervention import InterventionConfig, InterventionWrapper, SpacemouseReceiver
from mori.hil.sim_human import SimulatedHuman, SimulatedHumanConfig
from mori.learning.buffers import HUMAN, MoRIBuffers, Transition
from mori.learning.learner import SpaceAdapter
from mori.net.zenoh_session import free_port, open_session
from mori.tasks import make_task
from mori.tasks.drawer import DRAWER_OPEN, DrawerExpert
from mori.tasks.sockets import BODY_HALF, PLUGS, SOCKETS, TOP_Z, SocketsExpert
from mori.tasks.towel_box import LID_ASIDE_XY, LID_HALF
from mori.tasks.towel_moves import SUBPHASES, MoveExpert


@contextlib.contextmanager
def watched_env(task: str, human_config: SimulatedHumanConfig | None = None):
    """(env, human, receiver): the FR3 task with the simulated human on loopback Zenoh."""
    port = free_port()
    human_session, env_session = open_session(listen=port), open_session(connect=port)
    config = InterventionConfig()
    receiver = SpacemouseReceiver(env_session, config)
    # The oracle unless a test says otherwise: these tests are of the judge and the channel.
    human_config = human_config or SimulatedHumanConfig(model="oracle")
    human = SimulatedHuman(human_session, human_config, config, seed=0)
    assert human.wait_for_subscriber()
    env = InterventionWrapper(Fr3Env(make_task(task)), receiver, human=human)
    try:
        yield env, human, receiver
    finally:
        env.close()
        human.close()
        receiver.close()
        env_session.close()
        human_session.close()


def run_policy(env, policy, until=lambda info: False) -> list[dict]:
    """Step ``policy`` (a function of the simulation's view) to the episode's end, or to the
    first step whose info satisfies ``until``: the infos."""
    infos = []
    while True:
        *_, terminated, truncated, info = env.step(policy(env.unwrapped.view()))
        infos.append(info)
        if terminated or truncated or until(info):
            return infos


@pytest.mark.parametrize("task", ["drawer", "sockets", "towel_box", "towel_fold"])
def test_a_policy_that_does_the_task_itself_is_never_interrupted(task):
    with watched_env(task) as (env, human, _):
        env.reset(seed=2)
        policy = env.unwrapped.task.expert(np.random.default_rng(7))
        infos = run_policy(env, policy)
        assert infos[-1]["is_success"]
        # The person follows the policy's progress through the sub-goals and never steps in.
        assert human.takeovers == 0 and not any(info["intervened"] for info in infos)
        assert human._expert.phase == policy.phase


def _drawer_opened_by_someone_else(sim):
    sim.driver.data.qpos[sim.task._slide_qadr] = -DRAWER_OPEN
    policy = sim.task.expert(np.random.default_rng(7))
    policy.phase = 2  # it knows the drawer is open: on to the block
    return policy


def _first_plug_seated_by_someone_else(sim):
    a = sim.task._qadr[next(iter(PLUGS))]
    sim.driver.data.qpos[a : a + 3] = (*SOCKETS[next(iter(PLUGS))], TOP_Z + BODY_HALF[2])
    policy = sim.task.expert(np.random.default_rng(7))
    policy.plug = 1  # it knows the first plug is in: on to the second
    return policy


def _lid_taken_off_by_someone_else(sim):
    a = sim.task._lid_qadr
    sim.driver.data.qpos[a : a + 7] = (*LID_ASIDE_XY, LID_HALF[2], 1.0, 0.0, 0.0, 0.0)
    policy = sim.task.expert(np.random.default_rng(7))
    policy.phase = SUBPHASES  # it knows the lid is off: on to the towel
    return policy


SOMEONE_ELSE_DID_A_SUB_GOAL = {
    "drawer": (_drawer_opened_by_someone_else, DrawerExpert),
    "sockets": (_first_plug_seated_by_someone_else, SocketsExpert),
    "towel_box": (_lid_taken_off_by_someone_else, MoveExpert),
}


@pytest.mark.parametrize("sync", [True, False])
@pytest.mark.parametrize("task", list(SOMEONE_ELSE_DID_A_SUB_GOAL))
def test_the_person_judges_the_policy_against_the_stage_the_scene_shows(task, sync, monkeypatch):
    # Someone else did the first sub-goal (opened the drawer, seated the first plug, took the
    # lid off the box): the person watching knows it and lets the policy go on to the next.
    # Without reading the stage off the scene, the expert it judges by still wants the first
    # sub-goal, and it takes over.
    set_scene, expert_class = SOMEONE_ELSE_DID_A_SUB_GOAL[task]
    if not sync:
        monkeypatch.setattr(expert_class, "sync", lambda self, view: None)
    with watched_env(task) as (env, human, _):
        sim = env.unwrapped
        env.reset(seed=3)
        policy = set_scene(sim)
        mujoco.mj_forward(sim.driver.model, sim.driver.data)
        info = run_policy(env, policy, until=lambda info: not sync and info["intervened"])[-1]
        if sync:
            assert info["is_success"] and human.takeovers == 0
            assert human._expert.phase == policy.phase
            assert getattr(human._expert, "plug", None) == getattr(policy, "plug", None)
        else:
            assert human.takeovers > 0


@pytest.mark.parametrize("task", ["drawer", "sockets"])
def test_the_simulated_human_rescues_an_idle_policy_and_its_steps_become_demonstrations(task):
    with watched_env(task) as (env, human, receiver):
        spaces = SpaceAdapter(env.observation_space, env.action_space, -1)
        buffers = MoRIBuffers(spaces.obs_dim, spaces.action_dim)
        obs, _ = env.reset(seed=1)
        idle = np.zeros(7, np.float32)  # the deliberately bad policy: it never moves
        episode, events = [], []
        while True:
            next_obs, reward, terminated, truncated, info = env.step(idle)
            episode.append(
                Transition(
                    spaces.state(obs),
                    spaces.normalize(info["executed_action"]),
                    reward,
                    spaces.state(next_obs),
                    terminated,
                    intervened=info["human_input"],
                    expert=HUMAN if info["intervened"] else 0,
                )
            )
            if info["intervention_event"]:
                events.append(info["intervention_event"])
            obs = next_obs
            if terminated or truncated:
                break
        assert info["is_success"], f"{task}: the human did not rescue the episode"
        marked = [t for t in episode if t.intervened]
        # Alone the idle policy never succeeds; every takeover began with the policy stuck.
        assert human.takeovers >= 3 and human.reasons["stuck"] == human.takeovers
        # Each start names the person's reason, which the episode log records.
        assert events.count("start:stuck") == human.takeovers
        assert all(e in ("start:stuck", "end:released") for e in events)
        assert 0 < len(marked) < len(episode)
        # After each release the switch held the arm still (the device at rest) for hold_s:
        # executed, but not corrections, so no zero action is taught as a demonstration.
        held = [t for t in episode if t.expert == HUMAN and not t.intervened]
        assert len(held) >= human.takeovers
        assert all(not np.any(t.action) for t in held)
        assert all(np.any(t.action) for t in marked)
        buffers.add_online_episode(episode, success=True)
        assert len(buffers.demo) == len(marked) == buffers.intervention_transitions
        np.testing.assert_array_equal(
            buffers.demo.action[: len(marked)], [t.action for t in marked]
        )
        assert receiver.counters["accepted"] == len(episode) and receiver.counters["late"] == 0
        # Every step the person drove is compared (the oracle's hand is the expert's, so in
        # every phase the same action).
        agreement = human.stats()["hand_vs_expert"]
        assert sum(row["steps"] for row in agreement.values()) == human.steps_driven > 0
        for row in agreement.values():
            assert row["hand_speed"] == row["expert_speed"] and row["gripper_agrees"] == 1.0
            assert row["cosine"] is None or row["cosine"] == pytest.approx(1.0)


def _idle_episode(env, human, seed: int) -> tuple[list[dict], list[int]]:
    """An episode of a policy that never moves: each step's info and the person's count."""
    env.reset(seed=seed)
    infos, counts = [], []
    for _ in range(80):
        *_, terminated, truncated, info = env.step(np.zeros(7, np.float32))
        infos.append(info)
        counts.append(human.takeovers)
        if terminated or truncated:
            break
    return infos, counts


def test_a_watching_person_counts_the_takeovers_it_would_make_and_makes_none():
    # The same idle policy and scene, once with the person acting and once only judging: the
    # first takeover comes at the same step; watching, the arm is never driven and the count
    # goes on through the episode, no faster than takeovers could follow each other.
    with watched_env("drawer") as (env, human, _):
        acted, _ = _idle_episode(env, human, seed=1)
        first = next(i for i, info in enumerate(acted) if info["intervened"])
    with watched_env("drawer") as (env, human, _):
        human.watch_only = True
        watched, counts = _idle_episode(env, human, seed=1)
        assert not any(info["intervened"] for info in watched)
        assert human.reasons["stuck"] == human.takeovers >= 3
    cfg = human.config
    # The arm stood for stuck_steps (the history holds one more position than that).
    assert first == cfg.stuck_steps
    steps = [i for i in range(len(counts)) if counts[i] > (counts[i - 1] if i else 0)]
    assert steps[0] == first
    assert min(np.diff(steps)) > cfg.min_takeover_steps + cfg.cooldown_steps


class _LateGripper:
    """The expert, but it opens or closes the gripper one step after the expert would."""

    def __init__(self, expert) -> None:
        self.expert, self.previous = expert, None

    def __call__(self, view) -> np.ndarray:
        action = self.expert(view).copy()
        wanted = action[6]
        if self.previous is not None:
            action[6] = self.previous
        self.previous = wanted
        return action


@pytest.mark.parametrize("gripper_steps", [1, 3])
def test_a_gripper_one_step_late_is_no_takeover_even_for_a_person_with_no_patience(gripper_steps):
    # Closing on the block and opening over the drawer, each a step after the expert: the
    # fingers never move against the expert, only later than it.
    config = SimulatedHumanConfig(gripper_steps=gripper_steps)
    with watched_env("drawer", config) as (env, human, _):
        human.watch_only = True
        env.reset(seed=2)
        policy = _LateGripper(env.unwrapped.task.expert(np.random.default_rng(7)))
        assert run_policy(env, policy)[-1]["is_success"]
        assert human.reasons["gripper"] == 0


@pytest.mark.parametrize("gripper_steps", [1, 3])
def test_fingers_opening_under_a_held_object_are_a_takeover_after_gripper_steps(gripper_steps):
    with watched_env("drawer", SimulatedHumanConfig(gripper_steps=gripper_steps)) as (
        env,
        human,
        _,
    ):
        env.reset(seed=0)
        view = env.unwrapped.view()
        hold, release = np.zeros(7), np.zeros(7)
        hold[6], release[6] = -1.0, 1.0

        def judged(width_change: float) -> list[str]:
            """The judge's verdicts on six steps of the policy opening where the expert holds,
            the fingers moving ``width_change`` m a step."""
            human._drift = human._wrong_gripper = 0
            human._width_change = width_change
            return [human._should_take_over(view, hold, release) for _ in range(6)]

        opening = judged(2 * human.config.gripper_moved)
        assert opening.index("gripper") == gripper_steps - 1
        # The command alone, the fingers where they were (stalled, or already open): nothing.
        assert "gripper" not in judged(0.0)
        # The fingers closing while the command says open is not the policy's doing either.
        assert "gripper" not in judged(-2 * human.config.gripper_moved)


def test_at_the_floor_the_person_lets_the_policy_go_where_the_expert_goes():
    # The towel tasks pick from a floor 1 mm above the workspace's lower wall.
    with watched_env("towel_fold") as (env, human, _):
        env.reset(seed=0)
        sim = env.unwrapped
        view = sim.view()
        floor = replace(view, tcp_pos=np.array([0.5, 0.0, sim.task.workspace.low[2] + 0.001]))
        down, up = np.zeros(7), np.zeros(7)
        down[2], up[2] = -0.4, 0.4
        harder = down.copy()
        harder[2] = -0.4 - 2 * human.config.min_move

        def judged(expert_action, proposal):
            human._drift = human._wrong_gripper = 0
            return human._should_take_over(floor, expert_action, proposal)

        assert judged(down, down) == ""  # down onto the towel, as the expert does
        assert judged(down, harder) == "workspace"  # into the wall harder than the expert
        # Pressing a little where the expert holds still (closing its fingers on the towel).
        assert judged(np.zeros(7), 0.9 * down * human.config.min_move / 0.4) == ""
        assert judged(np.zeros(7), down) == "workspace"
        assert judged(up, down) == "workspace"  # into the wall where the expert leaves it
        assert judged(up, up) == ""


def test_a_teleoperating_person_finishes_the_drawer_one_who_never_pushes_fails_at_start(capsys):
    from mori.tools.cli import main

    def bench(*extra):
        argv = ["bench", "human", "--task", "drawer", "--episodes", "1", "--json", *extra]
        assert main(argv) == 0
        return json.loads(capsys.readouterr().out.strip().splitlines()[-1])

    # The operator's hand alone, every step through the spacemouse channel, opens the drawer
    # and stores the block; slower than the scripted expert, whose demonstration takes 156
    # steps on this seed (the oracle's replay of it: the same).
    operator, oracle = bench(), bench("--human", "oracle")
    assert oracle["success_rate"] == 1.0 and oracle["steps_to_success_median"] == 156
    assert operator["success_rate"] == 1.0
    assert operator["steps_to_success_median"] > oracle["steps_to_success_median"]
    # A person who takes anything within a metre as "there" never pushes: the episode times
    # out at the first stage, and the probe counts it there.
    idle = bench("--set", "human.behaviour={precision_m = 1.0}")
    assert idle["success_rate"] == 0.0 and idle["failed_at"]["start"] == 1
    assert idle["behaviour"]["precision_m"] == 1.0 and idle["behaviour"]["gain"] == 0.35
    # A bad change to the person is a clear error, before any episode runs.
    assert main(["bench", "human", "--set", "gain"]) == 2
    assert "--set needs section.key=value" in capsys.readouterr().err
    assert main(["bench", "human", "--set", "human.behaviour={grain = 0.3}"]) == 2
    assert "unknown human behaviour keys: grain" in capsys.readouterr().err


def test_a_person_gives_up_on_a_sub_goal_that_stands_still_not_on_one_that_progresses():
    with watched_env("drawer", SimulatedHumanConfig(model="operator")) as (env, human, _):
        env.reset(seed=0)
        limit = human.config.max_takeover_steps

        def given_up_at(advance_at: int | None) -> int:
            """The takeover step at which the person gives up; the plan advances one phase
            (of the two that would release) at step ``advance_at``."""
            human._early, human._idle_steps = False, 0
            human._taken_at_phase = human._progress_phase = human._progress_steps = 0
            for step in range(1, 10 * limit):
                human._takeover_steps = step
                phase = 1 if advance_at is not None and step >= advance_at else 0
                if human._release(phase):
                    assert human._release(phase) == "gave_up"
                    return step
            raise AssertionError("never gave up")

        assert given_up_at(None) == limit
        assert given_up_at(limit - 10) == 2 * limit - 10  # the count restarted at the advance
