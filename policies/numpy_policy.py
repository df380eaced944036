"""The MoRI action without JAX, for a process that must not start JAX (none of mori's does yet:
the actor acts through :meth:`MoRIAgent.act`; ``mori bench learner`` times this one).

A batch-1 forward pass through jit costs ~50 us median with a long tail and starts JAX's thread
pools in the control process; the same MLPs in NumPy cost a few tens of microseconds. This
module mirrors the flax modules of :mod:`mori.policies.networks` exactly (a test compares them)
and evaluates only what the executed action needs: the gate, the expert it selects (eq. 8) and
the gripper expert. State observations only; with cameras use :meth:`MoRIAgent.act`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

LN_EPS = 1e-6  # flax.linen.LayerNorm's default


def _np(tree):
    if isinstance(tree, dict):
        return {k: _np(v) for k, v in tree.items()}
    return np.asarray(tree, dtype=np.float32)


class _MLP:
    """Dense -> LayerNorm -> ReLU blocks (and an optional output layer) from flax params."""

    def __init__(self, params: dict) -> None:
        n_dense = sum(1 for k in params if k.startswith("Dense_"))
        n_ln = sum(1 for k in params if k.startswith("LayerNorm_"))
        self.layers = [
            (
                params[f"Dense_{i}"]["kernel"],
                params[f"Dense_{i}"]["bias"],
                params[f"LayerNorm_{i}"]["scale"],
                params[f"LayerNorm_{i}"]["bias"],
            )
            for i in range(n_ln)
        ]
        self.out = (
            (params[f"Dense_{n_ln}"]["kernel"], params[f"Dense_{n_ln}"]["bias"])
            if n_dense > n_ln
            else None
        )

    def with_output(self, out: tuple[np.ndarray, np.ndarray] | None) -> _MLP:
        """This MLP with ``out`` (kernel, bias) as its output layer (None: keep its own)."""
        if out is not None:
            self.out = out
        return self

    def __call__(self, x: np.ndarray) -> np.ndarray:
        # ndarray.mean costs ~10 us on a 256-vector here; sum and dot cost ~2 us.
        for W, b, scale, shift in self.layers:
            h = x @ W
            h += b
            h -= float(h.sum()) / h.shape[0]
            h *= 1.0 / math.sqrt(float(np.dot(h, h)) / h.shape[0] + LN_EPS)
            h *= scale
            h += shift
            np.maximum(h, 0.0, out=h)
            x = h
        if self.out is not None:
            W, b = self.out
            x = x @ W + b
        return x


@numba.njit(cache=True)
def _ln_relu(h: np.ndarray, scale: np.ndarray, shift: np.ndarray) -> None:
    n = h.shape[0]
    mu = 0.0
    for i in range(n):
        mu += h[i]
    mu /= n
    var = 0.0
    for i in range(n):
        h[i] -= mu
        var += h[i] * h[i]
    inv = 1.0 / math.sqrt(var / n + LN_EPS)
    for i in range(n):
        v = h[i] * inv * scale[i] + shift[i]
        h[i] = v if v > 0.0 else 0.0


@numba.njit(cache=True)
def _mlp2(x, W0, b0, s0, t0, W1, b1, s1, t1, Wo, bo):
    """Two Dense -> LayerNorm -> ReLU blocks and a linear output, compiled."""
    h = np.dot(x, W0) + b0
    _ln_relu(h, s0, t0)
    h = np.dot(h, W1) + b1
    _ln_relu(h, s1, t1)
    return np.dot(h, Wo) + bo


class CompiledMLP:
    """:class:`_MLP` with exactly two hidden layers and an output, in one compiled call."""

    def __init__(self, mlp: _MLP, out: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        if len(mlp.layers) != 2 or (mlp.out is None and out is None):
            raise ValueError("CompiledMLP needs two hidden layers and an output layer")
        (W0, b0, s0, t0), (W1, b1, s1, t1) = mlp.layers
        Wo, bo = out if out is not None else mlp.out
        c = np.ascontiguousarray
        self.args = tuple(c(a) for a in (W0, b0, s0, t0, W1, b1, s1, t1, Wo, bo))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return _mlp2(x, *self.args)


@dataclass
class NumpyAction:
    action: np.ndarray
    """(action_dim,) the executed arm action."""
    gripper: int
    """Gripper mode (open / hold / close)."""
    expert: int
    """0 = BC, 1 = RL."""
    w_bc: float
    w_rl: float


class NumpyMoRIPolicy:
    """Deterministic MoRI action at batch 1 from a parameter tree of :class:`MoRIAgent`."""

    def __init__(
        self, params: dict, *, compiled: bool = True, imitation_ignores: tuple[int, ...] = ()
    ) -> None:
        """``imitation_ignores``: the agent's :attr:`MoRIConfig.imitation_ignores` (zeroed in
        what the BC heads and the DBC gripper read)."""
        p = _np(params)
        if p.get("encoder"):
            raise ValueError("NumpyMoRIPolicy serves state observations only (no cameras)")
        head = p["bc"]["DenseGeneral_0"]
        hidden, heads, adim = head["kernel"].shape
        self.heads, self.action_dim = heads, adim
        # The networks with their output layers: the gate's logits, the BC heads' pre-tanh
        # actions stacked as one matmul, the actor's mean, the gripper's logits.
        nets = (
            (_MLP(p["gate"]["MLP_0"]), None),
            (_MLP(p["bc"]["MLP_0"]), (head["kernel"].reshape(hidden, -1), head["bias"].ravel())),
            (
                _MLP(p["actor"]["MLP_0"]),
                (p["actor"]["Dense_0"]["kernel"], p["actor"]["Dense_0"]["bias"]),
            ),
            (_MLP(p["gripper"]["MLP_0"]), None),
        )
        # One compiled call per network where each has two hidden layers: their LayerNorm and
        # ReLU cost a dozen numpy calls each otherwise (~170 us for the action instead of ~60).
        compiled = compiled and all(len(mlp.layers) == 2 for mlp, _ in nets)
        self.gate, self.bc, self.actor, self.gripper = (
            CompiledMLP(mlp, out) if compiled else mlp.with_output(out) for mlp, out in nets
        )
        self.compiled = compiled
        self.obs_mean = p["obs_norm"]["mean"].astype(np.float32)
        self.obs_inv_std = (1.0 / p["obs_norm"]["std"]).astype(np.float32)
        self.imitation_keep = np.ones_like(self.obs_mean)
        self.imitation_keep[list(imitation_ignores)] = 0.0
        if compiled:  # compile (or load from the cache) both branches now, not in a tick
            for k in (0, 1):
                self(np.zeros(self.obs_mean.shape[0], np.float32), force_expert=k)

    def __call__(self, obs: np.ndarray, force_expert: int | None = None) -> NumpyAction:
        obs = (np.asarray(obs, dtype=np.float32) - self.obs_mean) * self.obs_inv_std
        logits = self.gate(obs)
        # Two-way softmax: w_bc = sigmoid(l_bc - l_rl); eq. 8's hard switch.
        w_bc = 1.0 / (1.0 + math.exp(float(logits[1]) - float(logits[0])))
        use_bc = w_bc > 1.0 - w_bc if force_expert is None else force_expert == 0
        obs_il = obs * self.imitation_keep
        if use_bc:
            out = np.tanh(self.bc(obs_il)).reshape(self.heads, self.action_dim)
            action = out.sum(axis=0) / self.heads
        else:
            action = np.tanh(self.actor(obs))
        grip = int(np.argmax(self.gripper(obs_il)))
        return NumpyAction(action, grip, 0 if use_bc else 1, w_bc, 1.0 - w_bc)
