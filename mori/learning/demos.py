"""Demonstration files: one ``.npz`` of transitions, from any gymnasium environment.

Format (version 1). Arrays, N transitions in episode order:

- ``obs`` (N, ...) for a Box observation, or ``obs/<key>`` (N, ...) per key of a Dict one;
  ``next_obs`` / ``next_obs/<key>`` likewise;
- ``action`` (N, A) the demonstrator's action in the environment's own units: what a learner
  imitates;
- ``executed`` (N, A), optional: the action executed where it differed from ``action`` (DART
  execution noise); absent, ``action`` was executed;
- ``reward`` (N,) float; ``terminated``, ``truncated``, ``intervened`` (N,) bool;
- ``episode`` (N,) int, the episode each transition belongs to;
- ``meta``: a JSON string with ``format`` ("mori-demos"), ``version`` (1), ``env`` (a name),
  ``action_low`` / ``action_high`` and ``obs_keys`` (null for a Box observation).

Files are written to a temporary name and renamed, so a crash never leaves half a file.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from mori.errors import ConfigError

FORMAT, VERSION = "mori-demos", 1


@dataclass
class RawStep:
    obs: Any
    action: np.ndarray
    reward: float
    next_obs: Any
    terminated: bool
    truncated: bool
    intervened: bool = False
    executed: np.ndarray | None = None
    """What was executed, where it differs from ``action`` (execution noise); None: ``action``."""


def _stack(values: list, keys: list[str] | None, prefix: str) -> dict[str, np.ndarray]:
    if keys is None:
        return {prefix: np.stack([np.asarray(v) for v in values])}
    return {f"{prefix}/{k}": np.stack([np.asarray(v[k]) for v in values]) for k in keys}


def save_demos(path: Path, episodes: list[list[RawStep]], *, env: gym.Env, name: str) -> Path:
    """Write ``episodes`` to ``path`` (an .npz) in the format above."""
    if not episodes or not all(episodes):
        raise ConfigError("nothing to save: every episode needs at least one step")
    steps = [s for ep in episodes for s in ep]
    space = env.observation_space
    keys = list(space.spaces) if isinstance(space, gym.spaces.Dict) else None
    arrays = {
        **_stack([s.obs for s in steps], keys, "obs"),
        **_stack([s.next_obs for s in steps], keys, "next_obs"),
        "action": np.stack([np.asarray(s.action, np.float32) for s in steps]),
        "reward": np.array([s.reward for s in steps], np.float32),
        "terminated": np.array([s.terminated for s in steps]),
        "truncated": np.array([s.truncated for s in steps]),
        "intervened": np.array([s.intervened for s in steps]),
        "episode": np.concatenate([np.full(len(ep), i) for i, ep in enumerate(episodes)]),
    }
    if any(s.executed is not None for s in steps):
        arrays["executed"] = np.stack(
            [np.asarray(s.action if s.executed is None else s.executed, np.float32) for s in steps]
        )
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "env": name,
        "action_low": np.asarray(env.action_space.low).tolist(),
        "action_high": np.asarray(env.action_space.high).tolist(),
        "obs_keys": keys,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_demos(path: Path) -> tuple[dict, list[list[RawStep]]]:
    """(meta, episodes) of a demonstration file; a file that is not one, or whose arrays
    disagree in length or hold non-finite values, is a ConfigError that names it."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "meta" not in z.files:
                raise ConfigError(f"{path} is not a {FORMAT} file (no meta)")
            meta = json.loads(str(z["meta"]))
            data = {k: z[k] for k in z.files if k != "meta"}
    except ConfigError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise ConfigError(
            f"{path}: not a readable {FORMAT} file ({type(exc).__name__}): cut short or damaged"
        ) from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ConfigError(f"{path} is not a {FORMAT} v{VERSION} file")
    keys = meta.get("obs_keys")
    _check_arrays(path, data, keys)

    def obs_at(prefix: str, i: int):
        if keys is None:
            return data[prefix][i]
        return {k: data[f"{prefix}/{k}"][i] for k in keys}

    episodes: list[list[RawStep]] = []
    for e in np.unique(data["episode"]):
        idx = np.nonzero(data["episode"] == e)[0]
        episodes.append(
            [
                RawStep(
                    obs=obs_at("obs", i),
                    action=data["action"][i],
                    reward=float(data["reward"][i]),
                    next_obs=obs_at("next_obs", i),
                    terminated=bool(data["terminated"][i]),
                    truncated=bool(data["truncated"][i]),
                    intervened=bool(data["intervened"][i]),
                    executed=data["executed"][i] if "executed" in data else None,
                )
                for i in idx
            ]
        )
    return meta, episodes


def _check_arrays(path: Path, data: dict[str, np.ndarray], keys: list[str] | None) -> None:
    obs_names = (
        ["obs", "next_obs"]
        if keys is None
        else [f"{p}/{k}" for p in ("obs", "next_obs") for k in keys]
    )
    names = [*obs_names, "action", "reward", "terminated", "truncated", "intervened", "episode"]
    missing = [k for k in names if k not in data]
    if missing:
        raise ConfigError(f"{path}: the arrays {missing} are missing")
    n = len(data["action"])
    if n == 0 or data["action"].ndim != 2:
        raise ConfigError(f"{path}: 'action' must be (N, action_dim) with N >= 1")
    executed = ["executed"] if "executed" in data else []
    for k in [*names, *executed]:
        if len(data[k]) != n:
            raise ConfigError(f"{path}: {k!r} has {len(data[k])} rows, 'action' has {n}")
    if "executed" in data and data["executed"].shape != data["action"].shape:
        raise ConfigError(
            f"{path}: 'executed' is {data['executed'].shape}, 'action' is {data['action'].shape}"
        )
    for k in [*obs_names, "action", "reward", *executed]:
        if not np.issubdtype(data[k].dtype, np.number) or not np.all(np.isfinite(data[k])):
            raise ConfigError(f"{path}: {k!r} holds non-finite or non-numeric values")


def check_demos_fit(path: Path, episodes: list[list[RawStep]], env: gym.Env) -> None:
    """ConfigError unless the demonstrations' observations and actions fit ``env``'s spaces
    (shapes, and actions within the action Box: the learner would clip anything else)."""
    space, act_space = env.observation_space, env.action_space
    first = episodes[0][0]
    if isinstance(space, gym.spaces.Dict):
        if not isinstance(first.obs, dict) or set(first.obs) != set(space.spaces):
            got = sorted(first.obs) if isinstance(first.obs, dict) else "one array"
            raise ConfigError(
                f"{path}: observations have keys {got}, the environment {sorted(space.spaces)}"
            )
        for k, sub in space.spaces.items():
            if np.shape(first.obs[k]) != sub.shape:
                raise ConfigError(
                    f"{path}: observation {k!r} is {np.shape(first.obs[k])}, the environment's "
                    f"is {sub.shape}"
                )
    elif np.shape(first.obs) != space.shape:
        raise ConfigError(
            f"{path}: observations are {np.shape(first.obs)}, the environment's are {space.shape}"
        )
    actions = np.stack([s.action for ep in episodes for s in ep])
    if actions.shape[1:] != act_space.shape:
        raise ConfigError(
            f"{path}: actions are {actions.shape[1:]}, the environment's are {act_space.shape}"
        )
    executed = [s.executed for ep in episodes for s in ep if s.executed is not None]
    both = np.concatenate([actions, *([np.stack(executed)] if executed else [])])
    margin = 1e-3 * (act_space.high - act_space.low)
    outside = (both < act_space.low - margin) | (both > act_space.high + margin)
    if np.any(outside):
        worst = float(np.max(np.abs(both[np.any(outside, axis=1)])))
        raise ConfigError(
            f"{path}: {int(np.any(outside, axis=1).sum())} actions lie outside the environment's "
            f"action space (largest |a| {worst:.3g}; bounds {act_space.low} .. {act_space.high})"
        )


class ExecutionNoise:
    """DART-style disturbance: the demonstrator's action is executed with temporally correlated
    Gaussian noise added while the clean action is stored as the label, so the demonstrations
    show how the expert recovers from the small errors a learned policy makes.

    AR(1) per dimension: n_t = rho n_{t-1} + sqrt(1 - rho^2) N(0, std^2), stationary std ``std``;
    only the first ``dims`` action dimensions (the arm, not the gripper) are disturbed.
    """

    def __init__(self, std: float, dims: int, rho: float = 0.8, seed: int = 0) -> None:
        if std < 0 or not 0 <= rho < 1 or dims < 1:
            raise ConfigError("ExecutionNoise needs std >= 0, 0 <= rho < 1 and dims >= 1")
        self.std, self.dims, self.rho = float(std), int(dims), float(rho)
        self.rng = np.random.default_rng(seed)
        self.state = np.zeros(self.dims)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.state = self.rng.normal(0.0, self.std, self.dims)

    def __call__(self, action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
        shock = self.rng.normal(0.0, self.std * np.sqrt(1.0 - self.rho**2), self.dims)
        self.state = self.rho * self.state + shock
        out = np.array(action, np.float32)
        out[: self.dims] += self.state
        return np.clip(out, space.low, space.high).astype(np.float32)


def record(
    env: gym.Env,
    policy: Callable[[gym.Env, Any], np.ndarray],
    n: int,
    *,
    seed: int = 0,
    only_successes: bool = True,
    max_attempts: int | None = None,
    make_policy: Callable[[int], Callable] | None = None,
    execution_noise: ExecutionNoise | None = None,
    success_key: str = "is_success",
    on_episode: Callable[[], object] | None = None,
) -> tuple[list[list[RawStep]], int]:
    """Roll out ``n`` episodes (successful ones only, by default); returns (episodes, attempts).

    ``make_policy(episode_seed)`` builds a fresh policy per episode (a scripted expert with its
    own state); otherwise ``policy(env, obs)`` is called every step. With ``execution_noise``
    the disturbed action is executed and the policy's own action is stored. Where the
    environment says a person drove a step (``info["intervened"]``, an intervention wrapper),
    the action it executed is stored. With
    ``only_successes`` an episode is kept when its last ``info[success_key]`` is true; an
    environment that never reports that key is an error, not a recording that keeps nothing.
    ``on_episode()`` after each episode kept.
    """
    episodes: list[list[RawStep]] = []
    attempts = 0
    limit = max_attempts if max_attempts is not None else 3 * n
    while len(episodes) < n and attempts < limit:
        ep_seed = seed + attempts
        attempts += 1
        act = make_policy(ep_seed) if make_policy is not None else policy
        obs, _ = env.reset(seed=ep_seed)
        if execution_noise is not None:
            execution_noise.reset(ep_seed)
        steps: list[RawStep] = []
        while True:
            action = np.asarray(act(env, obs), np.float32)
            executed = (
                action if execution_noise is None else execution_noise(action, env.action_space)
            )
            nxt, reward, term, trunc, info = env.step(executed)
            if info.get("intervened") and "executed_action" in info:
                # A person drove this step (a teleoperated demonstration): their action is
                # the demonstration's, not the idle policy's beneath it.
                action = np.asarray(info["executed_action"], np.float32)
            steps.append(
                RawStep(
                    obs,
                    action,
                    float(reward),
                    nxt,
                    bool(term),
                    bool(trunc),
                    executed=None if execution_noise is None else executed,
                )
            )
            obs = nxt
            if term or trunc:
                break
        if only_successes and success_key not in info:
            raise ConfigError(
                f"the environment's info has no {success_key!r} at the end of an episode (it "
                f"has {sorted(info)}): give record() the success_key it reports, or "
                "only_successes=False"
            )
        if not only_successes or info[success_key]:
            episodes.append(steps)
            if on_episode is not None:
                on_episode()
    return episodes, attempts
