"""Transitions and the three buffers of MoRI's Stage II, with their sampling.

- D_demo: offline demonstrations, joined by every human-intervention transition.
- D_success: D_demo plus the transitions of successful online episodes.
- D_replay: every online transition, the policy's and the human's.

Batches: D_bc is half D_success, half D_demo; D_rl is half D_replay, half D_demo. Every
transition is stored with its own next observation, so a buffer never stitches the end of one
intervention segment to the start of another. Camera frames (the end-to-end vision path) are
kept once per observation in one :class:`~mori.learning.frame_store.FrameStore` that the three
buffers share; a row holds the ids of its two observations' frames.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mori.errors import ConfigError
from mori.learning.frame_store import FrameStore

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
    """A ring of individually stored transitions in preallocated arrays.

    With ``image_shape`` (or a shared ``frames`` store) each row also holds the ids of its
    observation's and next observation's frames in the store; the frames themselves are kept
    there once, for as long as a row refers to them.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        action_dim: int,
        image_shape: tuple[int, ...] | None = None,
        frames: FrameStore | None = None,
    ) -> None:
        if capacity < 1:
            raise ConfigError("capacity must be >= 1")
        if frames is not None and image_shape is not None:
            if tuple(image_shape) != frames.frame_shape:
                raise ConfigError(
                    f"image_shape {tuple(image_shape)} is not the frame store's "
                    f"{frames.frame_shape}"
                )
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
        self._own_frames = frames is None and image_shape is not None
        self.frames = FrameStore(image_shape) if self._own_frames else frames
        self.frame_ids = None
        """(capacity, 2) int64: the store's ids of each row's frames and next frames."""
        if self.frames is not None:
            self.frame_ids = np.full((capacity, 2), -1, np.int64)
        self.size = 0
        self.cursor = 0
        self.added = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self, t: Transition, uid: int | None = None, frame_ids: tuple[int, int] | None = None
    ) -> None:
        """Store ``t``; ``uid`` is its transition id (default: this buffer's serial number);
        ``frame_ids``: the shared store's ids of its frames and next frames, already stored
        (default: store ``t.images`` and ``t.next_images`` anew)."""
        i = self.cursor
        if self.frames is not None:
            if frame_ids is None:
                if t.images is None or t.next_images is None:
                    raise ConfigError("this buffer stores images: the transition has none")
                held = [self.frames.put(t.images), self.frames.put(t.next_images)]
            else:
                held = list(frame_ids)
                self.frames.retain(held)
            if i < self.size:  # the ring overwrites this row: its frames lose a holder
                self.frames.release(self.frame_ids[i])
            self.frame_ids[i] = held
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
        if self.frames is not None:
            ids = self.frame_ids[idx]
            out["images"] = self.frames.gather(ids[:, 0])
            out["next_images"] = self.frames.gather(ids[:, 1])
        return out

    def state_dict(self) -> dict[str, np.ndarray]:
        """The filled rows only (a ring fills from row 0, so they are rows ``[:size]``). With
        frames: ``frame_ids``, the store's ids; a buffer with its own store also keeps
        ``frames``, each once, and ``frame_ids`` as indices into them (a shared store's owner,
        :class:`MoRIBuffers`, does that for all its buffers)."""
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
        if self.frames is not None:
            d["frame_ids"] = self.frame_ids[:n]
            if self._own_frames:
                d["frames"], d["frame_ids"] = self.frames.state_dict(d["frame_ids"])
        return d

    def check_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Raise ConfigError unless ``d`` is a state of this buffer (before anything changes)."""
        rows = ["obs", "action", "reward", "next_obs", "done", "intervened", "expert"]
        required = ["meta", *rows]
        if self.frames is not None and "frame_ids" not in d:
            required += ["images", "next_images"]  # a checkpoint from before the frame store
        missing = [k for k in required if k not in d]
        if missing:
            raise ConfigError(f"the buffer state lacks {missing}")
        if np.shape(d["meta"]) != (4,):
            raise ConfigError("the buffer state's meta is not (size, cursor, added, capacity)")
        size, cursor, _added, capacity = (int(v) for v in d["meta"])
        if capacity != self.capacity or not 0 <= size <= capacity or not 0 <= cursor < capacity:
            raise ConfigError("checkpointed buffer does not match this buffer's capacity")
        for key in [*rows, "label", "mc_return", "uid"]:
            if key in d and np.shape(d[key]) != (size, *getattr(self, key).shape[1:]):
                raise ConfigError(
                    f"checkpointed buffer's {key!r} is {np.shape(d[key])}, this buffer holds "
                    f"{(size, *getattr(self, key).shape[1:])}"
                )
        if self.frames is None:
            return
        if "frame_ids" in d:
            ids = np.asarray(d["frame_ids"])
            if ids.shape != (size, 2) or ids.dtype.kind not in "iu":
                raise ConfigError(f"checkpointed frame ids are {ids.shape} {ids.dtype}")
            if self._own_frames:
                self.frames.check(d.get("frames"), ids)
        else:
            for key in ("images", "next_images"):
                if np.shape(d[key]) != (size, *self.frames.frame_shape):
                    raise ConfigError(
                        f"checkpointed {key} are {np.shape(d[key])}, this buffer holds "
                        f"{(size, *self.frames.frame_shape)}"
                    )

    def load_state_dict(
        self, d: dict[str, np.ndarray], loaded_frames: np.ndarray | None = None
    ) -> None:
        """Load ``d`` (a :meth:`state_dict`). ``loaded_frames``: the shared store's ids of the
        checkpoint's frames, which ``d["frame_ids"]`` index (its owner loaded them)."""
        self.check_state_dict(d)
        size, cursor, added, _capacity = (int(v) for v in d["meta"])
        for key in ("obs", "action", "reward", "next_obs", "done", "intervened", "expert"):
            getattr(self, key)[:size] = d[key]
        self.mc_return[:size] = d.get("mc_return", 0.0)
        self.label[:size] = d.get("label", d["action"])  # checkpoints from before labels
        # Checkpoints from before transition ids: the row index (fixed from here on).
        self.uid[:size] = d["uid"] if "uid" in d else np.arange(size, dtype=np.uint32)
        if self.frames is not None:
            self._load_frame_ids(d, size, loaded_frames)
        self.size, self.cursor, self.added = size, cursor, added

    def _load_frame_ids(self, d, size: int, loaded_frames: np.ndarray | None) -> None:
        own = self._own_frames and loaded_frames is None
        if loaded_frames is None and not own and "frame_ids" in d:
            raise ConfigError("a shared frame store's buffer loads through its owner's state")
        if own:
            loaded_frames = self.frames.load(d.get("frames"))
        self.frame_ids[:] = -1
        if "frame_ids" in d:
            self.frame_ids[:size] = loaded_frames[np.asarray(d["frame_ids"], np.int64)]
            self.frames.retain(self.frame_ids[:size])
        else:  # rows with their own frames, from before the store: each kept as it was
            for i in range(size):
                self.frame_ids[i] = (
                    self.frames.put(d["images"][i]),
                    self.frames.put(d["next_images"][i]),
                )
        if own:
            self.frames.release(loaded_frames)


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
        self.frames = None if image_shape is None else FrameStore(image_shape)
        """Every buffer's camera frames, each observation's once (None: no cameras)."""
        self.demo = ReplayBuffer(demo_capacity, obs_dim, action_dim, frames=self.frames)
        self.success = ReplayBuffer(success_capacity, obs_dim, action_dim, frames=self.frames)
        self.replay = ReplayBuffer(replay_capacity, obs_dim, action_dim, frames=self.frames)
        self.offline_demo_transitions = 0
        self.intervention_transitions = 0
        self.autonomous_success_transitions = 0
        self.transitions = 0
        """Transitions routed so far: the next one's id (``ReplayBuffer.uid``)."""

    def _next_uid(self) -> int:
        uid = self.transitions
        self.transitions += 1
        return uid

    def _store_frames(self, episode: list[Transition]) -> list[tuple[int, int] | None]:
        """Each step's (frames, next frames) ids in the store, held once by the caller; a
        step's frames are the previous step's next frames where they are equal (the same
        observation), stored once."""
        if self.frames is None:
            return [None] * len(episode)
        if any(t.images is None or t.next_images is None for t in episode):
            raise ConfigError("these buffers store images: a transition has none")
        out, prev = [], None
        for t in episode:
            same = prev is not None and np.array_equal(prev.next_images, t.images)
            first = out[-1][1] if same else self.frames.put(t.images)
            out.append((first, self.frames.put(t.next_images)))
            prev = t
        return out

    def _release(self, ids: list[tuple[int, int] | None]) -> None:
        """Drop :meth:`_store_frames`'s holds: what no buffer took is freed."""
        if self.frames is not None and ids:
            held = {i for pair in ids for i in pair}
            self.frames.release(sorted(held))

    def add_demonstration(self, episode: list[Transition]) -> None:
        """An offline demonstration: into D_demo and D_success."""
        frame_ids = self._store_frames(episode)
        for t, f in zip(episode, frame_ids, strict=True):
            uid = self._next_uid()
            self.demo.add(t, uid, f)
            self.success.add(t, uid, f)
        self._release(frame_ids)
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
        frame_ids = self._store_frames(episode)
        for t, label, f in zip(episode, labels, frame_ids, strict=True):
            uid = self._next_uid()
            self.replay.add(t, uid, f)
            if t.intervened:
                self.intervention_transitions += 1
                if self.imitate_corrections and label is not None:
                    imitated = dataclasses.replace(t, label=label)
                    self.demo.add(imitated, uid, f)
                    self.success.add(imitated, uid, f)
            elif own_steps_succeeded and t.expert != HUMAN:
                self.success.add(t, uid, f)
                self.autonomous_success_transitions += 1
        self._release(frame_ids)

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
        """Every buffer's rows, and (with cameras) ``frames``: the frames they refer to, each
        once, which their ``frame_ids`` index."""
        out = {}
        for name in ("demo", "success", "replay"):
            for k, v in getattr(self, name).state_dict().items():
                out[f"{name}/{k}"] = v
        if self.frames is not None:
            keys = [f"{name}/frame_ids" for name in ("demo", "success", "replay")]
            sizes = [len(out[k]) for k in keys]
            frames, ids = self.frames.state_dict(np.concatenate([out[k] for k in keys]))
            out["frames"] = frames
            for k, part in zip(keys, np.split(ids, np.cumsum(sizes)[:-1]), strict=True):
                out[k] = part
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
        with_ids = [p["frame_ids"] for p in parts.values() if "frame_ids" in p]
        if self.frames is not None and with_ids:
            self.frames.check(d.get("frames"), *with_ids)
        if "counters" not in d or np.shape(d["counters"]) not in ((3,), (4,)):
            raise ConfigError("the buffers' state lacks its counters")
        loaded = None
        if self.frames is not None:
            loaded = self.frames.load(d["frames"] if with_ids else None)
        for name, part in parts.items():
            getattr(self, name).load_state_dict(part, loaded)
        if loaded is not None:
            self.frames.release(loaded)
        counters = [int(v) for v in d["counters"]]
        if len(counters) == 3:  # from before transition ids: ids continue past every row
            counters.append(sum(len(getattr(self, n)) for n in ("demo", "success", "replay")))
        (
            self.offline_demo_transitions,
            self.intervention_transitions,
            self.autonomous_success_transitions,
            self.transitions,
        ) = counters
