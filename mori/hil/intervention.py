"""Human interventions: a spacemouse stream over Zenoh takes over the policy's action.

The receiver polls a Zenoh ring channel (no Python callbacks on Zenoh threads), decodes and
validates every message (:mod:`mori.net.codec`) and keeps the newest accepted one. The switch
turns that into an intervention: input above the dead-band (or a gripper button) starts one, it
lasts while input continues and for ``hold_s`` after it stops, and it ends at once when the
stream is lost (no accepted message for ``stream_timeout_s``). The gymnasium wrapper executes the
human's action instead of the policy's while an intervention is active and reports, per step,
``info["intervened"]`` (the human's action was executed), ``info["human_input"]`` (and the
device was moved or a button pressed: a correction the learner may learn from, unlike the
device at rest during ``hold_s``, which only holds the arm still), ``info["executed_action"]``,
``info["policy_action"]`` and ``info["intervention_event"]`` (for the episode log: "start",
"start:<why>" when a simulated person took over, or "end:<why>", released or stream_lost).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import zenoh

from mori.errors import ConfigError
from mori.net.codec import (
    BUTTON_CLOSE,
    BUTTON_OPEN,
    DecodeError,
    SpacemouseMsg,
    decode_spacemouse,
    spacemouse_key,
)

REJECT_REASONS = ("malformed", "version", "nonfinite", "range", "stale", "replayed")


@dataclass(frozen=True)
class InterventionConfig:
    name: str = "default"
    """Spacemouse name: the key expression is ``mori/spacemouse/<name>/twist``."""
    deadband: float = 0.05
    """Twist components at or below this are zero; input is active when one is above it."""
    hold_s: float = 0.8
    """The intervention continues this long (environment clock) after input stops. Longer
    than a person takes from the cap to a button: with 0.3 s (the default before) every press
    after a log-normal 0.5 s latency (the operator's; p90 0.7 s) ended the takeover first, and
    the policy acted at the grasp (docs/interventions.md, "The switch and the buttons")."""
    stream_timeout_s: float = 0.25
    """No accepted message for this long (wall clock): the publisher is gone, the intervention
    ends at once."""
    max_age_s: float | None = 0.5
    """A message stamped longer ago than this (receiver's Unix clock) is stale and refused;
    None turns the check off (publisher and receiver clocks not synchronised)."""
    translation_gain: float = 1.0
    """Action units per unit of twist (1 = full deflection commands the largest step)."""
    rotation_gain: float = 1.0
    person_time_steps: int = 0
    """Each step a person drives lengthens the episode's step limit by one, by at most this
    many steps (0: the person's steps count against the limit as the policy's do). The limits
    were set for the scripted expert; a person through the device takes 1.6-2.6x its steps
    (docs/interventions.md, "Can the person do the task at all?") and runs out of time
    finishing what the policy left. Evaluation is autonomous, so it keeps the task's limit.
    Needs an environment with an ``extra_steps`` attribute (both FR3 environments)."""

    def __post_init__(self) -> None:
        if self.person_time_steps < 0:
            raise ConfigError(f"person_time_steps must be >= 0, got {self.person_time_steps}")
        if not 0.0 <= self.deadband < 1.0:
            raise ConfigError(f"deadband must be in [0, 1), got {self.deadband}")
        if self.hold_s < 0 or self.stream_timeout_s <= 0:
            raise ConfigError("hold_s >= 0 and stream_timeout_s > 0 are required")
        if self.max_age_s is not None and self.max_age_s <= 0:
            raise ConfigError("max_age_s must be positive or None")


@dataclass
class _SourceState:
    """What the receiver remembers of one publisher (one source id)."""

    seen: deque[tuple[float, int]] = field(default_factory=deque)
    """(receive time, seq) of its accepted messages in the replay window, oldest first."""
    seqs: set[int] = field(default_factory=set)
    """The sequence numbers in ``seen``."""
    highest: int = -1
    last_accepted: float = -np.inf


class SpacemouseReceiver:
    """Polls, validates and counts spacemouse messages; keeps the newest accepted one.

    Replays: a message is refused as ``replayed`` if the same (source, seq) was accepted within
    the replay window (``2 * max_age_s``, or ``REPLAY_WINDOW_S`` with the age check off);
    older ones are refused as ``stale`` by their stamp. There is no "sequence numbers only
    rise" rule: on a channel anyone on the network can publish to, one message with a high
    number under a device's source id would make every later real input a "replay" and lock
    the person out. A restarted publisher draws a new source id (the spacemouse node does) or,
    with the same id, is accepted at once unless it repeats a number of the last window.
    The state is bounded: ``MAX_SOURCES`` sources (the least recently accepted is forgotten,
    counted as ``evicted``), ``MAX_SEEN`` numbers each.
    """

    REPLAY_WINDOW_S = 2.0
    MAX_SOURCES = 16
    MAX_SEEN = 4096

    def __init__(
        self, session: zenoh.Session, config: InterventionConfig, *, capacity: int = 256
    ) -> None:
        self.config = config
        self._sub = session.declare_subscriber(
            spacemouse_key(config.name), zenoh.handlers.RingChannel(capacity)
        )
        self.counters: dict[str, int] = {
            "accepted": 0,
            **dict.fromkeys(REJECT_REASONS, 0),
            "gaps": 0,
            "late": 0,
            "evicted": 0,
        }
        self.latest: SpacemouseMsg | None = None
        self.latest_received = -np.inf
        """time.monotonic() when ``latest`` was accepted."""
        self._sources: dict[int, _SourceState] = {}
        age = config.max_age_s
        self.replay_window_s = 2 * age if age is not None else self.REPLAY_WINDOW_S

    def accept(self, data: bytes, now_unix: float | None = None) -> SpacemouseMsg | None:
        """Validate one payload; returns it if accepted, else counts the reason."""
        try:
            msg = decode_spacemouse(data)
        except DecodeError as exc:
            self.counters[exc.reason] += 1
            return None
        age = (time.time() if now_unix is None else now_unix) - msg.stamp
        if self.config.max_age_s is not None and abs(age) > self.config.max_age_s:
            self.counters["stale"] += 1
            return None
        now = time.monotonic()
        src = self._source(msg.source, now)
        if msg.seq in src.seqs:
            self.counters["replayed"] += 1
            return None
        if src.highest >= 0 and msg.seq > src.highest + 1:
            self.counters["gaps"] += msg.seq - src.highest - 1
        src.highest = max(src.highest, msg.seq)
        src.seen.append((now, msg.seq))
        src.seqs.add(msg.seq)
        if len(src.seen) > self.MAX_SEEN:
            src.seqs.discard(src.seen.popleft()[1])
        src.last_accepted = now
        self.counters["accepted"] += 1
        self.latest, self.latest_received = msg, now
        return msg

    def _source(self, source: int, now: float) -> _SourceState:
        """The source's state, its window pruned; a new one (evicting the least recently
        accepted source when full) for an unknown id."""
        src = self._sources.get(source)
        if src is None:
            if len(self._sources) >= self.MAX_SOURCES:
                oldest = min(self._sources, key=lambda k: self._sources[k].last_accepted)
                del self._sources[oldest]
                self.counters["evicted"] += 1
            src = self._sources[source] = _SourceState()
        while src.seen and now - src.seen[0][0] > self.replay_window_s:
            src.seqs.discard(src.seen.popleft()[1])
        return src

    def poll(self, *, until: tuple[int, int] | None = None, timeout_s: float = 1.0) -> None:
        """Drain the channel. With ``until=(source, seq)``, first wait (up to ``timeout_s``) for
        that message to be accepted: a simulated publisher in the same loop uses it so simulated
        time does not run ahead of the transport."""
        deadline = time.monotonic() + timeout_s
        while True:
            sample = self._sub.try_recv()
            while sample is not None:
                self.accept(sample.payload.to_bytes())
                sample = self._sub.try_recv()
            src = None if until is None else self._sources.get(until[0])
            if until is None or (src is not None and until[1] in src.seqs):
                return
            if time.monotonic() > deadline:
                self.counters["late"] += 1
                return
            time.sleep(0)

    def live(self) -> bool:
        return time.monotonic() - self.latest_received <= self.config.stream_timeout_s

    def close(self) -> None:
        self._sub.undeclare()


def twist_to_action(msg: SpacemouseMsg, config: InterventionConfig) -> np.ndarray:
    """The 7-D environment action a spacemouse message commands (dead-band applied)."""
    t = msg.twist_array
    t[np.abs(t) <= config.deadband] = 0.0
    a = np.zeros(7)
    a[:3] = np.clip(config.translation_gain * t[:3], -1, 1)
    a[3:6] = np.clip(config.rotation_gain * t[3:], -1, 1)
    close, open_ = bool(msg.buttons & BUTTON_CLOSE), bool(msg.buttons & BUTTON_OPEN)
    a[6] = -1.0 if close and not open_ else 1.0 if open_ and not close else 0.0
    return a


def input_active(msg: SpacemouseMsg, config: InterventionConfig) -> bool:
    return bool(msg.buttons) or bool(np.any(np.abs(msg.twist_array) > config.deadband))


@dataclass
class InterventionSwitch:
    """When the human's action replaces the policy's (see the module docstring)."""

    config: InterventionConfig
    active: bool = False
    last_input: float = -np.inf
    started: int = 0
    steps: int = 0
    input: bool = False
    """The latest message is input (above the dead-band or a button), not the device at rest."""

    def update(self, receiver: SpacemouseReceiver, now: float) -> tuple[np.ndarray | None, str]:
        """(the human's action or None, event): event is "start", "end:<why>" or ""."""
        msg, live = receiver.latest, receiver.live()
        was, why = self.active, ""
        self.input = msg is not None and live and input_active(msg, self.config)
        if self.input:
            self.last_input = now
            self.active = True
        elif not live:
            self.active, why = False, "stream_lost"
        elif now - self.last_input > self.config.hold_s:
            self.active, why = False, "released"
        event = ""
        if self.active and not was:
            self.started += 1
            event = "start"
        elif was and not self.active:
            event = f"end:{why}"
        if not self.active:
            return None, event
        self.steps += 1
        return twist_to_action(msg, self.config), event

    def reset(self) -> None:
        self.active, self.input, self.last_input = False, False, -np.inf


class InterventionWrapper(gym.Wrapper):
    """Executes the spacemouse's action instead of the policy's while a human intervenes.

    ``human`` is an optional simulated person (:class:`mori.hil.sim_human.SimulatedHuman`) that
    publishes through the same Zenoh channel before each step; ``clock`` is the environment's
    time (simulated time in simulation; defaults to ``env.unwrapped.clock`` if it has one).
    """

    def __init__(
        self,
        env: gym.Env,
        receiver: SpacemouseReceiver,
        *,
        human: Any | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        super().__init__(env)
        self.receiver = receiver
        self.switch = InterventionSwitch(receiver.config)
        self.human = human
        self.clock = clock or getattr(env.unwrapped, "clock", time.monotonic)
        self.enabled = True
        """False: nobody may intervene (autonomous evaluation); the channel is not read."""
        self._step = 0
        if receiver.config.person_time_steps and not hasattr(env.unwrapped, "extra_steps"):
            raise ConfigError(
                f"intervention.person_time_steps needs an environment whose step limit can be "
                f"lengthened (an extra_steps attribute); {type(env.unwrapped).__name__} has none"
            )

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.switch.reset()
        self._step = 0
        if self.human is not None and self.enabled:
            self.human.reset(self.env.unwrapped, seed=kwargs.get("seed"))
        return obs, info

    def step(self, action):
        proposal = np.asarray(action, dtype=np.float32)
        human_action, event = None, ""
        if self.enabled:
            until = None
            if self.human is not None:
                until = self.human.publish(self.env.unwrapped, proposal)
            self.receiver.poll(until=until)
            human_action, event = self.switch.update(self.receiver, self.clock())
            if event == "start" and getattr(self.human, "last_reason", ""):
                event = f"start:{self.human.last_reason}"  # a simulated person says why
        executed = proposal if human_action is None else human_action.astype(np.float32)
        allowance = self.receiver.config.person_time_steps
        if human_action is not None and allowance:
            base = self.env.unwrapped
            base.extra_steps = min(allowance, base.extra_steps + 1)  # before the limit is judged
        obs, reward, terminated, truncated, info = self.env.step(executed)
        info["intervened"] = human_action is not None
        info["human_input"] = human_action is not None and self.switch.input
        info["executed_action"] = executed
        info["policy_action"] = proposal
        info["intervention_event"] = event
        info["step"] = self._step
        self._step += 1
        return obs, reward, terminated, truncated, info
