"""The losses of the paper's Method section, one pure function each, on plain arrays.

Equation numbers follow the paper (shared/paper). Network outputs come in as arrays, so each
loss can be checked against a NumPy re-derivation and differentiated by whoever calls it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

TANH_EPS = 1e-6


def bc_loss(pred: jax.Array, action: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Eq. 1: E ||pi_bc(s) - a||^2.

    ``pred`` is (heads, B, A) or (B, A); ``mask`` (heads, B) gives each head its bootstrap
    sample (mean over the masked pairs; without a mask, over all).
    """
    sq = jnp.sum((pred - action) ** 2, axis=-1)
    if mask is None:
        return jnp.mean(sq)
    return jnp.sum(sq * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def q_filter(q_label: jax.Array, q_policy: jax.Array) -> jax.Array:
    """The Q-filter of imitation (Nair et al., 2018): 1.0 where the critic values the label
    action at least as much as the BC expert's own action, Q(s, a) >= Q(s, pi_bc(s)), else 0.0;
    a weight of each pair in eq. 1, with no gradient."""
    return jax.lax.stop_gradient((q_label >= q_policy).astype(jnp.float32))


def residual_variance_loss(log_var: jax.Array, squared_error: jax.Array) -> jax.Array:
    """Gaussian negative log-likelihood of the BC expert's errors, up to constants:
    E[e / v + log v] over (s, e), v = exp(log_var(s)); its minimiser is v(s) = E[e | s]."""
    e = jax.lax.stop_gradient(squared_error)
    return jnp.mean(e * jnp.exp(-log_var) + log_var)


def td_target(
    reward: jax.Array, done: jax.Array, next_q_target: jax.Array, discount: float
) -> jax.Array:
    """y = r + gamma (1 - done) min_i Qbar_i(s', a'), a' ~ pi(s') (clipped double-Q).

    ``next_q_target`` is (ensemble, B). The paper's eq. 2/5 have no entropy bonus in y; terminal
    transitions (success) do not bootstrap.
    """
    return reward + discount * (1.0 - done) * jnp.min(next_q_target, axis=0)


def critic_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """Eqs. 2 and 5: E (Q_phi(s, a) - y)^2, summed over ensemble members, mean over the batch."""
    return jnp.sum(jnp.mean((q - jax.lax.stop_gradient(target)) ** 2, axis=-1))


def tanh_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """log pi(a|s) for a = tanh(u), u ~ N(mean, std^2); ``action`` in (-1, 1). Sum over dims."""
    a = jnp.clip(action, -1.0 + TANH_EPS, 1.0 - TANH_EPS)
    u = jnp.arctanh(a)
    return tanh_gaussian_log_prob_pre(mean, log_std, u)


def tanh_gaussian_log_prob_pre(mean: jax.Array, log_std: jax.Array, u: jax.Array) -> jax.Array:
    """log pi(tanh(u)|s) from the pre-squash sample u (numerically stable Jacobian term)."""
    gauss = -0.5 * (((u - mean) / jnp.exp(log_std)) ** 2 + 2.0 * log_std + jnp.log(2.0 * jnp.pi))
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.sum(gauss - log_det, axis=-1)


def awac_actor_loss(
    log_prob: jax.Array, advantage: jax.Array, lam: float, max_weight: float
) -> jax.Array:
    """Eq. 3: -E[log pi(a|s) exp(A(s, a) / lambda)], the weight clipped at ``max_weight``."""
    weight = jnp.minimum(jnp.exp(jax.lax.stop_gradient(advantage) / lam), max_weight)
    return -jnp.mean(log_prob * weight)


def sac_actor_loss(
    q: jax.Array,
    log_prob: jax.Array,
    alpha: jax.Array,
    rl_action: jax.Array,
    bc_action: jax.Array,
    beta: float,
) -> jax.Array:
    """Eq. 6: -E[Q(s, a~pi) + alpha H(pi(.|s)) - beta ||pi_rl(s) - pi_bc(s)||^2].

    The entropy is estimated by -log pi(a|s) of the reparameterised sample; ``alpha`` and the
    BC action are constants here.
    """
    entropy = -log_prob
    reg = jnp.sum((rl_action - jax.lax.stop_gradient(bc_action)) ** 2, axis=-1)
    return -jnp.mean(q + jax.lax.stop_gradient(alpha) * entropy - beta * reg)


def temperature_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> jax.Array:
    """SAC's adaptive temperature: alpha rises while the entropy is below its target."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def dbc_loss(
    logits: jax.Array, label: jax.Array, class_weight: jax.Array | None = None
) -> jax.Array:
    """Eq. 4: -E log pi_dbc(a_g|s) over the three gripper modes (open, hold, close).

    ``class_weight`` (modes,), optional, weighs each sample by its label's weight (a weighted
    mean): :func:`balanced_class_weights` makes a rare mode count as much as a common one.
    """
    log_p = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.take_along_axis(log_p, label[..., None], axis=-1)[..., 0]
    if class_weight is None:
        return jnp.mean(nll)
    w = class_weight[label]
    return jnp.sum(w * nll) / jnp.maximum(jnp.sum(w), 1e-8)


def balanced_class_weights(label: jax.Array, classes: int = 3) -> jax.Array:
    """(classes,) weights inverse to each label's count in the batch, so every mode present
    carries the same total weight (a mode absent from the batch gets 0)."""
    counts = jnp.sum(jax.nn.one_hot(label, classes), axis=tuple(range(label.ndim)))
    present = jnp.sum(counts > 0)
    return jnp.where(counts > 0, label.size / (present * jnp.maximum(counts, 1.0)), 0.0)


def dqn_gripper_loss(
    q: jax.Array,
    mode: jax.Array,
    reward: jax.Array,
    done: jax.Array,
    next_q_target: jax.Array,
    discount: float,
) -> jax.Array:
    """The DQN gripper of the ablation: E (Q(s, m) - (r + gamma (1 - done) max_m' Qbar(s', m')))^2
    over the three gripper modes, ``q`` and ``next_q_target`` (B, 3), ``mode`` (B,)."""
    y = reward + discount * (1.0 - done) * jnp.max(next_q_target, axis=-1)
    q_m = jnp.take_along_axis(q, mode[..., None], axis=-1)[..., 0]
    return jnp.mean((q_m - jax.lax.stop_gradient(y)) ** 2)


def calql_penalty(
    q_samples: jax.Array,
    q_data: jax.Array,
    mc_return: jax.Array,
    alpha: float,
    temperature: float = 1.0,
) -> jax.Array:
    """Cal-QL's conservative term (Nakamoto et al., 2023), in the form ConRFT's code uses:
    alpha E_D [tau log mean_j exp(Qc_j / tau) - Q(s, a)], the soft maximum over the sampled
    actions' calibrated values Qc_j = max(Q(s, a_j), V_mc(s)) and the data's own Q(s, a).

    ``q_samples`` is (ensemble, B, N) at the N sampled actions (random, current and next policy
    actions, all at s), ``q_data`` (ensemble, B) at the data's; the mean over ensemble members
    and the batch, as the TD loss beside it. The floor V_mc keeps the policy's values from being
    pushed below what the data's behaviour achieved; the data's Q inside the soft maximum bounds
    the term below by -tau log(N + 1), so a critic whose data Q already tops every sample is not
    pushed further.
    """
    calibrated = jnp.maximum(q_samples, mc_return[None, :, None])
    values = jnp.concatenate([calibrated, q_data[..., None]], axis=-1)
    soft_max = temperature * (logsumexp(values / temperature, axis=-1) - jnp.log(values.shape[-1]))
    return alpha * jnp.mean(soft_max - q_data)


def moe_gate_loss(
    weights: jax.Array,
    sigma_bc: jax.Array,
    sigma_rl: jax.Array,
    *,
    specialization: float,
    load_balance: float,
    entropy: float,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Eq. 7 over a batch: weighted variance + alpha specialisation + beta load balancing
    + gamma (-entropy). ``weights`` (B, 2) = (w_bc, w_rl); the sigmas (B,) are constants.

    E[w] in the load-balancing term is the batch mean of the weights.
    """
    w_bc, w_rl = weights[:, 0], weights[:, 1]
    s_bc, s_rl = jax.lax.stop_gradient(sigma_bc), jax.lax.stop_gradient(sigma_rl)
    variance = jnp.mean(w_bc * s_bc + w_rl * s_rl)
    special = jnp.mean(0.5 - jnp.abs(w_bc - 0.5))
    balance = (jnp.mean(w_bc) - 0.5) ** 2 + (jnp.mean(w_rl) - 0.5) ** 2
    ent = jnp.mean(-jnp.sum(weights * jnp.log(jnp.clip(weights, 1e-8, 1.0)), axis=-1))
    total = variance + specialization * special + load_balance * balance - entropy * ent
    return total, {
        "variance": variance,
        "specialization": special,
        "balance": balance,
        "entropy": ent,
    }
