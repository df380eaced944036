"""Actors and a learner in separate processes, over Zenoh: transitions one way, parameters the
other (`mori train --role learner` / `--role actor --actor-id K`).

Key expressions (``<name>`` defaults to ``mori``), payloads :mod:`mori.net.codec` messages:

- ``mori/learner/<name>/episode``: :class:`EpisodeMsg`, one per finished episode, actor ->
  learner (reliable; a slow learner drains them from a ring of ``EPISODE_RING``);
- ``mori/learner/<name>/params``: :class:`ParamsMsg`, learner -> actors, after Stage I and
  every ``publish_every`` updates (latest wins), the last one marked ``final``;
- ``mori/learner/<name>/actors/<id>-<incarnation>``: each actor's liveliness token, held
  while it may still send an episode (its session's life at most).

Any number of actors may feed one learner, and join or leave at any time. An episode is known
by (actor id, incarnation, seq): the incarnation is drawn at random by each actor process, so
a restarted actor's episodes are new ones and a replayed message is refused. The learner's
statistics in every parameter message say how far it has taken in each actor's episodes
(``sources``, at most ``MAX_SOURCES``) and how many updates it still owes (``pending``): an
actor waits on that, not on a count of its own, so the ratio holds with any number of actors.
The learner ends Stage II once the budget is reached, its updates are made and no actor's
token is left (a killed actor's token goes with its session), so no finished episode is lost
at the end.

The learner keeps the buffers, the agent and the checkpoints and does the updates: for each
received episode of T steps, T x ``updates_per_step`` updates, as the single process does, run
in chunks between which it publishes its parameters and takes in new episodes. An actor runs
the environment (with the human), acts with the newest parameters it has (polled every step,
never waiting for them), and evaluates. Nothing is a callback on a Zenoh thread: both sides
poll ring channels.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh
from flax import serialization

from mori.errors import DriverError
from mori.learning.buffers import Transition
from mori.learning.learner import EpisodeResult, MoRILearner
from mori.net.codec import DecodeError, EpisodeMsg, ParamsMsg

EPISODE_RING = 64
MAX_SOURCES = 1024
"""(actor, incarnation) pairs a learner keeps count of; episodes of more are refused."""


def learner_keys(name: str = "mori") -> dict[str, str]:
    base = f"mori/learner/{name}"
    return {"episode": f"{base}/episode", "params": f"{base}/params", "actors": f"{base}/actors"}


def source_name(actor: int, incarnation: int) -> str:
    """The name of one actor process's life: its token's last chunk, its ``sources`` key."""
    return f"{actor}-{incarnation:016x}"


def parse_source(name: str) -> tuple[int, int] | None:
    actor, _, incarnation = name.partition("-")
    if not (actor.isascii() and actor.isdigit() and len(incarnation) == 16):
        return None
    try:
        return int(actor), int(incarnation, 16)
    except ValueError:
        return None


def episode_message(
    actor: int, seq: int, result: EpisodeResult, incarnation: int = 0
) -> EpisodeMsg:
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
        incarnation=incarnation,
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


@dataclass
class SourceCount:
    """What the learner has taken in from one actor process (one incarnation)."""

    episodes: int = 0
    steps: int = 0
    successes: int = 0
    last_seq: int = 0


class LearnerService:
    """The learner's side: takes in the episodes of any number of actors, publishes
    parameters, and knows which actors are alive."""

    def __init__(self, learner: MoRILearner, session: zenoh.Session, name: str = "mori"):
        if learner.spaces.cameras:
            raise DriverError("the actor/learner split carries state observations only")
        self.learner = learner
        k = learner_keys(name)
        ring = zenoh.handlers.RingChannel
        self._episodes = session.declare_subscriber(k["episode"], ring(EPISODE_RING))
        # history: the tokens of actors that came before this learner count too.
        self._tokens = session.liveliness().declare_subscriber(
            f"{k['actors']}/*", zenoh.handlers.FifoChannel(256), history=True
        )
        self._params = session.declare_publisher(
            k["params"], congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.counters = {"episodes": 0, "malformed": 0, "version": 0, "nonfinite": 0, "range": 0}
        self.sources: dict[tuple[int, int], SourceCount] = {}
        self.live: set[tuple[int, int]] = set()
        """(actor, incarnation) of every actor whose token is up."""
        self.pending = 0
        """Updates due for the steps taken in and not yet made."""
        self.replayed = 0

    def _poll_tokens(self) -> None:
        sample = self._tokens.try_recv()
        while sample is not None:
            source = parse_source(str(sample.key_expr).rsplit("/", 1)[1])
            if source is None:
                self.counters["malformed"] += 1
            elif sample.kind == zenoh.SampleKind.PUT:
                if source in self.live or len(self.live) < MAX_SOURCES:
                    self.live.add(source)
            else:
                self.live.discard(source)
            sample = self._tokens.try_recv()

    def poll(self) -> list[EpisodeMsg]:
        """Drain the episode channel; returns the new, valid episodes (refusals counted).
        Also takes in the actors' comings and goings."""
        self._poll_tokens()
        sp = self.learner.spaces
        out = []
        sample = self._episodes.try_recv()
        while sample is not None:
            try:
                msg = EpisodeMsg.decode(sample.payload.to_bytes(), sp.obs_dim, sp.action_dim)
            except DecodeError as exc:
                self.counters[exc.reason if exc.reason in self.counters else "malformed"] += 1
            else:
                source = (msg.actor, msg.incarnation)
                known = self.sources.get(source)
                if known is None and len(self.sources) >= MAX_SOURCES:
                    self.counters["range"] += 1
                elif known is not None and msg.seq <= known.last_seq:
                    self.replayed += 1
                else:
                    self.sources.setdefault(source, SourceCount()).last_seq = msg.seq
                    self.counters["episodes"] += 1
                    out.append(msg)
            sample = self._episodes.try_recv()
        return out

    def ingest(self, msg: EpisodeMsg) -> int:
        """One received episode into the buffers; returns the updates it makes due (also
        added to :attr:`pending`)."""
        due = self.learner.add_online_episode(episode_transitions(msg), msg.success)
        count = self.sources[(msg.actor, msg.incarnation)]
        count.episodes += 1
        count.steps += len(msg.reward)
        count.successes += int(msg.success)
        self.pending += due
        return due

    def update(self, n: int) -> None:
        """``n`` of the pending updates."""
        self.learner.update(n)
        self.pending = max(0, self.pending - n)

    def actors(self) -> dict[str, dict]:
        """Per actor id: the episodes, steps and successes taken in, over its incarnations."""
        out: dict[str, dict] = {}
        for (actor, _), c in sorted(self.sources.items()):
            a = out.setdefault(
                str(actor), {"episodes": 0, "steps": 0, "successes": 0, "incarnations": 0}
            )
            a["episodes"] += c.episodes
            a["steps"] += c.steps
            a["successes"] += c.successes
            a["incarnations"] += 1
        return out

    def stats(self) -> dict:
        """The learner's counters, buffer sizes and ratios, the refused episodes, each
        actor's share, and what each live actor needs to pace itself."""
        lr = self.learner
        return {
            **lr.counters,
            **lr.buffers.ratios(),
            "demo": len(lr.buffers.demo),
            "replay": lr.buffers.replay.added,
            "refused": {k: v for k, v in self.counters.items() if k != "episodes"},
            "pending": self.pending,
            "actors": self.actors(),
            "live": sorted(source_name(*s) for s in self.live),
            # [last seq, steps] taken in from each actor process (its token up or not: an
            # actor's pacing must not hang on the liveliness of its token)
            "sources": {source_name(*s): [c.last_seq, c.steps] for s, c in self.sources.items()},
        }

    def publish(self, *, final: bool = False) -> None:
        lr = self.learner
        blob = serialization.to_bytes(lr.state.params)
        msg = ParamsMsg(lr.counters["updates"], lr.counters["env_steps"], final, self.stats(), blob)
        self._params.put(msg.encode())

    def close(self) -> None:
        self._episodes.undeclare()
        self._tokens.undeclare()
        self._params.undeclare()


class ActorClient:
    """The actor's side: sends episodes, takes the newest parameters into its agent, and
    holds a liveliness token while it may still send one."""

    def __init__(
        self,
        learner: MoRILearner,
        session: zenoh.Session,
        name: str = "mori",
        actor: int = 1,
        incarnation: int | None = None,
    ):
        if not 0 <= actor < 2**32:
            raise DriverError(f"an actor id is in [0, 2^32), got {actor}")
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
        self.incarnation = secrets.randbits(64) if incarnation is None else incarnation
        self.source = source_name(actor, self.incarnation)
        self._token = session.liveliness().declare_token(f"{k['actors']}/{self.source}")
        self.seq = 0
        self.sent_steps = 0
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
        self.sent_steps += result.length
        msg = episode_message(self.actor, self.seq, result, self.incarnation)
        self._episodes.put(msg.encode())

    def ensure_unique(self, timeout_s: float = 5.0) -> None:
        """Refuse to act beside a live actor of the same id (two actor 1s would both evaluate
        and report). Judged on parameters that show this actor's own token (the learner saw
        the others' first); waits up to ``timeout_s`` for a killed predecessor's to go."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll_params()
            live = self.params.stats.get("live", []) if self.params is not None else []
            others = [n for n in live if n.split("-")[0] == str(self.actor) and n != self.source]
            if self.source in live and not others:
                return
            if time.monotonic() > deadline:
                if others:
                    raise DriverError(
                        f"actor {self.actor} already feeds this learner ({others[0]}): give "
                        "this one another --actor-id"
                    )
                return  # a learner that does not list live actors (or is slow to): go on
            self._check_alive()
            time.sleep(0.05)

    def taken_in(self) -> tuple[int, int]:
        """(last seq, steps) of this actor's episodes in the newest parameters' statistics."""
        if self.params is None:
            return 0, 0
        seq, steps = self.params.stats.get("sources", {}).get(self.source, (0, 0))
        return int(seq), int(steps)

    def learner_env_steps(self) -> int:
        """The learner's Stage II steps, with this actor's episodes it has not yet taken in:
        exact with one actor, what is known with several."""
        if self.params is None:
            return self.sent_steps
        return self.params.env_steps + self.sent_steps - self.taken_in()[1]

    def wait_for_learner_to_catch_up(
        self, max_pending: float, timeout_s: float, poll_s: float = 0.005
    ) -> float:
        """Block until the learner has taken in every episode this actor sent and owes at most
        ``max_pending`` updates (a learner slower than its actors: the update ratio then holds
        in time, not only at the end), or until final parameters arrive; returns the seconds
        waited."""
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        self.poll_params()

        def behind() -> bool:
            p = self.params
            if p is None or p.final:
                return False
            return self.taken_in()[0] < self.seq or p.stats.get("pending", 0) > max_pending

        while behind():
            if time.monotonic() > deadline:
                raise DriverError(f"the learner did not catch up within {timeout_s} s")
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

    def leave(self) -> None:
        """No more episodes from this actor: the learner need not wait for it to finish."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def close(self) -> None:
        self.leave()
        self._params.undeclare()
        self._episodes.undeclare()
