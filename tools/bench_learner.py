"""`mori bench learner`: Stage II update throughput and the cost of one MoRI action.

- updates_per_s: full Stage II updates (critic, SAC actor + temperature, BC ensemble, DBC,
  gate; utd 1), batch 256, 40-D state observations, critic ensemble 2, default network sizes,
  scanned ``scan`` updates per call as the learner runs them;
- sac_updates_per_s: the critic + SAC actor + temperature part alone, for scale against
  other SAC implementations on the same machine;
- act_us_p50/p99: the deterministic MoRI action at batch 1, warm, as the control process calls
  it (NumPy: gate, the selected expert, the gripper expert); jax_act_us_*: the same through jit;
- jit_s: compile time of the scanned Stage II update;
- update_gflop: XLA's count of the floating-point work in one full update, and
  matmul_gflop_per_s: what this process's cores do of dense 256 x 256 float32 matmuls, so that
  update_gflop x updates_per_s / matmul_gflop_per_s says how near the update runs to the
  machine's own ceiling (the networks, the batch and the ratio fixed).
"""

from __future__ import annotations

import os
import time

import numpy as np

OBS_DIM, ACTION_DIM, BATCH = 40, 6, 256


def _batches(n: int, seed: int):
    import jax.numpy as jnp

    from mori.policies.agent import Batch

    r = np.random.default_rng(seed)
    f = np.float32
    return Batch(
        obs=jnp.asarray(r.normal(size=(n, BATCH, OBS_DIM)), f),
        action=jnp.asarray(r.uniform(-1, 1, (n, BATCH, ACTION_DIM)), f),
        gripper=jnp.asarray(r.integers(0, 3, (n, BATCH)), jnp.int32),
        reward=jnp.asarray(r.uniform(size=(n, BATCH)) < 0.1, f),
        next_obs=jnp.asarray(r.normal(size=(n, BATCH, OBS_DIM)), f),
        done=jnp.asarray(r.uniform(size=(n, BATCH)) < 0.05, f),
        uid=jnp.asarray(r.integers(0, 2**32, (n, BATCH)), jnp.uint32),
    )


def _matmul_gflop_per_s(n: int = 256, chain: int = 200, calls: int = 10) -> float:
    """Throughput of a jitted chain of dense n x n float32 matmuls (each through a tanh)."""
    import jax
    import jax.numpy as jnp

    x = jnp.ones((n, n), jnp.float32)
    w = jnp.full((n, n), 1.0 / n, jnp.float32)

    @jax.jit
    def chained(x, w):
        return jax.lax.scan(lambda c, _: (jnp.tanh(c @ w), None), x, None, length=chain)[0]

    chained(x, w).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(calls):
        chained(x, w).block_until_ready()
    return calls * chain * 2 * n**3 / (time.perf_counter() - t0) / 1e9


def run(*, scan: int = 10, calls: int = 10, act_samples: int = 3000, seed: int = 0) -> dict:
    import jax

    from mori.policies.agent import MoRIAgent
    from mori.policies.numpy_policy import NumpyMoRIPolicy

    agent = MoRIAgent(OBS_DIM, ACTION_DIM)
    state = agent.init(jax.random.PRNGKey(seed))
    bc, rl = _batches(scan, seed), _batches(scan, seed + 1)
    t0 = time.perf_counter()
    state, _ = agent.online_scan(state, bc, rl)
    jax.block_until_ready(state)
    jit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(calls):
        state, metrics = agent.online_scan(state, bc, rl)
    jax.block_until_ready(state)
    updates_per_s = scan * calls / (time.perf_counter() - t0)

    def sac_only(s, b):
        rng, k_c, k_f, k_a = jax.random.split(s.rng, 4)
        s, _ = agent._critic_step(s.replace(rng=rng), b, k_c)
        feat = agent._detached_features(s, b, k_f)
        return agent._sac_step(s, b, feat, k_a)

    sac_scan = jax.jit(agent._scan(sac_only))
    s2, _ = sac_scan(state, rl)
    jax.block_until_ready(s2)
    t0 = time.perf_counter()
    for _ in range(calls):
        s2, _ = sac_scan(s2, rl)
    jax.block_until_ready(s2)
    sac_per_s = scan * calls / (time.perf_counter() - t0)

    policy = NumpyMoRIPolicy(state.params)
    obs = np.random.default_rng(seed).normal(size=OBS_DIM).astype(np.float32)
    times = np.zeros(act_samples)
    for _ in range(100):
        policy(obs)
    for i in range(act_samples):
        t = time.perf_counter()
        policy(obs)
        times[i] = time.perf_counter() - t
    jax_times = np.zeros(act_samples)
    obs_j = jax.numpy.asarray(obs)
    key = jax.random.PRNGKey(0)
    for _ in range(100):
        agent.act(state.params, obs_j, key).action.block_until_ready()
    for i in range(act_samples):
        t = time.perf_counter()
        agent.act(state.params, obs_j, key).action.block_until_ready()
        jax_times[i] = time.perf_counter() - t
    us, jus = times * 1e6, jax_times * 1e6
    one = jax.tree.map(lambda x: x[0], bc), jax.tree.map(lambda x: x[0], rl)
    cost = jax.jit(agent._online_update).lower(state, *one).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return {
        "updates_per_s": round(updates_per_s, 1),
        "sac_updates_per_s": round(sac_per_s, 1),
        "cores": len(os.sched_getaffinity(0)),
        "act_us_p50": round(float(np.percentile(us, 50)), 1),
        "act_us_p99": round(float(np.percentile(us, 99)), 1),
        "jax_act_us_p50": round(float(np.percentile(jus, 50)), 1),
        "jax_act_us_p99": round(float(np.percentile(jus, 99)), 1),
        "jit_s": round(jit_s, 2),
        "update_gflop": round(float(cost.get("flops", float("nan"))) / 1e9, 3),
        "matmul_gflop_per_s": round(_matmul_gflop_per_s(), 1),
        "batch": BATCH,
        "obs_dim": OBS_DIM,
        "critic_ensemble": agent.config.critic_ensemble,
        "bc_heads": agent.config.bc_heads,
        "hidden": list(agent.config.hidden),
        "last_metrics_finite": bool(all(np.isfinite(float(v)) for v in metrics.values())),
    }
