"""Bootstrap membership of the BC ensemble's heads, fixed per transition.

Each BC head is fit on its own bootstrap resample of the data (Osband et al., 2016: a
Bernoulli(p) mask per head and transition). For the heads' spread to measure how well the data
pins the action down, a transition's membership must be drawn once and kept for the life of
that transition: a fresh mask per minibatch lets every head see every transition in
expectation, and the heads then differ by little more than their initialisation.

Membership is a pure function of the transition's id (its serial number in the learner's
buffers, salted by the run's seed) and the head's index, through an integer hash, so it needs no
storage, survives a resume, and is the same wherever the transition is sampled from (D_demo or
D_success).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_GOLDEN = 0x9E3779B1
_HEAD_STRIDE = 0x85EBCA77


def mix32(x: jax.Array) -> jax.Array:
    """A bijective 32-bit integer hash (the "lowbias32" finaliser) of uint32 ``x``."""
    x = x.astype(jnp.uint32)
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def bootstrap_mask(uid: jax.Array, heads: int, p: float) -> jax.Array:
    """(heads, B) float membership of transitions ``uid`` (B,) uint32 in each head's resample:
    1 with probability ``p``, independently per head, the same every time it is asked."""
    head = jnp.arange(1, heads + 1, dtype=jnp.uint32)[:, None]
    key = uid.astype(jnp.uint32)[None, :] * jnp.uint32(_GOLDEN) + head * jnp.uint32(_HEAD_STRIDE)
    u = mix32(mix32(key))
    # p = 1 keeps everything; otherwise compare against p as a fraction of 2^32.
    threshold = jnp.uint32(min(int(p * 2.0**32), 2**32 - 1))
    return jnp.where((u < threshold) | (p >= 1.0), 1.0, 0.0).astype(jnp.float32)
