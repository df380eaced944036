"""Actor and learner in separate processes, over Zenoh: transitions one way, parameters the
other (`mori train --role learner` / `--role actor`).

Key expressions (``<name>`` defaults to ``mori``), payloads :mod:`mori.net.codec` messages:

- ``mori/learner/<name>/episode``: :class:`EpisodeMsg`, one per finished episode, actor ->
  learner (reliable; a slow learner drains them from a ring of ``EPISODE_RING``);
- ``mori/learner/<name>/params``: :class:`ParamsMsg`, learner -> actors, after Stage I and
  every ``publish_every`` updates (latest wins), the last one marked ``final``.

The learner keeps the buffers, the agent and the checkpoints and does the updates: for each
received episode of T steps, T x ``updates_per_step`` updates, as the single process does, run
in chunks between which it publishes its parameters and takes in new episodes. The actor runs
the environment (with the human), acts with the newest parameters it has (polled every step,
never waiting for them), and evaluates. Nothing is a callback on a Zenoh thread: both sides
poll ring channels.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import zenoh
from flax import serialization

from mori.errors import DriverError
from mori.learning.buffers import Transition
from mori.learning.learner import EpisodeResult, MoRILearner
from mori.net.codec import DecodeError, EpisodeMsg, ParamsMsg

EPISODE_RING = 64


def learner_keys(name: str = "mori") -> dict[str, str]:
    base = f"mori/learner/{name}"
    return {"episode": f"{base}/episode", "params": f"{base}/params"}


def episode_message(actor: int, seq: int, result: EpisodeResult) -> EpisodeMsg:
    ts = result.transitions
    return EpisodeMsg(
        actor,
        seq,
        result.success,
        obs=np.stack([t.obs for t in ts]),
        next_obs=np.stack([t.next_obs for t in ts]),
        action=np.stack([t.action for t in ts]),
        reward=np.array([t.reward for t in ts]),
        done=np.array([t.done for t in ts]),
        intervened=np.array([t.intervened for t in ts]),
        expert=np.array([t.expert for t in ts], np.int8),
    )


def episode_transitions(msg: EpisodeMsg) -> list[Transition]:
    return [
        Transition(
            obs=msg.obs[i],
            action=msg.action[i],
            reward=float(msg.reward[i]),
            next_obs=msg.next_obs[i],
            done=bool(msg.done[i]),
            intervened=bool(msg.intervened[i]),
            expert=int(msg.expert[i]),
        )
        for i in range(len(msg.reward))
    ]


class LearnerService:
    """The learner's side: takes in episodes, publishes parameters."""

    def __init__(self, learner: MoRILearner, session: zenoh.Session, name: str = "mori"):
        if learner.spaces.cameras:
            raise DriverError("the actor/learner split carries state observations only")
        self.learner = learner
        k = learner_keys(name)
        ring = zenoh.handlers.RingChannel
        self._episodes = session.declare_subscriber(k["episode"], ring(EPISODE_RING))
        self._params = session.declare_publisher(
            k["params"], congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.counters = {"episodes": 0, "malformed": 0, "version": 0, "nonfinite": 0, "range": 0}
        self._last_seq: dict[int, int] = {}
        self.replayed = 0

    def poll(self) -> list[EpisodeMsg]:
        """Drain the episode channel; returns the new, valid episodes (refusals counted)."""
        sp = self.learner.spaces
        out = []
        sample = self._episodes.try_recv()
        while sample is not None:
            try:
                msg = EpisodeMsg.decode(sample.payload.to_bytes(), sp.obs_dim, sp.action_dim)
            except DecodeError as exc:
                self.counters[exc.reason if exc.reason in self.counters else "malformed"] += 1
            else:
                if msg.seq <= self._last_seq.get(msg.actor, -1):
                    self.replayed += 1
                else:
                    self._last_seq[msg.actor] = msg.seq
                    self.counters["episodes"] += 1
                    out.append(msg)
            sample = self._episodes.try_recv()
        return out

    def ingest(self, msg: EpisodeMsg) -> int:
        """One received episode into the buffers; returns the updates it makes due."""
        return self.learner.add_online_episode(episode_transitions(msg), msg.success)

    def stats(self) -> dict:
        """The learner's counters, buffer sizes and ratios, and the refused episodes."""
        lr = self.learner
        return {
            **lr.counters,
            **lr.buffers.ratios(),
            "demo": len(lr.buffers.demo),
            "replay": lr.buffers.replay.added,
            "refused": {k: v for k, v in self.counters.items() if k != "episodes"},
        }

    def publish(self, *, final: bool = False) -> None:
        lr = self.learner
        blob = serialization.to_bytes(lr.state.params)
        msg = ParamsMsg(lr.counters["updates"], lr.counters["env_steps"], final, self.stats(), blob)
        self._params.put(msg.encode())

    def close(self) -> None:
        self._episodes.undeclare()
        self._params.undeclare()


class ActorClient:
    """The actor's side: sends episodes, takes the newest parameters into its agent."""

    def __init__(
        self, learner: MoRILearner, session: zenoh.Session, name: str = "mori", actor: int = 1
    ):
        self.learner = learner
        k = learner_keys(name)
        ring = zenoh.handlers.RingChannel
        self._params = session.declare_subscriber(k["params"], ring(2))
        # An episode is data, not a latest-wins sample: never dropped under congestion.
        self._episodes = session.declare_publisher(
            k["episode"],
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.actor = actor
        self.seq = 0
        self.params: ParamsMsg | None = None
        self.refused = 0
        self.learner_alive: Callable[[], bool] = lambda: True
        """Asked while waiting: False (a learner process that exited) ends any wait at once."""

    def _check_alive(self) -> None:
        if not self.learner_alive():
            raise DriverError("the learner has stopped")

    def poll_params(self) -> bool:
        """Apply the newest parameters received since the last call; True if there were."""
        newest = None
        sample = self._params.try_recv()
        while sample is not None:
            try:
                newest = ParamsMsg.decode(sample.payload.to_bytes())
            except DecodeError:
                self.refused += 1
            sample = self._params.try_recv()
        if newest is None:
            return False
        lr = self.learner
        try:
            params = serialization.from_bytes(lr.state.params, newest.blob)
        except Exception:  # msgpack or a tree of another agent: refuse it, keep acting
            self.refused += 1
            return False
        lr.state = lr.state.replace(params=params)
        self.params = newest
        return True

    def wait_params(self, timeout_s: float, *, final: bool = False) -> ParamsMsg:
        """Block until parameters (the final ones, with ``final``) have arrived."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll_params()
            if self.params is not None and (self.params.final or not final):
                return self.params
            if time.monotonic() > deadline:
                what = "final parameters" if final else "parameters"
                raise DriverError(f"no {what} from the learner within {timeout_s} s")
            self._check_alive()
            time.sleep(0.01)

    def send(self, result: EpisodeResult) -> None:
        self.seq += 1
        self._episodes.put(episode_message(self.actor, self.seq, result).encode())

    def wait_for_updates(self, due: float, timeout_s: float, poll_s: float = 0.005) -> float:
        """Block until the learner's parameters carry at least ``due`` updates (a learner
        slower than the actor: the update ratio then holds in time, not only at the end), or
        until final parameters arrive; returns the seconds waited."""
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        self.poll_params()
        while self.params is not None and not self.params.final and self.params.updates < due:
            if time.monotonic() > deadline:
                raise DriverError(f"the learner made no {due:.0f} updates within {timeout_s} s")
            self._check_alive()
            time.sleep(poll_s)
            self.poll_params()
        return time.monotonic() - t0

    def wait_for_learner(self, timeout_s: float = 10.0) -> bool:
        """True once the learner listens for episodes (after its Stage I), False at the
        timeout."""
        from mori.net.zenoh_session import wait_for_subscriber

        deadline = time.monotonic() + timeout_s
        while not wait_for_subscriber(self._episodes, min(1.0, timeout_s)):
            self._check_alive()
            if time.monotonic() > deadline:
                return False
        return True

    def close(self) -> None:
        self._params.undeclare()
        self._episodes.undeclare()
