"""A learned success classifier: the reward the paper trains from success and failure examples.

A small MLP (state keys) or CNN + MLP (camera keys; or the camera keys through a frozen frame
encoder, then the MLP) on the observation, trained with binary
cross-entropy on balanced batches: half successes, half failures. Frames come from
:mod:`mori.learning.demos` files: an observation reached with a positive reward is a success
example, every observation before it a failure example.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import flax.linen as nn
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mori.errors import ConfigError
from mori.policies.networks import MLP, PixelEncoder


@dataclass(frozen=True)
class ClassifierConfig:
    keys: tuple[str, ...] = ("tcp_pos", "gripper_width", "object")
    """Observation keys the classifier reads; ``image_*`` keys go through a CNN."""
    hidden: tuple[int, ...] = (128, 128)
    lr: float = 1e-3
    steps: int = 1500
    batch_size: int = 128
    threshold: float = 0.5
    """Probability above which a frame counts as a success."""
    seed: int = 0
    frame_encoder: str = ""
    """A frame encoder file (:mod:`mori.policies.frame_encoder`): ``image_*`` keys are encoded
    by it, frozen, and join the state keys, instead of going through a CNN trained here (the
    vision runs' classifier: cheap on a CPU)."""


class _Net(nn.Module):
    hidden: tuple[int, ...]
    image_keys: tuple[str, ...]

    @nn.compact
    def __call__(self, state, images):
        feats = [state]
        for i, _ in enumerate(self.image_keys):
            feats.append(PixelEncoder(name=f"camera{i}")(images[i]))
        return MLP(self.hidden, 1)(jnp.concatenate(feats, axis=-1))[..., 0]


class SuccessClassifier:
    """p(success | observation), fit on labelled frames."""

    def __init__(self, config: ClassifierConfig | None = None) -> None:
        self.config = cfg = config or ClassifierConfig()
        image_keys = tuple(k for k in cfg.keys if k.startswith("image_"))
        self.state_keys = tuple(k for k in cfg.keys if not k.startswith("image_"))
        self.encoder = None
        self.encoded_keys: tuple[str, ...] = ()
        if cfg.frame_encoder:
            from mori.policies.frame_encoder import FrameEncoder

            self.encoder = FrameEncoder.load(Path(cfg.frame_encoder))
            self.encoded_keys, image_keys = image_keys, ()
        self.image_keys = image_keys
        self.net = _Net(cfg.hidden, self.image_keys)
        self.params = None
        self.mean: np.ndarray | None = None
        self.std: np.ndarray | None = None
        self._image_shapes: list[tuple[int, ...]] = []
        self._prob = jax.jit(lambda p, s, im: jax.nn.sigmoid(self.net.apply({"params": p}, s, im)))

    def _split(self, frames: list[dict]) -> tuple[np.ndarray, list[np.ndarray]]:
        missing = [k for k in self.config.keys if k not in frames[0]]
        if missing:
            raise ConfigError(f"frames lack observation keys {missing}")
        empty = [np.zeros(0, np.float32)]  # every key a camera
        state = np.stack(
            [np.concatenate([np.ravel(f[k]) for k in self.state_keys] or empty) for f in frames]
        ).astype(np.float32)
        if self.encoded_keys:
            encoded = [
                self.encoder.encode_many(np.stack([f[k] for f in frames]))
                for k in self.encoded_keys
            ]
            state = np.hstack([state, *encoded])
        images = [np.stack([f[k] for f in frames]) for k in self.image_keys]
        return state, images

    def fit(self, frames: list[dict], labels: np.ndarray) -> dict[str, float]:
        """Train on frames with 0/1 labels; returns the training accuracy and loss."""
        cfg = self.config
        labels = np.asarray(labels, np.float32)
        pos, neg = np.nonzero(labels > 0.5)[0], np.nonzero(labels <= 0.5)[0]
        if len(pos) == 0 or len(neg) == 0:
            raise ConfigError("a success classifier needs both success and failure frames")
        state, images = self._split(frames)
        self._image_shapes = [im.shape[1:] for im in images]
        self.mean = state.mean(0)
        self.std = state.std(0) + 1e-6
        state = (state - self.mean) / self.std
        rng = np.random.default_rng(cfg.seed)
        key = jax.random.PRNGKey(cfg.seed)
        self.params = self.net.init(key, state[:1], [im[:1] for im in images])["params"]
        tx = optax.adam(cfg.lr)
        opt = tx.init(self.params)

        @jax.jit
        def step(params, opt, s, ims, y):
            def loss_fn(p):
                logits = self.net.apply({"params": p}, s, ims)
                return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, y))

            loss, grads = jax.value_and_grad(loss_fn)(params)
            updates, opt = tx.update(grads, opt, params)
            return optax.apply_updates(params, updates), opt, loss

        half = cfg.batch_size // 2
        loss = jnp.nan
        for _ in range(cfg.steps):
            idx = np.r_[rng.choice(pos, half), rng.choice(neg, half)]
            self.params, opt, loss = step(
                self.params, opt, state[idx], [im[idx] for im in images], labels[idx]
            )
        predicted = self.prob_batch(frames) > cfg.threshold
        return {"accuracy": float(np.mean(predicted == (labels > 0.5))), "loss": float(loss)}

    def prob_batch(self, frames: list[dict]) -> np.ndarray:
        if self.params is None:
            raise ConfigError("the classifier is not trained")
        state, images = self._split(frames)
        state = (state - self.mean) / self.std
        return np.asarray(self._prob(self.params, state, images))

    def __call__(self, obs: dict) -> bool:
        """Whether ``obs`` looks like a success."""
        return bool(self.prob_batch([obs])[0] > self.config.threshold)

    def save(self, path: Path) -> None:
        blob = {
            "config": json.dumps(asdict(self.config)),
            "params": flax.serialization.to_bytes(self.params),
            "mean": self.mean,
            "std": self.std,
            "image_shapes": np.array(self._image_shapes, np.int64).reshape(-1, 3),
        }
        np.savez(
            path,
            **{
                k: np.frombuffer(v, np.uint8) if isinstance(v, bytes) else v
                for k, v in blob.items()
            },
        )

    @classmethod
    def load(cls, path: Path) -> SuccessClassifier:
        with np.load(path) as z:
            raw = json.loads(str(z["config"]))
            cfg = ClassifierConfig(
                **{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
            )
            clf = cls(cfg)
            clf.mean, clf.std = z["mean"], z["std"]
            params_bytes = z["params"].tobytes()
            clf._image_shapes = [tuple(int(v) for v in s) for s in z["image_shapes"]]
        state = np.zeros((1, clf.mean.shape[0]), np.float32)
        images = [np.zeros((1, *s), np.uint8) for s in clf._image_shapes]
        template = clf.net.init(jax.random.PRNGKey(0), state, images)["params"]
        clf.params = flax.serialization.from_bytes(template, params_bytes)
        return clf


def frames_from_demos(paths: list[Path]) -> tuple[list[dict], np.ndarray]:
    """Labelled frames of demonstration files: next_obs after a positive reward is a success,
    every obs a failure (the state before success)."""
    from mori.learning.demos import load_demos

    frames, labels = [], []
    for path in paths:
        _, episodes = load_demos(path)
        for episode in episodes:
            for step in episode:
                frames.append(step.obs)
                labels.append(0.0)
                if step.reward > 0:
                    frames.append(step.next_obs)
                    labels.append(1.0)
    return frames, np.array(labels, np.float32)


def frames_from_rollouts(env, make_policy, episodes: int, *, seed: int = 0, hold_steps: int = 10):
    """Labelled frames from simulated rollouts, labelled by the task's detector (a simulated
    labeller): every step of ``make_policy(seed)`` episodes, and ``hold_steps`` more steps of
    holding still after a success (successes stay successes: plenty of positive examples)."""
    hold = np.zeros(7, np.float32)
    frames, labels = [], []
    for i in range(episodes):
        policy = make_policy(seed + i)
        obs, _ = env.reset(seed=seed + i)
        extra = None
        while True:
            action = policy(env, obs) if extra is None else hold
            obs, _, term, trunc, info = env.step(action)
            frames.append(obs)
            labels.append(float(info["detector_success"]))
            if extra is not None:
                extra -= 1
                if extra == 0:
                    break
            elif info["detector_success"]:
                extra = hold_steps
            elif term or trunc:
                break
    return frames, np.array(labels, np.float32)
