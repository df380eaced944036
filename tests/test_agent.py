"""The agent's structure: what each step may touch, the hard switch, the gripper mapping."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mori.errors import ConfigError
from mori.policies.agent import (
    BC,
    RL,
    Batch,
    MoRIAgent,
    MoRIConfig,
    hard_switch,
    sigma_bc_of,
    sigma_rl_of,
)
from mori.policies.gripper import CLOSE, HOLD, OPEN, command_to_mode, mode_to_command
from mori.policies.numpy_policy import NumpyMoRIPolicy

OBS, ACT, B = 12, 4, 32


@pytest.fixture(scope="module")
def agent():
    return MoRIAgent(OBS, ACT, MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16)))


def _batch(seed: int) -> Batch:
    r = np.random.default_rng(seed)
    f = np.float32
    return Batch(
        obs=jnp.asarray(r.normal(size=(B, OBS)), f),
        action=jnp.asarray(r.uniform(-1, 1, (B, ACT)), f),
        gripper=jnp.asarray(r.integers(0, 3, B), jnp.int32),
        reward=jnp.asarray(r.uniform(size=B), f),
        next_obs=jnp.asarray(r.normal(size=(B, OBS)), f),
        done=jnp.asarray(r.uniform(size=B) < 0.1, f),
        uid=jnp.arange(seed * B, (seed + 1) * B, dtype=jnp.uint32),
    )


def _same(a, b) -> bool:
    return all(
        bool(jnp.array_equal(x, y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_the_compiled_initialisation_draws_the_bits_of_the_op_by_op_one(agent):
    key = jax.random.PRNGKey(17)
    op_by_op = type(agent).init(agent, key)  # the method itself, not the compiled program
    assert _same(agent.init(key), op_by_op)


def test_gate_step_moves_only_the_gate(agent):
    state = agent.init(jax.random.PRNGKey(0))
    feat = _batch(1).obs
    new, _ = jax.jit(agent._gate_step)(state, feat)
    for head in ("encoder", "bc", "actor", "critic", "gripper", "log_alpha"):
        assert _same(state.params[head], new.params[head]), head
        assert _same(state.opt[head], new.opt[head]), head
    assert not _same(state.params["gate"], new.params["gate"])
    assert _same(state.target_critic, new.target_critic)
    assert int(new.steps["gate"]) == 1 and int(new.steps["bc"]) == 0


def test_unstepped_optimisers_keep_their_state(agent):
    state = agent.init(jax.random.PRNGKey(0))
    new, _ = agent.offline_update(state, _batch(2))
    # Stage I steps BC, DBC, critic and actor; the gate and the temperature never.
    for head in ("gate", "log_alpha"):
        assert _same(state.params[head], new.params[head])
        assert _same(state.opt[head], new.opt[head])
        assert int(new.steps[head]) == 0
    for head in ("bc", "gripper", "critic", "actor"):
        assert int(new.steps[head]) == 1
        assert not _same(state.opt[head], new.opt[head])
    # Stage II steps every head once (utd = 1).
    newer, _ = agent.online_update(new, _batch(3), _batch(4))
    for head in ("bc", "gripper", "critic", "actor", "gate", "log_alpha"):
        assert int(newer.steps[head]) == int(new.steps[head]) + 1


def _assert_polyak(target_new, target_old, params, agent) -> None:
    """target_new = (1 - tau) target_old + tau params, leaf by leaf."""
    tau = agent.config.polyak
    for t_new, t_old, p in zip(
        jax.tree.leaves(target_new), jax.tree.leaves(target_old), jax.tree.leaves(params),
        strict=True,
    ):  # fmt: skip
        np.testing.assert_allclose(t_new, (1 - tau) * t_old + tau * p, rtol=1e-6, atol=1e-7)


def test_target_network_is_a_polyak_average(agent):
    state = agent.init(jax.random.PRNGKey(0))
    new, _ = jax.jit(agent._critic_step)(state, _batch(5), jax.random.PRNGKey(1))
    _assert_polyak(new.target_critic, state.target_critic, new.params["critic"], agent)


def test_hard_switch_eq8_is_exact():
    w = jnp.array([[0.7, 0.3], [0.3, 0.7], [0.5, 0.5]])
    bc, rl = jnp.full((3, 2), 1.0), jnp.full((3, 2), -1.0)
    action, expert = hard_switch(w, bc, rl)
    np.testing.assert_array_equal(action, [[1, 1], [-1, -1], [-1, -1]])  # a tie goes to RL
    np.testing.assert_array_equal(expert, [BC, RL, RL])


def test_gripper_modes_round_trip():
    np.testing.assert_array_equal(
        command_to_mode([1.0, 0.5, 0.49, 0.0, -0.49, -0.5, -1.0]),
        [OPEN, OPEN, HOLD, HOLD, HOLD, CLOSE, CLOSE],
    )
    np.testing.assert_array_equal(mode_to_command([OPEN, HOLD, CLOSE]), [1.0, 0.0, -1.0])
    for mode in (OPEN, HOLD, CLOSE):
        assert command_to_mode(mode_to_command(mode)) == mode


def test_expert_variances():
    heads = jnp.array([[[0.0, 1.0]], [[1.0, 1.0]]])  # 2 heads, 1 sample, 2 dims
    np.testing.assert_allclose(sigma_bc_of(heads), [0.125])  # var(0, 1) = 0.25 on one dim of two
    mean, log_std = jnp.zeros((1, 2)), jnp.log(jnp.full((1, 2), 0.1))
    np.testing.assert_allclose(sigma_rl_of(mean, log_std), [0.01], rtol=1e-6)  # tanh'(0) = 1
    # Saturated mean: the squashed action barely varies.
    assert float(sigma_rl_of(jnp.full((1, 2), 3.0), log_std)[0]) < 1e-4


def test_act_combines_the_switch_and_the_gripper(agent):
    state = agent.init(jax.random.PRNGKey(3))
    obs = _batch(6).obs
    out = agent.act(state.params, obs, jax.random.PRNGKey(0))
    use_bc = np.asarray(out.weights[:, 0] > out.weights[:, 1])
    expected = np.where(use_bc[:, None], np.asarray(out.bc_action), np.asarray(out.rl_action))
    np.testing.assert_array_equal(out.action, expected)
    np.testing.assert_array_equal(out.expert, np.where(use_bc, BC, RL))
    assert np.all((np.asarray(out.gripper) >= 0) & (np.asarray(out.gripper) <= 2))
    np.testing.assert_allclose(np.asarray(out.weights).sum(-1), 1.0, rtol=1e-6)


def test_the_observation_normaliser_is_what_the_networks_see(agent):
    state = agent.init(jax.random.PRNGKey(8))
    state, _ = agent.offline_update(state, _batch(9))
    rng = np.random.default_rng(0)
    mean, std = rng.normal(size=OBS), rng.uniform(0.1, 3.0, OBS)
    normed = agent.with_obs_normalizer(state, mean, std)
    obs = jnp.asarray(rng.normal(size=(6, OBS)), jnp.float32)
    ref = agent.act(state.params, (obs - mean) / std, jax.random.PRNGKey(0))
    out = agent.act(normed.params, obs, jax.random.PRNGKey(0))
    np.testing.assert_allclose(out.action, ref.action, atol=1e-5)
    np.testing.assert_allclose(out.q_bc, ref.q_bc, rtol=1e-4, atol=1e-5)
    # Updates see normalised batches too, and never train the normaliser.
    batch = _batch(10)
    raw = batch.replace(obs=batch.obs * std + mean, next_obs=batch.next_obs * std + mean)
    a, _ = agent.offline_update(normed, raw)
    b, _ = agent.offline_update(state, batch)
    np.testing.assert_allclose(
        a.params["bc"]["DenseGeneral_0"]["kernel"],
        b.params["bc"]["DenseGeneral_0"]["kernel"],
        atol=1e-5,
    )
    np.testing.assert_array_equal(a.params["obs_norm"]["std"], np.float32(std))
    with pytest.raises(ConfigError):
        agent.with_obs_normalizer(state, mean, np.zeros(OBS))


def test_numpy_policy_matches_the_jax_policy(agent):
    state = agent.init(jax.random.PRNGKey(4))
    state, _ = agent.offline_update(state, _batch(7))
    rng = np.random.default_rng(1)
    state = agent.with_obs_normalizer(state, rng.normal(size=OBS), rng.uniform(0.5, 2.0, OBS))
    compiled = NumpyMoRIPolicy(state.params)
    plain = NumpyMoRIPolicy(state.params, compiled=False)  # what serves nets of other depths
    assert compiled.compiled and not plain.compiled
    for i in range(20):
        obs = np.random.default_rng(i).normal(size=OBS).astype(np.float32)
        ref = agent.act(state.params, jnp.asarray(obs), jax.random.PRNGKey(0))
        for policy in (compiled, plain):
            mine = policy(obs)
            np.testing.assert_allclose(mine.action, ref.action, atol=1e-5)
            assert mine.expert == int(ref.expert) and mine.gripper == int(ref.gripper)
            assert mine.w_bc == pytest.approx(float(ref.weights[0]), abs=1e-6)


def test_camera_encoder_learns_from_the_critic_only():
    agent = MoRIAgent(
        OBS, ACT, MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16), cameras=2, image_size=40)
    )
    state = agent.init(jax.random.PRNGKey(0))
    r = np.random.default_rng(0)
    images = jnp.asarray(r.integers(0, 255, (B, 2, 40, 40, 3)), jnp.uint8)
    batch = _batch(8).replace(images=images, next_images=images)
    new, _ = jax.jit(agent._critic_step)(state, batch, jax.random.PRNGKey(1))
    assert not _same(state.params["encoder"], new.params["encoder"])
    assert int(new.steps["encoder"]) == 1
    # The actor, BC, DBC and gate read detached features: their steps leave the encoder alone.
    feat = agent._detached_features(new, batch, jax.random.PRNGKey(2))
    assert feat.shape == (B, OBS + 2 * 64)
    newer, _ = jax.jit(agent._bc_step)(new, batch, feat)
    assert _same(new.params["encoder"], newer.params["encoder"])
    out = agent.act(newer.params, batch.obs[:1], jax.random.PRNGKey(0), images[:1])
    assert out.action.shape == (1, ACT)


def test_random_shift_moves_images_by_at_most_the_pad():
    from mori.policies.networks import random_shift

    img = jnp.zeros((4, 1, 16, 16, 3), jnp.uint8).at[:, :, 8, 8, :].set(255)
    shifted = np.asarray(random_shift(jax.random.PRNGKey(0), img, pad=2))
    for k in range(4):
        ys, xs = np.nonzero(shifted[k, 0, :, :, 0])
        assert len(ys) == 1 and abs(ys[0] - 8) <= 2 and abs(xs[0] - 8) <= 2
    assert not all(np.array_equal(shifted[0], shifted[k]) for k in range(1, 4))


def test_the_dqn_gripper_learns_which_mode_pays_and_tracks_its_target():
    agent = MoRIAgent(
        OBS, ACT, MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16), gripper_learner="dqn")
    )
    state = agent.init(jax.random.PRNGKey(11))
    # One-step episodes, every state tried with all three modes: closing pays 1, the others 0
    # (done, so no bootstrap).
    base = _batch(12)
    modes = jnp.tile(jnp.arange(3, dtype=jnp.int32), B)
    batch = jax.tree.map(lambda x: jnp.repeat(x, 3, axis=0), base).replace(
        gripper=modes,
        reward=jnp.asarray(modes == CLOSE, jnp.float32),
        done=jnp.ones(3 * B, jnp.float32),
    )
    first, metrics = agent.offline_update(state, batch)
    assert "dqn_loss" in metrics and "dbc_loss" not in metrics
    _assert_polyak(first.target_gripper, state.target_gripper, first.params["gripper"], agent)
    stacked = jax.tree.map(lambda x: jnp.stack([x] * 200), batch)
    trained, _ = agent.offline_scan(first, stacked)
    out = agent.act(trained.params, batch.obs, jax.random.PRNGKey(0))
    assert np.all(np.asarray(out.gripper) == CLOSE)
    # Acting stochastically explores: epsilon-greedy picks other modes now and then.
    obs = jnp.broadcast_to(batch.obs[0], (2000, OBS))
    noisy = agent.act(trained.params, obs, jax.random.PRNGKey(1), deterministic=False)
    other = float(np.mean(np.asarray(noisy.gripper) != CLOSE))
    assert other == pytest.approx(agent.config.dqn_epsilon * 2 / 3, abs=0.03)


def test_a_stochastic_action_takes_the_dbc_grippers_likeliest_mode_unless_told_to_sample():
    obs = jnp.asarray(np.random.default_rng(5).normal(size=(2000, OBS)), jnp.float32)
    modes = {}
    for sample in (False, True):
        config = MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16), sample_gripper=sample)
        agent = MoRIAgent(OBS, ACT, config)
        params = agent.init(jax.random.PRNGKey(3)).params
        # The classifier's own argmax, from its module: the reference.
        feat = agent.features(params["encoder"], agent._normalized(params, obs), None)
        logits = np.asarray(agent.gripper.apply({"params": params["gripper"]}, feat))
        likeliest = np.argmax(logits, -1)
        p = np.exp(logits - logits.max(-1, keepdims=True))
        p_likeliest = np.max(p / p.sum(-1, keepdims=True), -1)
        out = agent.act(params, obs, jax.random.PRNGKey(4), deterministic=False)
        modes[sample] = np.asarray(out.gripper)
        # The arm still explores either way.
        assert not np.allclose(out.action, agent.act(params, obs, jax.random.PRNGKey(4)).action)
    assert np.array_equal(modes[False], likeliest)
    # Sampled, a mode leaves the argmax with the probability the classifier gives the others.
    assert np.mean(modes[True] != likeliest) == pytest.approx(np.mean(1 - p_likeliest), abs=0.035)


def test_the_predictive_bc_variance_learns_where_the_demonstrations_disagree():
    """Each state is demonstrated twice: with one action where obs[0] < 0, with +0.5 and -0.5
    where obs[0] > 0. The BC mean is 0 in both; its expected squared error, re-derived, is 0
    and 0.5^2 = 0.25 (per dimension, as sigma_bc is averaged over them)."""
    config = MoRIConfig(hidden=(64, 64), gate_hidden=(64, 64), bc_variance="predictive")
    agent = MoRIAgent(OBS, ACT, config)
    state = agent.init(jax.random.PRNGKey(21))
    assert "bc_var" in state.params and "bc_var" in state.opt
    r = np.random.default_rng(22)
    obs = np.repeat(r.normal(size=(B // 2, OBS)), 2, axis=0).astype(np.float32)
    noisy = obs[:, 0] > 0
    flip = np.tile([0.5, -0.5], B // 2)[:, None]
    action = (np.where(noisy[:, None], flip, 0.0) * np.ones((1, ACT))).astype(np.float32)
    batch = _batch(23).replace(obs=jnp.asarray(obs), action=jnp.asarray(action))
    stacked = jax.tree.map(lambda x: jnp.stack([x] * 600), batch)
    trained, metrics = agent.offline_scan(state, stacked)
    assert "bc_var_loss" in metrics
    out = agent.act(trained.params, jnp.asarray(obs), jax.random.PRNGKey(0))
    sigma = np.asarray(out.sigma_bc)
    assert np.median(sigma[noisy]) == pytest.approx(0.25, rel=0.2)
    assert np.median(sigma[~noisy]) < 0.02
    # The gate's loss reads the same sigma_bc: a Stage II step reports its mean over D_bc.
    _, online = agent.online_update(trained, batch, batch)
    assert float(online["sigma_bc"]) == pytest.approx(float(np.mean(sigma)), rel=1e-4)
    # Without the head, sigma_bc is the heads' spread alone and there is no bc_var head.
    plain = MoRIAgent(OBS, ACT, MoRIConfig(hidden=(64, 64), gate_hidden=(64, 64)))
    assert "bc_var" not in plain.init(jax.random.PRNGKey(21)).params
    with pytest.raises(ConfigError, match="bc_variance"):
        MoRIConfig(bc_variance="dropout")


def test_the_configs_refuse_values_no_run_could_use():
    from mori.errors import ConfigError
    from mori.learning.learner import LearnerConfig

    for bad in (
        {"awac_lambda": 0.0},
        {"polyak": 0.0},
        {"polyak": 1.5},
        {"lr": -1e-4},
        {"lr_temperature": 0.0},
        {"gate_specialization": -0.1},
        {"gate_load_balance": float("nan")},
        {"bc_regularizer": float("inf")},
        {"hidden": ()},
        {"discount": 1.0},
    ):
        with pytest.raises(ConfigError):
            MoRIConfig(**bad)
    with pytest.raises(ConfigError, match="must divide"):
        LearnerConfig(batch_size=256, agent=MoRIConfig(utd=3))
    LearnerConfig(batch_size=256, agent=MoRIConfig(utd=4))  # 4 minibatches of 64


IGNORED = (2, 3, 7)


def test_imitation_experts_do_not_read_ignored_dimensions():
    """With imitation_ignores, the BC heads and the DBC gripper give the same answers whatever
    those dimensions hold, learn nothing through them (their first-layer weights for them get
    no gradient), while the critic, the RL expert and the gate still read them."""
    agent = MoRIAgent(
        OBS, ACT, MoRIConfig(hidden=(32, 32), gate_hidden=(16, 16), imitation_ignores=IGNORED)
    )
    state = agent.init(jax.random.PRNGKey(5))
    state, _ = agent.offline_update(state, _batch(9))
    obs = np.random.default_rng(3).normal(size=(8, OBS)).astype(np.float32)
    moved = obs.copy()
    moved[:, IGNORED] += np.float32(3.0)
    a = agent.act(state.params, jnp.asarray(obs), jax.random.PRNGKey(0))
    b = agent.act(state.params, jnp.asarray(moved), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(a.bc_action, b.bc_action)
    np.testing.assert_array_equal(a.sigma_bc, b.sigma_bc)
    np.testing.assert_array_equal(a.gripper, b.gripper)
    assert np.max(np.abs(np.asarray(a.rl_action) - np.asarray(b.rl_action))) > 1e-3
    assert np.max(np.abs(np.asarray(a.weights) - np.asarray(b.weights))) > 1e-4
    # A Stage II step: the rows of the BC and gripper first layers for ignored inputs stay put.
    new, _ = agent.online_update(state, _batch(10), _batch(11))
    for head in ("bc", "gripper"):
        k_old = np.asarray(state.params[head]["MLP_0"]["Dense_0"]["kernel"])
        k_new = np.asarray(new.params[head]["MLP_0"]["Dense_0"]["kernel"])
        np.testing.assert_array_equal(k_old[list(IGNORED)], k_new[list(IGNORED)])
        kept = [i for i in range(OBS) if i not in IGNORED]
        assert not np.array_equal(k_old[kept], k_new[kept]), head
    k_old = np.asarray(state.params["actor"]["MLP_0"]["Dense_0"]["kernel"])
    k_new = np.asarray(new.params["actor"]["MLP_0"]["Dense_0"]["kernel"])
    assert not np.array_equal(k_old[list(IGNORED)], k_new[list(IGNORED)])
    # The NumPy policy serves the same action, given the same dimensions.
    policy = NumpyMoRIPolicy(new.params, imitation_ignores=IGNORED)
    for i in range(8):
        ref = agent.act(new.params, jnp.asarray(moved[i]), jax.random.PRNGKey(0))
        for k in (BC, RL):
            mine = policy(moved[i], force_expert=k)
            want = ref.bc_action if k == BC else ref.rl_action
            np.testing.assert_allclose(mine.action, want, atol=1e-5)
            assert mine.gripper == int(ref.gripper)


def test_imitation_ignores_must_lie_in_the_observation():
    with pytest.raises(ConfigError):
        MoRIAgent(OBS, ACT, MoRIConfig(imitation_ignores=(OBS,)))
    with pytest.raises(ConfigError):
        MoRIConfig(imitation_ignores=(-1,))


def _rows(batch: Batch, rows: np.ndarray) -> Batch:
    return jax.tree.map(lambda x: x[rows], batch)


def _bc_step_as_if_dropped(agent, plain, state, batch, dropped: np.ndarray) -> dict:
    """``agent``'s BC step equals ``plain``'s on the batch without the ``dropped`` rows (a row
    of weight 0 in eq. 1 is a row that is not there); the step's metrics."""
    feat = batch.obs
    new, out = jax.jit(agent._bc_step)(state, batch, feat)
    keep = np.flatnonzero(~dropped)
    want, _ = jax.jit(plain._bc_step)(state, _rows(batch, keep), feat[keep])
    for a, b in zip(
        jax.tree.leaves(new.params["bc"]), jax.tree.leaves(want.params["bc"]), strict=True
    ):
        np.testing.assert_allclose(a, b, atol=2e-6)
    unfiltered, _ = jax.jit(plain._bc_step)(state, batch, feat)
    assert not _same(unfiltered.params["bc"], new.params["bc"])
    return out.metrics


@pytest.mark.parametrize("mode", ["corrections", "all"])
def test_q_filter_imitates_only_the_labels_the_critic_prefers(mode):
    """bc_q_filter (Nair et al., 2018): a filtered pair whose label the clipped double-Q values
    below the BC expert's own action counts for nothing in eq. 1, which is the same BC step as
    on the batch without those rows; with ``corrections`` only a person's corrections are
    filtered. The preference is re-derived here from the critic and BC heads themselves."""
    small = dict(hidden=(32, 32), gate_hidden=(16, 16))
    plain = MoRIAgent(OBS, ACT, MoRIConfig(**small))
    filtered = MoRIAgent(OBS, ACT, MoRIConfig(**small, bc_q_filter=mode))
    state = plain.init(jax.random.PRNGKey(7))
    for i in range(3):  # a critic and BC expert that disagree with the labels in places
        state, _ = plain.offline_update(state, _batch(20 + i))
    batch = _batch(30).replace(corrected=jnp.asarray(np.arange(B) % 2, jnp.float32))
    feat = batch.obs
    p = state.params
    bc_action = jnp.mean(plain.bc.apply({"params": p["bc"]}, feat), axis=0)
    q_label = jnp.min(plain.critic.apply({"params": p["critic"]}, feat, batch.action), axis=0)
    q_bc = jnp.min(plain.critic.apply({"params": p["critic"]}, feat, bc_action), axis=0)
    worse = np.asarray(q_label < q_bc)
    corrected = np.asarray(batch.corrected) > 0
    dropped = worse & corrected if mode == "corrections" else worse
    assert dropped.sum() >= 2 and (~dropped).sum() >= 2
    if mode == "corrections":
        assert (worse & ~corrected).any()  # an uncorrected pair the filter had to keep

    metrics = _bc_step_as_if_dropped(filtered, plain, state, batch, dropped)
    total = corrected.sum() if mode == "corrections" else B
    assert float(metrics["bc_q_kept"]) == pytest.approx(1 - dropped.sum() / total)


def test_q_filter_is_checked():
    with pytest.raises(ConfigError, match="bc_q_filter"):
        MoRIConfig(bc_q_filter="some")
    with pytest.raises(ConfigError, match="bc_q_filter"):
        MoRIConfig(bc_q_filter="all", algorithm="conrft")
    agent = MoRIAgent(OBS, ACT, MoRIConfig(hidden=(32, 32), bc_q_filter="corrections"))
    state = agent.init(jax.random.PRNGKey(0))
    with pytest.raises(ConfigError, match="corrected"):
        agent._bc_step(state, _batch(1), _batch(1).obs)


def test_a_persons_still_corrections_are_not_imitated_by_bc_but_their_buttons_are():
    """bc_min_correction: a correction whose arm label has no component of at least the bound
    (the hand still, a button down) counts for nothing in eq. 1, the same BC step as without
    those rows; a still pair that is no correction (a demonstration) still counts; the DBC
    gripper and the critic learn from every row as before."""
    small = dict(hidden=(32, 32), gate_hidden=(16, 16))
    plain = MoRIAgent(OBS, ACT, MoRIConfig(**small))
    skipping = MoRIAgent(OBS, ACT, MoRIConfig(**small, bc_min_correction=0.05))
    state = plain.init(jax.random.PRNGKey(3))
    batch = _batch(40)
    action = np.asarray(batch.action).copy()
    action[:8] *= 0.04  # rows 0-7 still, the even ones corrections
    corrected = (np.arange(B) % 2 == 0).astype(np.float32)
    batch = batch.replace(action=jnp.asarray(action), corrected=jnp.asarray(corrected))
    dropped = (np.arange(B) < 8) & (corrected > 0)
    metrics = _bc_step_as_if_dropped(skipping, plain, state, batch, dropped)
    assert float(metrics["bc_still_share"]) == pytest.approx(dropped.mean())
    # A whole Stage II update: BC differs, the gripper and the critic do not.
    a, _ = skipping.online_update(state, batch, _batch(41))
    b, _ = plain.online_update(state, batch, _batch(41))
    assert not _same(a.params["bc"], b.params["bc"])
    assert _same(a.params["gripper"], b.params["gripper"])
    assert _same(a.params["critic"], b.params["critic"])
    with pytest.raises(ConfigError, match="bc_min_correction"):
        MoRIConfig(bc_min_correction=1.5)


@pytest.mark.parametrize("on", ["sample", "mean"])
def test_the_bc_term_on_the_sampled_action_holds_the_rl_experts_spread(on):
    """Eq. 6 with a flat critic and pi_bc(s) = 0, the temperature held: per dimension
    the loss is beta E[tanh(u)^2] - alpha H(tanh(u)), u ~ N(m, s^2). Near m = 0,
    tanh(u) ~ u and H(tanh(u)) ~ H(u) - E[u^2], so the regulariser on the sample has its
    minimum at s* = sqrt(alpha / (2 (beta + alpha))); on the mean alone nothing but the
    entropy acts on s, which then grows to where tanh's squashing stops it (s > 0.5)."""
    alpha, beta = 0.05, 2.5
    cfg = MoRIConfig(
        hidden=(32, 32),
        gate_hidden=(16, 16),
        init_temperature=alpha,
        lr_temperature=1e-12,  # alpha stays put
        lr=1e-3,
        bc_regularizer=beta,
        bc_regularizer_action=on,
    )
    agent = MoRIAgent(OBS, ACT, cfg)
    state = agent.init(jax.random.PRNGKey(3))
    zeros = jax.tree.map(jnp.zeros_like, state.params["critic"])
    bc_zero = jax.tree.map(jnp.zeros_like, state.params["bc"])
    state = state.replace(params={**state.params, "critic": zeros, "bc": bc_zero})
    batch = _batch(4)

    def steps(state, keys):
        def one(s, k):
            s, m = agent._sac_step(s, batch, batch.obs, k)
            return s, m["alpha"]

        return jax.lax.scan(one, state, keys)

    state, alphas = jax.jit(steps)(state, jax.random.split(jax.random.PRNGKey(5), 3000))
    assert float(alphas[-1]) == pytest.approx(alpha, rel=1e-3)
    mean, log_std = agent.actor.apply({"params": state.params["actor"]}, batch.obs)
    s = np.exp(np.asarray(log_std))
    if on == "sample":
        assert np.abs(np.asarray(mean)).max() < 0.05
        assert np.median(s) == pytest.approx(np.sqrt(alpha / (2 * (beta + alpha))), rel=0.15)
    else:
        assert s.min() > 0.5


def test_the_bc_regularizers_action_is_checked():
    with pytest.raises(ConfigError, match="bc_regularizer_action"):
        MoRIConfig(bc_regularizer_action="both")
