"""The MoRI action in plain NumPy, for the process that drives the arm.

A batch-1 forward pass through jit costs ~50 us median with a long tail and starts JAX's thread
pools in the control process; the same MLPs in NumPy cost a few tens of microseconds. This
module mirrors the flax modules of :mod:`mori.policies.networks` exactly (a test compares them)
and evaluates only what the executed action needs: the gate, the expert it selects (eq. 8) and
the gripper expert. State observations only; with cameras use :meth:`MoRIAgent.act`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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

    def __init__(self, params: dict) -> None:
        p = _np(params)
        if p.get("encoder"):
            raise ValueError("NumpyMoRIPolicy serves state observations only (no cameras)")
        self.gate = _MLP(p["gate"]["MLP_0"])
        self.bc_torso = _MLP(p["bc"]["MLP_0"])
        head = p["bc"]["DenseGeneral_0"]
        hidden, heads, adim = head["kernel"].shape
        # Mean over heads of tanh(head_k): keep the heads stacked as one matmul.
        self.bc_kernel = head["kernel"].reshape(hidden, heads * adim)
        self.bc_bias = head["bias"].reshape(heads * adim)
        self.heads, self.action_dim = heads, adim
        self.actor_torso = _MLP(p["actor"]["MLP_0"])
        self.actor_mean = (p["actor"]["Dense_0"]["kernel"], p["actor"]["Dense_0"]["bias"])
        self.gripper = _MLP(p["gripper"]["MLP_0"])

    def bc_action(self, obs: np.ndarray) -> np.ndarray:
        h = self.bc_torso(obs)
        out = np.tanh(h @ self.bc_kernel + self.bc_bias).reshape(self.heads, self.action_dim)
        return out.mean(axis=0)

    def rl_action(self, obs: np.ndarray) -> np.ndarray:
        W, b = self.actor_mean
        return np.tanh(self.actor_torso(obs) @ W + b)

    def __call__(self, obs: np.ndarray) -> NumpyAction:
        obs = np.asarray(obs, dtype=np.float32)
        logits = self.gate(obs)
        # Two-way softmax: w_bc = sigmoid(l_bc - l_rl).
        w_bc = 1.0 / (1.0 + math.exp(float(logits[1]) - float(logits[0])))
        w = (w_bc, 1.0 - w_bc)
        use_bc = w[0] > w[1]
        action = self.bc_action(obs) if use_bc else self.rl_action(obs)
        grip = int(np.argmax(self.gripper(obs)))
        return NumpyAction(action, grip, 0 if use_bc else 1, float(w[0]), float(w[1]))
