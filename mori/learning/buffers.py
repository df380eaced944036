"""Transitions and the three buffers of MoRI's Stage II, with their sampling.

- D_demo: offline demonstrations, joined by every human-intervention transition.
- D_success: D_demo plus the transitions of successful online episodes.
- D_replay: every online transition, the policy's and the human's.

Batches: D_bc is half D_success, half D_demo; D_rl is half D_replay, half D_demo. Every
transition is stored with its own next observation, so a buffer never stitches the end of one
intervention segment to the start of another.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mori.errors import ConfigError

HUMAN = -1
"""``Transition.expert`` of an action the human (or a scripted demonstrator) executed."""


@dataclass(frozen=True)
class Transition:
    """One environment step, as the learner stores it."""

    obs: np.ndarray
    """(obs_dim,) flattened state observation."""
    action: np.ndarray
    """(action_dim,) executed action, normalised to [-1, 1], gripper dimension included."""
    reward: float
    next_obs: np.ndarray
    done: bool
    """The episode reached a terminal state (success or failure): no bootstrapping past it."""
    intervened: bool = False
    """A human's correction (input given, executed instead of the policy's action): it joins
    D_demo. A human step without input (the intervention switch holding the arm still) has
    ``expert == HUMAN`` and ``intervened`` False: D_replay only."""
    expert: int = HUMAN
    """Who chose the action: -1 the human or demonstrator, 0 the BC expert, 1 the RL expert."""
    images: np.ndarray | None = None
    """(cameras, H, W, 3) uint8, or None."""
    next_images: np.ndarray | None = None
    mc_return: float = 0.0
    """Discounted return from this step to the end of its episode (Cal-QL's reference value)."""
    label: np.ndarray | None = None
    """The action BC imitates where it differs from the executed ``action`` (a DART
    demonstration: noise was executed, the demonstrator's clean action is the label); None:
    ``action`` itself."""


def with_mc_returns(episode: list[Transition], discount: float) -> list[Transition]:
    """``episode`` with each step's discounted reward-to-go filled in."""
    out, g = [], 0.0
    for t in reversed(episode):
        g = t.reward + discount * g
        out.append(dataclasses.replace(t, mc_return=g))
    return out[::-1]


class ReplayBuffer:
    """A ring of individually stored transitions in preallocated arrays."""

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        action_dim: int,
        image_shape: tuple[int, ...] | None = None,
    ) -> None:
        if capacity < 1:
            raise ConfigError("capacity must be >= 1")
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.label = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.mc_return = np.zeros(capacity, np.float32)
        self.intervened = np.zeros(capacity, bool)
        self.expert = np.zeros(capacity, np.int8)
        self.uid = np.zeros(capacity, np.uint32)
        """Each row's transition id: its serial number in :class:`MoRIBuffers` (the same in
        every buffer it joined), which fixes its BC bootstrap membership."""
        self.images = self.next_images = None
        if image_shape is not None:
            self.images = np.zeros((capacity, *image_shape), np.uint8)
            self.next_images = np.zeros((capacity, *image_shape), np.uint8)
        self.size = 0
        self.cursor = 0
        self.added = 0

    def __len__(self) -> int:
        return self.size

    def add(self, t: Transition, uid: int | None = None) -> None:
        """Store ``t``; ``uid`` is its transition id (default: this buffer's serial number)."""
        i = self.cursor
        self.uid[i] = (self.added if uid is None else uid) & 0xFFFFFFFF
        self.obs[i] = t.obs
        self.action[i] = t.action
        self.label[i] = t.action if t.label is None else t.label
        self.reward[i] = t.reward
        self.next_obs[i] = t.next_obs
        self.done[i] = float(t.done)
        self.mc_return[i] = t.mc_return
        self.intervened[i] = t.intervened
        self.expert[i] = t.expert
        if self.images is not None:
            if t.images is None or t.next_images is None:
                raise ConfigError("this buffer stores images: the transition has none")
            self.images[i] = t.images
            self.next_images[i] = t.next_images
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.added += 1

    def sample_indices(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.size == 0:
            raise ConfigError("cannot sample from an empty buffer")
        return rng.integers(0, self.size, n)

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        out = {
            "obs": self.obs[idx],
            "action": self.action[idx],
            "label": self.label[idx],
            "reward": self.reward[idx],
            "next_obs": self.next_obs[idx],
            "done": self.done[idx],
            "mc_return": self.mc_return[idx],
            "uid": self.uid[idx],
            "intervened": self.intervened[idx],
        }
        if self.images is not None:
            out["images"] = self.images[idx]
            out["next_images"] = self.next_images[idx]
        return out

    def state_dict(self) -> dict[str, np.ndarray]:
        """The filled rows only (a ring fills from row 0, so they are rows ``[:size]``)."""
        n = self.size
        d = {
            "obs": self.obs[:n],
            "action": self.action[:n],
            "label": self.label[:n],
            "reward": self.reward[:n],
            "next_obs": self.next_obs[:n],
            "done": self.done[:n],
            "mc_return": self.mc_return[:n],
            "intervened": self.intervened[:n],
            "expert": self.expert[:n],
            "uid": self.uid[:n],
            "meta": np.array([self.size, self.cursor, self.added, self.capacity]),
        }
        if self.images is not None:
            d["images"], d["next_images"] = self.images[:n], self.next_images[:n]
        return d

    def check_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Raise ConfigError unless ``d`` is a state of this buffer (before anything changes)."""
        required = ["meta", "obs", "action", "reward", "next_obs", "done", "intervened", "expert"]
        if self.images is not None:
            required += ["images", "next_images"]
        missing = [k for k in required if k not in d]
        if missing:
            raise ConfigError(f"the buffer state lacks {missing}")
        if np.shape(d["meta"]) != (4,):
            raise ConfigError("the buffer state's meta is not (size, cursor, added, capacity)")
        size, cursor, _added, capacity = (int(v) for v in d["meta"])
        if capacity != self.capacity or not 0 <= size <= capacity or not 0 <= cursor < capacity:
            raise ConfigError("checkpointed buffer does not match this buffer's capacity")
        for key in [*required[1:], "label", "mc_return", "uid"]:
            if key in d and np.shape(d[key]) != (size, *getattr(self, key).shape[1:]):
                raise ConfigError(
                    f"checkpointed buffer's {key!r} is {np.shape(d[key])}, this buffer holds "
                    f"{(size, *getattr(self, key).shape[1:])}"
                )

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.check_state_dict(d)
        size, cursor, added, _capacity = (int(v) for v in d["meta"])
        for key in ("obs", "action", "reward", "next_obs", "done", "intervened", "expert"):
            getattr(self, key)[:size] = d[key]
        self.mc_return[:size] = d.get("mc_return", 0.0)
        self.label[:size] = d.get("label", d["action"])  # checkpoints from before labels
        # Checkpoints from before transition ids: the row index (fixed from here on).
        self.uid[:size] = d["uid"] if "uid" in d else np.arange(size, dtype=np.uint32)
        if self.images is not None:
            self.images[:size] = d["images"]
            self.next_images[:size] = d["next_images"]
        self.size, self.cursor, self.added = size, cursor, added


def lagged_labels(episode: list[Transition], lag: int) -> list[np.ndarray | None]:
    """What BC imitates at each step of ``episode`` when a person's action answers what they
    saw ``lag`` steps before (their perception-action delay): at a correction, the person's
    executed action ``lag`` steps later, while the same takeover goes on (the person's steps
    with the device at rest count); None where the takeover ends sooner (the answer to that
    state was never given: not imitated). Other steps, and every step with ``lag == 0``, keep
    their own label (or executed action). The later step counts with its own label where it
    has one (a person's hold labelled with the command it kept).

    Imitating the executed action as it is pairs each state with the answer to an older
    one: a delayed proportional hand, copied onto the present state, overshoots."""
    own = [t.action if t.label is None else t.label for t in episode]
    if lag == 0:
        return own
    out: list[np.ndarray | None] = list(own)
    for i, t in enumerate(episode):
        if not t.intervened:
            continue
        j = i + lag
        # The same takeover: the person's steps, holding the device still included.
        inside = j < len(episode) and all(u.expert == HUMAN for u in episode[i + 1 : j + 1])
        out[i] = own[j] if inside else None
    return out


def concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


class MoRIBuffers:
    """D_demo, D_success and D_replay, with the paper's routing and the paper's two samplers."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        demo_capacity: int = 50_000,
        success_capacity: int = 200_000,
        replay_capacity: int = 200_000,
        image_shape: tuple[int, ...] | None = None,
        assisted_successes: bool = True,
        imitate_corrections: bool = True,
        correction_lag_steps: int = 0,
    ) -> None:
        if correction_lag_steps < 0:
            raise ConfigError("correction_lag_steps must be >= 0")
        self.correction_lag_steps = correction_lag_steps
        """A person's action answers what they saw this many steps before: an imitated
        correction is labelled with the person's action that many steps later in the same
        takeover (0: its own action, the paper's reading); see :func:`lagged_labels`."""
        self.assisted_successes = assisted_successes
        """A success with interventions adds the policy's own steps to D_success (False: only
        a success no person stepped into does)."""
        self.imitate_corrections = imitate_corrections
        """Interventions go to D_demo and D_success, imitated (the paper); False: to D_replay
        only, for the critic, a probe of what a person's corrections teach the BC expert."""
        self.demo = ReplayBuffer(demo_capacity, obs_dim, action_dim, image_shape)
        self.success = ReplayBuffer(success_capacity, obs_dim, action_dim, image_shape)
        self.replay = ReplayBuffer(replay_capacity, obs_dim, action_dim, image_shape)
        self.offline_demo_transitions = 0
        self.intervention_transitions = 0
        self.autonomous_success_transitions = 0
        self.transitions = 0
        """Transitions routed so far: the next one's id (``ReplayBuffer.uid``)."""

    def _next_uid(self) -> int:
        uid = self.transitions
        self.transitions += 1
        return uid

    def add_demonstration(self, episode: list[Transition]) -> None:
        """An offline demonstration: into D_demo and D_success."""
        for t in episode:
            uid = self._next_uid()
            self.demo.add(t, uid)
            self.success.add(t, uid)
        self.offline_demo_transitions += len(episode)

    def add_online_episode(self, episode: list[Transition], success: bool) -> None:
        """Route an online episode: all of it to D_replay, its interventions to D_demo (and so
        D_success), and, if it succeeded, the policy's own steps to D_success. The human's
        steps that are not corrections (the device at rest while the switch holds) go to
        D_replay only: they are what happened, not what to imitate. Without
        ``assisted_successes``, a success a person stepped into adds only its interventions;
        without ``imitate_corrections``, interventions too stay in D_replay alone."""
        assisted = any(t.expert == HUMAN for t in episode)
        own_steps_succeeded = success and (self.assisted_successes or not assisted)
        labels = lagged_labels(episode, self.correction_lag_steps)
        for t, label in zip(episode, labels, strict=True):
            uid = self._next_uid()
            self.replay.add(t, uid)
            if t.intervened:
                self.intervention_transitions += 1
                if self.imitate_corrections and label is not None:
                    imitated = dataclasses.replace(t, label=label)
                    self.demo.add(imitated, uid)
                    self.success.add(imitated, uid)
            elif own_steps_succeeded and t.expert != HUMAN:
                self.success.add(t, uid)
                self.autonomous_success_transitions += 1

    def _half_half(self, a: ReplayBuffer, b: ReplayBuffer, rng, n: int) -> dict[str, np.ndarray]:
        if len(a) == 0:
            return b.gather(b.sample_indices(rng, n))
        half = n // 2
        return concat(
            [a.gather(a.sample_indices(rng, half)), b.gather(b.sample_indices(rng, n - half))]
        )

    def sample_bc(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        """D_bc: uniform, half from D_success and half from D_demo."""
        return self._half_half(self.success, self.demo, rng, n)

    def sample_rl(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        """D_rl: half from D_replay and half from D_demo (all D_demo while D_replay is empty)."""
        return self._half_half(self.replay, self.demo, rng, n)

    def sample_demo(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        return self.demo.gather(self.demo.sample_indices(rng, n))

    def ratios(self) -> dict[str, float | None]:
        """The paper's buffer metrics, relative to the replay buffer's size.

        demo_ratio: (offline demonstration + intervention transitions) / |D_replay|;
        auto_success_ratio: autonomous transitions of successful episodes / |D_replay|.
        Both are undefined (None) while the replay buffer is empty (after Stage I alone).
        """
        n = self.replay.added
        if n == 0:
            return {"demo_ratio": None, "auto_success_ratio": None}
        return {
            "demo_ratio": (self.offline_demo_transitions + self.intervention_transitions) / n,
            "auto_success_ratio": self.autonomous_success_transitions / n,
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        out = {}
        for name in ("demo", "success", "replay"):
            for k, v in getattr(self, name).state_dict().items():
                out[f"{name}/{k}"] = v
        out["counters"] = np.array(
            [
                self.offline_demo_transitions,
                self.intervention_transitions,
                self.autonomous_success_transitions,
                self.transitions,
            ]
        )
        return out

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Load ``d`` (a :meth:`state_dict`); a ConfigError leaves the buffers as they were."""
        parts = {}
        for name in ("demo", "success", "replay"):
            prefix = f"{name}/"
            parts[name] = {k[len(prefix) :]: v for k, v in d.items() if k.startswith(prefix)}
            getattr(self, name).check_state_dict(parts[name])
        if "counters" not in d or np.shape(d["counters"]) not in ((3,), (4,)):
            raise ConfigError("the buffers' state lacks its counters")
        for name, part in parts.items():
            getattr(self, name).load_state_dict(part)
        counters = [int(v) for v in d["counters"]]
        if len(counters) == 3:  # from before transition ids: ids continue past every row
            counters.append(sum(len(getattr(self, n)) for n in ("demo", "success", "replay")))
        (
            self.offline_demo_transitions,
            self.intervention_transitions,
            self.autonomous_success_transitions,
            self.transitions,
        ) = counters
