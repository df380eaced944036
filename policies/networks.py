"""Flax modules of the MoRI experts and gate.

Every expert reads an encoded observation: the state vector as it is, or, with cameras, the
state joined to one small convolutional encoding per camera (:class:`PixelEncoder`).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -5.0
LOG_STD_MAX = 1.0


class MLP(nn.Module):
    """Dense -> LayerNorm -> ReLU blocks, then an optional linear output."""

    hidden: Sequence[int] = (256, 256)
    out: int | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.LayerNorm()(nn.Dense(width)(x)))
        if self.out is not None:
            x = nn.Dense(self.out)(x)
        return x


class TanhGaussianActor(nn.Module):
    """The RL expert: a Gaussian over pre-squash actions; actions are tanh(u) in [-1, 1]."""

    action_dim: int
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean, log_std) of u, each (..., action_dim)."""
        h = MLP(self.hidden)(obs)
        mean = nn.Dense(self.action_dim)(h)
        log_std = nn.Dense(self.action_dim)(h)
        # Soft clamp keeps the gradient alive at the bounds.
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
        return mean, log_std


class CriticEnsemble(nn.Module):
    """``ensemble`` independent Q(s, a) MLPs, vmapped: output (ensemble, ...)."""

    ensemble: int = 2
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        vmapped = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.ensemble,
        )
        q = vmapped(self.hidden, 1)(jnp.concatenate([obs, action], axis=-1))
        return q[..., 0]


class BCEnsemble(nn.Module):
    """The BC expert: a shared torso and ``heads`` linear heads, each squashed to [-1, 1].

    The action is the heads' mean; their spread measures the expert's uncertainty (each head is
    trained on its own bootstrap mask of the data, so they agree only where data agrees).
    """

    action_dim: int
    heads: int = 5
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """Per-head actions, (heads, ..., action_dim)."""
        h = MLP(self.hidden)(obs)
        out = nn.DenseGeneral((self.heads, self.action_dim))(h)  # (..., heads, action_dim)
        return jnp.tanh(jnp.moveaxis(out, -2, 0))


class ResidualVariance(nn.Module):
    """log E[||pi_bc(s) - a||^2 / A | s]: the BC expert's expected squared error at s.

    Its own MLP, so that fitting it leaves the BC expert's features and eq. 1 as they are.
    """

    hidden: Sequence[int] = (128, 128)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1)(obs)[..., 0]


class GripperExpert(nn.Module):
    """The discrete gripper expert: logits over (open, hold, close)."""

    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 3)(obs)


class Gate(nn.Module):
    """The gating network g(s): softmax weights (w_bc, w_rl), summing to 1."""

    hidden: Sequence[int] = (128, 128)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return nn.softmax(MLP(self.hidden, 2)(obs), axis=-1)


class PixelEncoder(nn.Module):
    """A small DrQ-style convolutional encoder for one 128x128x3 camera, uint8 in."""

    features: Sequence[int] = (32, 32, 32, 32)
    strides: Sequence[int] = (2, 2, 2, 1)
    latent: int = 64

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        x = image.astype(jnp.float32) / 255.0 - 0.5
        for f, s in zip(self.features, self.strides, strict=True):
            x = nn.relu(nn.Conv(f, (3, 3), strides=(s, s), padding="VALID")(x))
        x = x.reshape(*x.shape[:-3], -1)
        return jnp.tanh(nn.LayerNorm()(nn.Dense(self.latent)(x)))


class ObsEncoder(nn.Module):
    """State vector joined to one :class:`PixelEncoder` output per camera (none by default)."""

    cameras: int = 0

    @nn.compact
    def __call__(self, state: jax.Array, images: jax.Array | None = None) -> jax.Array:
        if self.cameras == 0:
            return state
        feats = [
            PixelEncoder(name=f"camera{i}")(images[..., i, :, :, :]) for i in range(self.cameras)
        ]
        return jnp.concatenate([state, *feats], axis=-1)


def random_shift(rng: jax.Array, images: jax.Array, pad: int = 4) -> jax.Array:
    """DrQ augmentation: pad by replicating edges, crop back at a random offset per image.

    ``images`` is (batch, cameras, H, W, C); every (sample, camera) gets its own shift.
    """
    b, c, h, w, _ = images.shape
    padded = jnp.pad(images, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(rng, (b, c, 2), 0, 2 * pad + 1)

    def crop(img, off):
        return jax.lax.dynamic_slice(img, (off[0], off[1], 0), (h, w, img.shape[-1]))

    return jax.vmap(jax.vmap(crop))(padded, offsets)
