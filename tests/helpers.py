"""Helpers shared by the tests (importable as ``helpers``: pytest puts tests/ on the path)."""

import numpy as np

from mori.description import fr3


def random_arm_q(rng: np.random.Generator, margin: float = 0.1) -> np.ndarray:
    """A random arm configuration at least ``margin`` inside the joint limits."""
    return rng.uniform(fr3.Q_MIN + margin, fr3.Q_MAX - margin)


def run_episode(env, policy, seed: int) -> dict:
    """One episode of ``policy(env, obs)`` from ``env.reset(seed)``; returns the last info,
    with ``stages``: the task's stage after each step."""
    obs, _ = env.reset(seed=seed)
    stages = []
    while True:
        obs, _, term, trunc, info = env.step(policy(env, obs))
        stages.append(info["stage"])
        if term or trunc:
            return {**info, "stages": stages}


def expert_wins(env, seeds) -> int:
    """Successes of the task's scripted expert over seeded episodes. Each success went
    through every one of the task's stages (its failure probe's sub-goals), in order."""
    wins = 0
    for seed in seeds:
        expert = env.task.expert(np.random.default_rng(seed))
        info = run_episode(env, lambda e, o, ex=expert: ex(e.view()), seed)
        if info["is_success"]:
            wins += 1
            first = [info["stages"].index(k) for k in range(len(env.task.stages))]
            assert first == sorted(first), (env.task.name, seed, first)
    return wins


def random_wins(env, seeds, rng_seed: int) -> int:
    """Successes of a uniform random policy over seeded episodes."""
    rng = np.random.default_rng(rng_seed)
    return sum(
        run_episode(env, lambda e, o: rng.uniform(-1, 1, 7).astype(np.float32), s)["is_success"]
        for s in seeds
    )


def start_sim_node(*args: str, port: int | None = None):
    """A ``mori node --backend sim`` process on loopback (``sleep`` pacing, stderr dropped);
    returns (process, its first stdout line). ``args`` are more command-line options."""
    import subprocess

    from mori.net.zenoh_session import free_port
    from mori.tools.bench_node import spawn_node

    port = port if port is not None else free_port()
    return spawn_node(port, *args, stderr=subprocess.DEVNULL)


def wait_until(pred, timeout: float = 5.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def query_reply(session, key: str, payload: bytes):
    """The node's decoded reply to one query (it must answer within 2 s)."""
    from mori.net.codec import CommandReply

    replies = [r for r in session.get(key, payload=payload, timeout=2.0) if r.ok is not None]
    assert replies, f"no reply on {key}"
    return CommandReply.decode(replies[0].ok.payload.to_bytes())


def node_publisher(session, key: str):
    """A publisher whose puts wait rather than drop, once the node's subscriber is matched."""
    import zenoh

    from mori.net.zenoh_session import wait_for_subscriber

    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_for_subscriber(pub)
    return pub


def tiny_train_args(env_steps: int = 60, eval_every: int = 1000, lag: int = 5) -> list[str]:
    """`mori train` overrides for a run of seconds: small networks, 2 demonstrations,
    30-step episodes, 20 offline updates."""
    pairs = {
        "agent.hidden": "[32, 32]",
        "agent.gate_hidden": "[16, 16]",
        "run.demos": "2",
        "run.env_steps": str(env_steps),
        "run.eval_every": str(eval_every),
        "run.max_episode_steps": "30",
        "run.final_eval_episodes": "1",
        "learner.offline_iterations": "20",
        "learner.batch_size": "32",
        "learner.max_update_lag": str(lag),
    }
    return [x for k, v in pairs.items() for x in ("--set", f"{k}={v}")]
