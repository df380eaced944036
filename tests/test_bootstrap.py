"""The BC ensemble's bootstrap, the gate's routing by variance, and the agent's use of keys."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mori.learning.buffers import MoRIBuffers, Transition
from mori.policies import losses
from mori.policies.agent import Batch, MoRIAgent, MoRIConfig, sigma_bc_of
from mori.policies.bootstrap import bootstrap_mask
from mori.policies.networks import Gate


def _lowbias32(x: np.ndarray) -> np.ndarray:
    """The hash re-derived in numpy (uint32 wrap-around arithmetic)."""
    x = x.astype(np.uint64) & 0xFFFFFFFF
    x ^= x >> 16
    x = (x * 0x7FEB352D) & 0xFFFFFFFF
    x ^= x >> 15
    x = (x * 0x846CA68B) & 0xFFFFFFFF
    return x ^ (x >> 16)


def test_membership_is_a_fixed_bernoulli_per_transition_and_head():
    uid = np.arange(200_000, dtype=np.uint32)
    mask = np.asarray(bootstrap_mask(jnp.asarray(uid), 5, 0.8))
    # Independent reference: the documented hash, computed in numpy.
    head = np.arange(1, 6, dtype=np.uint64)[:, None]
    key = (uid[None, :].astype(np.uint64) * 0x9E3779B1 + head * 0x85EBCA77) & 0xFFFFFFFF
    expected = (_lowbias32(_lowbias32(key)) < int(0.8 * 2**32)).astype(np.float32)
    np.testing.assert_array_equal(mask, expected)
    assert np.all(np.abs(mask.mean(axis=1) - 0.8) < 0.005)  # the rate
    c = np.corrcoef(mask)
    assert np.all(np.abs(c[np.triu_indices(5, 1)]) < 0.01)  # heads resample independently
    # The same transition has the same membership however it is batched.
    perm = np.random.default_rng(0).permutation(1000)
    again = np.asarray(bootstrap_mask(jnp.asarray(uid[perm]), 5, 0.8))
    np.testing.assert_array_equal(again, mask[:, perm])
    assert np.all(np.asarray(bootstrap_mask(jnp.asarray(uid[:10]), 5, 1.0)) == 1.0)


def _t(i: float, intervened: bool = False) -> Transition:
    o = np.full(2, i, np.float32)
    return Transition(o, np.zeros(3, np.float32), 0.0, o, False, intervened=intervened, expert=0)


def test_a_transition_keeps_its_id_in_every_buffer_and_across_a_resume():
    bufs = MoRIBuffers(2, 3, demo_capacity=50, success_capacity=50, replay_capacity=50)
    bufs.add_demonstration([_t(0), _t(1)])
    bufs.add_online_episode([_t(2), _t(3, intervened=True), _t(4)], success=True)
    by_obs = {}
    for name in ("demo", "success", "replay"):
        b = getattr(bufs, name)
        for row in range(len(b)):
            by_obs.setdefault(float(b.obs[row, 0]), set()).add(int(b.uid[row]))
    assert all(len(ids) == 1 for ids in by_obs.values())  # one id wherever it is stored
    assert sorted(next(iter(v)) for v in by_obs.values()) == [0, 1, 2, 3, 4]
    restored = MoRIBuffers(2, 3, demo_capacity=50, success_capacity=50, replay_capacity=50)
    restored.load_state_dict(bufs.state_dict())
    np.testing.assert_array_equal(restored.success.uid[:5], bufs.success.uid[:5])
    restored.add_online_episode([_t(5)], success=False)
    assert int(restored.replay.uid[len(restored.replay) - 1]) == 5  # ids go on, not restart


def _fit_bc(obs, act, *, fixed: bool, seed: int, iters: int = 2000) -> MoRIAgent:
    """The agent's own BC step on (obs, act); ``fixed``: membership from the row index (the
    bootstrap); otherwise a fresh draw per minibatch (the masks before the bootstrap)."""
    agent = MoRIAgent(2, 2, MoRIConfig(hidden=(64, 64), gate_hidden=(16, 16)))
    state = agent.init(jax.random.PRNGKey(seed))

    def step(s, inp):
        ob, a, uid = inp
        z = jnp.zeros(ob.shape[0])
        batch = Batch(ob, a, z.astype(jnp.int32), z, ob, z, uid=uid)
        return agent._bc_step(s, batch, agent.features(s.params["encoder"], ob))[0], None

    run = jax.jit(lambda s, *xs: jax.lax.scan(step, s, xs)[0])
    r = np.random.default_rng(seed)
    for _ in range(iters // 100):
        idx = r.integers(0, len(obs), (100, 128))
        uid = idx if fixed else r.integers(0, 2**32, idx.shape)
        state = run(
            state, jnp.asarray(obs[idx]), jnp.asarray(act[idx]), jnp.asarray(uid, jnp.uint32)
        )
    return agent, state


@pytest.mark.slow
def test_the_bootstrap_spread_is_large_where_demonstrations_are_thin():
    # Dense, noisy demonstrations on [-1, 1], 8 more on [1.2, 1.6], none beyond.
    r = np.random.default_rng(0)
    x = np.concatenate([r.uniform(-1, 1, (400, 1)), r.uniform(1.2, 1.6, (8, 1))])
    clean = 0.8 * np.tanh(np.concatenate([np.sin(2 * x), np.cos(3 * x)], 1))
    act = np.clip(clean + 0.15 * r.normal(size=clean.shape), -1, 1).astype(np.float32)

    def feat(xs):
        return np.concatenate([xs, xs**2], 1).astype(np.float32)

    spread = {}
    for fixed in (True, False):
        rows = []
        for seed in range(3):
            agent, state = _fit_bc(feat(x), act, fixed=fixed, seed=seed)

            def sigma(xs, agent=agent, state=state):
                heads = agent.bc.apply({"params": state.params["bc"]}, jnp.asarray(feat(xs)))
                return float(jnp.mean(sigma_bc_of(heads)))

            rows.append(
                [
                    sigma(np.linspace(-1, 1, 50)[:, None]),  # on the dense data
                    sigma(x[400:]),  # the thin demonstrations
                    sigma(np.linspace(1.8, 2.5, 50)[:, None]),  # off the data
                ]
            )
        spread[fixed] = np.mean(rows, axis=0)
    on, thin, off = spread[True]
    # Measured (3 seeds): on 2.8e-4, thin 1.7e-3, off 5.8e-3; fresh masks 1.1e-4, 7.8e-4, 5.3e-3.
    assert off > 10 * on and thin > 3 * on
    # Where few noisy demonstrations pin the action down, heads fit on their own resamples
    # disagree; with a fresh mask per minibatch every head sees them all, and they agree more.
    assert thin > 1.8 * spread[False][1]
    # Off the data the spread is the heads' extrapolation, which the masks barely change.
    assert off > 0.8 * spread[False][2]


@pytest.mark.parametrize("seed", [0, 1])
def test_a_trained_gate_routes_each_state_to_the_expert_with_the_lower_variance(seed):
    """Eq. 7 with the agent's default coefficients, on states where BC's variance is low on
    one half and RL's on the other (variance gaps comparable to alpha = 0.1: far smaller gaps
    leave the partition to the gate's initialisation, see docs)."""
    cfg = MoRIConfig()
    gate = Gate((32, 32))
    x = np.linspace(-1, 1, 256, dtype=np.float32)[:, None]
    s_bc = jnp.where(x[:, 0] < 0, 0.02, 0.5)
    s_rl = jnp.full(256, 0.1)
    params = gate.init(jax.random.PRNGKey(seed), x)["params"]
    tx = optax.adam(cfg.lr)

    def loss(p):
        return losses.moe_gate_loss(
            gate.apply({"params": p}, x),
            s_bc,
            s_rl,
            specialization=cfg.gate_specialization,
            load_balance=cfg.gate_load_balance,
            entropy=cfg.gate_entropy,
        )[0]

    def step(carry, _):
        p, o = carry
        u, o = tx.update(jax.grad(loss)(p), o, p)
        return (optax.apply_updates(p, u), o), None

    (params, _), _ = jax.jit(lambda c: jax.lax.scan(step, c, None, length=2000))(
        (params, tx.init(params))
    )
    w = np.asarray(gate.apply({"params": params}, x))
    assert np.all(w[:128, 0] > w[:128, 1])  # BC where sigma_bc < sigma_rl
    assert np.all(w[128:, 1] > w[128:, 0])  # RL where sigma_rl < sigma_bc


def _batch(seed: int, cameras: int, b: int = 8) -> Batch:
    r = np.random.default_rng(seed)
    f = np.float32
    images = r.integers(0, 256, (2, b, cameras, 32, 32, 3), dtype=np.uint8) if cameras else None
    return Batch(
        obs=jnp.asarray(r.normal(size=(b, 6)), f),
        action=jnp.asarray(r.uniform(-1, 1, (b, 3)), f),
        gripper=jnp.asarray(r.integers(0, 3, b), jnp.int32),
        reward=jnp.asarray(r.uniform(size=b), f),
        next_obs=jnp.asarray(r.normal(size=(b, 6)), f),
        done=jnp.zeros(b, f),
        uid=jnp.arange(b, dtype=jnp.uint32),
        images=None if images is None else jnp.asarray(images[0]),
        next_images=None if images is None else jnp.asarray(images[1]),
    )


@pytest.mark.parametrize(("gripper_learner", "cameras"), [("dbc", 0), ("dqn", 1)])
def test_no_key_is_used_twice_in_an_update(monkeypatch, gripper_learner, cameras):
    """Traces both updates and records every key a jax.random function consumes: a key is one
    traced value, so a key used twice is the same object twice (with a camera the DrQ shifts
    draw keys too)."""
    used: list = []

    def recording(fn):
        def wrapped(key, *args, **kwargs):
            used.append(key)
            return fn(key, *args, **kwargs)

        return wrapped

    agent = MoRIAgent(
        6,
        3,
        MoRIConfig(
            hidden=(8, 8),
            gate_hidden=(8, 8),
            gripper_learner=gripper_learner,
            cameras=cameras,
            image_size=32,
        ),
    )
    state = agent.init(jax.random.PRNGKey(0))
    for name in ("split", "fold_in", "normal", "uniform", "bernoulli", "categorical", "randint"):
        monkeypatch.setattr(jax.random, name, recording(getattr(jax.random, name)))
    for update, batches in (
        (agent._offline_update, (_batch(0, cameras),)),
        (agent._online_update, (_batch(1, cameras), _batch(2, cameras))),
    ):
        used.clear()
        carried = []

        def traced(state, *batches, update=update, carried=carried):
            new, metrics = update(state, *batches)
            carried.append(new.rng)
            return new, metrics

        jax.make_jaxpr(traced)(state, *batches)
        assert len({id(k) for k in used}) == len(used), f"{update.__name__}: a key used twice"
        assert all(k is not carried[0] for k in used), f"{update.__name__}: carried key used"
