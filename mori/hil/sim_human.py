"""A simulated person at the spacemouse, for simulation: watches, takes over, lets go.

Two parts. A judge, built on the task's scripted expert, which it asks every step "what would
I do" to compare the robot against. While it watches, the expert first reads the stage the
scene shows (:meth:`~mori.tasks.base.ScriptedExpert.sync`: the drawer is open, the block is in
the hand), so a policy that did a sub-goal by another path than the expert's is judged against
the next one, not sent back. And a person (``[human] model``, :mod:`mori.hil.human_model`),
who does something about what the judge sees. The judge fires when:

- **stuck**: the TCP moved less than ``stuck_distance`` over the last ``stuck_steps`` steps
  while the expert would do something else (move, or open or close the gripper);
- **drifting**: for ``drift_steps`` consecutive steps the policy's commanded translation
  points away from the expert's (cosine below ``drift_cos``, both moves non-trivial);
- **the fingers moving the wrong way**: for ``gripper_steps`` consecutive steps the policy
  commands the gripper against the expert and the fingers move its way (by more than
  ``gripper_moved`` a step): they open where the expert holds them closed (the object would
  drop), or close where the expert opens them. A person sees the fingers, not the command: a
  command that leaves them as they are (closing a step later than the expert, letting go a
  step later) is lateness, which the stuck rule judges if it lasts;
- **tilting**: the hand points more than ``max_tilt`` away from straight down (every task
  here works from above);
- **leaving the workspace**: the TCP is within ``workspace_margin`` of the task's workspace
  box and the policy pushes outward harder than the expert does, by more than ``min_move``:
  the towel tasks pick from a floor just above the lower wall, where the expert itself goes
  and a policy closing its fingers there presses a little.

The person notices a failure with the probability their attention gives (falling over the
session), steps in if their budget allows (safety failures always), after a reaction latency;
drives, through spacemouse messages on Zenoh exactly as :mod:`mori.tools.spacemouse_node` does
for a real device: the oracle sends the expert's own actions, the others aim their hand at
where the expert heads (:class:`~mori.hil.human_model.Hand`); and lets go once the expert has
advanced ``release_phases`` phases (the sub-goal the policy failed at is done; sometimes one
early), after ``max_takeover_steps`` with no phase advanced (a person keeps at a sub-goal while
it visibly progresses), or when the hand has rested for the switch's ``hold_s``.
After letting go it watches ``cooldown_steps`` steps before it may take over again. When not
intervening it publishes an idle (zero) twist, as a device at rest does, so the stream stays
live.

With ``watch_only`` it never takes over: it counts each time it would have (``takeovers``,
``reasons``), then judges afresh after as many steps as the shortest takeover and its cooldown
would have lasted. That measures the judge against a policy (``mori eval RUN --watch``).

With ``teleop`` it drives every step from the episode's first and never lets go: the person
teleoperating a whole episode, as a demonstration is recorded (``mori bench human``: can this
person do the task at all with this hand).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from mori.errors import ConfigError
from mori.hil.human_model import (
    Hand,
    HumanBehaviour,
    attention,
    engagement,
    lognormal_latency,
    resolve,
)
from mori.hil.intervention import InterventionConfig
from mori.net.codec import BUTTON_CLOSE, BUTTON_OPEN, SpacemouseMsg, spacemouse_key
from mori.net.zenoh_session import wait_for_subscriber
from mori.policies.gripper import command_to_mode


@dataclass(frozen=True)
class SimulatedHumanConfig:
    """The ``[human]`` section: who the person is (``model``) and when they judge the policy
    to be failing (the thresholds below, the same for every model)."""

    model: str = "operator"
    """oracle (instant, perfect: the scripted expert's own actions), operator (a trained
    operator) or novice: :data:`mori.hil.human_model.PRESETS`."""
    behaviour: dict[str, Any] = field(default_factory=dict, hash=False)
    """Changes to the model's numbers (keys of :class:`~mori.hil.human_model.HumanBehaviour`),
    e.g. ``behaviour = {reaction_mean_s = 0.8}``."""
    stuck_steps: int = 10
    stuck_distance: float = 0.005
    """m the TCP must move over ``stuck_steps`` steps not to count as stuck."""
    drift_steps: int = 5
    """Half a second. Measured with the oracle only watching: a MoRI policy that succeeds alone
    in 10 of 10 drawer episodes heads against the expert for 3 steps 1.4 times an episode on
    its way (a person lets that go), for 5 steps once in 10 episodes; in the failing episodes
    of an RL-expert run at 20k the longest such stretch was 7 to 11 steps."""
    drift_cos: float = -0.5
    """The policy's move heads away from the expert's: more than 120 degrees apart. With 0
    (more than 90, the default before 2026-12-23) a move across the expert's counted, as the
    towel_box policy's lift where the expert heads straight on to the next pick does
    (docs/interventions.md, "Calibrating the judge")."""
    gripper_steps: int = 3
    """Consecutive steps of the fingers moving the wrong way before the person steps in: 0.3
    s, a glance. Calibrated on the Stage I policies of towel_box and the drawer: at 1 (the
    default before 2026-12-23), counting commands, the judge flagged 4.7-6.5 gripper events
    per episode those policies went on to win, 1.0-1.4 since (docs/interventions.md)."""
    gripper_moved: float = 0.0005
    """m the fingers must move in a step (the policy's way) for a wrong command to count."""
    min_move: float = 0.25
    """Action units (norm of the translation part) below which a move is not judged."""
    workspace_margin: float = 0.01
    max_tilt: float = 0.3
    """rad the hand may tilt away from pointing down before the person steps in."""
    release_phases: int = 2
    min_takeover_steps: int = 3
    max_takeover_steps: int = 60
    """Steps a takeover may go on without the expert's plan advancing a phase before the
    person gives up (the count restarts at each phase: a slow hand on a long task goes on)."""
    cooldown_steps: int = 2
    expert_noise: float = 0.0

    def __post_init__(self) -> None:
        if min(self.stuck_steps, self.drift_steps, self.gripper_steps, self.release_phases) < 1:
            raise ConfigError(
                "stuck_steps, drift_steps, gripper_steps and release_phases must be >= 1"
            )
        if not -1.0 <= self.drift_cos <= 1.0 or not self.gripper_moved >= 0.0:
            raise ConfigError("drift_cos must be in [-1, 1] and gripper_moved >= 0")
        if self.max_takeover_steps < self.min_takeover_steps:
            raise ConfigError("max_takeover_steps must be >= min_takeover_steps")
        if not isinstance(self.behaviour, dict):
            raise ConfigError("human.behaviour must be a table of numbers")
        self.person  # noqa: B018 - the model and its changes must resolve

    @property
    def person(self) -> HumanBehaviour:
        """The model's numbers with ``behaviour``'s changes."""
        return resolve(self.model, self.behaviour)


REASONS = ("stuck", "drift", "gripper", "tilt", "workspace")
SAFETY = ("tilt", "workspace")
"""Failures a person steps in for whatever their budget: the robot itself is at risk."""
RELEASES = ("recovered", "early", "gave_up", "idle")


def action_message(
    action: np.ndarray | None, intervention: InterventionConfig, source: int, seq: int
) -> SpacemouseMsg:
    """The spacemouse message whose twist and buttons command ``action`` under
    ``intervention``'s gains (None: the device at rest)."""
    twist = np.zeros(6)
    buttons = 0
    if action is not None:
        twist[:3] = action[:3] / intervention.translation_gain
        twist[3:] = action[3:6] / intervention.rotation_gain
        twist = np.clip(twist, -1.0, 1.0).astype(np.float32)
        # A person pressing a button: close or open; the hold band releases both.
        buttons = BUTTON_CLOSE if action[6] <= -0.5 else BUTTON_OPEN if action[6] >= 0.5 else 0
    return SpacemouseMsg(tuple(float(v) for v in twist), buttons, source, seq, time.time())


def step_seconds(env) -> float:
    """The environment's policy period, s (0.1 at the tasks' 10 Hz)."""
    ticks, driver = getattr(env, "ticks_per_step", None), getattr(env, "driver", None)
    return ticks * driver.dt if ticks and driver is not None else 0.1


class HandAgreement:
    """How the person's driven actions compare with the scripted expert's in the same states,
    by the expert's phase: what a learner that imitates the person is taught against what the
    demonstrations teach. Per phase: steps driven, the share with the arm still, the mean
    largest translation component of the hand's and the expert's action, their mean cosine
    (where both translate) and the share in the same gripper mode. The arm is still where no
    arm component passes the device's ``deadband`` (what the intervention switch reads as a
    hand at rest)."""

    FIELDS = ("steps", "still", "hand_speed", "expert_speed", "cosine", "gripper_agrees")

    def __init__(self, deadband: float) -> None:
        self.deadband = deadband
        self._sums: dict[int, np.ndarray] = {}
        self._cos_n: dict[int, int] = {}

    def add(self, phase: int, hand: np.ndarray, expert: np.ndarray) -> None:
        h, e = np.asarray(hand, float), np.asarray(expert, float)
        sums = self._sums.setdefault(phase, np.zeros(len(self.FIELDS)))
        norms = np.linalg.norm(h[:3]) * np.linalg.norm(e[:3])
        cos = float(h[:3] @ e[:3]) / norms if norms > 1e-12 else 0.0
        self._cos_n[phase] = self._cos_n.get(phase, 0) + int(norms > 1e-12)
        same_mode = command_to_mode(h[6]) == command_to_mode(e[6])
        still = np.max(np.abs(h[:6])) <= self.deadband
        sums += (1.0, still, np.max(np.abs(h[:3])), np.max(np.abs(e[:3])), cos, same_mode)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for phase in sorted(self._sums):
            sums, n = self._sums[phase], self._sums[phase][0]
            row = {"steps": int(n)}
            for k, v in zip(self.FIELDS[1:], sums[1:], strict=True):
                row[k] = float(v / n)
            cos_n = self._cos_n[phase]
            row["cosine"] = float(sums[self.FIELDS.index("cosine")] / cos_n) if cos_n else None
            out[str(phase)] = row
        return out


class SimulatedHuman:
    """Decides, per step, whether to intervene, and publishes the spacemouse stream."""

    def __init__(
        self,
        session: zenoh.Session,
        config: SimulatedHumanConfig | None = None,
        intervention: InterventionConfig | None = None,
        *,
        seed: int = 0,
    ) -> None:
        self.config = config = config or SimulatedHumanConfig()
        self.intervention = intervention = intervention or InterventionConfig()
        self.behaviour: HumanBehaviour = config.person
        self._pub = session.declare_publisher(spacemouse_key(intervention.name))
        self._rng = np.random.default_rng(seed)
        self.source = int(self._rng.integers(1, 2**32))
        self.seq = 0
        self.takeovers = 0
        """Times it took over, over its lifetime (while only watching: would have)."""
        self.reasons: dict[str, int] = dict.fromkeys(REASONS, 0)
        """The takeovers by the judge's reason."""
        self.noticed = self.missed = self.declined = 0
        """Failures the judge saw that the person noticed (and stepped in for, after a
        latency), did not notice (attention), or noticed and let be (budget, engagement)."""
        self.latencies_s: list[float] = []
        """The reaction latency of each takeover, s."""
        self.releases: dict[str, int] = dict.fromkeys(RELEASES, 0)
        """How takeovers ended: the failed sub-goal done (``release_phases`` of the expert's
        phases, or one with an early release), given up after ``max_takeover_steps`` with no
        phase advanced, or the hand held still long enough for the intervention to end."""
        self.steps_driven = 0
        self.hand_agreement = HandAgreement(intervention.deadband)
        """The driven steps' actions against the expert's, by its phase."""
        self.episodes = -1
        self.session_steps = 0
        """Steps watched over the person's lifetime (the session's time on duty)."""
        self._expert = None
        self._last_expert_action = np.zeros(7)
        self._hand: Hand | None = None
        self.watch_only = False
        """Judge only: count the takeovers it would make, never make them."""
        self.teleop = False
        """Drive every step, never judge or let go (a whole teleoperated episode)."""

    def wait_for_subscriber(self, timeout_s: float = 5.0) -> bool:
        """Wait until a subscriber matches (routes propagate asynchronously)."""
        return wait_for_subscriber(self._pub, timeout_s)

    def reset(self, env, seed: int | None = None) -> None:
        """A new episode: a fresh expert (seeded from the episode seed), nothing in view."""
        rng = np.random.default_rng(self._rng.integers(2**63) if seed is None else seed)
        self._expert = env.task.expert(rng, noise=self.config.expert_noise)
        ws = env.task.workspace
        self._workspace = (np.asarray(ws.low, float), np.asarray(ws.high, float))
        self.dt = step_seconds(env)
        if self._hand is None:
            self._hand = Hand(self.behaviour, self._rng, self.intervention.deadband, self.dt)
        self._tcp_history: list[np.ndarray] = []
        self._drift = 0
        self._wrong_gripper = 0
        self._width: float | None = None
        self._width_change = 0.0
        self.active = False
        self._taken_at_phase = 0
        self._takeover_steps = 0
        self._cooldown = 0
        self._pending: tuple[str, int] | None = None
        self._episode_takeovers = 0
        self._idle_steps = 0
        self._early = False
        self.episodes += 1
        self.last_reason = ""

    def _should_take_over(self, view, expert_action: np.ndarray, proposal: np.ndarray) -> str:
        cfg = self.config
        hist = self._tcp_history
        expert_move, policy_move = expert_action[:3], proposal[:3]
        expert_moves = np.linalg.norm(expert_move) > cfg.min_move
        disagree = np.max(np.abs(expert_action - proposal)) > cfg.min_move
        if (
            disagree
            and len(hist) > cfg.stuck_steps
            and np.linalg.norm(hist[-1] - hist[-1 - cfg.stuck_steps]) < cfg.stuck_distance
        ):
            return "stuck"
        if expert_moves and np.linalg.norm(policy_move) > cfg.min_move:
            cos = float(
                expert_move
                @ policy_move
                / (np.linalg.norm(expert_move) * np.linalg.norm(policy_move))
            )
            self._drift = self._drift + 1 if cos < cfg.drift_cos else 0
        else:
            self._drift = 0
        # Opening where the expert holds (a dropped object), or closing where it would open,
        # and the fingers moving that way (over the last step, as a person sees them).
        moved = self._width_change * np.sign(proposal[6]) > cfg.gripper_moved
        wrong_gripper = expert_action[6] * proposal[6] <= -0.25 and moved
        self._wrong_gripper = self._wrong_gripper + 1 if wrong_gripper else 0
        if self._drift >= cfg.drift_steps:
            return "drift"
        if self._wrong_gripper >= cfg.gripper_steps:
            return "gripper"
        # The approach axis (TCP z) against world -z: every task here works from above.
        if -view.tcp_rot[2, 2] < np.cos(cfg.max_tilt):
            return "tilt"
        # At a wall of the workspace, pushing into it harder than the expert (by min_move): the
        # towel tasks pick from a floor just above the lower wall, where the expert itself goes.
        lo, hi = self._workspace
        p, harder = view.tcp_pos, policy_move - expert_move
        near_lo = (p - lo < cfg.workspace_margin) & (policy_move < 0) & (harder < -cfg.min_move)
        near_hi = (hi - p < cfg.workspace_margin) & (policy_move > 0) & (harder > cfg.min_move)
        return "workspace" if np.any(near_lo | near_hi) else ""

    def decide(self, env, proposal: np.ndarray) -> np.ndarray | None:
        """The action the person commands now, or None while only watching."""
        cfg = self.config
        view = env.view()
        self.session_steps += 1
        if self.teleop and not self.active:
            self.active = True  # the hand is on the device from the first step
            self._hand.reset()
        # A driving person watches the fingers close (or open) before going on: their plan,
        # the expert, waits with them (its timers do not run) and the hand holds still.
        waiting = self.active and self._hand.waiting(view)
        if waiting:
            expert, expert_action = self._expert, self._last_expert_action
        else:
            if not self.active:
                # A person knows the stage the robot has reached, whatever path it took there.
                self._expert.sync(view)
            # While only watching, ask a copy: the expert's timers (wait while closing) must
            # not run while the policy does something else with the gripper.
            expert = self._expert if self.active else copy.copy(self._expert)
            expert.aim = None
            expert_action = self._last_expert_action = expert(view)
            if not self.active and (
                getattr(expert, "phase", 0) != getattr(self._expert, "phase", 0)
                or command_to_mode(proposal[6]) == command_to_mode(expert_action[6])
            ):
                # The policy reached the expert's next sub-goal itself, or does with the
                # gripper what the expert would (its timers may run): follow its progress, or
                # the person would judge the policy against a sub-goal it has already done.
                self._expert = expert
        phase = getattr(self._expert, "phase", 0)
        self._tcp_history.append(view.tcp_pos.copy())
        del self._tcp_history[: -cfg.stuck_steps - 2]
        width = float(view.gripper_width)
        self._width_change = 0.0 if self._width is None else width - self._width
        self._width = width
        if self.active:
            if not self.teleop:  # teleoperating, the person never lets go
                self._takeover_steps += 1
                release = self._release(phase)
                if release:
                    self.releases[release] += 1
                    self.active, self._cooldown = False, cfg.cooldown_steps
                    self._forget_what_it_saw()
                    return None
            self.steps_driven += 1
            return self._drive(view, expert, expert_action, hold=waiting)
        if self._pending is not None:
            reason, steps = self._pending
            if steps > 1:
                self._pending = (reason, steps - 1)
                return None
            return self._take_over(reason, expert, phase, view, expert_action)
        if self._cooldown > 0:
            self._cooldown -= 1
            return None
        reason = self._should_take_over(view, expert_action, np.asarray(proposal, float))
        if not reason:
            return None
        if self.watch_only:
            self.reasons[reason] += 1
            self.takeovers += 1
            self._cooldown = cfg.min_takeover_steps + cfg.cooldown_steps
            self._forget_what_it_saw()
            return None
        b = self.behaviour
        if self._rng.random() >= attention(b, self.session_steps * self.dt):
            self.missed += 1
            return self._look_away(b.miss_recheck_s)
        budget = b.max_takeovers_per_episode
        if reason not in SAFETY and (
            (budget and self._episode_takeovers >= budget)
            or self._rng.random() >= engagement(b, self.episodes)
        ):
            self.declined += 1
            return self._look_away(b.miss_recheck_s)
        self.noticed += 1
        latency = lognormal_latency(self._rng, b.reaction_mean_s, b.reaction_sd_s)
        self.latencies_s.append(latency)
        steps = round(latency / self.dt)
        if steps == 0:
            return self._take_over(reason, expert, phase, view, expert_action)
        self._pending = (reason, steps)
        return None

    def _look_away(self, seconds: float) -> None:
        """Let this failure be: judge afresh after ``seconds`` (at least the cooldown)."""
        self._cooldown = max(self.config.cooldown_steps, round(seconds / self.dt))
        self._forget_what_it_saw()
        return None

    def _take_over(self, reason: str, expert, phase: int, view, expert_action) -> np.ndarray:
        self._pending = None
        self.reasons[reason] += 1
        self.takeovers += 1
        self._episode_takeovers += 1
        self._expert = expert
        self.active, self.last_reason = True, reason
        self._taken_at_phase, self._takeover_steps, self._idle_steps = phase, 0, 0
        self._progress_phase, self._progress_steps = phase, 0
        self._early = self._rng.random() < self.behaviour.release_early
        self._hand.reset()
        self.steps_driven += 1
        return self._drive(view, expert, expert_action)

    def _release(self, phase: int) -> str:
        """Why the person lets go now ("" to go on driving)."""
        cfg = self.config
        advanced = phase - self._taken_at_phase
        if self._takeover_steps >= cfg.min_takeover_steps:
            if advanced >= cfg.release_phases:
                return "recovered"
            if advanced >= 1 and self._early:
                return "early"
        if phase != self._progress_phase:
            self._progress_phase, self._progress_steps = phase, self._takeover_steps
        if self._takeover_steps - self._progress_steps >= cfg.max_takeover_steps:
            return "gave_up"
        # The intervention switch ends a takeover once the device rests for hold_s; the person
        # knows it, and a hand held still that long has let go.
        if self._idle_steps * self.dt >= self.intervention.hold_s:
            return "idle"
        return ""

    def _drive(self, view, expert, expert_action: np.ndarray, hold: bool = False) -> np.ndarray:
        """The hand's action toward the expert's aim (``hold``: the hand still, the gripper
        as ``expert_action`` wants it)."""
        phase = getattr(expert, "phase", 0)
        if self.behaviour.replay_expert:
            self.hand_agreement.add(phase, expert_action, expert_action)
            return expert_action
        action = self._hand.command(view, expert.aim, expert_action, hold=hold)
        self.hand_agreement.add(phase, action, expert_action)
        resting = np.all(np.abs(action[:6]) <= self.intervention.deadband) and action[6] == 0
        self._idle_steps = self._idle_steps + 1 if resting else 0
        return action

    def resume(self, episodes: int, env_steps: int) -> None:
        """The person of a resumed run: ``episodes`` episodes and ``env_steps`` steps on duty
        already (what their attention and engagement depend on)."""
        self.episodes, self.session_steps = episodes - 1, env_steps

    def stats(self) -> dict[str, Any]:
        """What the person did over their lifetime (``mori eval RUN --human``)."""
        lat = np.asarray(self.latencies_s)
        return {
            "model": self.config.model,
            "takeovers": self.takeovers,
            "reasons": dict(self.reasons),
            "noticed": self.noticed,
            "missed": self.missed,
            "declined": self.declined,
            "releases": dict(self.releases),
            "steps_driven": self.steps_driven,
            "hand_vs_expert": self.hand_agreement.summary(),
            "steps_watched": self.session_steps,
            "latency_s": {
                "mean": float(lat.mean()) if lat.size else None,
                "p10": float(np.percentile(lat, 10)) if lat.size else None,
                "p50": float(np.percentile(lat, 50)) if lat.size else None,
                "p90": float(np.percentile(lat, 90)) if lat.size else None,
            },
        }

    def _forget_what_it_saw(self) -> None:
        self._tcp_history.clear()
        self._drift = self._wrong_gripper = 0

    def message(self, action: np.ndarray | None) -> SpacemouseMsg:
        """The spacemouse message that commands ``action`` (None: the device at rest)."""
        self.seq += 1
        return action_message(action, self.intervention, self.source, self.seq)

    def publish(self, env, proposal: np.ndarray) -> tuple[int, int]:
        """Decide and publish one message; returns (source, seq) for the receiver to await."""
        msg = self.message(self.decide(env, proposal))
        self._pub.put(msg.encode())
        return self.source, msg.seq

    def close(self) -> None:
        self._pub.undeclare()
