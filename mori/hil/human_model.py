"""How a person at a 6-D spacemouse behaves: the numbers of the simulated human's presets.

The simulated human (:mod:`mori.hil.sim_human`) judges when the policy is failing; this module
says what a person does about it. Three presets:

- ``oracle``: notices every failure at once and sends the scripted expert's own actions (the
  project's first simulated human, kept for comparison);
- ``operator``: a trained operator who watches the robot with a hand on the device;
- ``novice``: a first-time user.

A person (i) notices a failure with a probability that falls over the session (vigilance) and
reacts after a skewed, random latency; (ii) corrects by aiming the hand at where the robot
should go, as a delayed proportional controller on what it saw (McRuer's crossover model for a
rate-controlled element), with signal-dependent motor noise, a slow drift, cross-talk between
the device's axes, limited precision and the device's dead-band; the gripper through buttons,
with their own latency, waiting to see the fingers close or open before going on; (iii) lets
go once the failed sub-goal looks done, sometimes a sub-goal too early; (iv) steps in less
often as training goes on. Each number's source is in ``docs/interventions.md`` ("The
simulated human's numbers").
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from mori.errors import ConfigError
from mori.policies.gripper import command_to_mode, mode_to_command
from mori.tasks.base import ACTION_ROTATION, ACTION_TRANSLATION, Aim, SimView, rotation_to_down

MODELS = ("oracle", "operator", "novice")
FINGERS_SETTLED = 0.001
"""m the finger opening may change in one step and still look at rest (moving, the Hand's
fingers cover 1 cm a step)."""
FINGERS_REST_S = 0.2
"""How long the fingers must look at rest, after the last press, before the person goes on,
s (the gripper answers a press a step late: a person sees that it has begun to move)."""


@dataclass(frozen=True)
class HumanBehaviour:
    """What one kind of person does once the judge says the policy is failing."""

    replay_expert: bool = False
    """Send the scripted expert's actions themselves (the oracle); the fields of the hand
    below are then unused."""
    # -- noticing and reacting --
    reaction_mean_s: float = 1.0
    """Mean time from a visible failure to the hand on the device, s (log-normal)."""
    reaction_sd_s: float = 0.35
    attention_start: float = 0.95
    """Probability of noticing a failure at the start of a session."""
    attention_end: float = 0.85
    """... after a long one (vigilance decrement toward this level)."""
    attention_tau_s: float = 1800.0
    """Time constant of the decrement, s of the session (the robot's time)."""
    miss_recheck_s: float = 2.0
    """A missed failure goes unnoticed this long before the person may notice it again."""
    # -- the hand --
    gain: float = 0.35
    """Fraction of the seen position error commanded per 0.1 s step (crossover gain)."""
    delay_s: float = 0.2
    """Effective perception-action delay: the hand acts on what was seen this long ago."""
    precision_m: float = 0.004
    """Position error the person takes as "there" and stops pushing at (scaled down where the
    expert moves slower than its full step: the person aims finer there)."""
    rotation_precision: float = 0.08
    """rad of orientation error the person lets be; beyond it the hand turns the cap too."""
    motor_noise: float = 0.1
    """SD of a deflection per unit of deflection (signal-dependent noise)."""
    remnant: float = 0.02
    """SD of the deflection added whatever it is (the operator's remnant), full scale = 1."""
    drift_sd: float = 0.04
    """Stationary SD of a slow bias in every axis of the deflection, full scale = 1."""
    drift_tau_s: float = 2.0
    """Correlation time of that bias, s."""
    crosstalk: float = 0.1
    """Fraction of a translation push that leaks into a rotation of the cap."""
    button_mean_s: float = 0.5
    """Mean time from "the gripper should close/open now" to the button press, s."""
    button_sd_s: float = 0.15
    button_press_s: float = 0.3
    """How long a button is held down."""
    # -- letting go --
    release_early: float = 0.2
    """Probability of letting go once one sub-goal looks recovered, instead of the
    configured ``release_phases``."""
    # -- the budget --
    max_takeovers_per_episode: int = 4
    """A person steps in at most this often in one episode (0: no limit)."""
    engagement_half_life: float = 150.0
    """Episodes after which the person steps in for half of the (non-safety) failures they
    notice (0: never less)."""
    engagement_floor: float = 0.3
    """The share of noticed failures the person still steps in for late in training."""

    def __post_init__(self) -> None:
        probabilities = ("attention_start", "attention_end", "release_early", "engagement_floor")
        bad = [k for k in probabilities if not 0.0 <= getattr(self, k) <= 1.0]
        if bad:
            raise ConfigError(f"human: {', '.join(bad)} must be in [0, 1]")
        numbers = [f.name for f in dataclasses.fields(self) if f.type in ("float", float)]
        bad = [k for k in numbers if not math.isfinite(getattr(self, k)) or getattr(self, k) < 0]
        if bad:
            raise ConfigError(f"human: {', '.join(bad)} must be finite and >= 0")
        if not self.replay_expert and not 0.0 < self.gain <= 1.0:
            raise ConfigError("human: gain must be in (0, 1]")
        if self.attention_tau_s <= 0 or self.drift_tau_s <= 0:
            raise ConfigError("human: attention_tau_s and drift_tau_s must be > 0")
        if self.max_takeovers_per_episode < 0:
            raise ConfigError("human: max_takeovers_per_episode must be >= 0")


PRESETS: dict[str, HumanBehaviour] = {
    "oracle": HumanBehaviour(
        replay_expert=True,
        reaction_mean_s=0.0,
        reaction_sd_s=0.0,
        attention_start=1.0,
        attention_end=1.0,
        miss_recheck_s=0.0,
        button_mean_s=0.0,
        button_sd_s=0.0,
        release_early=0.0,
        max_takeovers_per_episode=0,
        engagement_half_life=0.0,
        engagement_floor=1.0,
    ),
    "operator": HumanBehaviour(),
    "novice": HumanBehaviour(
        reaction_mean_s=1.5,
        reaction_sd_s=0.6,
        attention_start=0.85,
        attention_end=0.7,
        attention_tau_s=1200.0,
        miss_recheck_s=3.0,
        gain=0.3,
        delay_s=0.3,
        precision_m=0.006,
        rotation_precision=0.12,
        motor_noise=0.2,
        remnant=0.04,
        drift_sd=0.08,
        crosstalk=0.25,
        button_mean_s=0.8,
        button_sd_s=0.3,
        release_early=0.4,
        max_takeovers_per_episode=3,
        engagement_half_life=100.0,
        engagement_floor=0.2,
    ),
}


def lognormal_latency(rng: np.random.Generator, mean_s: float, sd_s: float) -> float:
    """A latency, s, log-normal with the given mean and SD (0 if the mean is 0)."""
    if mean_s <= 0:
        return 0.0
    if sd_s <= 0:
        return mean_s
    sigma2 = math.log1p((sd_s / mean_s) ** 2)
    return float(rng.lognormal(math.log(mean_s) - 0.5 * sigma2, math.sqrt(sigma2)))


def attention(b: HumanBehaviour, session_s: float) -> float:
    """Probability of noticing a failure after ``session_s`` seconds on duty."""
    return b.attention_end + (b.attention_start - b.attention_end) * math.exp(
        -session_s / b.attention_tau_s
    )


def engagement(b: HumanBehaviour, episode: int) -> float:
    """Share of the noticed (non-safety) failures the person steps in for in ``episode``."""
    if b.engagement_half_life <= 0:
        return 1.0
    return b.engagement_floor + (1.0 - b.engagement_floor) * 0.5 ** (
        episode / b.engagement_half_life
    )


class Hand:
    """A person's hand on the spacemouse: from where the robot should go to a 7-D action.

    ``command`` is called once per step while the person drives. Translation is
    ``gain * (aim - tcp)`` as seen ``delay_s`` ago, in action units (2 cm per unit), capped at
    the expert's own per-step limit toward that aim, pushed at least past the dead-band while
    the error exceeds ``precision_m`` (times that limit over the full step), and zero (the
    hand still) once within it. Rotation
    follows the same law once the orientation error exceeds ``rotation_precision``. Then
    motor noise (SD ``motor_noise`` x |deflection| + ``remnant``), a slow Ornstein-Uhlenbeck
    drift and cross-talk from translation into rotation; full deflection saturates at 1. The
    gripper: when the wanted mode changes, the button is pressed after a log-normal latency
    for ``button_press_s``, then released (hold). While a press is pending or held, or the
    fingers still move, the person waits (:meth:`waiting`): a person lifts what they see
    held, not what a clock says should be by now."""

    def __init__(
        self, behaviour: HumanBehaviour, rng: np.random.Generator, deadband: float, dt: float
    ) -> None:
        self.b, self.rng, self.deadband, self.dt = behaviour, rng, deadband, dt
        self.delay_steps = round(behaviour.delay_s / dt)
        # A person's own, fixed habit of tilting the cap while pushing it sideways.
        self.crosstalk = behaviour.crosstalk * rng.normal(0.0, 1.0 / math.sqrt(3.0), (3, 3))
        self.drift = np.zeros(6)
        self.reset()

    def reset(self) -> None:
        """A new takeover: nothing seen yet, no button pending (the drift persists)."""
        self._seen: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.delay_steps + 1)
        self._mode = 0.0
        self._wanted = None
        self._press_in = -1
        self._pressing = 0
        self._width: float | None = None
        self._at_rest = self.rest_steps = max(1, round(FINGERS_REST_S / self.dt))

    def waiting(self, view: SimView) -> bool:
        """Whether the person waits on the gripper this step: a button press pending or held,
        or the fingers not yet at rest (changed by at most ``FINGERS_SETTLED`` a step) for
        ``FINGERS_REST_S`` since. Called once a step, before :meth:`command`: it also keeps
        the wanted button down while the fingers move."""
        last, self._width = self._width, float(view.gripper_width)
        if self.b.replay_expert:
            return False
        moving = last is not None and abs(self._width - last) > FINGERS_SETTLED
        if moving and self._wanted and self._press_in < 0:
            # The button stays down while the fingers move (a button is input: the switch
            # keeps the intervention on while the person waits).
            self._pressing = max(self._pressing, 1)
        pressing = self._press_in >= 0 or self._pressing > 0
        self._at_rest = 0 if moving or pressing else self._at_rest + 1
        return self._at_rest < self.rest_steps

    def _gripper(self, wanted: float) -> float:
        """The button command (-1 close, +1 open, 0 none) for the wanted gripper command."""
        b = self.b
        # The command the wanted mode executes: -1 close (left button), +1 open (right), 0 hold.
        mode = float(mode_to_command(command_to_mode(wanted)))
        if self._wanted is None:
            # Taking over: the hand goes to the buttons as it goes to the cap.
            self._wanted = mode
            self._press_in = 0 if mode else -1
        elif mode != self._wanted:
            self._wanted = mode
            latency = lognormal_latency(self.rng, b.button_mean_s, b.button_sd_s)
            self._press_in = round(latency / self.dt) if mode else -1
        if self._press_in == 0:
            self._pressing = max(1, round(b.button_press_s / self.dt))
        if self._press_in >= 0:
            self._press_in -= 1
        if self._pressing > 0:
            self._pressing -= 1
            return self._wanted
        return 0.0

    def command(
        self, view: SimView, aim: Aim | None, expert_action: np.ndarray, hold: bool = False
    ) -> np.ndarray:
        """The 7-D action this step; ``hold``: the person sees as ever but holds the cap still
        (waiting on the gripper), the buttons as the gripper wants."""
        b = self.b
        if aim is None:
            # The expert's step is no move toward a point (it waits): the person holds still.
            error, rot_error = np.zeros(3), np.zeros(3)
            cap, grip = 1.0, float(expert_action[6])
        else:
            error = aim.position - view.tcp_pos
            rot_error = rotation_to_down(view, aim.yaw)
            cap, grip = min(1.0, aim.max_step / ACTION_TRANSLATION), aim.grip
        self._seen.append((error, rot_error))
        seen_error, seen_rot = self._seen[0]  # the oldest: what was seen delay_s ago
        if hold:
            seen_error, seen_rot = np.zeros(3), np.zeros(3)
        u = np.zeros(6)
        # Where the expert moves carefully the person does too, and aims finer (Fitts: a
        # smaller target, a slower approach).
        if np.linalg.norm(seen_error) > b.precision_m * cap:
            u[:3] = np.clip(b.gain * seen_error / ACTION_TRANSLATION, -cap, cap)
            # A push the device would not pass is no push: the person presses past the band.
            peak = np.max(np.abs(u[:3]))
            floor = min(cap, self.deadband + 0.05)
            if peak < floor:
                u[:3] *= floor / peak
        if np.linalg.norm(seen_rot) > b.rotation_precision:
            u[3:] = np.clip(b.gain * seen_rot / ACTION_ROTATION, -1.0, 1.0)
        pushing = np.abs(u) > 0
        u += self.rng.normal(0.0, 1.0, 6) * (b.motor_noise * np.abs(u) + b.remnant) * pushing
        # The drift: a slow bias of the resting hand, felt only while it pushes the cap.
        keep = math.exp(-self.dt / b.drift_tau_s)
        self.drift = keep * self.drift + b.drift_sd * math.sqrt(1 - keep**2) * self.rng.normal(
            0.0, 1.0, 6
        )
        if np.any(pushing):
            u += self.drift
            u[3:] += self.crosstalk @ u[:3]
        action = np.zeros(7)
        action[:6] = np.clip(u, -1.0, 1.0)
        action[6] = self._gripper(grip)
        return action


def resolve(model: str, overrides: dict[str, object]) -> HumanBehaviour:
    """The preset ``model`` with the given fields replaced (the config's non-None values)."""
    if model not in PRESETS:
        raise ConfigError(f"human.model must be one of {', '.join(MODELS)}, got {model!r}")
    known = {f.name for f in dataclasses.fields(HumanBehaviour)}
    unknown = set(overrides) - known
    if unknown:
        raise ConfigError(f"unknown human behaviour keys: {', '.join(sorted(unknown))}")
    return dataclasses.replace(PRESETS[model], **overrides)
