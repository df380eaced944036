"""`mori demos record` and `mori bench env`."""

from __future__ import annotations

import os
import time

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.pipeline.demo_recording import record_demos
from mori.tasks import make_task

__all__ = ["bench_env", "record_demos"]


def _episode_success(env, policy, seed: int) -> bool:
    obs, _ = env.reset(seed=seed)
    while True:
        obs, _, term, trunc, info = env.step(policy(obs))
        if term or trunc:
            return bool(info["is_success"])


def bench_env(
    task: str,
    *,
    steps: int = 300,
    repeats: int = 3,
    seed: int = 0,
    random_episodes: int = 0,
    expert_episodes: int = 0,
    obs: str = "state",
) -> dict:
    """Policy steps per second under a uniform random policy (one core): the median and the
    best of ``repeats`` runs of ``steps`` steps (on a shared machine the best is the one least
    disturbed); one offscreen frame's cost; and the success rates of the random policy and the
    scripted expert over seeded episodes (seeds ``seed``, ``seed + 1``, ...). With
    ``obs="vision"`` the steps render the vision preset's cameras, and ``render_ms`` is what
    one step's frames cost (all cameras), ``encode_ms`` what the frozen frame encoder adds."""
    from mori.pipeline.config import TrainConfig

    config = TrainConfig.of_obs(obs)
    env = Fr3Env(make_task(task), **config.env_options())
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    rates = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
            if term or trunc:
                env.reset()
        rates.append(steps / (time.perf_counter() - t0))
    result = {
        "task": task,
        "env_steps_per_s": round(float(np.median(rates)), 1),
        "env_steps_per_s_best": round(max(rates), 1),
        "repeats": len(rates),
        "obs": obs,
        **(_frame_costs(env, config) if config.vision else {"render_ms": _render_ms(task)}),
    }
    if random_episodes > 0:
        wins = sum(
            _episode_success(env, lambda o: rng.uniform(-1, 1, 7).astype(np.float32), seed + k)
            for k in range(random_episodes)
        )
        result["random_success_rate"] = wins / random_episodes
    if expert_episodes > 0:
        wins = 0
        for k in range(expert_episodes):
            expert = env.task.expert(np.random.default_rng(seed + k))
            wins += _episode_success(env, lambda o, ex=expert: ex(env.view()), seed + k)
        result["expert_success_rate"] = wins / expert_episodes
    env.close()
    return result


def _frame_costs(env: Fr3Env, config) -> dict:
    """ms of one step's frames (every camera) and of encoding them, median of 50."""
    from mori.policies.frame_encoder import FrameEncoder

    encoder = FrameEncoder.untrained(config.encoder)
    render, encode = [], []
    for _ in range(50):
        t0 = time.perf_counter()
        frames = np.stack([env.render_camera(c) for c in env.cameras])
        t1 = time.perf_counter()
        encoder.encode(frames)
        render.append(t1 - t0)
        encode.append(time.perf_counter() - t1)
    return {
        "render_ms": round(float(np.median(render)) * 1e3, 2),
        "encode_ms": round(float(np.median(encode[5:])) * 1e3, 2),
        "cameras": list(env.cameras),
        "image_size": config.encoder.image_size,
    }


def _render_ms(task: str) -> float | None:
    """One 128x128 offscreen frame, ms; None where no GL backend can be had."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco

        from mori.drivers.mujoco_scene import build_scene

        model = build_scene([make_task(task).add_to_scene])
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        renderer = mujoco.Renderer(model, 128, 128)
    except Exception:  # no EGL/OSMesa on this machine: report it, do not fail the bench
        return None
    try:
        renderer.update_scene(data)
        renderer.render()
        t0 = time.perf_counter()
        for _ in range(20):
            renderer.update_scene(data)
            renderer.render()
        return round((time.perf_counter() - t0) / 20 * 1e3, 2)
    finally:
        renderer.close()
