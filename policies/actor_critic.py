"""What MoRI and the ConRFT baseline share, and the protocol the learner drives them by.

Both agents have an observation encoder (per-camera CNNs; empty for state observations) and a
fixed observation normaliser, a Q ensemble with Polyak targets trained on clipped double-Q TD
targets with a' ~ pi(s') from the agent's own policy, and one optax transform per head: a
head's optimiser state changes only in the step of that head's own loss. What differs is the
policy: :class:`mori.policies.agent.MoRIAgent` (BC ensemble, tanh-Gaussian RL expert, gripper
expert, gate) and :class:`mori.policies.conrft.ConRFTAgent` (one consistency policy).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import flax
import jax
import jax.numpy as jnp
import optax

from mori.errors import ConfigError
from mori.policies import losses
from mori.policies.networks import CriticEnsemble, ObsEncoder, random_shift

if TYPE_CHECKING:
    from mori.policies.agent import MoRIConfig


@flax.struct.dataclass
class Batch:
    """Transitions for an update; actions are the arm part, normalised to [-1, 1]."""

    obs: jax.Array
    """(B, obs_dim) state observations."""
    action: jax.Array
    """(B, action_dim) continuous (arm) action."""
    gripper: jax.Array
    """(B,) int gripper mode of the action (open / hold / close)."""
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    """(B,) 1.0 where the episode ended in a terminal state (no bootstrapping)."""
    images: jax.Array | None = None
    """(B, cameras, H, W, 3) uint8, or None."""
    next_images: jax.Array | None = None
    mc_return: jax.Array | None = None
    """(B,) discounted reward-to-go of each transition's episode (ConRFT's Cal-QL)."""
    label: jax.Array | None = None
    """(B, action_dim) the arm action BC imitates, where it differs from the executed
    ``action`` the critic learns from (DART demonstrations); None: ``action``."""
    uid: jax.Array | None = None
    """(B,) uint32 transition ids, which fix each transition's BC bootstrap membership
    (required by the BC step)."""
    corrected: jax.Array | None = None
    """(B,) 1.0 where the transition is a person's correction, 0.0 elsewhere (read by the BC
    step where it treats corrections apart: ``bc_q_filter``, ``bc_min_correction``)."""

    @property
    def bc_target(self) -> jax.Array:
        return self.action if self.label is None else self.label


@flax.struct.dataclass
class AgentState:
    params: dict[str, Any]
    target_critic: Any
    target_encoder: Any
    target_gripper: Any
    """Polyak target of MoRI's gripper head (its DQN gripper only; empty otherwise)."""
    opt: dict[str, Any]
    rng: jax.Array
    steps: dict[str, jax.Array]
    """Number of optimiser steps each head has taken."""


@flax.struct.dataclass
class ActOutput:
    action: jax.Array
    """(..., action_dim) executed arm action (MoRI: BC's or RL's by the hard switch, eq. 8)."""
    gripper: jax.Array
    """(...,) gripper mode from the gripper expert (unused where the action carries it)."""
    expert: jax.Array
    """(...,) 0 = BC, 1 = RL."""
    weights: jax.Array
    """(..., 2) gate output (w_bc, w_rl)."""
    bc_action: jax.Array
    rl_action: jax.Array
    sigma_bc: jax.Array
    sigma_rl: jax.Array
    q_bc: jax.Array
    """(...,) the critic's clipped double-Q (ensemble minimum) of the BC expert's action."""
    q_rl: jax.Array
    """(...,) the same for the RL expert's action."""


class Agent(Protocol):
    """What the learner calls: the state, the two stages' updates (one, or many stacked with
    ``lax.scan``) and the action, all pure and jitted."""

    config: MoRIConfig
    obs_dim: int
    action_dim: int
    offline_update: Callable[[AgentState, Batch], tuple[AgentState, dict]]
    """Stage I on a D_demo batch."""
    online_update: Callable[[AgentState, Batch, Batch], tuple[AgentState, dict]]
    """Stage II on a D_bc batch and a D_rl batch."""
    offline_scan: Callable[..., tuple[AgentState, dict]]
    online_scan: Callable[..., tuple[AgentState, dict]]
    act: Callable[..., ActOutput]
    act_and_split: Callable[..., tuple[jax.Array, ActOutput]]

    def init(self, rng: jax.Array) -> AgentState: ...

    def with_obs_normalizer(self, state: AgentState, mean, std) -> AgentState: ...

    def q_values(self, params, obs, action, images=None) -> jax.Array: ...


class ActorCritic:
    """The shared machinery; a subclass names its ``heads``, builds its policy networks before
    calling ``__init__`` and defines ``init``, ``_next_action``, ``_act`` and the two stages'
    updates."""

    heads: tuple[str, ...] = ("encoder", "actor", "critic")

    def __init__(self, obs_dim: int, action_dim: int, config: MoRIConfig) -> None:
        self.config = cfg = config
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.encoder = ObsEncoder(cfg.cameras)
        self.critic = CriticEnsemble(cfg.critic_ensemble, cfg.hidden)

        def adam(lr: float) -> optax.GradientTransformation:
            return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(lr))

        self.tx: dict[str, optax.GradientTransformation] = {
            h: adam(cfg.lr_temperature if h == "log_alpha" else cfg.lr) for h in self.heads
        }
        self.offline_update = jax.jit(self._offline_update)
        self.online_update = jax.jit(self._online_update)
        self.offline_scan = jax.jit(self._scan(self._offline_update))
        self.online_scan = jax.jit(self._scan(self._online_update))
        self.act = jax.jit(self._act, static_argnames=("deterministic",))
        self.act_and_split = jax.jit(self._act_and_split, static_argnames=("deterministic",))
        # One program for the whole initialisation: run op by op, it compiled some 150 small
        # ones (each layer's truncated normal, each broadcast), seconds at every start. The
        # same random bits either way (checked in tests/test_agent.py).
        self.init = jax.jit(self.init)

    # -- initialisation --

    def _shared_params(self, k_enc: jax.Array, k_critic: jax.Array):
        """(the encoder's, the critic's and the normaliser's parameters, dummy features)."""
        cfg = self.config
        obs = jnp.zeros((1, self.obs_dim))
        images = (
            jnp.zeros((1, cfg.cameras, cfg.image_size, cfg.image_size, 3), jnp.uint8)
            if cfg.cameras > 0
            else None
        )
        enc_params = self.encoder.init(k_enc, obs, images).get("params", {})
        feat = self.encoder.apply({"params": enc_params}, obs, images)
        act = jnp.zeros((1, self.action_dim))
        params = {
            "encoder": enc_params,
            "critic": self.critic.init(k_critic, feat, act)["params"],
            # Not trained: fixed from D_demo before Stage I (identity until then).
            "obs_norm": {
                "mean": jnp.zeros(self.obs_dim, jnp.float32),
                "std": jnp.ones(self.obs_dim, jnp.float32),
            },
        }
        return params, feat

    def _state(self, params: dict, rng: jax.Array, target_gripper: Any = None) -> AgentState:
        return AgentState(
            params=params,
            target_critic=params["critic"],
            target_encoder=params["encoder"],
            target_gripper={} if target_gripper is None else target_gripper,
            opt={h: self.tx[h].init(params[h]) for h in self.heads},
            rng=rng,
            steps={h: jnp.zeros((), jnp.int32) for h in self.heads},
        )

    # -- observation normalisation --

    @staticmethod
    def with_obs_normalizer(state: AgentState, mean, std) -> AgentState:
        """``state`` whose networks see (obs - mean) / std (from the demonstrations)."""
        norm = {"mean": jnp.asarray(mean, jnp.float32), "std": jnp.asarray(std, jnp.float32)}
        if norm["mean"].shape != state.params["obs_norm"]["mean"].shape:
            raise ConfigError("the normaliser's size differs from the observation's")
        if not bool(jnp.all(norm["std"] > 0)):
            raise ConfigError("every normaliser std must be > 0")
        return state.replace(params={**state.params, "obs_norm": norm})

    @staticmethod
    def _normalized(params, obs):
        return (obs - params["obs_norm"]["mean"]) / params["obs_norm"]["std"]

    def _normalized_batch(self, state: AgentState, batch: Batch) -> Batch:
        p = state.params
        return batch.replace(
            obs=self._normalized(p, batch.obs), next_obs=self._normalized(p, batch.next_obs)
        )

    # -- forward passes --

    def features(self, enc_params, obs, images=None):
        return self.encoder.apply({"params": enc_params}, obs, images)

    def q_values(self, params, obs, action, images=None) -> jax.Array:
        """Q of (obs, action) for every critic member, (ensemble, ...)."""
        feat = self.features(params["encoder"], self._normalized(params, obs), images)
        return self.critic.apply({"params": params["critic"]}, feat, action)

    def _next_action(self, actor_params, feat, rng) -> jax.Array:
        """a' ~ pi(s') for the TD target."""
        raise NotImplementedError

    def _act(self, params, obs, rng, images=None, *, deterministic: bool = True) -> ActOutput:
        raise NotImplementedError

    def _act_and_split(self, params, obs, key, images=None, *, deterministic: bool = True):
        """(the next key, the action of :meth:`_act` with this key's split): one call per
        step, where splitting the key outside would cost an eager dispatch of its own."""
        key, sub = jax.random.split(key)
        return key, self._act(params, obs, sub, images, deterministic=deterministic)

    # -- the shared steps --

    def _apply(self, state: AgentState, head: str, grads) -> AgentState:
        params = state.params
        updates, opt = self.tx[head].update(grads, state.opt[head], params[head])
        new_params = dict(params)
        new_params[head] = optax.apply_updates(params[head], updates)
        return state.replace(
            params=new_params,
            opt={**state.opt, head: opt},
            steps={**state.steps, head: state.steps[head] + 1},
        )

    def _augment(self, rng, images):
        if images is None:
            return None
        return random_shift(rng, images, self.config.image_shift)

    def _critic_step(self, state: AgentState, batch: Batch, rng) -> tuple[AgentState, dict]:
        """One TD step of the Q ensemble (eqs. 2 and 5), then the Polyak targets."""
        cfg = self.config
        p = state.params
        k_aug, k_aug2, k_next = jax.random.split(rng, 3)
        images = self._augment(k_aug, batch.images)
        next_images = self._augment(k_aug2, batch.next_images)
        # Target: a' ~ pi(s') from the current actor, Q from the target networks.
        next_feat_actor = self.features(p["encoder"], batch.next_obs, next_images)
        next_a = self._next_action(p["actor"], jax.lax.stop_gradient(next_feat_actor), k_next)
        next_feat_t = self.features(state.target_encoder, batch.next_obs, next_images)
        next_q = self.critic.apply({"params": state.target_critic}, next_feat_t, next_a)
        y = losses.td_target(batch.reward, batch.done, next_q, cfg.discount)
        has_encoder = cfg.cameras > 0

        def loss_fn(critic_params, enc_params):
            feat = self.features(enc_params, batch.obs, images)
            q = self.critic.apply({"params": critic_params}, feat, batch.action)
            return losses.critic_loss(q, y), q

        (loss, q), (g_critic, g_enc) = jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)(
            p["critic"], p["encoder"]
        )
        state = self._apply(state, "critic", g_critic)
        if has_encoder:  # the encoder learns from the critic only (DrQ)
            state = self._apply(state, "encoder", g_enc)
        return self._update_targets(state), {"critic_loss": loss, "q_mean": jnp.mean(q)}

    def _update_targets(self, state: AgentState) -> AgentState:
        """One Polyak step of the target critic and encoder."""
        tau = self.config.polyak
        target_critic = optax.incremental_update(state.params["critic"], state.target_critic, tau)
        target_encoder = optax.incremental_update(
            state.params["encoder"], state.target_encoder, tau
        )
        return state.replace(target_critic=target_critic, target_encoder=target_encoder)

    def _detached_features(self, state: AgentState, batch: Batch, rng):
        images = self._augment(rng, batch.images)
        return jax.lax.stop_gradient(self.features(state.params["encoder"], batch.obs, images))

    def _offline_update(self, state: AgentState, demo: Batch) -> tuple[AgentState, dict]:
        raise NotImplementedError

    def _online_update(
        self, state: AgentState, bc_batch: Batch, rl_batch: Batch
    ) -> tuple[AgentState, dict]:
        raise NotImplementedError

    @staticmethod
    def _scan(update: Callable) -> Callable:
        """Many updates in one call: batches stacked on a leading axis."""

        def run(state, *batches):
            def body(s, bs):
                return update(s, *bs)

            state, metrics = jax.lax.scan(body, state, batches)
            return state, jax.tree.map(lambda x: x[-1], metrics)

        return run
