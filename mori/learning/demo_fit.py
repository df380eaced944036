"""How closely a policy repeats its demonstrations: the failure probe for Stage I.

A policy that cannot reproduce the actions it was trained to imitate, on the very states they
were taken in, will not do the task; a policy that reproduces them and still fails is let down
by something else (the states it drifts into, the gate, Stage II). The fit is the policy's
deterministic action against each demonstrated step's label (what the demonstrator meant,
before any execution noise), in the environment's action units, per dimension.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from mori.learning.demos import RawStep

CHUNK = 512
"""States per forward pass (a vision run's three 128 x 128 cameras: 75 MB of frames)."""


@dataclass(frozen=True)
class DemoFit:
    transitions: int
    rms: list[float]
    """Per action dimension, rms of (policy action - label), environment units."""
    label_rms: list[float]
    """Per action dimension, rms of the label itself: the scale ``rms`` is read against."""
    gripper_agreement: float | None
    """Share of steps whose gripper mode (open, hold, close) is the label's; None without a
    gripper dimension (ConRFT's is a continuous one, read in ``rms``)."""

    def as_dict(self) -> dict:
        return {
            "transitions": self.transitions,
            "rms": self.rms,
            "label_rms": self.label_rms,
            "gripper_agreement": self.gripper_agreement,
        }


def demo_fit(learner, episodes: list[list[RawStep]], force_expert: int | None = None) -> DemoFit:
    """The deterministic policy of ``learner`` (a :class:`mori.learning.learner.MoRILearner`)
    on every step of ``episodes``; ``force_expert`` (0 = BC, 1 = RL) reads one expert's arm
    action instead of the gated one."""
    steps = [s for episode in episodes for s in episode]
    if not steps:
        raise ValueError("no demonstrated steps to fit")
    sp = learner.spaces
    key = jax.random.PRNGKey(0)  # unused by a deterministic action
    actions, modes = [], []
    for start in range(0, len(steps), CHUNK):
        chunk = steps[start : start + CHUNK]
        states = np.stack([sp.state(s.obs) for s in chunk])
        images = None if not sp.image_keys else np.stack([sp.images(s.obs) for s in chunk])
        out = jax.device_get(
            learner.agent.act(learner.state.params, states, key, images, deterministic=True)
        )
        arm = {None: out.action, 0: out.bc_action, 1: out.rl_action}[force_expert]
        for a, mode in zip(np.asarray(arm), np.asarray(out.gripper), strict=True):
            actions.append(sp.denormalize(sp.compose(a, int(mode))))
        modes.append(np.asarray(out.gripper))
    policy = np.stack(actions).astype(np.float64)
    labels = np.stack([np.asarray(s.action, np.float64) for s in steps])
    agreement = None
    if sp.gripper is not None:  # the mode the action carries, against the label's
        label_modes = sp.gripper_modes(sp.normalize(labels))
        agreement = float(np.mean(np.concatenate(modes) == label_modes))
    return DemoFit(
        transitions=len(steps),
        rms=np.sqrt(np.mean((policy - labels) ** 2, axis=0)).tolist(),
        label_rms=np.sqrt(np.mean(labels**2, axis=0)).tolist(),
        gripper_agreement=agreement,
    )
