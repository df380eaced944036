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
  machine's own ceiling (the networks, the batch and the ratio fixed);
- with ``parts``, part_ms: milliseconds per update of each head's step run alone (critic TD
  step, SAC actor and temperature, BC ensemble, DBC gripper, gate with its own BC forward) and
  of the full update, medians of interleaved rounds, so that a change to one head shows where
  its time went.
"""

from __future__ import annotations

import os
import time

import numpy as np

OBS_DIM, ACTION_DIM, BATCH = 40, 6, 256


def _batches(n: int, seed: int, obs_dim: int = OBS_DIM, images: tuple[int, ...] | None = None):
    import jax.numpy as jnp

    from mori.policies.agent import Batch

    r = np.random.default_rng(seed)
    f = np.float32
    frames = {}
    if images is not None:
        shape = (n, BATCH, *images)
        frames = {
            "images": jnp.asarray(r.integers(0, 256, shape), jnp.uint8),
            "next_images": jnp.asarray(r.integers(0, 256, shape), jnp.uint8),
        }
    return Batch(
        obs=jnp.asarray(r.normal(size=(n, BATCH, obs_dim)), f),
        action=jnp.asarray(r.uniform(-1, 1, (n, BATCH, ACTION_DIM)), f),
        gripper=jnp.asarray(r.integers(0, 3, (n, BATCH)), jnp.int32),
        reward=jnp.asarray(r.uniform(size=(n, BATCH)) < 0.1, f),
        next_obs=jnp.asarray(r.normal(size=(n, BATCH, obs_dim)), f),
        done=jnp.asarray(r.uniform(size=(n, BATCH)) < 0.05, f),
        uid=jnp.asarray(r.integers(0, 2**32, (n, BATCH)), jnp.uint32),
        **frames,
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


def _latency_us(call, samples: int, warm: int = 100) -> np.ndarray:
    """Microseconds of each of ``samples`` calls of ``call()``, after ``warm`` untimed ones."""
    for _ in range(warm):
        call()
    times = np.zeros(samples)
    for i in range(samples):
        t = time.perf_counter()
        call()
        times[i] = time.perf_counter() - t
    return times * 1e6


def _part_ms(agent, state, bc, rl, rounds: int = 5, calls: int = 5) -> dict[str, float]:
    """Milliseconds per update of each head's step alone and of the full update, each scanned
    over the stacked batches; the median of ``rounds`` interleaved rounds of ``calls`` calls
    (interleaved, so that a slow phase of the machine weighs on every part alike)."""
    import jax

    def critic(s, b, r):
        rng, k = jax.random.split(s.rng)
        return agent._critic_step(s.replace(rng=rng), agent._normalized_batch(s, r), k)

    # Each head's step on the features the full update gives it (agent._online_update).
    def sac(s, b, r):
        rng, k_f, k = jax.random.split(s.rng, 3)
        r = agent._normalized_batch(s, r)
        return agent._sac_step(s.replace(rng=rng), r, agent._detached_features(s, r, k_f), k)

    def bc_step(s, b, r):
        rng, k_f = jax.random.split(s.rng)
        b = agent._normalized_batch(s, b)
        s, step = agent._bc_step(s.replace(rng=rng), b, agent._detached_features(s, b, k_f))
        return s, step.metrics

    def dbc(s, b, r):
        rng, k_f = jax.random.split(s.rng)
        b = agent._normalized_batch(s, b)
        return agent._dbc_step(s.replace(rng=rng), b, agent._detached_features(s, b, k_f))

    def gate(s, b, r):
        rng, k_f = jax.random.split(s.rng)
        b = agent._normalized_batch(s, b)
        return agent._gate_step(s.replace(rng=rng), agent._detached_features(s, b, k_f))

    parts = {"critic": critic, "sac": sac, "bc": bc_step, "dbc": dbc, "gate": gate}
    scanned = {name: jax.jit(agent._scan(f)) for name, f in parts.items()}
    scanned["full"] = agent.online_scan
    for f in scanned.values():
        jax.block_until_ready(f(state, bc, rl))
    n = jax.tree.leaves(bc)[0].shape[0]
    times: dict[str, list[float]] = {name: [] for name in scanned}
    for _ in range(rounds):
        for name, f in scanned.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                out = f(state, bc, rl)
            jax.block_until_ready(out)
            times[name].append((time.perf_counter() - t0) / (calls * n) * 1e3)
    return {name: round(float(np.median(t)), 2) for name, t in times.items()}


def run(
    *,
    scan: int = 10,
    calls: int = 10,
    act_samples: int = 3000,
    seed: int = 0,
    obs_dim: int = OBS_DIM,
    parts: bool = False,
) -> dict:
    import jax

    from mori.policies.agent import MoRIAgent
    from mori.policies.numpy_policy import NumpyMoRIPolicy

    agent = MoRIAgent(obs_dim, ACTION_DIM)
    state = agent.init(jax.random.PRNGKey(seed))
    bc, rl = _batches(scan, seed, obs_dim), _batches(scan, seed + 1, obs_dim)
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
    obs = np.random.default_rng(seed).normal(size=obs_dim).astype(np.float32)
    us = _latency_us(lambda: policy(obs), act_samples)
    obs_j = jax.numpy.asarray(obs)
    key = jax.random.PRNGKey(0)
    jus = _latency_us(
        lambda: agent.act(state.params, obs_j, key).action.block_until_ready(), act_samples
    )
    one = jax.tree.map(lambda x: x[0], bc), jax.tree.map(lambda x: x[0], rl)
    cost = jax.jit(agent._online_update).lower(state, *one).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    result = {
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
        "obs_dim": obs_dim,
        "critic_ensemble": agent.config.critic_ensemble,
        "bc_heads": agent.config.bc_heads,
        "hidden": list(agent.config.hidden),
        "last_metrics_finite": bool(all(np.isfinite(float(v)) for v in metrics.values())),
    }
    if parts:
        result["part_ms"] = _part_ms(agent, state, bc, rl)
    return result


def run_vision(
    *,
    scan: int = 10,
    calls: int = 10,
    act_samples: int = 3000,
    seed: int = 0,
    end_to_end: bool = False,
) -> dict:
    """`mori bench learner --obs vision`: the vision preset's learner (the frozen frame
    encoder's numbers beside the robot's state: :func:`run` at that observation size), the
    encoder's cost per observation, and with ``end_to_end`` the rate of a full update that
    trains per-camera CNNs through the critic instead (DrQ; one scanned update, timed once)."""
    import jax

    from mori.envs.fr3_env import observation_space
    from mori.pipeline.config import RunSection
    from mori.policies.frame_encoder import FrameEncoder, FrameEncoderConfig
    from mori.tasks import make_task

    cfg, cameras = FrameEncoderConfig(), len(RunSection().cameras)
    # The robot's own numbers: the vision observation's non-camera keys.
    robot = observation_space(make_task("drawer"), privileged=False)
    proprio_dim = sum(int(np.prod(space.shape)) for space in robot.spaces.values())
    result = run(
        scan=scan,
        calls=calls,
        act_samples=act_samples,
        seed=seed,
        obs_dim=proprio_dim + cameras * cfg.latent,
    )
    encoder = FrameEncoder.untrained(cfg)
    frames = np.random.default_rng(seed).integers(
        0, 256, (cameras, cfg.image_size, cfg.image_size, 3), np.uint8
    )
    times = _latency_us(lambda: encoder.encode(frames), 500, warm=20)
    result.update(
        obs="vision",
        cameras=cameras,
        image_size=cfg.image_size,
        latent=cfg.latent,
        encode_us_p50=round(float(np.percentile(times, 50)), 1),
        encode_us_p99=round(float(np.percentile(times, 99)), 1),
    )
    if end_to_end:
        from mori.policies.agent import MoRIAgent, MoRIConfig

        agent = MoRIAgent(
            proprio_dim, ACTION_DIM, MoRIConfig(cameras=cameras, image_size=cfg.image_size)
        )
        state = agent.init(jax.random.PRNGKey(seed))
        images = (cameras, cfg.image_size, cfg.image_size, 3)
        bc = _batches(1, seed, proprio_dim, images)
        rl = _batches(1, seed + 1, proprio_dim, images)
        t0 = time.perf_counter()
        state, _ = agent.online_scan(state, bc, rl)
        jax.block_until_ready(state)
        jit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        state, _ = agent.online_scan(state, bc, rl)
        jax.block_until_ready(state)
        result.update(
            end_to_end_updates_per_s=round(1.0 / (time.perf_counter() - t0), 4),
            end_to_end_jit_s=round(jit_s, 1),
        )
    return result
