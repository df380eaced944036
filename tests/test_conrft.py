"""The ConRFT baseline: the consistency policy's boundary condition, Cal-QL's term, and that
Stage I teaches the policy to denoise demonstrated actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pointmass import PointMassGrasp, demonstrations

from mori.errors import ConfigError
from mori.learning.learner import LearnerConfig, MoRILearner
from mori.policies import losses
from mori.policies.agent import MoRIConfig
from mori.policies.conrft import (
    ConRFTAgent,
    ConRFTConfig,
    bc_weights,
    c_skip_out,
    noise_levels,
)


def test_the_noise_schedule_and_the_boundary_condition():
    config = MoRIConfig(hidden=(16, 16), gate_hidden=(8, 8), algorithm="conrft")
    k_min, k_max = ConRFTConfig().k_min, ConRFTConfig().k_max
    assert (k_min, k_max) == (0.02, 80.0)  # the released sigma_min, sigma_max
    levels = np.asarray(noise_levels(k_min, k_max, 40))
    assert levels[0] == pytest.approx(k_min) and levels[-1] == pytest.approx(k_max)
    assert np.all(np.diff(levels) > 0)
    # Karras's schedule: the rho-th roots of the levels are evenly spaced.
    np.testing.assert_allclose(np.diff(levels ** (1 / 7)), np.diff(levels ** (1 / 7))[0], rtol=1e-4)
    skip, out = c_skip_out(jnp.asarray(k_min), k_min)
    assert float(skip) == pytest.approx(1.0) and float(out) == pytest.approx(0.0)
    # So f(a, k_min | s) = a whatever the network's weights.
    agent = ConRFTAgent(5, 3, config)
    state = agent.init(jax.random.PRNGKey(0))
    # Its own heads only: no BC ensemble, gate, gripper expert or temperature carried along.
    assert sorted(state.params) == ["actor", "critic", "encoder", "obs_norm"]
    a = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (4, 3)), jnp.float32)
    obs = jnp.ones((4, 5))
    f = agent.policy.apply({"params": state.params["actor"]}, obs, a, k_min)
    np.testing.assert_allclose(f, a, atol=1e-6)


def test_the_denoising_loss_is_weighted_by_signal_to_noise_as_released():
    # w(k) = SNR(k) + 1 / sigma_data^2 with SNR = 1 / k^2 and sigma_data = 0.5.
    k = jnp.asarray([0.02, 0.5, 80.0])
    np.testing.assert_allclose(
        bc_weights(k, "karras"), [2500.0 + 4.0, 8.0, 4.0 + 1 / 6400], rtol=1e-6
    )
    np.testing.assert_allclose(bc_weights(k, "uniform"), 1.0)
    with pytest.raises(ConfigError, match="bc_weighting"):
        ConRFTConfig(bc_weighting="snr")
    with pytest.raises(ConfigError, match="k_min"):
        ConRFTConfig(k_min=0.0)
    with pytest.raises(ConfigError, match="calql_actions"):
        ConRFTConfig(calql_actions=0)
    with pytest.raises(ConfigError, match="calql_temperature"):
        ConRFTConfig(calql_temperature=0.0)


def test_calql_penalty_is_the_calibrated_soft_maximum_less_the_data_q(rng):
    q_s = rng.normal(size=(2, 6, 5)).astype(np.float32)  # (ensemble, B, sampled actions)
    q_data = rng.normal(size=(2, 6)).astype(np.float32)
    mc = rng.normal(size=6).astype(np.float32)
    tau = 0.7
    expected = []
    for i in range(2):
        for b in range(6):
            values = [max(q_s[i, b, j], mc[b]) for j in range(5)] + [q_data[i, b]]
            soft = tau * np.log(np.mean(np.exp(np.asarray(values, np.float64) / tau)))
            expected.append(soft - q_data[i, b])
    got = losses.calql_penalty(
        jnp.asarray(q_s), jnp.asarray(q_data), jnp.asarray(mc), 2.0, temperature=tau
    )
    assert float(got) == pytest.approx(2.0 * np.mean(expected), rel=1e-5)
    # Where the data's Q tops every sample by far the term is its floor, -tau log(N + 1).
    low = losses.calql_penalty(
        jnp.full((2, 6, 5), -50.0), jnp.zeros((2, 6)), jnp.full(6, -60.0), 1.0, temperature=tau
    )
    assert float(low) == pytest.approx(-tau * np.log(6), rel=1e-5)
    # ... and it no longer pushes the data's Q up: the simplified term's gradient there was
    # -alpha per member, whatever the values (what inflated Stage II's critic).
    grad = jax.grad(
        lambda q: losses.calql_penalty(jnp.full((2, 6, 5), -50.0), q, jnp.full(6, -60.0), 1.0)
    )(jnp.zeros((2, 6)))
    assert float(jnp.max(jnp.abs(grad))) < 1e-6


def test_stage_one_teaches_the_policy_to_denoise_demonstrated_actions():
    agent_cfg = MoRIConfig(hidden=(64, 64), gate_hidden=(16, 16), algorithm="conrft")
    cfg = LearnerConfig(agent=agent_cfg, batch_size=128, gripper_index=None, seed=0)
    learner = MoRILearner(PointMassGrasp(), cfg)
    learner.add_demonstrations(demonstrations(learner, 20, seed=0))
    assert learner.buffers.demo.mc_return.max() == pytest.approx(1.0)  # the success step

    def denoising_error(state) -> float:
        d = learner.buffers.demo
        obs = learner.agent._normalized(state.params, jnp.asarray(d.obs[: d.size]))
        a = jnp.asarray(d.action[: d.size])
        noisy = a + 0.5 * jax.random.normal(jax.random.PRNGKey(3), a.shape)
        f = learner.agent.policy.apply({"params": state.params["actor"]}, obs, noisy, 0.5)
        return float(jnp.mean(jnp.sum((f - a) ** 2, axis=-1)))

    learner.pretrain(1)
    before = denoising_error(learner.state)
    metrics = learner.pretrain(600)
    after = denoising_error(learner.state)
    # The noise alone costs 3 * 0.25 = 0.75; the trained policy removes most of it (from 0.59
    # untrained to 0.23).
    assert after < 0.25 and after < 0.5 * before
    assert np.isfinite(metrics["calql_penalty"]) and np.isfinite(metrics["q_pi"])
    action, expert, _ = learner.policy_action(np.zeros(5, np.float32), deterministic=True)
    assert action.shape == (3,) and expert == 1 and np.all(np.abs(action) <= 1.0)


def test_stage_two_critic_on_the_demonstrations_stays_within_their_returns():
    """Stage I, then Stage II's TD and policy steps on batches of demonstrations alone: the
    critic's values stay in the range of the returns (rewards are 0 or 1, so values lie in
    [0, 1]). With the simplified conservative term the port had before (the mean of
    max(Q, V_mc) over policy samples less the data's Q, weight 1), Stage II's critic climbed
    out of that range with its policy (towel_box: 0.37 -> 5.75 in 1000 updates,
    docs/results/conrft-q-on-demos; here 1.00 to 1.08, where this term gives 0.12 to 0.27)."""
    agent_cfg = MoRIConfig(hidden=(64, 64), gate_hidden=(16, 16), algorithm="conrft")
    cfg = LearnerConfig(agent=agent_cfg, batch_size=128, gripper_index=None, seed=0)
    learner = MoRILearner(PointMassGrasp(), cfg)
    learner.add_demonstrations(demonstrations(learner, 20, seed=0))
    learner.pretrain(600)
    q_means = []
    for _ in range(4):
        bc = learner._stacked(learner.buffers.sample_demo, 100)
        rl = learner._stacked(learner.buffers.sample_demo, 100)
        learner.state, m = learner.agent.online_scan(learner.state, bc, rl)
        q_means.append(float(jnp.mean(m["q_mean"])))
    assert all(-0.1 < q < 1.0 for q in q_means), q_means
