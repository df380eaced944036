"""The frame encoder's recipe: render a task's frames offline, pre-train, check what it kept.

`mori encoder train` and a vision run's first step (``run.obs = "vision"``): the task's
scripted expert runs ``episodes`` episodes with DART execution noise (so the frames show the
scene off the demonstrations' path too), every camera's frame of every step is kept, and
:func:`mori.policies.frame_encoder.pretrain` fits the autoencoder on them. Nothing is
downloaded: the frames are the project's own renders.

The check (:func:`probe`): a small MLP from the frozen encoding of a step's frames to the task's
privileged object state, fit on the pre-training episodes and scored (R^2 per object dimension)
on held-out episodes, beside the same probe of the encoder before pre-training. The policy
never sees the object state; the probe says whether the encoding holds it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mori.envs.fr3_env import Fr3Env
from mori.errors import ConfigError
from mori.learning.demos import ExecutionNoise, record
from mori.policies.frame_encoder import FrameEncoder, FrameEncoderConfig, pretrain
from mori.tasks import make_task

FRAME_SEED = 50_000
"""Scene seed of a run's first pre-training episode (the run's seed x 1000 is added): apart from
the demonstrations' (the run seed on), the evaluations' (10,000 on) and training's."""


@dataclass
class FrameSet:
    frames: np.ndarray
    """(N, cameras, H, W, 3) uint8, one row per step."""
    objects: np.ndarray
    """(N, k) the task's privileged object state at the same steps (for the probe only)."""
    episodes: np.ndarray
    """(N,) the episode each row came from."""


def collect_frames(
    task: str,
    episodes: int,
    *,
    cameras: tuple[str, ...],
    image_size: int,
    seed: int = 0,
    execution_noise: float = 0.3,
) -> FrameSet:
    """``episodes`` scripted episodes (successful or not) and every step's frames."""
    if episodes < 1 or not cameras:
        raise ConfigError("collecting frames needs episodes >= 1 and at least one camera")
    env = Fr3Env(make_task(task), cameras=cameras, image_size=image_size)
    try:
        noise = None
        if execution_noise > 0:
            noise = ExecutionNoise(execution_noise, dims=env.action_space.shape[0] - 1)

        def make_policy(ep_seed: int):
            expert = env.task.expert(np.random.default_rng(ep_seed))
            return lambda e, obs: expert(e.view())

        runs, _ = record(
            env,
            None,
            episodes,
            seed=FRAME_SEED + 1000 * seed,
            only_successes=False,
            make_policy=make_policy,
            execution_noise=noise,
        )
    finally:
        env.close()
    keys = [f"image_{c}" for c in cameras]
    frames, objects, index = [], [], []
    for i, steps in enumerate(runs):
        for s in steps:
            frames.append(np.stack([s.obs[k] for k in keys]))
            objects.append(s.obs["object"])
            index.append(i)
    return FrameSet(np.stack(frames), np.stack(objects), np.asarray(index))


def probe(
    encoder: FrameEncoder, train: FrameSet, test: FrameSet, *, steps: int = 1500, seed: int = 0
) -> list[float | None]:
    """R^2 on ``test`` of a small MLP (two layers of 128, as the experts read their input)
    fit on ``train`` from a step's encoded frames (every camera's, joined) to each dimension
    of the object state; None for a dimension that does not vary in ``test``."""
    import jax
    import jax.numpy as jnp
    import optax

    from mori.policies.networks import MLP

    def features(s: FrameSet) -> np.ndarray:
        n, c = s.frames.shape[:2]
        return encoder.encode_many(s.frames.reshape(n * c, *s.frames.shape[2:])).reshape(n, -1)

    z, zt = jnp.asarray(features(train)), features(test)
    mean, std = train.objects.mean(axis=0), train.objects.std(axis=0) + 1e-6
    target = jnp.asarray((train.objects - mean) / std, jnp.float32)
    net = MLP((128, 128), target.shape[1])
    params = net.init(jax.random.PRNGKey(seed), z[:1])
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state):
        grads = jax.grad(lambda p: jnp.mean((net.apply(p, z) - target) ** 2))(params)
        updates, opt_state = opt.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state

    for _ in range(steps):
        params, opt_state = step(params, opt_state)
    pred = np.asarray(net.apply(params, jnp.asarray(zt))) * std + mean
    y = test.objects
    residual = ((pred - y) ** 2).sum(axis=0)
    total = ((y - y.mean(axis=0)) ** 2).sum(axis=0)
    scale = np.maximum(np.abs(y).max(axis=0), 1e-3)
    return [
        round(float(1.0 - r / t), 3) if t > 1e-6 * len(y) * s**2 else None
        for r, t, s in zip(residual, total, scale, strict=True)
    ]


def train_frame_encoder(
    task: str,
    *,
    cameras: tuple[str, ...],
    config: FrameEncoderConfig,
    episodes: int = 20,
    probe_episodes: int = 5,
    seed: int = 0,
    progress: bool = False,
) -> FrameEncoder:
    """The recipe, whole: frames of ``episodes`` episodes, pre-training on every camera's
    frames pooled, and the probe on ``probe_episodes`` more (its R^2 in the history)."""
    import time

    from tqdm import tqdm

    t0 = time.perf_counter()
    data = collect_frames(
        task, episodes + probe_episodes, cameras=cameras, image_size=config.image_size, seed=seed
    )
    render_s = time.perf_counter() - t0
    fit = data.episodes < episodes
    train = FrameSet(data.frames[fit], data.objects[fit], data.episodes[fit])
    held = FrameSet(data.frames[~fit], data.objects[~fit], data.episodes[~fit])
    pooled = train.frames.reshape(-1, *train.frames.shape[2:])
    with tqdm(total=config.steps, desc="frame encoder", unit="it", disable=not progress) as bar:
        encoder = pretrain(pooled, config, on_progress=bar.update)
    encoder.history.update(
        task=task,
        cameras=list(cameras),
        episodes=episodes,
        render_s=round(render_s, 1),
        probe_episodes=probe_episodes,
        probe_r2=probe(encoder, train, held) if len(held.frames) else None,
        probe_r2_untrained=(
            probe(FrameEncoder.untrained(config), train, held) if len(held.frames) else None
        ),
    )
    return encoder
