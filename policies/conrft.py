"""The ConRFT baseline (Chen et al., RSS 2025), as released, on MoRI's critic and buffers.

One policy, no gate and no gripper expert: the gripper is the action's last, continuous
dimension (>= 0.5 open, <= -0.5 close, else hold, as the environment reads it).

- Policy: a consistency policy a = f(a^k, k | s), a^k ~ N(0, k^2 I), that maps a noisy action to
  a clean one in one step; acting samples from the largest noise level K.
  f = c_skip(k) a^k + c_out(k) F(a^k, k, s) (the boundary condition f(a, eps) = a). The released
  code has no deterministic mode (it acts and evaluates with sampled noise, which is the
  stochastic evaluation here); this port's deterministic action is the one from z = 0.
- Its loss, the same in both stages with constant per-stage weights:
  L_pi = beta L_BC + eta L_Q, L_BC = E w(k_m) mean_j (f(a + k_m z, k_m | s) - a)_j^2 over
  demonstrated (s, a) and a noise level k_m of the schedule above the smallest, with Karras et
  al.'s weight w(k) = 1/k^2 + 1/sigma_data^2, and L_Q = -E mean_i Q_i(s, f(K z, K | s)) (the
  mean over the critic ensemble). The noise levels run from 0.02 to K = 80, as released.
  Stage I: beta = 1.0, eta = 0.1 on D_demo, for the released 20,000 iterations; Stage II:
  beta = 0.5, eta = 1.0 on D_rl (half D_replay, half D_demo: ConRFT's symmetric sampling).
- Critic: Stage I is Cal-QL as released, E (Q - y)^2 (the mean over members)
  + alpha E_D [log mean_j exp Qc_j - Q(s, a)] (temperature 1, alpha 0.1): the soft maximum
  over 10 uniform, 10 pi(s) and 10 pi(s') actions valued at s, each floored at V_mc(s), and
  the data's own Q. V_mc is the demonstration's discounted return-to-go (the released helper's
  return-to-go does not discount with gamma: with its default reward_neg of 0 it is the step's
  reward alone, so its floor is 0 before the last step; here the floor is Cal-QL's). Stage II
  drops the conservative term. y is MoRI's clipped double-Q target with a' ~ pi(s').
- One critic step per policy step in both stages, as MoRI's ``utd = 1`` (the released scripts
  take two, ``cta_ratio = 2``): the two algorithms get the same updates per batch.

The consistency policy and the critic are small MLPs on the state observation here; the paper's
policy head sits on a frozen Octo encoder of camera images.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp

from mori.errors import ConfigError
from mori.policies import losses
from mori.policies.actor_critic import ActorCritic, ActOutput, AgentState, Batch
from mori.policies.agent import RL, MoRIConfig
from mori.policies.networks import MLP


@dataclass(frozen=True)
class ConRFTConfig:
    """The ``[conrft]`` section: the baseline's own numbers (it shares the ``[agent]``
    section's widths, critic, optimiser, discount and cameras with MoRI)."""

    bc_weight_offline: float = 1.0
    """beta in Stage I (the released value)."""
    q_weight_offline: float = 0.1
    """eta in Stage I."""
    bc_weight_online: float = 0.5
    q_weight_online: float = 1.0
    calql_alpha: float = 0.1
    """Weight of Cal-QL's calibrated conservative term (Stage I): the released default (its
    run scripts do not set it)."""
    calql_actions: int = 10
    """Actions of each kind the conservative term samples per state: uniform in [-1, 1], the
    policy's at s and the policy's at s' (the released ``cql_n_actions``)."""
    calql_temperature: float = 1.0
    """Temperature of the term's soft maximum (the released ``cql_temp``)."""
    k_min: float = 0.02
    """Smallest noise level of the consistency policy (the released sigma_min)."""
    k_max: float = 80.0
    """Largest noise level, the one actions are generated from (the released sigma_max; the
    actions lie in [-1, 1])."""
    bc_weighting: str = "karras"
    """Weight of each noise level k in L_BC: karras, 1/k^2 + 1/sigma_data^2 (as released), or
    uniform."""
    levels: int = 40
    """Noise levels of the consistency policy's (Karras) schedule."""
    offline_iterations: int = 20_000
    """ConRFT's own Stage I length, in place of ``learner.offline_iterations``: the released
    run scripts' ``pretrain_steps`` (20,000). Its consistency policy fits demonstrations more
    slowly than MoRI's MSE BC: on towel_box's (seed 0) its one-step action is 4.3 mm rms off
    the labels after 2000 iterations (BC: 3.0 mm) and 2.8 mm after 10,000 (docs/results.md).
    0 takes the learner's."""

    def __post_init__(self) -> None:
        weights = ("bc_weight_offline", "q_weight_offline", "bc_weight_online",
                   "q_weight_online", "calql_alpha")  # fmt: skip
        bad = [k for k in weights if not math.isfinite(getattr(self, k)) or getattr(self, k) < 0]
        if bad:
            raise ConfigError(f"conrft: {', '.join(bad)} must be finite and >= 0")
        if self.calql_actions < 1:
            raise ConfigError("conrft.calql_actions must be >= 1")
        if not (math.isfinite(self.calql_temperature) and self.calql_temperature > 0):
            raise ConfigError("conrft.calql_temperature must be finite and > 0")
        if self.offline_iterations < 0:
            raise ConfigError("conrft.offline_iterations must be >= 0 (0: the learner's)")
        if not 0 < self.k_min < self.k_max < math.inf or self.levels < 2:
            raise ConfigError("conrft: needs 0 < k_min < k_max and levels >= 2")
        if self.bc_weighting not in ("karras", "uniform"):
            raise ConfigError(
                f"conrft.bc_weighting must be karras or uniform, got {self.bc_weighting!r}"
            )


SIGMA_DATA = 0.5
"""Scale of the clean actions in the consistency parametrisation (actions lie in [-1, 1])."""


def noise_levels(k_min: float, k_max: float, n: int, rho: float = 7.0) -> jnp.ndarray:
    """The n noise levels of the Karras schedule from k_min to k_max."""
    i = jnp.arange(n) / (n - 1)
    return (k_min ** (1 / rho) + i * (k_max ** (1 / rho) - k_min ** (1 / rho))) ** rho


def c_skip_out(k: jax.Array, k_min: float) -> tuple[jax.Array, jax.Array]:
    """Consistency-model coefficients: c_skip(k_min) = 1 and c_out(k_min) = 0."""
    skip = SIGMA_DATA**2 / ((k - k_min) ** 2 + SIGMA_DATA**2)
    out = SIGMA_DATA * (k - k_min) / jnp.sqrt(SIGMA_DATA**2 + k**2)
    return skip, out


def bc_weights(k: jax.Array, weighting: str) -> jax.Array:
    """Weight of the denoising error at noise level k: Karras et al.'s 1/k^2 + 1/sigma_data^2
    (the signal-to-noise ratio plus a constant, which the released code uses), or 1."""
    if weighting == "karras":
        return 1.0 / k**2 + 1.0 / SIGMA_DATA**2
    return jnp.ones_like(k)


class ConsistencyPolicy(nn.Module):
    """f(a^k, k | s): the clean action from a noisy one at noise level k."""

    action_dim: int
    hidden: Sequence[int] = (256, 256)
    k_min: float = 0.02

    @nn.compact
    def __call__(self, obs: jax.Array, noisy: jax.Array, k: jax.Array) -> jax.Array:
        k = jnp.broadcast_to(k, noisy.shape[:-1])[..., None]
        skip, out = c_skip_out(k, self.k_min)
        c_in = 1.0 / jnp.sqrt(k**2 + SIGMA_DATA**2)
        x = jnp.concatenate([obs, c_in * noisy, 0.25 * jnp.log(k)], axis=-1)
        return skip * noisy + out * MLP(self.hidden, self.action_dim)(x)


class ConRFTAgent(ActorCritic):
    """ConRFT's pure update and act functions: an encoder, the Q ensemble and one consistency
    policy (heads ``encoder``, ``actor``, ``critic``)."""

    heads = ("encoder", "actor", "critic")

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        config: MoRIConfig | None = None,
        conrft: ConRFTConfig | None = None,
    ):
        config = config or MoRIConfig(algorithm="conrft")
        self.conrft = c = conrft or ConRFTConfig()
        self.policy = ConsistencyPolicy(action_dim, config.hidden, c.k_min)
        self.levels = noise_levels(c.k_min, c.k_max, c.levels)
        super().__init__(obs_dim, action_dim, config)

    def init(self, rng: jax.Array) -> AgentState:
        k_enc, k_critic, k_pi, rng = jax.random.split(rng, 4)
        params, feat = self._shared_params(k_enc, k_critic)
        a = jnp.zeros((1, self.action_dim))
        params["actor"] = self.policy.init(k_pi, feat, a, 1.0)["params"]
        return self._state(params, rng)

    # -- the policy --

    def sample(self, actor_params, feat, rng, *, deterministic: bool = False) -> jax.Array:
        """One-step generation from the largest noise level, clipped into [-1, 1]."""
        k_max = self.conrft.k_max
        shape = (*feat.shape[:-1], self.action_dim)
        z = jnp.zeros(shape) if deterministic else jax.random.normal(rng, shape)
        a = self.policy.apply({"params": actor_params}, feat, k_max * z, k_max)
        return jnp.clip(a, -1.0, 1.0)

    def _next_action(self, actor_params, feat, rng) -> jax.Array:
        return self.sample(actor_params, feat, rng)

    def _act(self, params, obs, rng, images=None, *, deterministic: bool = True) -> ActOutput:
        feat = self.features(params["encoder"], self._normalized(params, obs), images)
        action = self.sample(params["actor"], feat, rng, deterministic=deterministic)
        q = jnp.min(self.critic.apply({"params": params["critic"]}, feat, action), axis=0)
        batch_shape = action.shape[:-1]
        zero = jnp.zeros(batch_shape)
        return ActOutput(
            action=action,
            gripper=jnp.ones(batch_shape, jnp.int32),  # unused: the gripper is in the action
            expert=jnp.full(batch_shape, RL, jnp.int32),
            weights=jnp.stack([zero, zero + 1.0], axis=-1),
            bc_action=action,
            rl_action=action,
            sigma_bc=zero,
            sigma_rl=zero,
            q_bc=q,
            q_rl=q,
        )

    # -- the two losses --

    def _calql_critic_step(self, state: AgentState, batch: Batch, rng) -> tuple[AgentState, dict]:
        """Cal-QL: the TD loss plus the calibrated conservative term (Stage I only)."""
        cfg, c = self.config, self.conrft
        p = state.params
        k_next, k_rand, k_cur, k_nxt = jax.random.split(rng, 4)
        feat = self.features(p["encoder"], batch.obs)
        next_feat = self.features(state.target_encoder, batch.next_obs)
        next_a = self.sample(p["actor"], next_feat, k_next)
        next_q = self.critic.apply({"params": state.target_critic}, next_feat, next_a)
        y = losses.td_target(batch.reward, batch.done, next_q, cfg.discount)
        # The conservative term's actions, all valued at s: uniform, pi(s) and pi(s').
        n = c.calql_actions
        shape = (n, *batch.action.shape)
        a_rand = jax.random.uniform(k_rand, shape, minval=-1.0, maxval=1.0)
        feat_n = jnp.broadcast_to(feat, (n, *feat.shape))
        next_feat_n = jnp.broadcast_to(self.features(p["encoder"], batch.next_obs), feat_n.shape)
        a_cur = self.sample(p["actor"], feat_n, k_cur)
        a_nxt = self.sample(p["actor"], next_feat_n, k_nxt)
        a_samples = jax.lax.stop_gradient(jnp.concatenate([a_rand, a_cur, a_nxt]))

        def loss_fn(critic_params):
            q = self.critic.apply({"params": critic_params}, feat, batch.action)
            q_s = jax.vmap(lambda a: self.critic.apply({"params": critic_params}, feat, a))(
                a_samples
            )  # (3n, ensemble, B)
            td = losses.critic_loss(q, y) / q.shape[0]  # the mean over members, as released
            penalty = losses.calql_penalty(
                jnp.moveaxis(q_s, 0, -1), q, batch.mc_return, c.calql_alpha, c.calql_temperature
            )
            return td + penalty, (q, penalty, jnp.mean(q_s))

        (loss, (q, penalty, q_s)), grads = jax.value_and_grad(loss_fn, has_aux=True)(p["critic"])
        state = self._apply(state, "critic", grads)
        state = self._update_targets(state)
        metrics = {"critic_loss": loss, "calql_penalty": penalty, "q_mean": jnp.mean(q)}
        return state, {**metrics, "q_sampled": q_s}

    def _policy_step(self, state: AgentState, batch: Batch, rng, beta: float, eta: float):
        feat = jax.lax.stop_gradient(self.features(state.params["encoder"], batch.obs))
        k_m, k_z, k_pi = jax.random.split(rng, 3)
        # A noise level of the schedule above the smallest for each demonstrated action.
        target = batch.bc_target
        m = jax.random.randint(k_m, target.shape[:-1], 1, self.conrft.levels)
        k = self.levels[m]
        noisy = target + k[..., None] * jax.random.normal(k_z, target.shape)
        weight = bc_weights(k, self.conrft.bc_weighting)
        critic = state.params["critic"]

        def loss_fn(actor_params):
            denoised = self.policy.apply({"params": actor_params}, feat, noisy, k)
            bc = jnp.mean(weight * jnp.mean((denoised - target) ** 2, axis=-1))
            a_pi = self.sample(actor_params, feat, k_pi)
            q = jnp.mean(self.critic.apply({"params": critic}, feat, a_pi))
            return beta * bc - eta * q, (bc, q)

        (loss, (bc, q)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params["actor"])
        state = self._apply(state, "actor", grads)
        return state, {"actor_loss": loss, "bc_loss": bc, "q_pi": q}

    # -- the two stages --

    def _stage_update(self, state: AgentState, batch: Batch, critic_step, beta: float, eta: float):
        """One critic step, then one BC + Q policy step, on a normalised ``batch``."""
        rng, k_c, k_pi = jax.random.split(state.rng, 3)
        state = state.replace(rng=rng)
        batch = self._normalized_batch(state, batch)
        state, m_c = critic_step(state, batch, k_c)
        state, m_pi = self._policy_step(state, batch, k_pi, beta, eta)
        return state, {**m_c, **m_pi}

    def _offline_update(self, state: AgentState, demo: Batch) -> tuple[AgentState, dict]:
        """Stage I (Cal-ConRFT): Cal-QL critic, BC + Q policy (beta 1.0, eta 0.1) on D_demo."""
        c = self.conrft
        return self._stage_update(
            state,
            demo,
            self._calql_critic_step,
            c.bc_weight_offline,
            c.q_weight_offline,
        )

    def _online_update(
        self, state: AgentState, bc_batch: Batch, rl_batch: Batch
    ) -> tuple[AgentState, dict]:
        """Stage II (HIL-ConRFT): TD critic and BC + Q policy (beta 0.5, eta 1.0) on D_rl.

        ConRFT samples D_demo and D_replay symmetrically, which is D_rl; D_bc is unused."""
        c = self.conrft
        return self._stage_update(
            state,
            rl_batch,
            self._critic_step,
            c.bc_weight_online,
            c.q_weight_online,
        )
