"""The simulated person's behaviours against the numbers they are configured with: the reaction
latency's distribution, the dead-band and the hand's precision, the overshoot a delayed hand
makes, a missed failure, the budget falling over episodes, and the presets in the config."""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mori.errors import ConfigError
from mori.hil.human_model import (
    PRESETS,
    Hand,
    attention,
    engagement,
    lognormal_latency,
)
from mori.hil.intervention import InterventionConfig, twist_to_action
from mori.hil.sim_human import HandAgreement, SimulatedHumanConfig, action_message
from mori.pipeline import config as run_config
from mori.tasks.base import ACTION_TRANSLATION, R_DOWN, Aim, SimView

sys.path.insert(0, str(Path(__file__).parent))
from test_sim_human import watched_env

OPERATOR = PRESETS["operator"]
DT = 0.1


def view_at(position) -> SimView:
    """A view of the hand at ``position``, pointing straight down (what the hand reads)."""
    return SimView(None, None, np.asarray(position, float), R_DOWN.copy(), 0.08)


def test_the_reaction_latency_has_the_configured_mean_and_spread():
    rng = np.random.default_rng(0)
    for model in ("operator", "novice"):
        b = PRESETS[model]
        s = np.array(
            [lognormal_latency(rng, b.reaction_mean_s, b.reaction_sd_s) for _ in range(40000)]
        )
        assert abs(s.mean() - b.reaction_mean_s) < 0.02 * b.reaction_mean_s
        assert abs(s.std() - b.reaction_sd_s) < 0.05 * b.reaction_sd_s
        # Right-skewed as reaction times are: the median below the mean, none negative.
        assert np.median(s) < s.mean() and s.min() > 0
    assert lognormal_latency(rng, 0.0, 0.0) == 0.0  # the oracle


def test_a_person_takes_over_one_reaction_time_after_the_failure_is_visible():
    # An idle policy: the oracle steps in the moment the arm has stood for stuck_steps; a
    # person with a fixed 1.0 s reaction, 10 steps later.
    fixed = {"reaction_mean_s": 1.0, "reaction_sd_s": 0.0, "attention_start": 1.0,
             "attention_end": 1.0}  # fmt: skip
    firsts = {}
    for model, behaviour in (("oracle", {}), ("operator", fixed)):
        config = SimulatedHumanConfig(model=model, behaviour=behaviour)
        with watched_env("drawer", config) as (env, human, _):
            env.reset(seed=1)
            for i in range(40):
                *_, info = env.step(np.zeros(7, np.float32))
                if info["intervened"]:
                    firsts[model] = i
                    break
        if model == "operator":
            assert human.latencies_s == [1.0] and human.noticed == 1
    assert firsts["oracle"] == human.config.stuck_steps
    assert firsts["operator"] == firsts["oracle"] + round(1.0 / DT)


def test_the_hand_presses_past_the_dead_band_until_it_is_within_its_precision():
    ic = InterventionConfig()
    quiet = replace(OPERATOR, motor_noise=0.0, remnant=0.0, drift_sd=0.0, crosstalk=0.0,
                    delay_s=0.0)  # fmt: skip
    hand = Hand(quiet, np.random.default_rng(0), ic.deadband, DT)
    aim = Aim(np.array([0.5, 0.0, 0.3]), 0.0, 0.0, ACTION_TRANSLATION)
    for error in (3 * quiet.precision_m, 0.01, 0.1):
        hand.reset()
        action = hand.command(view_at(aim.position - [error, 0, 0]), aim, np.zeros(7))
        executed = twist_to_action(action_message(action, ic, 1, 1), ic)
        # gain * error / 2 cm, but never a push the device's dead-band would swallow.
        expected = max(quiet.gain * error / ACTION_TRANSLATION, ic.deadband + 0.05)
        assert executed[0] == pytest.approx(min(expected, 1.0), abs=1e-6)
        assert executed[0] > ic.deadband
    hand.reset()
    inside = hand.command(view_at(aim.position - [0.8 * quiet.precision_m, 0, 0]), aim, np.zeros(7))
    assert not np.any(twist_to_action(action_message(inside, ic, 1, 1), ic)[:6])


def _settle(behaviour, steps: int = 60) -> np.ndarray:
    """The hand driving a pure integrator (2 cm per unit and step) from 10 cm to an aim."""
    hand = Hand(behaviour, np.random.default_rng(0), 0.05, DT)
    aim = Aim(np.array([0.1, 0.0, 0.0]), 0.0, 0.0, ACTION_TRANSLATION)
    x, xs = np.zeros(3), []
    for _ in range(steps):
        x = x + hand.command(view_at(x), aim, np.zeros(7))[:3] * ACTION_TRANSLATION
        xs.append(x[0])
    return np.array(xs)


def test_a_delayed_hand_overshoots_and_an_undelayed_one_does_not():
    quiet = replace(OPERATOR, motor_noise=0.0, remnant=0.0, drift_sd=0.0, crosstalk=0.0)
    undelayed = _settle(replace(quiet, delay_s=0.0))
    delayed = _settle(replace(quiet, delay_s=0.3))
    # x_{k+1} = x_k + g (a - x_{k-d}): for d = 0 and g < 1 it never passes the aim; with a
    # delay it does (here by more than the person's precision), and both settle within it.
    assert undelayed.max() <= 0.1 + 1e-12
    assert delayed.max() > 0.1 + quiet.precision_m
    for xs in (undelayed, delayed):
        assert abs(xs[-1] - 0.1) <= quiet.precision_m + 1e-9


def test_a_person_who_does_not_notice_lets_the_failure_go_on_and_looks_again_later():
    blind = {"attention_start": 0.0, "attention_end": 0.0, "miss_recheck_s": 2.0}
    with watched_env("drawer", SimulatedHumanConfig(model="operator", behaviour=blind)) as (
        env,
        human,
        _,
    ):
        env.reset(seed=1)
        infos = [env.step(np.zeros(7, np.float32))[-1] for _ in range(80)]
    assert not any(info["intervened"] for info in infos)
    assert human.takeovers == 0 and human.noticed == 0
    # The judge first fires at step stuck_steps; the person looks away for 2 s (20 steps) and
    # looks again the step after: the arm has stood all along, so every 21 steps a miss.
    first, period = human.config.stuck_steps, round(2.0 / DT) + 1
    assert human.missed == 1 + (80 - 1 - first) // period == 4


def test_attention_falls_over_the_session_to_its_end_level():
    b = OPERATOR
    assert attention(b, 0.0) == b.attention_start
    assert attention(b, b.attention_tau_s) == pytest.approx(
        b.attention_end + (b.attention_start - b.attention_end) / math.e
    )
    assert attention(b, 1e9) == pytest.approx(b.attention_end)


def test_the_budget_a_person_steps_in_with_falls_over_the_episodes():
    b = OPERATOR
    assert engagement(b, 0) == 1.0
    assert engagement(b, int(b.engagement_half_life)) == pytest.approx(
        b.engagement_floor + 0.5 * (1 - b.engagement_floor)
    )
    assert engagement(PRESETS["oracle"], 10**6) == 1.0
    # Through the person on the task: half-life 2 episodes, no floor: a noticed failure gets a
    # takeover 3 times in 4 over the first 3 episodes, 1 time in 16 or fewer from episode 8.
    keen = {"engagement_half_life": 2.0, "engagement_floor": 0.0, "attention_start": 1.0,
            "attention_end": 1.0, "reaction_mean_s": 0.0,
            "max_takeovers_per_episode": 0}  # fmt: skip
    per_episode = []
    with watched_env("drawer", SimulatedHumanConfig(model="operator", behaviour=keen)) as (
        env,
        human,
        _,
    ):
        for _ in range(12):
            env.reset(seed=1)
            before = (human.takeovers, human.declined)
            for _ in range(60):
                env.step(np.zeros(7, np.float32))
            per_episode.append((human.takeovers - before[0], human.declined - before[1]))

    def share(episodes):
        taken, declined = np.sum(episodes, axis=0)
        return taken / (taken + declined)

    assert share(per_episode[:3]) >= 0.6
    assert share(per_episode[-4:]) <= 0.2
    assert sum(d for _, d in per_episode[-4:]) >= 4  # late failures were seen, and let be


def test_at_most_the_budget_of_takeovers_in_one_episode():
    capped = {"max_takeovers_per_episode": 2, "attention_start": 1.0, "attention_end": 1.0,
              "engagement_half_life": 0.0, "release_early": 1.0}  # fmt: skip
    with watched_env("drawer", SimulatedHumanConfig(model="operator", behaviour=capped)) as (
        env,
        human,
        _,
    ):
        env.reset(seed=1)
        for _ in range(200):
            env.step(np.zeros(7, np.float32))
    assert human.takeovers == 2 and human.declined >= 1


def test_the_presets_come_from_the_human_section_with_changes():
    config = run_config.apply(
        run_config.TrainConfig(),
        {"human": {"model": "novice", "behaviour": {"reaction_mean_s": 2.0}}},
    )
    person = config.human.person
    assert person.reaction_mean_s == 2.0
    assert person.gain == PRESETS["novice"].gain
    assert run_config.TrainConfig().human.model == "operator"
    # Saved and loaded, the run is the same person.
    saved = run_config.to_dict(config)
    assert run_config.apply(run_config.TrainConfig(), saved).human == config.human
    with pytest.raises(ConfigError, match=r"human\.model"):
        SimulatedHumanConfig(model="superhuman")
    with pytest.raises(ConfigError, match="reaction_time"):
        SimulatedHumanConfig(behaviour={"reaction_time": 1.0})
    with pytest.raises(ConfigError, match="attention_start"):
        SimulatedHumanConfig(behaviour={"attention_start": 1.5})


def test_the_person_of_a_resumed_run_has_been_on_duty_all_along():
    with watched_env("drawer", SimulatedHumanConfig(model="operator")) as (env, human, _):
        human.resume(episodes=300, env_steps=36000)
        env.reset(seed=1)
        env.step(np.zeros(7, np.float32))
    # Episode 300 of their budget, an hour on duty: attention and engagement of that time.
    assert human.episodes == 300 and human.session_steps == 36001
    b = human.behaviour
    assert attention(b, human.session_steps * DT) < attention(b, 0.0)
    assert engagement(b, human.episodes) < 0.5


def test_the_hand_waits_for_a_button_press_and_for_moving_fingers():
    hand = Hand(OPERATOR, np.random.default_rng(0), 0.05, DT)
    close = np.array([0, 0, 0, 0, 0, 0, -1.0])

    def step(width: float) -> tuple[bool, float]:
        """One step of a person who wants the gripper closed: (waits, button command)."""
        view = SimView(None, None, np.array([0.5, 0.0, 0.3]), R_DOWN.copy(), width)
        waits = hand.waiting(view)
        return waits, hand.command(view, None, close, hold=waits)[6]

    hand.command(view_at([0.5, 0.0, 0.3]), None, np.zeros(7))  # on the device, gripper held
    # Wanted: close, from step 0. The press comes after a latency and lasts button_press_s;
    # the person waits from step 1 until the fingers have looked at rest two steps (0.2 s).
    steps = [step(0.08) for _ in range(20)]
    pressed = [k for k, (_, button) in enumerate(steps) if button == -1.0]
    assert pressed and pressed == list(range(pressed[0], pressed[0] + 3))  # 0.3 s
    waited = [k for k, (waits, _) in enumerate(steps) if waits]
    assert waited == list(range(1, pressed[-1] + 2))
    # Now the fingers close, 1 cm a step: the button stays down until they stop.
    closing = [step(w) for w in (0.07, 0.06, 0.05, 0.05, 0.05, 0.05)]
    assert closing == [(True, -1.0)] * 3 + [(True, 0.0), (False, 0.0), (False, 0.0)]
    oracle = Hand(PRESETS["oracle"], np.random.default_rng(0), 0.05, DT)
    assert not oracle.waiting(view_at([0, 0, 0]))


def test_a_teleoperating_person_lifts_only_what_the_fingers_have_closed_on():
    with watched_env("drawer", SimulatedHumanConfig(model="operator")) as (env, human, _):
        human.teleop = True
        env.reset(seed=0)
        widths, moves = [], []
        while True:
            *_, terminated, truncated, info = env.step(np.zeros(7, np.float32))
            widths.append(env.unwrapped.view().gripper_width)
            moves.append(np.abs(info["executed_action"][:3]).max())
            if terminated or truncated:
                break
        assert info["is_success"]
        # The fingers moved during step k + 1 (they move ~1 cm a step): seen at the start of
        # step k + 2, that step the person waits and the hand pushes nothing.
        moving = np.flatnonzero(np.abs(np.diff(widths)) > 0.001)
        assert len(moving) >= 5  # they closed on the handle and the block, opened between
        pushed = [k for k in moving if k + 2 < len(moves) and moves[k + 2] > 0]
        assert not pushed, f"pushed while the fingers moved: steps {pushed}"
        # What a learner imitating this person is taught, against the demonstrations: the
        # hand heads where the expert does, slower (a proportional hand against the expert's
        # full steps), and stands still while the fingers close on the block (phase 4), where
        # the expert presses on down.
        agree = human.stats()["hand_vs_expert"]
        approach, grasp = agree["3"], agree["4"]
        assert approach["cosine"] > 0.4  # toward the expert's aim, with its delay and noise
        assert approach["hand_speed"] < 0.75 * approach["expert_speed"]
        assert grasp["still"] > 0.5 and grasp["expert_speed"] > 0.2
        assert sum(row["steps"] for row in agree.values()) == human.steps_driven


def test_the_hands_agreement_with_the_expert_is_averaged_by_phase():
    agree = HandAgreement(deadband=0.05)
    expert = np.array([1.0, 0.0, 0.0, 0, 0, 0, -1.0])
    agree.add(3, np.array([0.5, 0.5, 0.0, 0, 0, 0, 0.0]), expert)  # 45 degrees off, holds
    agree.add(3, np.array([0.0, 0.0, 0.0, 0, 0, 0, -1.0]), expert)  # still, closes
    agree.add(5, expert, expert)
    out = agree.summary()
    assert out["3"] == pytest.approx(
        {"steps": 2, "still": 0.5, "hand_speed": 0.25, "expert_speed": 1.0,
         "cosine": math.sqrt(0.5), "gripper_agrees": 0.5}
    )  # fmt: skip
    assert out["5"]["cosine"] == pytest.approx(1.0) and out["5"]["gripper_agrees"] == 1.0
