"""Each loss of the paper against an independent NumPy re-derivation: value and gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mori.policies import losses


@pytest.fixture(autouse=True)
def x64():
    """Float64 for exact comparisons, in these tests only."""
    with jax.enable_x64(True):
        yield


def num_grad(f, x, eps=1e-6):
    """Central finite differences of a scalar NumPy function."""
    g = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        i = it.multi_index
        xp, xm = x.copy(), x.copy()
        xp[i] += eps
        xm[i] -= eps
        g[i] = (f(xp) - f(xm)) / (2 * eps)
    return g


def check(jax_fn, np_fn, x, rtol=1e-6):
    value = float(jax_fn(jnp.asarray(x)))
    assert value == pytest.approx(np_fn(x), rel=rtol, abs=1e-9)
    grad = np.asarray(jax.grad(jax_fn)(jnp.asarray(x)))
    np.testing.assert_allclose(grad, num_grad(np_fn, x), rtol=1e-4, atol=1e-6)


def test_bc_mse_eq1(rng):
    pred, target = rng.normal(size=(5, 16, 6)), rng.normal(size=(16, 6))
    mask = (rng.uniform(size=(5, 16)) < 0.8).astype(float)

    def ref(p):  # mean over (head, sample) pairs in the mask of ||p - a||^2
        sq = ((p - target) ** 2).sum(-1)
        return (sq * mask).sum() / mask.sum()

    check(lambda p: losses.bc_loss(p, jnp.asarray(target), jnp.asarray(mask)), ref, pred)
    check(
        lambda p: losses.bc_loss(p, jnp.asarray(target)),
        lambda p: ((p - target) ** 2).sum(-1).mean(),
        pred,
    )


def test_td_target_is_clipped_double_q(rng):
    r, done = rng.normal(size=8), (rng.uniform(size=8) < 0.3).astype(float)
    q1, q2 = rng.normal(size=8), rng.normal(size=8)
    y = losses.td_target(jnp.asarray(r), jnp.asarray(done), jnp.asarray(np.stack([q1, q2])), 0.9)
    np.testing.assert_allclose(y, r + 0.9 * (1 - done) * np.minimum(q1, q2))


def test_critic_loss_eq2_eq5(rng):
    q, y = rng.normal(size=(2, 32)), rng.normal(size=32)
    check(
        lambda q_: losses.critic_loss(q_, jnp.asarray(y)),
        lambda q_: sum(((qi - y) ** 2).mean() for qi in q_),
        q,
    )


def _np_tanh_gauss_logp(mean, log_std, a):
    u = np.arctanh(a)
    std = np.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return (gauss - np.log(1 - a**2)).sum(-1)


def test_tanh_gaussian_log_prob_is_the_change_of_variables(rng):
    mean, log_std = rng.normal(size=(10, 6)), rng.normal(-1, 0.3, size=(10, 6))
    a = np.tanh(rng.normal(size=(10, 6)))
    np.testing.assert_allclose(
        losses.tanh_gaussian_log_prob(mean, log_std, a),
        _np_tanh_gauss_logp(mean, log_std, a),
        rtol=1e-6,
    )


def test_awac_eq3(rng):
    mean, log_std = rng.normal(size=(16, 4)), rng.normal(-0.5, 0.2, size=(16, 4))
    a = np.tanh(rng.normal(size=(16, 4)))
    adv = rng.normal(0, 2.0, size=16)
    lam, wmax = 0.7, 5.0

    def ref(m):
        w = np.minimum(np.exp(adv / lam), wmax)
        return -(_np_tanh_gauss_logp(m, log_std, a) * w).mean()

    def jfn(m):
        lp = losses.tanh_gaussian_log_prob(m, jnp.asarray(log_std), jnp.asarray(a))
        return losses.awac_actor_loss(lp, jnp.asarray(adv), lam, wmax)

    check(jfn, ref, mean)
    assert np.exp(adv / lam).max() > wmax  # the clip is exercised


def test_sac_actor_eq6(rng):
    q, logp = rng.normal(size=16), rng.normal(size=16)
    rl, bc = rng.normal(size=(16, 6)), rng.normal(size=(16, 6))
    alpha, beta = 0.2, 2.5

    def ref(rl_):
        return -(q + alpha * (-logp) - beta * ((rl_ - bc) ** 2).sum(-1)).mean()

    check(
        lambda x: losses.sac_actor_loss(
            jnp.asarray(q), jnp.asarray(logp), jnp.asarray(alpha), x, jnp.asarray(bc), beta
        ),
        ref,
        rl,
    )
    # and through Q and log pi
    check(
        lambda x: losses.sac_actor_loss(
            x, jnp.asarray(logp), jnp.asarray(alpha), jnp.asarray(rl), jnp.asarray(bc), beta
        ),
        lambda x: -(x + alpha * (-logp) - beta * ((rl - bc) ** 2).sum(-1)).mean(),
        q,
    )


def test_temperature_moves_alpha_toward_the_target_entropy(rng):
    logp = rng.normal(size=32)
    g = jax.grad(lambda la: losses.temperature_loss(la, jnp.asarray(logp), -3.0))(0.0)
    # d/d(log alpha) of -log_alpha * mean(logp + H_target) = -mean(logp + H_target)
    assert float(g) == pytest.approx(-(logp - 3.0).mean())


def test_dbc_cross_entropy_eq4(rng):
    logits, labels = rng.normal(size=(20, 3)), rng.integers(0, 3, 20)

    def ref(z):
        logp = z - np.log(np.exp(z).sum(-1, keepdims=True))
        return -logp[np.arange(20), labels].mean()

    check(lambda z: losses.dbc_loss(z, jnp.asarray(labels)), ref, logits)


def test_moe_gate_loss_eq7_four_terms(rng):
    logits = rng.normal(size=(24, 2))
    s_bc, s_rl = rng.uniform(0, 1, 24), rng.uniform(0, 1, 24)
    a, b, c = 0.3, 1.5, 0.05

    def weights(z):
        e = np.exp(z - z.max(-1, keepdims=True))
        return e / e.sum(-1, keepdims=True)

    def ref(z):
        w = weights(z)
        wb, wr = w[:, 0], w[:, 1]
        variance = (wb * s_bc + wr * s_rl).mean()
        special = (0.5 - np.abs(wb - 0.5)).mean()
        balance = (wb.mean() - 0.5) ** 2 + (wr.mean() - 0.5) ** 2
        entropy = (-(w * np.log(w)).sum(-1)).mean()
        return variance + a * special + b * balance + c * (-entropy)

    def jfn(z):
        w = jax.nn.softmax(z, axis=-1)
        return losses.moe_gate_loss(
            w, jnp.asarray(s_bc), jnp.asarray(s_rl), specialization=a, load_balance=b, entropy=c
        )[0]

    check(jfn, ref, logits)


def test_dqn_gripper_loss_is_the_one_step_td_error(rng):
    q = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    next_q = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    mode = jnp.asarray([0, 1, 2, 1, 0])
    reward = jnp.asarray(rng.uniform(size=5), jnp.float32)
    done = jnp.asarray([0, 0, 1, 0, 1], jnp.float32)
    expected = np.mean(
        [
            (
                float(q[i, int(mode[i])])
                - (float(reward[i]) + 0.9 * (1 - float(done[i])) * float(np.max(next_q[i])))
            )
            ** 2
            for i in range(5)
        ]
    )
    got = losses.dqn_gripper_loss(q, mode, reward, done, next_q, 0.9)
    assert float(got) == pytest.approx(expected, rel=1e-5)
