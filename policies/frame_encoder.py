"""A camera-frame encoder pre-trained offline on rendered frames, then frozen.

The vision path on a CPU (``run.obs = "vision"``): an end-to-end convolutional encoder trained
through the critic (DrQ, :class:`mori.policies.networks.PixelEncoder`, ``agent.cameras``)
costs about 20 s per full MoRI update on one core of the 2-core development machine (64x64
frames, two cameras, batch 256), so 50k updates would take eleven days. This encoder is trained
once, before Stage I, as an autoencoder on the project's own rendered frames (SAC-AE, Yarats et
al. 2019), with DrQ's random shift on its input; then it is frozen and every frame is encoded
once, when it is observed, into a few numbers the experts read beside the robot's own state.

The model: three stride-2 3x3 convolutions, a dense latent with LayerNorm and tanh; the
decoder, an MLP, rebuilds the frame at half resolution. The loss: the mean squared error of
that reconstruction of the (shifted) frame, plus ``latent_l2`` times the latent's squared
norm (SAC-AE's penalty, which keeps the decoder from reading a latent of any scale).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mori.errors import ConfigError
from mori.policies.networks import random_shift

FORMAT = "mori-frame-encoder"
VERSION = 1


@dataclass(frozen=True)
class FrameEncoderConfig:
    image_size: int = 64
    """Side of the square RGB frames, pixels (a multiple of 8)."""
    features: tuple[int, ...] = (16, 32, 32)
    """Channels of the stride-2 convolutions."""
    latent: int = 32
    """Numbers per frame."""
    decoder_hidden: int = 512
    shift: int = 4
    """DrQ random shift of the input during pre-training, pixels (0: none)."""
    latent_l2: float = 1e-3
    lr: float = 1e-3
    batch_size: int = 64
    steps: int = 3000
    seed: int = 0

    def __post_init__(self) -> None:
        down = 2 ** len(self.features)
        if self.image_size < down or self.image_size % down:
            raise ConfigError(
                f"frame encoder: image_size must be a multiple of {down}, got {self.image_size}"
            )
        if self.latent < 1 or self.batch_size < 1 or self.steps < 0 or self.shift < 0:
            raise ConfigError("frame encoder: latent, batch_size >= 1; steps, shift >= 0")


def _pixels(frames: jax.Array) -> jax.Array:
    return frames.astype(jnp.float32) / 255.0 - 0.5


class ConvEncoder(nn.Module):
    features: Sequence[int]
    latent: int

    @nn.compact
    def __call__(self, frames: jax.Array) -> jax.Array:
        """(..., H, W, 3) uint8 -> (..., latent) in (-1, 1)."""
        x = _pixels(frames)
        for f in self.features:
            x = nn.relu(nn.Conv(f, (3, 3), strides=(2, 2), padding="SAME")(x))
        x = x.reshape(*x.shape[:-3], -1)
        return jnp.tanh(nn.LayerNorm()(nn.Dense(self.latent)(x)))


class FrameDecoder(nn.Module):
    """An MLP from the latent to the frame at half resolution: a mirrored transposed-conv
    decoder made a pre-training step 4x slower on one core of the development machine for the
    same encoder."""

    hidden: int
    image_size: int

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        """(..., latent) -> (..., H/2, W/2, 3) in the encoder's pixel units."""
        side = self.image_size // 2
        x = nn.relu(nn.Dense(self.hidden)(z))
        return nn.Dense(side * side * 3)(x).reshape(*z.shape[:-1], side, side, 3)


def half_resolution(pixels: jax.Array) -> jax.Array:
    """(..., H, W, C) -> (..., H/2, W/2, C): the mean of each 2x2 block (the decoder's target)."""
    *lead, h, w, c = pixels.shape
    return pixels.reshape(*lead, h // 2, 2, w // 2, 2, c).mean(axis=(-4, -2))


class FrameAutoencoder(nn.Module):
    config: FrameEncoderConfig

    def setup(self) -> None:
        self.encoder = ConvEncoder(self.config.features, self.config.latent)
        self.decoder = FrameDecoder(self.config.decoder_hidden, self.config.image_size)

    def __call__(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        z = self.encoder(frames)
        return z, self.decoder(z)


def autoencoder_loss(
    model: FrameAutoencoder, params, rng: jax.Array, frames: jax.Array
) -> tuple[jax.Array, dict]:
    """SAC-AE's loss on a batch (B, H, W, 3) of uint8 frames, each randomly shifted first."""
    shift = model.config.shift
    if shift:
        frames = random_shift(rng, frames[:, None], shift)[:, 0]
    z, recon = model.apply({"params": params}, frames)
    mse = jnp.mean((recon - half_resolution(_pixels(frames))) ** 2)
    l2 = jnp.mean(jnp.sum(z**2, axis=-1))
    return mse + model.config.latent_l2 * l2, {"mse": mse, "latent_l2": l2}


@dataclass
class FrameEncoder:
    """The frozen encoder: frames in, numbers out (a NumPy interface; jitted inside)."""

    config: FrameEncoderConfig
    params: dict
    """The encoder's parameters (the decoder is not kept)."""
    history: dict = field(default_factory=dict)
    """How pre-training went (losses, frames, seconds), saved with it."""

    def __post_init__(self) -> None:
        module = ConvEncoder(self.config.features, self.config.latent)
        self._apply = jax.jit(lambda p, x: module.apply({"params": p}, x))
        self._device_params = jax.device_put(self.params)  # once, not at every frame

    @classmethod
    def untrained(cls, config: FrameEncoderConfig) -> FrameEncoder:
        """The encoder as initialised, before pre-training (the probe's baseline; benches)."""
        return cls(config, jax.tree.map(np.asarray, init_params(config)["encoder"]))

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """(..., H, W, 3) uint8 -> (..., latent) float32."""
        frames = np.asarray(frames)
        size = self.config.image_size
        if frames.dtype != np.uint8 or frames.shape[-3:] != (size, size, 3):
            raise ConfigError(
                f"the frame encoder takes ({size}, {size}, 3) uint8 frames, got "
                f"{frames.shape} {frames.dtype}"
            )
        return np.asarray(self._apply(self._device_params, frames), np.float32)

    def encode_many(self, frames: np.ndarray, chunk: int = 256) -> np.ndarray:
        """:meth:`encode` over a long (N, ..., H, W, 3) array, ``chunk`` at a time."""
        parts = [self.encode(frames[i : i + chunk]) for i in range(0, len(frames), chunk)]
        return np.concatenate(parts) if parts else np.zeros((0, self.config.latent), np.float32)

    def save(self, path: Path) -> Path:
        """One msgpack file, written to a temporary name and renamed."""
        path = Path(path)
        meta = {"format": FORMAT, "version": VERSION, "config": asdict(self.config)}
        blob = flax.serialization.msgpack_serialize(
            {"meta": json.dumps(meta), "history": json.dumps(self.history), "params": self.params}
        )
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: Path) -> FrameEncoder:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"no frame encoder at {path} (`mori encoder train` makes one)")
        try:
            blob = flax.serialization.msgpack_restore(path.read_bytes())
            meta = json.loads(blob["meta"])
        except Exception as exc:
            raise ConfigError(f"{path} is not a frame encoder file: {exc}") from exc
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise ConfigError(f"{path}: not a {FORMAT} version {VERSION} file")
        raw = meta["config"]
        config = FrameEncoderConfig(**{**raw, "features": tuple(raw["features"])})
        params = jax.tree.map(np.asarray, blob["params"])
        expected = jax.eval_shape(lambda: init_params(config))["encoder"]  # shapes only
        if jax.tree.structure(params) != jax.tree.structure(expected) or jax.tree.map(
            np.shape, params
        ) != jax.tree.map(lambda a: a.shape, expected):
            raise ConfigError(f"{path}: the parameters do not fit its own configuration")
        return cls(config, params, json.loads(blob.get("history", "{}")))


def init_params(config: FrameEncoderConfig) -> dict:
    """The autoencoder's initial parameters ({"encoder": ..., "decoder": ...})."""
    model = FrameAutoencoder(config)
    dummy = jnp.zeros((1, config.image_size, config.image_size, 3), jnp.uint8)
    return model.init(jax.random.PRNGKey(config.seed), dummy)["params"]


def pretrain(frames: np.ndarray, config: FrameEncoderConfig, *, on_progress=None) -> FrameEncoder:
    """Train the autoencoder on ``frames`` (N, H, W, 3) uint8 (every camera's frames pooled:
    one encoder serves all cameras) and return its frozen encoder."""
    import time

    frames = np.asarray(frames)
    size = config.image_size
    if frames.ndim != 4 or frames.shape[1:] != (size, size, 3) or frames.dtype != np.uint8:
        raise ConfigError(f"pre-training needs (N, {size}, {size}, 3) uint8 frames")
    if len(frames) < 2:
        raise ConfigError("pre-training needs at least two frames")
    model = FrameAutoencoder(config)
    params = init_params(config)
    opt = optax.adam(config.lr)
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, rng, batch):
        (loss, aux), grads = jax.value_and_grad(
            lambda p: autoencoder_loss(model, p, rng, batch), has_aux=True
        )(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, aux

    rng = np.random.default_rng(config.seed)
    key = jax.random.PRNGKey(config.seed + 1)
    t0 = time.perf_counter()
    losses: list[float] = []
    mse = float("nan")
    for i in range(config.steps):
        key, sub = jax.random.split(key)
        batch = frames[rng.integers(0, len(frames), config.batch_size)]
        params, opt_state, loss, aux = step(params, opt_state, sub, batch)
        if i % 100 == 0 or i == config.steps - 1:
            losses.append(float(loss))
            mse = float(aux["mse"])
        if on_progress is not None:
            on_progress(1)
    history = {
        "frames": len(frames),
        "steps": config.steps,
        "loss_every_100": losses,
        "final_mse": mse,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    return FrameEncoder(config, jax.tree.map(np.asarray, params["encoder"]), history)
