"""The MoRI learner on any gymnasium environment: Stage I offline, Stage II online.

The environment's observation must be a Box or a Dict of Boxes (uint8 HxWx3 boxes are cameras,
the rest is flattened into the state), its action a Box; ``gripper_index`` names the action
dimension that is the gripper (mapped to open / hold / close), the others are the continuous
arm action the BC and RL experts produce. Actions are stored normalised to [-1, 1].
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from mori.errors import ConfigError
from mori.learning.buffers import HUMAN, MoRIBuffers, Transition, with_mc_returns
from mori.learning.checkpoint import (
    AVERAGE,
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    load_policy,
    save_checkpoint,
    save_policy,
)
from mori.learning.episode_log import EXPERT_NAMES, EpisodeLog, EpisodeRecorder, initial_state
from mori.policies.agent import AgentState, Batch, MoRIConfig, shared_agent
from mori.policies.conrft import ConRFTConfig
from mori.policies.frame_encoder import FrameEncoder
from mori.policies.gripper import HOLD, GripperMap

Intervention = Callable[[Any, np.ndarray], "np.ndarray | None"]
"""(raw observation, proposed env action) -> the human's env action, or None to let it be."""


EVAL_SEED = 10_000
"""Seed of the first evaluation episode; the others follow it (EVAL_SEED + 1, ...)."""


def training_episode_seed(run_seed: int, episode: int) -> int:
    """The scene seed of a run's ``episode``-th training episode (the same in a resumed run,
    and in the split actor's episodes)."""
    return run_seed * 1_000_003 + episode


def evaluation_act_key(episode_seed: int) -> jax.Array:
    """The policy's sampling key of the evaluation episode with scene seed ``episode_seed``
    (folded, so it is no key a training episode or the scene draws from)."""
    return jax.random.fold_in(jax.random.PRNGKey(episode_seed), 0x5EED)


def scan_lengths(n: int, chunk: int) -> list[int]:
    """``n`` updates as scans of ``chunk`` and then powers of two below it, largest first.

    A scan's length is part of its compiled shape: a learner asked for every count from 1 to
    50 (the split learner's pending updates) would compile 50 programs, seconds each. These
    lengths are at most ``log2(chunk) + 2`` programs for any ``n``."""
    lengths = [chunk] * (n // chunk)
    rest = n % chunk
    while rest:
        lengths.append(1 << (rest.bit_length() - 1))
        rest -= lengths[-1]
    return lengths


SUCCESS_STEPS = ("assisted", "unassisted")
""":attr:`LearnerSettings.success_steps`."""
CORRECTIONS = ("imitate", "replay")
""":attr:`LearnerSettings.corrections`."""
IMITATED_HOLDS = ("hold", "latched")
""":attr:`LearnerSettings.imitated_hold`."""


@dataclass(frozen=True)
class LearnerSettings:
    """How the learner runs the agent on an environment (a preset's ``[learner]`` section);
    :class:`LearnerConfig` adds the agent's configuration and the seed."""

    gripper_index: int | None = -1
    """Action dimension that is the gripper command; None for an arm-only action."""
    gripper_threshold: float = 0.5
    """How far (a fraction of the way) from the hold command toward open or close a recorded
    gripper command must lie to count as that mode."""
    gripper_close: str = "low"
    """Which bound of the gripper dimension closes the gripper: low (the FR3 tasks: -1 closes,
    +1 opens) or high (an environment whose command grows toward closing)."""
    gripper_commands: tuple[float, float, float] | None = None
    """The commands executed for open, hold and close, in the environment's units (e.g.
    (0, 1, 2) for a gripper dimension that takes 0 = open, 1 = hold, 2 = close); None: the
    dimension's bounds and their midpoint, as ``gripper_close`` orders them."""
    success_key: str = "is_success"
    """The ``info`` key whose value says an episode succeeded (gymnasium's ``is_success`` by
    default); without it in ``info``, a positive terminal reward is a success."""
    batch_size: int = 256
    offline_iterations: int = 2000
    """N_offline: Stage I iterations on D_demo."""
    updates_per_step: float = 1.0
    """Stage II updates per environment step."""
    update_every: int = 10
    """Environment steps between update calls (updates are scanned in one call)."""
    policy_average: float = 0.0
    """Polyak rate, per Stage II update, of a running average of the agent's parameters that
    evaluations act with and that kept and exported policies hold (training's episodes act
    with the newest parameters); from Stage II's first update: 5e-4 averages over about the
    last 2000 updates. 0: evaluations judge the newest parameters (the paper's reading)."""
    overlap: bool = False
    """`mori train`'s Stage II runs the updates on a thread beside the environment
    (:class:`mori.learning.background.BackgroundUpdates`): the policy acts with the newest
    parameters and the updates keep ``updates_per_step`` on average, but which parameters act at
    a step depends on timing, so a seed no longer repeats. False (default): between steps, in turn,
    reproducibly."""
    max_update_lag: int = 500
    """With ``overlap``: at an episode's end the environment waits while more than this many
    updates are due (the learner slower than the environment), so the ratio holds."""
    control_log_every: int = 0
    """Episode logs get the 1 kHz controller's telemetry every this many ticks (0: none)."""
    normalize_obs: bool = True
    """Standardise the state observation by D_demo's mean and std, fixed before Stage I."""
    obs_std_floor: float = 0.01
    """Smallest std the normaliser divides by (dimensions the demonstrations barely move)."""
    success_steps: str = "assisted"
    """Which successful online episodes give D_success the policy's own steps: assisted, every
    one (the paper's reading: a success with a takeover adds the steps the person corrected,
    which are the failure the person saw); unassisted, only episodes no person stepped into.
    Interventions go where ``corrections`` says either way."""
    corrections: str = "imitate"
    """Where a person's corrections go: imitate, to D_demo and D_success as well as D_replay
    (the paper: the BC expert imitates them); replay, to D_replay alone (the critic still
    learns from them), a probe of whether a person's corrections take the BC expert down."""
    correction_lag_steps: int = 0
    """A person's correction answers what they saw this many policy steps before (their
    perception-action delay, about 0.2 s for a trained operator): BC imitates, at each
    corrected step, the person's action this many steps later in the same takeover, and not
    the last steps of a takeover, whose answers were never given (the critic still learns
    from every executed step). 0: the executed action (the paper's reading)."""
    imitated_hold: str = "hold"
    """What BC's gripper expert imitates where a person's correction held the gripper (no
    button pressed): hold, the hold itself (the paper's three modes); latched, the open or
    close command the hold keeps, the last one executed before it in the episode (the FR3
    tasks' gripper holds by re-sending its last command, so the two act alike). Most of a
    person's steps in a takeover hold, the demonstrations never do, and the DBC's balanced
    class weights then give those holds a third of its loss (docs/learner.md)."""
    imitation_ignores: tuple[str, ...] = ()
    """Observation keys the imitation experts (BC and the DBC gripper) do not read; the critic,
    the RL expert and the gate read every key (:attr:`MoRIConfig.imitation_ignores`). E.g.
    ``["tcp_vel"]``: a BC expert that reads the hand's velocity can copy the demonstrator's
    last motion instead of answering the scene (docs/learner.md)."""
    frame_encoder: str = ""
    """A pre-trained frame encoder file (:mod:`mori.policies.frame_encoder`, `mori encoder
    train`): camera frames are encoded by it, frozen, into the state; empty: frames go to the
    agent's own per-camera CNNs (``agent.cameras``), trained through the critic (DrQ)."""

    def __post_init__(self) -> None:
        if self.control_log_every < 0:
            raise ConfigError("control_log_every must be >= 0")
        if self.batch_size < 2 or self.offline_iterations < 0 or self.update_every < 1:
            raise ConfigError("batch_size >= 2, offline_iterations >= 0, update_every >= 1")
        if not 0 <= self.policy_average < 1:
            raise ConfigError("policy_average must be in [0, 1)")
        if not 0 <= self.updates_per_step < float("inf"):
            raise ConfigError("updates_per_step must be finite and >= 0")
        if self.max_update_lag < 1:
            raise ConfigError("max_update_lag must be >= 1")
        if not self.obs_std_floor > 0:
            raise ConfigError("obs_std_floor must be > 0")
        if self.gripper_close not in ("low", "high"):
            raise ConfigError(f"gripper_close must be low or high, got {self.gripper_close!r}")
        if not 0 < self.gripper_threshold <= 1:
            raise ConfigError("gripper_threshold must be in (0, 1]")
        if self.gripper_commands is not None and len(self.gripper_commands) != 3:
            raise ConfigError("gripper_commands must be three numbers: open, hold, close")
        if not self.success_key:
            raise ConfigError("success_key must name an info key")
        if self.success_steps not in SUCCESS_STEPS:
            raise ConfigError(
                f"success_steps must be {' or '.join(SUCCESS_STEPS)}, got {self.success_steps!r}"
            )
        if self.correction_lag_steps < 0:
            raise ConfigError("correction_lag_steps must be >= 0")
        if self.imitated_hold not in IMITATED_HOLDS:
            raise ConfigError(
                f"imitated_hold must be {' or '.join(IMITATED_HOLDS)}, got {self.imitated_hold!r}"
            )
        if len(set(self.imitation_ignores)) != len(self.imitation_ignores):
            raise ConfigError(
                f"imitation_ignores names a key twice: {list(self.imitation_ignores)}"
            )
        if self.corrections not in CORRECTIONS:
            raise ConfigError(
                f"corrections must be {' or '.join(CORRECTIONS)}, got {self.corrections!r}"
            )


@dataclass(frozen=True)
class LearnerConfig(LearnerSettings):
    """Everything :class:`MoRILearner` needs: the settings, the agent's configuration and the
    seed of the whole learner (networks, sampling, bootstrap salt, episode seeds)."""

    agent: MoRIConfig = field(default_factory=MoRIConfig)
    conrft: ConRFTConfig = field(default_factory=ConRFTConfig)
    """The ConRFT baseline's own numbers (read only with ``agent.algorithm == "conrft"``)."""
    seed: int = 0

    @property
    def stage1_iterations(self) -> int:
        """Stage I's length: ConRFT's own (``conrft.offline_iterations``, the released one) for
        the ConRFT agent, else ``offline_iterations``."""
        if self.agent.algorithm == "conrft" and self.conrft.offline_iterations:
            return self.conrft.offline_iterations
        return self.offline_iterations

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.batch_size % self.agent.utd:
            raise ConfigError(
                f"agent.utd ({self.agent.utd}) must divide learner.batch_size ({self.batch_size}):"
                " the D_rl batch is split into utd minibatches"
            )

    @classmethod
    def of(
        cls,
        settings: LearnerSettings,
        agent: MoRIConfig,
        seed: int,
        conrft: ConRFTConfig | None = None,
    ) -> LearnerConfig:
        values = {f.name: getattr(settings, f.name) for f in dataclasses.fields(LearnerSettings)}
        return cls(**values, agent=agent, conrft=conrft or ConRFTConfig(), seed=seed)


class SpaceAdapter:
    """Flattens observations and normalises actions of a gymnasium environment."""

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        gripper_index: int | None,
        *,
        gripper_close: str = "low",
        gripper_commands: tuple[float, float, float] | None = None,
        gripper_threshold: float = 0.5,
        frame_encoder: FrameEncoder | None = None,
    ) -> None:
        """The gripper dimension's modes: ``gripper_commands`` (open, hold, close) in env units,
        or else its bounds with ``gripper_close`` naming the closing one (see LearnerConfig).
        With a ``frame_encoder`` the camera keys are encoded by it (frozen) into the state
        vector, once per observation, and the agent sees no images."""
        if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
            raise ConfigError(f"the action space must be a 1-D Box, got {action_space}")
        if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
            raise ConfigError("the action Box must be bounded")
        self.low = action_space.low.astype(np.float64)
        self.high = action_space.high.astype(np.float64)
        n = action_space.shape[0]
        self.gripper_index = None if gripper_index is None else gripper_index % n
        self.arm_idx = np.array([i for i in range(n) if i != self.gripper_index])
        self.action_dim = n
        self.gripper: GripperMap | None = None
        if self.gripper_index is not None:
            g = self.gripper_index
            lo, hi = float(self.low[g]), float(self.high[g])
            try:
                self.gripper = (
                    GripperMap(*gripper_commands, threshold=gripper_threshold)
                    if gripper_commands is not None
                    else GripperMap.of_bounds(
                        lo, hi, close=gripper_close, threshold=gripper_threshold
                    )
                )
            except ValueError as exc:
                raise ConfigError(f"the gripper's commands: {exc}") from exc
            if np.any(self.gripper.commands < lo) or np.any(self.gripper.commands > hi):
                raise ConfigError(
                    f"gripper commands {self.gripper.commands.tolist()} lie outside the gripper "
                    f"dimension's bounds [{lo}, {hi}]"
                )
        self.key_slices: dict[str, slice] = {}
        """Where each state key lies in the flattened state vector."""
        if isinstance(observation_space, gym.spaces.Box):
            self.keys: list[str] | None = None
            self.image_keys: list[str] = []
            self.obs_dim = int(np.prod(observation_space.shape))
        elif isinstance(observation_space, gym.spaces.Dict):
            self.keys, self.image_keys = [], []
            dim = 0
            for key, space in observation_space.spaces.items():
                if not isinstance(space, gym.spaces.Box):
                    raise ConfigError(f"observation {key!r} is not a Box")
                if space.dtype == np.uint8 and len(space.shape) == 3 and space.shape[-1] == 3:
                    self.image_keys.append(key)
                else:
                    self.keys.append(key)
                    self.key_slices[key] = slice(dim, dim + int(np.prod(space.shape)))
                    dim += int(np.prod(space.shape))
            self.obs_dim = dim
        else:
            raise ConfigError(
                f"the observation space must be a Box or a Dict of Boxes: {observation_space}"
            )
        self.frame_encoder = frame_encoder
        self.encoded_keys: list[str] = []
        if frame_encoder is not None:
            if not self.image_keys:
                raise ConfigError("a frame encoder needs camera observations (uint8 HxWx3 keys)")
            size = frame_encoder.config.image_size
            for key in self.image_keys:
                shape = observation_space.spaces[key].shape
                if shape != (size, size, 3):
                    raise ConfigError(
                        f"camera {key!r} gives {shape} frames, the frame encoder takes "
                        f"({size}, {size}, 3)"
                    )
            self.encoded_keys, self.image_keys = self.image_keys, []
            self.obs_dim += len(self.encoded_keys) * frame_encoder.config.latent
        self._recent: list[tuple[np.ndarray, np.ndarray]] = []
        """The last few observations' frames (copies) and their encodings: an observation is
        acted on and then stored twice (as a transition's next and the following one's first),
        and is encoded once. Compared by content, not identity: an environment may reuse its
        frame buffers."""

    @property
    def cameras(self) -> int:
        return len(self.image_keys)

    def dims_of(self, keys: Iterable[str]) -> tuple[int, ...]:
        """The state vector's dimensions that hold observation ``keys`` (state keys of a Dict
        observation), sorted."""
        keys = list(keys)
        unknown = [k for k in keys if k not in self.key_slices]
        if unknown:
            known = ", ".join(self.key_slices) or "none: the observation is not a Dict"
            raise ConfigError(f"observation keys {unknown} are not state keys (they are: {known})")
        return tuple(sorted(d for k in keys for d in range(self.obs_dim)[self.key_slices[k]]))

    def state(self, obs) -> np.ndarray:
        if self.keys is None:
            return np.asarray(obs, np.float32).reshape(-1)
        parts = [np.asarray(obs[k], np.float32).reshape(-1) for k in self.keys]
        if self.encoded_keys:
            parts.append(self._encoded(np.stack([np.asarray(obs[k]) for k in self.encoded_keys])))
        return np.concatenate(parts)

    def _encoded(self, frames: np.ndarray) -> np.ndarray:
        for seen, encoding in self._recent:
            if np.array_equal(seen, frames):
                return encoding
        encoding = self.frame_encoder.encode(frames).reshape(-1)
        self._recent = [(frames, encoding), *self._recent[:2]]
        return encoding

    def images(self, obs) -> np.ndarray | None:
        if not self.image_keys:
            return None
        return np.stack([np.asarray(obs[k], np.uint8) for k in self.image_keys])

    def normalize(self, env_action: np.ndarray) -> np.ndarray:
        a = 2.0 * (np.asarray(env_action, np.float64) - self.low) / (self.high - self.low) - 1.0
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def denormalize(self, action: np.ndarray) -> np.ndarray:
        return (
            self.low + 0.5 * (np.asarray(action, np.float64) + 1.0) * (self.high - self.low)
        ).astype(np.float32)

    def compose(self, arm: np.ndarray, gripper_mode: int) -> np.ndarray:
        """Normalised full action from the arm action and a gripper mode."""
        a = np.zeros(self.action_dim, np.float32)
        a[self.arm_idx] = arm
        if self.gripper is not None:
            a[self.gripper_index] = self.normalized_gripper(gripper_mode)
        return a

    def normalized_gripper(self, gripper_mode: int) -> float:
        """The gripper dimension's normalised value that commands ``gripper_mode``."""
        g = self.gripper_index
        command = self.gripper.command(gripper_mode)
        return 2.0 * (command - self.low[g]) / (self.high[g] - self.low[g]) - 1.0

    def with_latched_holds(self, episode: list[Transition]) -> list[Transition]:
        """``episode`` with each of the person's steps that held the gripper labelled with the
        command the hold kept: the last open or close executed before it in the episode (by
        anyone). Only corrections are imitated; a step with the device at rest is labelled too,
        for a lagged correction that imitates it. A hold before any command keeps its label;
        the executed actions are untouched."""
        if self.gripper is None or not episode:
            return episode
        modes = self.gripper_modes(np.stack([t.action for t in episode]))
        out, latched = [], None
        for t, mode in zip(episode, modes, strict=True):
            if t.expert == HUMAN and mode == HOLD and latched is not None:
                label = np.array(t.action if t.label is None else t.label, np.float32)
                label[self.gripper_index] = self.normalized_gripper(latched)
                t = dataclasses.replace(t, label=label)
            if mode != HOLD:
                latched = int(mode)
            out.append(t)
        return out

    def gripper_modes(self, normalized_actions: np.ndarray) -> np.ndarray:
        """The gripper modes (N,) of normalised full actions (N, action_dim); HOLD without a
        gripper."""
        if self.gripper is None:
            return np.full(len(normalized_actions), HOLD, np.int32)
        g = self.gripper_index
        lo, hi = self.low[g], self.high[g]
        command = lo + 0.5 * (np.asarray(normalized_actions[:, g], np.float64) + 1.0) * (hi - lo)
        return self.gripper.mode(command)


def default_success(reward: float, terminated: bool, info: dict, key: str = "is_success") -> bool:
    """``info[key]`` (gymnasium's ``is_success`` by default) where the environment reports it,
    else a positive terminal reward (the sparse-reward convention)."""
    if key in info:
        return bool(info[key])
    return bool(terminated and reward > 0)


@dataclass
class EpisodeResult:
    transitions: list[Transition]
    success: bool
    length: int
    return_: float
    interventions: int
    rl_steps: int
    """Policy steps the RL expert chose (the paper's RL-expert selection ratio numerator)."""
    policy_steps: int
    stage: int | None = None
    """The furthest sub-goal the episode reached, where the environment reports one
    (``info["stage"]``, an index into its task's ``stages``)."""


def stage_name(env, stage: int | None) -> str | None:
    """The name of sub-goal ``stage`` of the environment's task (its index as text where the
    task names none); None for an episode that reported no stage."""
    if stage is None:
        return None
    names = getattr(getattr(env.unwrapped, "task", None), "stages", None)
    return names[stage] if names is not None and 0 <= stage < len(names) else str(stage)


def failed_at(env, episodes: Iterable[tuple[bool, int | None]]) -> dict[str, int] | None:
    """The failure probe: of the failed episodes (``(success, furthest stage)`` pairs), how
    many got no further than each sub-goal, in the order of the stages; None where no episode
    reported a stage."""
    episodes = list(episodes)
    if all(stage is None for _, stage in episodes):
        return None
    failed = sorted(stage for success, stage in episodes if not success and stage is not None)
    return dict(Counter(stage_name(env, stage) for stage in failed))


class MoRILearner:
    """Stage I + Stage II MoRI on one gymnasium environment."""

    def __init__(
        self,
        env: gym.Env,
        config: LearnerConfig | None = None,
        *,
        success_fn: Callable[[float, bool, dict], bool] | None = None,
    ) -> None:
        """``success_fn(reward, terminated, info)`` judges an episode's end (default:
        :func:`default_success` with the configured ``success_key``)."""
        self.env = env
        self.config = cfg = config or LearnerConfig()
        self.scan_chunk = max(1, round(cfg.update_every * cfg.updates_per_step))
        """Updates per scan: ``update_every`` steps' worth (see :func:`scan_lengths`)."""
        self.spaces = SpaceAdapter(
            env.observation_space,
            env.action_space,
            cfg.gripper_index,
            gripper_close=cfg.gripper_close,
            gripper_commands=cfg.gripper_commands,
            gripper_threshold=cfg.gripper_threshold,
            frame_encoder=FrameEncoder.load(Path(cfg.frame_encoder)) if cfg.frame_encoder else None,
        )
        if self.spaces.cameras != cfg.agent.cameras:
            raise ConfigError(
                f"the environment has {self.spaces.cameras} cameras, the agent expects "
                f"{cfg.agent.cameras}"
            )
        key = cfg.success_key
        self.success_fn = success_fn or (lambda r, t, info: default_success(r, t, info, key))
        agent_config = cfg.agent
        if cfg.imitation_ignores:
            if cfg.agent.algorithm != "mori":
                raise ConfigError(
                    f"imitation_ignores is read by the MoRI agent, not {cfg.agent.algorithm}"
                )
            dims = self.spaces.dims_of(cfg.imitation_ignores)
            agent_config = dataclasses.replace(
                cfg.agent, imitation_ignores=tuple(sorted({*cfg.agent.imitation_ignores, *dims}))
            )
        self.agent = shared_agent(
            self.spaces.obs_dim, len(self.spaces.arm_idx), agent_config, cfg.conrft
        )
        self.state: AgentState = self.agent.init(jax.random.PRNGKey(cfg.seed))
        image_shape = None
        if self.spaces.cameras:
            space = env.observation_space.spaces[self.spaces.image_keys[0]]
            image_shape = (self.spaces.cameras, *space.shape)
        self.buffers = MoRIBuffers(
            self.spaces.obs_dim,
            self.spaces.action_dim,
            image_shape=image_shape,
            assisted_successes=cfg.success_steps == "assisted",
            imitate_corrections=cfg.corrections == "imitate",
            correction_lag_steps=cfg.correction_lag_steps,
        )
        self.rng = np.random.default_rng(cfg.seed)
        # Transition ids salted by the seed: each seed draws its own BC bootstrap resamples.
        self._uid_salt = np.uint32((cfg.seed * 0x9E3779B9) & 0xFFFFFFFF)
        self._act_key = jax.random.PRNGKey(cfg.seed + 1)
        self.counters = {"episodes": 0, "env_steps": 0, "updates": 0, "offline_updates": 0}
        self.average: dict | None = None
        """The running average of the parameters (``policy_average``), None before Stage II's
        first update or without it."""
        self._acting: dict | None = None
        """Parameters the policy acts with in place of the newest (within :meth:`judging`)."""
        self._pending_updates = 0.0
        self.buffer_lock = threading.Lock()
        """Held while the buffers change or are sampled (an update thread samples them while
        the environment's episodes are added)."""
        self.last_update: dict[str, float] = {}
        """The losses and gate statistics of the latest Stage II update (for the metrics file)."""
        from mori.learning import live_view

        self.live = live_view.current()
        """A :class:`mori.learning.live_view.LiveView` every episode's steps also go to (the
        process's, `--live PORT`), or None."""

    # -- data --

    def transition(
        self,
        obs,
        env_action: np.ndarray,
        reward: float,
        next_obs,
        terminated: bool,
        *,
        intervened: bool = False,
        expert: int = HUMAN,
        label: np.ndarray | None = None,
    ) -> Transition:
        """``env_action`` is what was executed; ``label``, where given, what BC imitates."""
        sp = self.spaces
        return Transition(
            obs=sp.state(obs),
            action=sp.normalize(env_action),
            reward=float(reward),
            next_obs=sp.state(next_obs),
            done=bool(terminated),
            intervened=intervened,
            expert=expert,
            images=sp.images(obs),
            next_images=sp.images(next_obs),
            label=None if label is None else sp.normalize(label),
        )

    def add_demonstrations(self, episodes: list[list[Transition]]) -> None:
        for episode in episodes:
            self.buffers.add_demonstration(with_mc_returns(episode, self.config.agent.discount))

    def add_demonstration_file(self, path: Path) -> int:
        """Load a :mod:`mori.learning.demos` file into D_demo; returns the number of episodes.

        With execution noise recorded, the critic learns from the executed action (what led to
        the next state) and BC imitates the demonstrator's clean one.
        """
        from mori.learning.demos import check_demos_fit, load_demos

        def transition(s):
            if s.executed is None:
                return self.transition(s.obs, s.action, s.reward, s.next_obs, s.terminated)
            return self.transition(
                s.obs, s.executed, s.reward, s.next_obs, s.terminated, label=s.action
            )

        _, episodes = load_demos(path)
        check_demos_fit(path, episodes, self.env)
        self.add_demonstrations([[transition(s) for s in episode] for episode in episodes])
        return len(episodes)

    def _batch(self, d: dict[str, np.ndarray]) -> Batch:
        sp = self.spaces
        action, label = d["action"], d["label"]
        return Batch(
            obs=d["obs"],
            action=action[:, sp.arm_idx],
            label=label[:, sp.arm_idx],
            gripper=sp.gripper_modes(label),
            reward=d["reward"],
            next_obs=d["next_obs"],
            done=d["done"],
            images=d.get("images"),
            next_images=d.get("next_images"),
            mc_return=d["mc_return"],
            uid=d["uid"] ^ self._uid_salt,
            corrected=d["intervened"].astype(np.float32),
        )

    def _stacked(self, sampler, n: int) -> Batch:
        batches = [self._batch(sampler(self.rng, self.config.batch_size)) for _ in range(n)]
        return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *batches)

    # -- Stage I --

    def pretrain(
        self,
        iterations: int | None = None,
        chunk: int = 50,
        on_progress: Callable[[int], object] | None = None,
    ) -> dict[str, float]:
        """Stage I on D_demo: BC, DBC, critic, AWAC actor. Returns the last metrics;
        ``on_progress(k)`` after each ``k`` iterations."""
        n = self.config.stage1_iterations if iterations is None else iterations
        if len(self.buffers.demo) == 0:
            raise ConfigError("Stage I needs demonstrations in D_demo")
        if self.config.normalize_obs and self.counters["offline_updates"] == 0:
            self.fit_obs_normalizer()
        metrics: dict = {}
        done = 0
        while done < n:
            k = min(chunk, n - done)
            batch = self._stacked(self.buffers.sample_demo, k)
            self.state, metrics = self.agent.offline_scan(self.state, batch)
            done += k
            if on_progress is not None:
                on_progress(k)
        self.counters["offline_updates"] += n
        return {k: float(v) for k, v in jax.device_get(metrics).items()}

    def fit_obs_normalizer(self) -> tuple[np.ndarray, np.ndarray]:
        """Fix the agent's observation normaliser to D_demo's per-dimension mean and std."""
        demo = self.buffers.demo
        obs = np.concatenate([demo.obs[: demo.size], demo.next_obs[: demo.size]])
        mean = obs.mean(axis=0)
        std = np.maximum(obs.std(axis=0), self.config.obs_std_floor)
        self.state = self.agent.with_obs_normalizer(self.state, mean, std)
        return mean, std

    # -- Stage II --

    def update(self, n: int) -> dict[str, float]:
        """n Stage II updates (D_bc for BC, DBC and gate; D_rl for critic and actor), made in
        scans of the few lengths :func:`scan_lengths` gives (each length compiles once)."""
        if n <= 0:
            return {}
        with self.buffer_lock:
            bc = self._stacked(self.buffers.sample_bc, n)
            rl = self._stacked(self.buffers.sample_rl, n)
        lengths = scan_lengths(n, self.scan_chunk)
        start = 0
        for length in lengths:
            end = start + length
            # One scan (the usual case) takes the batches as stacked, no slice copied.
            parts = (
                (bc, rl)
                if len(lengths) == 1
                else jax.tree.map(lambda x, a=start, b=end: x[a:b], (bc, rl))
            )
            self.state, metrics = self.agent.online_scan(self.state, *parts)
            start = end
        self.counters["updates"] += n
        self._average_in(n)
        # One transfer: converting field by field re-takes the GIL for each (an update thread
        # then waits a switch interval per metric behind the environment's thread).
        self.last_update = {k: float(v) for k, v in jax.device_get(metrics).items()}
        return self.last_update

    def _average_in(self, n: int) -> None:
        """The running average after ``n`` more updates: the rate compounded over them (the
        newest parameters stand for the ``n``, which the scan does not return one by one)."""
        rate = self.config.policy_average
        if rate == 0:
            return
        params = self.state.params
        if self.average is None:
            self.average = params
            return
        w = 1.0 - (1.0 - rate) ** n
        self.average = _toward(self.average, params, w)

    @property
    def judged_params(self) -> dict:
        """The parameters evaluations act with and kept policies hold: the running average
        where there is one, else the newest."""
        return self.state.params if self.average is None else self.average

    def policy_action(self, obs, *, deterministic: bool, force_expert: int | None = None):
        """(env action, expert, info) of the MoRI policy at one raw observation.

        ``force_expert`` (0 = BC, 1 = RL) bypasses the gate: the single-expert baselines.
        """
        sp = self.spaces
        images = sp.images(obs)
        params = self.state.params if self._acting is None else self._acting
        self._act_key, out = self.agent.act_and_split(
            params, sp.state(obs), self._act_key, images, deterministic=deterministic
        )
        out = jax.device_get(out)  # every field to the host in one transfer
        arm, expert = np.asarray(out.action), int(out.expert)
        if force_expert is not None:
            arm = np.asarray(out.bc_action if force_expert == 0 else out.rl_action)
            expert = force_expert
        action = sp.compose(arm, int(out.gripper))
        return sp.denormalize(action), expert, out

    @contextlib.contextmanager
    def judging(self, key: jax.Array) -> Iterator[None]:
        """Within it the policy acts as an evaluation judges it: with :attr:`judged_params`,
        a stochastic policy sampling from ``key`` (an evaluation episode's,
        :func:`evaluation_act_key`). The learner's own stream, which training samples from,
        is where it was after it."""
        own, self._act_key = self._act_key, key
        self._acting = self.judged_params
        try:
            yield
        finally:
            self._act_key, self._acting = own, None

    def run_episode(
        self,
        *,
        train: bool,
        deterministic: bool = False,
        intervene: Intervention | None = None,
        seed: int | None = None,
        on_step: Callable[[dict], None] | None = None,
        force_expert: int | None = None,
        log: EpisodeLog | None = None,
        inline_updates: bool = True,
    ) -> EpisodeResult:
        """One episode; with ``train`` it goes to the buffers and updates run as it goes
        (``inline_updates`` False: none here, an update thread makes them, see
        :mod:`mori.learning.background`). With ``log`` every step, expert switch and
        intervention goes to that MCAP log."""
        cfg = self.config
        if seed is None and train:
            # Seeded per training episode, so a resumed run replays the same scenes.
            seed = training_episode_seed(cfg.seed, self.counters["episodes"])
        obs, _ = self.env.reset(seed=seed)
        recorder = None
        telemetry = getattr(self.env.unwrapped, "set_telemetry", None)
        joints = getattr(self.env.unwrapped, "joint_positions", None)
        arm_points = getattr(self.env.unwrapped, "arm_points", None)
        if self.live is not None:
            from mori.learning.live_view import Tee

            log = self.live if log is None else Tee(log, self.live)
        if log is not None:
            recorder = EpisodeRecorder(log)
            if telemetry is not None and self.config.control_log_every:
                telemetry(lambda m: log.write("/mori/control", m), self.config.control_log_every)
            recorder.start(
                seed=seed,
                train=train,
                deterministic=deterministic,
                updates=self.counters["updates"],
                episode=self.counters["episodes"],
                **initial_state(self.env),
            )
        transitions: list[Transition] = []
        success, total, interventions, rl_steps, policy_steps = False, 0.0, 0, 0, 0
        stage = None
        while True:
            proposed, expert, out = self.policy_action(
                obs, deterministic=deterministic, force_expert=force_expert
            )
            human = intervene(obs, proposed) if intervene is not None else None
            executed = proposed if human is None else np.asarray(human, np.float32)
            next_obs, reward, terminated, truncated, info = self.env.step(executed)
            correction = human is not None
            if info.get("intervened"):  # the environment's own channel: a spacemouse
                human = executed = np.asarray(info["executed_action"], np.float32)
                # The device at rest in the hold window holds the arm still; it is not a
                # correction to learn from (as a demonstration it taught the policy to stop
                # exactly where the human lets go).
                correction = bool(info.get("human_input", True))
            if human is None:
                policy_steps += 1
                rl_steps += expert == 1
            else:
                interventions += 1
            total += float(reward)
            if info.get("stage") is not None:  # the furthest: a later step may undo a sub-goal
                stage = int(info["stage"]) if stage is None else max(stage, int(info["stage"]))
            transitions.append(
                self.transition(
                    obs,
                    executed,
                    reward,
                    next_obs,
                    terminated,
                    intervened=correction,
                    expert=HUMAN if human is not None else expert,
                )
            )
            if on_step is not None:
                on_step({"obs": obs, "action": executed, "expert": expert, "act": out})
            if recorder is not None:
                recorder.step(
                    obs,
                    next_obs,
                    {
                        "t": float(getattr(self.env.unwrapped, "clock", lambda: 0.0)()),
                        "action": executed,
                        "proposal": proposed,
                        "expert": EXPERT_NAMES[HUMAN if human is not None else expert],
                        "w_bc": float(out.weights[0]),
                        "w_rl": float(out.weights[1]),
                        "sigma_bc": float(out.sigma_bc),
                        "sigma_rl": float(out.sigma_rl),
                        "q_bc": float(out.q_bc),
                        "q_rl": float(out.q_rl),
                        "reward": float(reward),
                        "intervened": human is not None,
                        # after the step, with /mori/tcp: the arm as it now stands
                        "q": None if joints is None else joints(),
                    },
                    info.get("intervention_event", ""),
                    None if arm_points is None else arm_points(),
                )
            if train and inline_updates:
                self.counters["env_steps"] += 1
                self._pending_updates += cfg.updates_per_step
                if self.counters["env_steps"] % cfg.update_every == 0 and len(self.buffers.replay):
                    n = int(self._pending_updates)
                    self._pending_updates -= n
                    self.update(n)
            obs = next_obs
            if terminated or truncated:
                success = self.success_fn(float(reward), bool(terminated), info)
                break
        if recorder is not None:
            recorder.end(success=success, end=info.get("end"), interventions=interventions)
            if telemetry is not None:
                telemetry(None)
        if train:
            episode = self._routed(transitions)
            with self.buffer_lock:
                self.buffers.add_online_episode(episode, success)
                self.counters["episodes"] += 1
                if not inline_updates:
                    self.counters["env_steps"] += len(transitions)
        return EpisodeResult(
            transitions,
            success,
            len(transitions),
            total,
            interventions,
            rl_steps,
            policy_steps,
            stage,
        )

    def _routed(self, transitions: list[Transition]) -> list[Transition]:
        """An online episode as the buffers take it: returns to go, and holds latched."""
        episode = with_mc_returns(transitions, self.config.agent.discount)
        if self.config.imitated_hold == "latched":
            episode = self.spaces.with_latched_holds(episode)
        return episode

    def add_online_episode(self, transitions: list[Transition], success: bool) -> int:
        """A Stage II episode run elsewhere (an actor process, :mod:`mori.learning.actor_learner`)
        into the buffers, counted as ``run_episode(train=True)`` counts its own; returns the
        updates it makes due (``updates_per_step`` per step), for the caller to run."""
        self.buffers.add_online_episode(self._routed(transitions), success)
        self.counters["episodes"] += 1
        self.counters["env_steps"] += len(transitions)
        self._pending_updates += self.config.updates_per_step * len(transitions)
        n = int(self._pending_updates)
        self._pending_updates -= n
        return n

    def finetune(
        self,
        env_steps: int,
        *,
        intervene: Intervention | None = None,
        on_episode: Callable[[EpisodeResult], None] | None = None,
    ) -> list[EpisodeResult]:
        """Stage II for at least ``env_steps`` environment steps (whole episodes)."""
        results = []
        start = self.counters["env_steps"]
        while self.counters["env_steps"] - start < env_steps:
            result = self.run_episode(train=True, intervene=intervene)
            results.append(result)
            if on_episode is not None:
                on_episode(result)
        return results

    def evaluate(
        self,
        episodes: int,
        *,
        deterministic: bool = True,
        seed: int = EVAL_SEED,
        force_expert: int | None = None,
        on_episode: Callable[[], object] | None = None,
    ) -> dict:
        """Success rate, mean length and RL-expert selection ratio, no learning; ``results``
        holds each episode's own (seed, success, length, return, interventions, rl_steps,
        policy_steps). ``on_episode()`` after each episode."""
        t0 = time.perf_counter()
        res = []
        for i in range(episodes):
            with self.judging(evaluation_act_key(seed + i)):
                res.append(
                    self.run_episode(
                        train=False,
                        deterministic=deterministic,
                        seed=seed + i,
                        force_expert=force_expert,
                    )
                )
            if on_episode is not None:
                on_episode()
        policy = sum(r.policy_steps for r in res)
        return {
            "success_rate": float(np.mean([r.success for r in res])),
            "episodes": episodes,
            "episode_length": float(np.mean([r.length for r in res])),
            "rl_ratio": sum(r.rl_steps for r in res) / max(1, policy),
            "eval_s": time.perf_counter() - t0,
            **self._failure_probe(res),
            "results": [
                {
                    "seed": seed + i,
                    "success": r.success,
                    "length": r.length,
                    "return": r.return_,
                    "interventions": r.interventions,
                    "rl_steps": r.rl_steps,
                    "policy_steps": r.policy_steps,
                    "stage": r.stage,
                }
                for i, r in enumerate(res)
            ],
        }

    def _failure_probe(self, results: list[EpisodeResult]) -> dict:
        """``failed_at`` (:func:`failed_at`) of ``results``; nothing where no stage was
        reported."""
        counts = failed_at(self.env, [(r.success, r.stage) for r in results])
        return {} if counts is None else {"failed_at": counts}

    # -- checkpoints --

    def save(self, directory: Path) -> Path:
        meta = {
            "counters": self.counters,
            "pending_updates": self._pending_updates,
            "np_rng": self.rng.bit_generator.state,
            "act_key": np.asarray(jax.random.key_data(self._act_key)).tolist()
            if jnp.issubdtype(self._act_key.dtype, jax.dtypes.prng_key)
            else np.asarray(self._act_key).tolist(),
        }
        return save_checkpoint(
            directory,
            self.counters["updates"] + self.counters["offline_updates"],
            state=self.state,
            buffers=self.buffers.state_dict(),
            meta={**meta, "average": self.average is not None},
            average=self.average,
        )

    def save_policy(self, path: Path) -> Path:
        """The parameters evaluations judge (:attr:`judged_params`), alone
        (:func:`checkpoint.save_policy`): to keep and evaluate."""
        return save_policy(path, self.judged_params)

    def restore_policy(self, path: Path) -> Path:
        """Act with the parameters of a :meth:`save_policy` file (training state untouched)."""
        self.state = self.state.replace(params=load_policy(path, self.state.params))
        self.average = None  # the file's parameters are what is judged now
        return Path(path)

    def restore(self, directory: Path) -> Path:
        """Restore the newest checkpoint in ``directory``; returns its path."""
        path = latest_checkpoint(directory)
        state, buffers, meta = load_checkpoint(path, self.state)
        try:
            counters = {k: int(meta["counters"][k]) for k in self.counters}
            pending = float(meta["pending_updates"])
            act_key = jnp.asarray(np.array(meta["act_key"], dtype=np.uint32))
            rng = np.random.default_rng()
            rng.bit_generator.state = meta["np_rng"]
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise CheckpointError(
                f"{path / 'meta.json'}: a field is missing or malformed ({type(exc).__name__}: "
                f"{exc})"
            ) from exc
        average = None
        if meta.get("average"):  # written with a running average: it must be there
            average = load_policy(path / AVERAGE, self.state.params)
        try:
            self.buffers.load_state_dict(buffers)  # checked whole before anything changes
        except ConfigError as exc:
            raise CheckpointError(
                f"{path / 'buffers.npz'}: does not hold this learner's buffers ({exc})"
            ) from exc
        self.state = state
        self.average = average
        self.counters = counters
        self._pending_updates = pending
        self.rng.bit_generator.state = rng.bit_generator.state
        self._act_key = act_key
        return path


@jax.jit
def _toward(average, params, w: float):
    """``average`` moved a fraction ``w`` of the way to ``params``, leaf by leaf (floating
    leaves; others, such as step counts, taken as they are). One compiled call, not three
    dispatches per leaf; ``w`` is traced, so any count of updates reuses it."""

    def step(a, p):
        return a + w * (p - a) if jnp.issubdtype(p.dtype, jnp.floating) else p

    return jax.tree.map(step, average, params)
