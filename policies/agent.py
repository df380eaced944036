"""The MoRI agent: every head in one parameter tree, one optimiser per head, pure updates.

Heads: ``encoder`` (per-camera CNNs; empty for state observations), ``bc`` (BC ensemble),
``actor`` (tanh-Gaussian RL expert), ``critic`` (Q ensemble), ``gripper`` (DBC expert), ``gate``
and ``log_alpha`` (SAC temperature). Each head has its own optax transform, and a head's
optimiser state changes only in the step of that head's own loss: no shared multi-transform that
would advance Adam moments of frozen heads.

Stage I (:meth:`MoRIAgent.offline_update`): BC (eq. 1), DBC (eq. 4), critic (eq. 2) and the AWAC
actor (eq. 3) on D_demo; the gate untouched. Stage II (:meth:`MoRIAgent.online_update`): the
critic ``utd`` times (eq. 5), the SAC actor with the BC regulariser (eq. 6), the temperature, BC
and DBC on D_bc, and the gate (eq. 7) on D_bc. Both are jitted; ``*_scan`` variants run many
updates per call with ``lax.scan``.

Expert variances (the gate's sigma_bc(s), sigma_rl(s)), in squared action units, averaged over
the action dimensions:

- sigma_rl(s): the variance of the RL expert's action distribution. For a = tanh(u),
  u ~ N(mu, s^2), the delta method gives Var[a_i] ~= (1 - tanh(mu_i)^2)^2 s_i^2.
- sigma_bc(s): the variance of the BC ensemble's heads around their mean. Each head is fit on
  its own bootstrap resample of the data, so heads agree where the demonstrations pin the
  action down and disagree away from them: an estimate of the expert's epistemic uncertainty,
  which is what "how sure is this expert here" asks. With ``bc_variance = "predictive"`` it
  is the deep-ensemble predictive variance instead (Lakshminarayanan et al., 2017): that spread
  plus the expert's expected squared error at s, learned by a ``bc_var`` head (a Gaussian NLL
  on the BC action's errors): where the demonstrations disagree or change faster with the
  state than BC can follow, which heads fit on the same data agree about.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mori.errors import ConfigError
from mori.policies import losses
from mori.policies.actor_critic import ActorCritic, ActOutput, Agent, AgentState, Batch
from mori.policies.bootstrap import bootstrap_mask
from mori.policies.networks import (
    BCEnsemble,
    Gate,
    GripperExpert,
    ResidualVariance,
    TanhGaussianActor,
)

if TYPE_CHECKING:
    from mori.policies.conrft import ConRFTConfig

HEADS = ("encoder", "bc", "actor", "critic", "gripper", "gate", "log_alpha")
PREDICTIVE_HEADS = ("bc_var",)
"""Heads that exist only with ``bc_variance = "predictive"``."""
BC, RL = 0, 1
"""Expert indices (the gate's output order)."""
BC_Q_FILTERS = ("none", "corrections", "all")
""":attr:`MoRIConfig.bc_q_filter`."""


@dataclass(frozen=True)
class MoRIConfig:
    """Hyper-parameters of the learner (paper symbols in brackets)."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the BC, RL, critic and gripper MLPs."""
    gate_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the gate (and of the ``bc_var`` head of the predictive sigma_bc)."""
    critic_ensemble: int = 2
    bc_heads: int = 5
    bc_bootstrap: float = 0.8
    """Probability that a transition is in a BC head's bootstrap resample (drawn once per
    transition and head from the transition's id: :mod:`mori.policies.bootstrap`)."""
    cameras: int = 0
    """Number of cameras; 0 means state observations only."""
    image_size: int = 128
    """Side of the square RGB camera images, pixels."""
    discount: float = 0.97
    """[gamma] of the TD target."""
    polyak: float = 0.005
    """Target-network step: target <- (1 - polyak) target + polyak critic."""
    lr: float = 3e-4
    """Adam learning rate of every head but the temperature."""
    lr_temperature: float = 3e-4
    grad_clip: float = 10.0
    init_temperature: float = 0.05
    target_entropy: float | None = None
    """SAC target entropy; None means -action_dim / 2."""
    awac_lambda: float = 1.0
    """[lambda] of eq. 3."""
    awac_max_weight: float = 20.0
    """Clip of exp(A / lambda) in eq. 3."""
    value_samples: int = 4
    """Actor samples for V(s) = E_{a~pi} Q(s, a) in the AWAC advantage."""
    bc_regularizer: float = 2.5
    """[beta] of eq. 6."""
    bc_regularizer_action: str = "mean"
    """Which pi_rl(s) eq. 6's BC term holds near pi_bc(s): mean, the actor's deterministic
    action tanh(mean) (the default); sample, the reparameterised action the Q and entropy
    terms see, so the term costs the spread too (E||a - pi_bc||^2 = ||mean - pi_bc||^2 +
    spread) and exploration stays "within the distributional support of the BC policy".
    With mean nothing but the critic pulls the spread down: on the sockets the temperature
    fell to 0.001 while the actor's standard deviation stayed near 0.4 (8 mm a step), and
    MoRI won 5 of 115 training episodes. With sample the spread settles at
    sqrt(alpha / 2 beta) and MoRI won 66 of 136 with the person, but its deterministic
    policy won 0 of 60, its BC expert standing still where it should grasp
    (docs/results.md, "The RL expert's spread")."""
    gate_specialization: float = 0.1
    """[alpha] of eq. 7."""
    gate_load_balance: float = 1.0
    """[beta] of eq. 7."""
    gate_entropy: float = 0.01
    """[gamma] of eq. 7."""
    utd: int = 1
    """Critic updates per Stage II update (update-to-data ratio of the critic)."""
    image_shift: int = 4
    """DrQ random-shift padding, pixels."""
    bc_variance: str = "ensemble"
    """sigma_bc(s) of the gate: ensemble, the BC heads' spread; predictive, that spread plus the
    BC action's expected squared error (a learned ``bc_var`` head)."""
    gripper_learner: str = "dbc"
    """dbc: discrete BC of the gripper mode on D_bc (eq. 4, the paper's); dqn: a Q-function over
    the three modes trained by TD on D_rl (the ablation of the paper's Table 4)."""
    gripper_class_weighting: str = "balanced"
    """The DBC loss's weighting of the three modes: balanced, each mode present in a batch
    weighs as much as any other (demonstrations that close once and hold for hundreds of
    steps otherwise teach a head that never closes); none, eq. 4's plain mean."""
    dqn_epsilon: float = 0.1
    """epsilon-greedy exploration of the DQN gripper when acting stochastically."""
    sample_gripper: bool = True
    """A stochastic action samples the DBC gripper's mode from its classifier (as every result
    so far); False: takes its most likely mode, as a deterministic action does. The DBC learns
    by imitation alone, so a sampled mode explores nothing it learns from, and a rare mode
    sampled under a held object lets it go: acting alone, a towel_box policy lost 2 of 6
    episodes to it, 0 of 6 with the likeliest mode (docs/results.md, "The judge and the sampled
    gripper"); in training that alone did not stop Stage II's fall."""
    imitation_ignores: tuple[int, ...] = ()
    """Dimensions of the state observation the imitation experts (the BC heads, their
    ``bc_var`` head and the DBC gripper) do not read: zeroed, after normalisation, in what they
    see; the critic, the RL expert and the gate read everything. Set by the learner from
    ``learner.imitation_ignores`` (observation keys). A cloned policy that reads the hand's
    velocity learns to go on doing what it was doing, which predicts a smooth demonstrator's
    next action well and steers badly (the copycat problem of behaviour cloning:
    docs/learner.md)."""
    bc_q_filter: str = "none"
    """Which D_bc pairs BC imitates only where the critic prefers their label to the BC
    expert's own action, Q(s, a) >= Q(s, pi_bc(s)) (the Q-filter of Nair et al., 2018): none,
    every pair (eq. 1 as it is); corrections, a person's corrections (demonstrations and the
    policy's own successes always count); all, every pair. A person's correction that the
    critic rates below what BC would do there is a hand that answers the scene worse than
    the demonstrations' controller, and eq. 1 would average the two."""
    bc_min_correction: float = 0.0
    """A person's correction whose arm action has no component of at least this (normalised
    units; the hand still on the device while a button is down, waiting on the fingers) is
    left out of BC's loss (eq. 1); the DBC still imitates its button, the critic still learns
    from it. A person stops to watch the fingers close where the demonstrations close on the
    move, and a BC expert fit to both stalls there. 0: every correction is imitated."""
    algorithm: str = "mori"
    """mori: this agent; conrft: the ConRFT baseline (:mod:`mori.policies.conrft`), which
    reads the fields above that the two share (networks' widths, critic, optimiser,
    discount, cameras) and its own :class:`~mori.policies.conrft.ConRFTConfig`."""

    def __post_init__(self) -> None:
        numbers = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), float)
        }
        bad = [k for k, v in numbers.items() if not math.isfinite(v)]
        if bad:
            raise ConfigError(f"agent: {', '.join(bad)} must be finite")
        positive = ("lr", "lr_temperature", "grad_clip", "init_temperature", "awac_lambda",
                    "awac_max_weight")  # fmt: skip
        bad = [k for k in positive if not getattr(self, k) > 0]
        if bad:
            raise ConfigError(f"agent: {', '.join(bad)} must be > 0")
        not_negative = ("bc_regularizer", "gate_specialization", "gate_load_balance",
                        "gate_entropy")  # fmt: skip
        bad = [k for k in not_negative if getattr(self, k) < 0]
        if bad:
            raise ConfigError(f"agent: {', '.join(bad)} must be >= 0")
        if not 0 < self.polyak <= 1:
            raise ConfigError("agent: polyak must be in (0, 1]")
        if not (self.hidden and self.gate_hidden) or min(*self.hidden, *self.gate_hidden) < 1:
            raise ConfigError("agent: hidden and gate_hidden need at least one layer, each >= 1")
        if self.cameras < 0 or self.image_size < 8 or self.image_shift < 0:
            raise ConfigError("agent: cameras >= 0, image_size >= 8 and image_shift >= 0")
        if self.critic_ensemble < 2:
            raise ConfigError("critic_ensemble must be >= 2 for clipped double-Q")
        if any(d < 0 for d in self.imitation_ignores):
            raise ConfigError("imitation_ignores must be observation dimensions (>= 0)")
        if self.bc_heads < 2:
            raise ConfigError("bc_heads must be >= 2 to measure the BC expert's spread")
        if not 0 < self.bc_bootstrap <= 1:
            raise ConfigError("bc_bootstrap must be in (0, 1]")
        if not 0 <= self.discount < 1:
            raise ConfigError("discount must be in [0, 1)")
        if self.utd < 1 or self.value_samples < 1:
            raise ConfigError("utd and value_samples must be >= 1")
        if self.bc_regularizer_action not in ("sample", "mean"):
            raise ConfigError(
                f"bc_regularizer_action must be sample or mean, got {self.bc_regularizer_action!r}"
            )
        if self.gripper_learner not in ("dbc", "dqn"):
            raise ConfigError(f"gripper_learner must be dbc or dqn, got {self.gripper_learner!r}")
        if self.gripper_class_weighting not in ("balanced", "none"):
            raise ConfigError(
                "gripper_class_weighting must be balanced or none, got "
                f"{self.gripper_class_weighting!r}"
            )
        if not 0.0 <= self.dqn_epsilon <= 1.0:
            raise ConfigError("dqn_epsilon must be in [0, 1]")
        if self.bc_variance not in ("ensemble", "predictive"):
            raise ConfigError(
                f"bc_variance must be ensemble or predictive, got {self.bc_variance!r}"
            )
        if self.algorithm not in ("mori", "conrft"):
            raise ConfigError(f"algorithm must be mori or conrft, got {self.algorithm!r}")
        if self.bc_q_filter not in BC_Q_FILTERS:
            raise ConfigError(
                f"bc_q_filter must be {' or '.join(BC_Q_FILTERS)}, got {self.bc_q_filter!r}"
            )
        if self.bc_q_filter != "none" and self.algorithm != "mori":
            raise ConfigError(f"bc_q_filter is read by the MoRI agent, not {self.algorithm}")
        if not 0.0 <= self.bc_min_correction <= 1.0:
            raise ConfigError("bc_min_correction must be in [0, 1] (normalised action units)")
        if self.bc_min_correction > 0 and self.algorithm != "mori":
            raise ConfigError(f"bc_min_correction is read by the MoRI agent, not {self.algorithm}")


@flax.struct.dataclass
class BCStep:
    """What a BC step gives besides the new state."""

    metrics: dict[str, jax.Array]
    sigma_bc: jax.Array
    """(B,) the gate's sigma_bc(s) of the batch, from the step's own forward passes (before
    the step's update): the gate's step reuses it instead of running the heads again."""


def hard_switch(weights: jax.Array, bc_action: jax.Array, rl_action: jax.Array):
    """Eq. 8: the BC action where w_bc > w_rl, else the RL action; also the chosen expert."""
    use_bc = weights[..., 0] > weights[..., 1]
    action = jnp.where(use_bc[..., None], bc_action, rl_action)
    return action, jnp.where(use_bc, BC, RL)


def sigma_rl_of(mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Delta-method variance of tanh(u), u ~ N(mean, std^2), averaged over dimensions."""
    return jnp.mean((1.0 - jnp.tanh(mean) ** 2) ** 2 * jnp.exp(2.0 * log_std), axis=-1)


def sigma_bc_of(head_actions: jax.Array) -> jax.Array:
    """Variance of the BC heads (heads, ..., A) around their mean, averaged over dimensions."""
    return jnp.mean(jnp.var(head_actions, axis=0), axis=-1)


class MoRIAgent(ActorCritic):
    """Pure functions of the MoRI learner for fixed observation and action sizes."""

    def __init__(self, obs_dim: int, action_dim: int, config: MoRIConfig | None = None):
        cfg = config or MoRIConfig()
        self.target_entropy = (
            -0.5 * action_dim if cfg.target_entropy is None else float(cfg.target_entropy)
        )
        self.bc = BCEnsemble(action_dim, cfg.bc_heads, cfg.hidden)
        self.actor = TanhGaussianActor(action_dim, cfg.hidden)
        self.gripper = GripperExpert(cfg.hidden)
        self.gate = Gate(cfg.gate_hidden)
        self.bc_var = ResidualVariance(cfg.gate_hidden)
        self.predictive = cfg.bc_variance == "predictive"
        self.heads = HEADS + (PREDICTIVE_HEADS if self.predictive else ())
        if any(d >= obs_dim for d in cfg.imitation_ignores):
            raise ConfigError(
                f"imitation_ignores names dimensions {sorted(cfg.imitation_ignores)} of a "
                f"{obs_dim}-dimensional observation"
            )
        super().__init__(obs_dim, action_dim, cfg)

    # -- initialisation --

    def init(self, rng: jax.Array) -> AgentState:
        cfg = self.config
        keys = jax.random.split(rng, 8)
        params, feat = self._shared_params(keys[0], keys[3])
        params |= {
            "bc": self.bc.init(keys[1], feat)["params"],
            "actor": self.actor.init(keys[2], feat)["params"],
            "gripper": self.gripper.init(keys[4], feat)["params"],
            "gate": self.gate.init(keys[5], feat)["params"],
            "log_alpha": jnp.log(jnp.asarray(cfg.init_temperature, jnp.float32)),
            **({"bc_var": self.bc_var.init(keys[7], feat)["params"]} if self.predictive else {}),
        }
        return self._state(params, keys[6], target_gripper=params["gripper"])

    # -- forward passes --

    def _imitation_view(self, feat: jax.Array) -> jax.Array:
        """``feat`` as the imitation experts read it: the ignored dimensions zeroed (the
        demonstrations' mean, after normalisation)."""
        ignored = self.config.imitation_ignores
        if not ignored:
            return feat
        keep = np.ones(feat.shape[-1], np.float32)
        keep[list(ignored)] = 0.0
        return feat * keep

    def _policy_sample(self, actor_params, feat, rng):
        mean, log_std = self.actor.apply({"params": actor_params}, feat)
        u = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
        return jnp.tanh(u), losses.tanh_gaussian_log_prob_pre(mean, log_std, u), mean, log_std

    def _next_action(self, actor_params, feat, rng) -> jax.Array:
        return self._policy_sample(actor_params, feat, rng)[0]

    def _act(self, params, obs, rng, images=None, *, deterministic: bool = True) -> ActOutput:
        """The MoRI action for observations (..., obs_dim): eq. 8 plus the DBC gripper mode."""
        feat = self.features(params["encoder"], self._normalized(params, obs), images)
        feat_il = self._imitation_view(feat)
        heads = self.bc.apply({"params": params["bc"]}, feat_il)
        bc_action = jnp.mean(heads, axis=0)
        mean, log_std = self.actor.apply({"params": params["actor"]}, feat)
        k_a, k_g = jax.random.split(rng)
        if deterministic:
            rl_action = jnp.tanh(mean)
        else:
            rl_action = jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(k_a, mean.shape))
        # DBC imitates, so reads the imitation view; the DQN ablation learns by TD, as the
        # critic does, and reads everything.
        grip_feat = feat if self.config.gripper_learner == "dqn" else feat_il
        logits = self.gripper.apply({"params": params["gripper"]}, grip_feat)
        if deterministic:
            grip = jnp.argmax(logits, axis=-1)
        elif self.config.gripper_learner == "dqn":  # epsilon-greedy on the modes' Q-values
            k_e, k_m = jax.random.split(k_g)
            explore = jax.random.bernoulli(k_e, self.config.dqn_epsilon, logits.shape[:-1])
            uniform = jax.random.randint(k_m, logits.shape[:-1], 0, logits.shape[-1])
            grip = jnp.where(explore, uniform, jnp.argmax(logits, axis=-1))
        elif self.config.sample_gripper:
            grip = jax.random.categorical(k_g, logits, axis=-1)
        else:
            grip = jnp.argmax(logits, axis=-1)
        weights = self.gate.apply({"params": params["gate"]}, feat)
        action, expert = hard_switch(weights, bc_action, rl_action)
        both = jnp.stack([bc_action, rl_action])
        critic = self.critic.apply(
            {"params": params["critic"]}, jnp.broadcast_to(feat, (2, *feat.shape)), both
        )
        q = jnp.min(critic, axis=0)  # (2, ...): Q of the BC action, of the RL action
        return ActOutput(
            action=action,
            gripper=grip,
            expert=expert,
            weights=weights,
            bc_action=bc_action,
            rl_action=rl_action,
            sigma_bc=self._sigma_bc(heads, self._bc_log_var(params, feat_il)),
            sigma_rl=sigma_rl_of(mean, log_std),
            q_bc=q[0],
            q_rl=q[1],
        )

    def _bc_log_var(self, params, feat) -> jax.Array | None:
        """The ``bc_var`` head's log expected squared error, None without the head."""
        if not self.predictive:
            return None
        return self.bc_var.apply({"params": params["bc_var"]}, feat)

    @staticmethod
    def _sigma_bc(heads, log_var) -> jax.Array:
        """The gate's sigma_bc(s): the heads' spread, plus the expected squared error of their
        mean where the ``bc_var`` head gives it (``log_var`` not None)."""
        spread = sigma_bc_of(heads)
        return spread if log_var is None else spread + jnp.exp(log_var)

    # -- steps of single heads (each returns new state pieces for its own head only) --

    def _bc_step(self, state: AgentState, batch: Batch, feat) -> tuple[AgentState, BCStep]:
        cfg = self.config
        if batch.uid is None:
            raise ConfigError("the BC step needs the batch's transition ids (Batch.uid)")
        mask = bootstrap_mask(batch.uid, cfg.bc_heads, cfg.bc_bootstrap)
        feat_all, feat = feat, self._imitation_view(feat)

        def loss_fn(bc_params):
            heads = self.bc.apply({"params": bc_params}, feat)
            # The options' weights judge BC's action before this step: the same forward pass.
            bc_action = jax.lax.stop_gradient(jnp.mean(heads, axis=0))
            weight, parts = self._imitation_weights(state.params, batch, feat_all, bc_action)
            pairs = mask if weight is None else mask * weight
            return losses.bc_loss(heads, batch.bc_target, pairs), (heads, parts)

        (loss, (heads, metrics)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params["bc"]
        )
        state = self._apply(state, "bc", grads)
        metrics = {**metrics, "bc_loss": loss}
        log_var = None
        if self.predictive:  # the squared error of the executed (mean) action, per dimension
            error = jnp.mean((jnp.mean(heads, axis=0) - batch.bc_target) ** 2, axis=-1)

            def var_fn(var_params):
                log_var = self.bc_var.apply({"params": var_params}, feat)
                return losses.residual_variance_loss(log_var, error), log_var

            (v_loss, log_var), v_grads = jax.value_and_grad(var_fn, has_aux=True)(
                state.params["bc_var"]
            )
            state = self._apply(state, "bc_var", v_grads)
            metrics["bc_var_loss"] = v_loss
        # sigma_bc before this step, from the forward passes above, for the gate to reuse.
        return state, BCStep(metrics, self._sigma_bc(heads, log_var))

    def _imitation_weights(
        self, params, batch: Batch, feat, bc_action
    ) -> tuple[jax.Array | None, dict[str, jax.Array]]:
        """(B,) weights of the batch's pairs in eq. 1 under :attr:`MoRIConfig.bc_q_filter` and
        :attr:`MoRIConfig.bc_min_correction` (None with both off), and what each left out.
        The critic reads ``feat``; ``bc_action`` is the BC expert's action on the batch."""
        cfg = self.config
        if cfg.bc_q_filter == "none" and cfg.bc_min_correction == 0:
            return None, {}
        by_corrections = cfg.bc_q_filter == "corrections" or cfg.bc_min_correction > 0
        if by_corrections and batch.corrected is None:
            raise ConfigError(
                "bc_q_filter = corrections and bc_min_correction need the batch's Batch.corrected"
            )
        weight, metrics = jnp.ones(batch.bc_target.shape[0]), {}
        if cfg.bc_q_filter != "none":
            critic = self.critic.apply(
                {"params": params["critic"]},
                jnp.broadcast_to(feat, (2, *feat.shape)),
                jnp.stack([batch.bc_target, bc_action]),
            )
            q = jnp.min(critic, axis=0)  # clipped double-Q of the label, of BC's action
            better = losses.q_filter(q[0], q[1])
            every = jnp.ones_like(better, bool)
            filtered = batch.corrected > 0 if cfg.bc_q_filter == "corrections" else every
            weight = jnp.where(filtered, better, weight)
            kept = jnp.sum(jnp.where(filtered, better, 0.0)) / jnp.maximum(jnp.sum(filtered), 1)
            metrics["bc_q_kept"] = kept
        if cfg.bc_min_correction > 0:
            moving = jnp.max(jnp.abs(batch.bc_target), axis=-1) >= cfg.bc_min_correction
            still = (batch.corrected > 0) & ~moving
            weight = jnp.where(still, 0.0, weight)
            metrics["bc_still_share"] = jnp.mean(still)
        return weight, metrics

    def _dbc_step(self, state: AgentState, batch: Batch, feat) -> tuple[AgentState, dict]:
        weight = None
        if self.config.gripper_class_weighting == "balanced":
            weight = losses.balanced_class_weights(batch.gripper)
        feat = self._imitation_view(feat)

        def loss_fn(gripper_params):
            logits = self.gripper.apply({"params": gripper_params}, feat)
            return losses.dbc_loss(logits, batch.gripper, weight)

        loss, grads = jax.value_and_grad(loss_fn)(state.params["gripper"])
        return self._apply(state, "gripper", grads), {"dbc_loss": loss}

    def _dqn_step(self, state: AgentState, batch: Batch, feat, rng) -> tuple[AgentState, dict]:
        """The ablation's gripper: one TD step of Q(s, mode), then its Polyak target."""
        cfg = self.config
        next_images = self._augment(rng, batch.next_images)
        next_feat = self.features(state.target_encoder, batch.next_obs, next_images)
        next_q = self.gripper.apply({"params": state.target_gripper}, next_feat)

        def loss_fn(gripper_params):
            q = self.gripper.apply({"params": gripper_params}, feat)
            return losses.dqn_gripper_loss(
                q, batch.gripper, batch.reward, batch.done, next_q, cfg.discount
            )

        loss, grads = jax.value_and_grad(loss_fn)(state.params["gripper"])
        state = self._apply(state, "gripper", grads)
        target = optax.incremental_update(state.params["gripper"], state.target_gripper, cfg.polyak)
        return state.replace(target_gripper=target), {"dqn_loss": loss}

    def _awac_step(self, state: AgentState, batch: Batch, feat, rng) -> tuple[AgentState, dict]:
        cfg = self.config
        p = state.params
        q_data = jnp.min(self.critic.apply({"params": p["critic"]}, feat, batch.action), axis=0)
        keys = jax.random.split(rng, cfg.value_samples)

        def q_of_sample(k):
            a, _, _, _ = self._policy_sample(p["actor"], feat, k)
            return jnp.min(self.critic.apply({"params": p["critic"]}, feat, a), axis=0)

        value = jnp.mean(jax.vmap(q_of_sample)(keys), axis=0)
        advantage = q_data - value

        def loss_fn(actor_params):
            mean, log_std = self.actor.apply({"params": actor_params}, feat)
            log_prob = losses.tanh_gaussian_log_prob(mean, log_std, batch.action)
            return losses.awac_actor_loss(log_prob, advantage, cfg.awac_lambda, cfg.awac_max_weight)

        loss, grads = jax.value_and_grad(loss_fn)(p["actor"])
        return self._apply(state, "actor", grads), {
            "awac_loss": loss,
            "advantage": jnp.mean(advantage),
        }

    def _sac_step(self, state: AgentState, batch: Batch, feat, rng) -> tuple[AgentState, dict]:
        cfg = self.config
        p = state.params
        alpha = jnp.exp(p["log_alpha"])
        bc_action = jnp.mean(self.bc.apply({"params": p["bc"]}, self._imitation_view(feat)), axis=0)

        def loss_fn(actor_params):
            a, log_prob, mean, _ = self._policy_sample(actor_params, feat, rng)
            q = jnp.min(self.critic.apply({"params": p["critic"]}, feat, a), axis=0)
            rl_action = a if cfg.bc_regularizer_action == "sample" else jnp.tanh(mean)
            loss = losses.sac_actor_loss(
                q, log_prob, alpha, rl_action, bc_action, cfg.bc_regularizer
            )
            return loss, log_prob

        (loss, log_prob), grads = jax.value_and_grad(loss_fn, has_aux=True)(p["actor"])
        state = self._apply(state, "actor", grads)

        def temp_fn(log_alpha):
            return losses.temperature_loss(log_alpha, log_prob, self.target_entropy)

        t_loss, t_grad = jax.value_and_grad(temp_fn)(state.params["log_alpha"])
        state = self._apply(state, "log_alpha", t_grad)
        return state, {
            "actor_loss": loss,
            "entropy": -jnp.mean(log_prob),
            "alpha": alpha,
            "temperature_loss": t_loss,
        }

    def _gate_step(self, state: AgentState, feat, s_bc=None) -> tuple[AgentState, dict]:
        cfg = self.config
        p = state.params
        if s_bc is None:
            feat_il = self._imitation_view(feat)
            heads = self.bc.apply({"params": p["bc"]}, feat_il)
            s_bc = self._sigma_bc(heads, self._bc_log_var(p, feat_il))
        mean, log_std = self.actor.apply({"params": p["actor"]}, feat)
        s_bc = jax.lax.stop_gradient(s_bc)
        s_rl = jax.lax.stop_gradient(sigma_rl_of(mean, log_std))

        def loss_fn(gate_params):
            w = self.gate.apply({"params": gate_params}, feat)
            loss, parts = losses.moe_gate_loss(
                w,
                s_bc,
                s_rl,
                specialization=cfg.gate_specialization,
                load_balance=cfg.gate_load_balance,
                entropy=cfg.gate_entropy,
            )
            return loss, (parts, w)

        (loss, (parts, w)), grads = jax.value_and_grad(loss_fn, has_aux=True)(p["gate"])
        state = self._apply(state, "gate", grads)
        return state, {
            "gate_loss": loss,
            "w_rl": jnp.mean(w[:, 1]),
            "sigma_bc": jnp.mean(s_bc),
            "sigma_rl": jnp.mean(s_rl),
            **{f"gate_{k}": v for k, v in parts.items()},
        }

    # -- the two stages --

    def _offline_update(self, state: AgentState, demo: Batch) -> tuple[AgentState, dict]:
        """Stage I: BC, DBC, critic and AWAC actor on a D_demo batch; the gate untouched."""
        # Every key is used once; the first is carried to the next update and used by none.
        rng, k_c, k_f, k_g, k_aw = jax.random.split(state.rng, 5)
        state = state.replace(rng=rng)
        demo = self._normalized_batch(state, demo)
        state, m_c = self._critic_step(state, demo, k_c)
        feat = self._detached_features(state, demo, k_f)
        state, bc = self._bc_step(state, demo, feat)
        m_bc = bc.metrics
        if self.config.gripper_learner == "dqn":
            state, m_g = self._dqn_step(state, demo, feat, k_g)
        else:
            state, m_g = self._dbc_step(state, demo, feat)
        state, m_a = self._awac_step(state, demo, feat, k_aw)
        return state, {**m_c, **m_bc, **m_g, **m_a}

    def _online_update(
        self, state: AgentState, bc_batch: Batch, rl_batch: Batch
    ) -> tuple[AgentState, dict]:
        """Stage II: critic x utd and SAC actor on D_rl; BC, DBC and gate on D_bc.

        With utd > 1 the D_rl batch is split into utd minibatches, one per critic step.
        """
        cfg = self.config
        # Every key is used once; the first is carried to the next update and used by none.
        rng, k_c, k_f, k_g, k_sac, k_fb = jax.random.split(state.rng, 6)
        state = state.replace(rng=rng)
        bc_batch = self._normalized_batch(state, bc_batch)
        rl_batch = self._normalized_batch(state, rl_batch)
        if cfg.utd == 1:
            state, m_c = self._critic_step(state, rl_batch, k_c)
        else:
            minis = jax.tree.map(
                lambda x: x.reshape(cfg.utd, x.shape[0] // cfg.utd, *x.shape[1:]), rl_batch
            )
            state, m_cs = jax.lax.scan(
                lambda s, inp: self._critic_step(s, *inp),
                state,
                (minis, jax.random.split(k_c, cfg.utd)),
            )
            m_c = jax.tree.map(lambda x: x[-1], m_cs)
        feat_rl = self._detached_features(state, rl_batch, k_f)
        state, m_a = self._sac_step(state, rl_batch, feat_rl, k_sac)
        feat_bc = self._detached_features(state, bc_batch, k_fb)
        state, bc = self._bc_step(state, bc_batch, feat_bc)
        if cfg.gripper_learner == "dqn":  # TD on D_rl, where the rewards are
            state, m_g = self._dqn_step(state, rl_batch, feat_rl, k_g)
        else:
            state, m_g = self._dbc_step(state, bc_batch, feat_bc)
        state, m_gate = self._gate_step(state, feat_bc, bc.sigma_bc)
        return state, {**m_c, **m_a, **bc.metrics, **m_g, **m_gate}


@functools.lru_cache(maxsize=8)
def shared_agent(
    obs_dim: int, action_dim: int, config: MoRIConfig, conrft: ConRFTConfig | None = None
) -> Agent:
    """One agent (and so one set of compiled functions) per (sizes, configs) in a process:
    MoRI, or with ``config.algorithm == "conrft"`` the ConRFT baseline with ``conrft``."""
    if config.algorithm == "conrft":
        from mori.policies.conrft import ConRFTAgent, ConRFTConfig

        return ConRFTAgent(obs_dim, action_dim, config, conrft or ConRFTConfig())
    return MoRIAgent(obs_dim, action_dim, config)


def param_count(tree) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))


__all__ = [
    "BC",
    "RL",
    "ActOutput",
    "AgentState",
    "Batch",
    "MoRIAgent",
    "MoRIConfig",
    "hard_switch",
    "param_count",
    "shared_agent",
    "sigma_bc_of",
    "sigma_rl_of",
]
