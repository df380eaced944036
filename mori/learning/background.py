"""Stage II's updates on a thread beside the environment.

The environment's thread runs episodes with ``run_episode(train=True, inline_updates=False)``
and reports each finished episode's steps with :meth:`BackgroundUpdates.add_steps`; this
thread makes the updates they are due (``updates_per_step`` per step) in scans of a fixed
length, so one compiled function serves them all. The policy acts with whatever parameters the
latest update left (an assignment, so never a half-written tree). The two overlap because the
updates run inside XLA, which releases the GIL, while the environment is Python and MuJoCo.

The environment never waits inside an episode; at an episode's end it waits while more than
``max_update_lag`` updates are due, so a learner slower than the environment still makes
``updates_per_step`` on average. :meth:`paused` stops the updates between two scans for a
checkpoint or an evaluation: what is saved is one consistent state (parameters, buffers,
counters and the updates still due), and a run resumed from it goes on from exactly there.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from mori.learning.learner import MoRILearner


class BackgroundUpdates:
    """The learner's Stage II updates on a daemon thread; a context manager."""

    def __init__(self, learner: MoRILearner) -> None:
        self.learner = learner
        cfg = learner.config
        self.max_lag = cfg.max_update_lag
        self._cond = threading.Condition()
        self._paused = 0
        self._busy = False
        self._stop = False
        self._error: BaseException | None = None
        self.waited_s = 0.0
        """Time the environment waited for the updates (episode ends)."""
        self._thread = threading.Thread(target=self._run, name="mori-updates", daemon=True)
        self._thread.start()

    # -- the environment's side --

    def add_steps(self, steps: int) -> None:
        """A finished training episode's ``steps``: their updates become due; waits while
        more than ``max_lag`` are."""
        learner = self.learner
        with self._cond:
            self._raise_if_failed()
            learner._pending_updates += learner.config.updates_per_step * steps
            self._cond.notify_all()
            t0 = time.perf_counter()
            while self._due() > self.max_lag and self._error is None:
                self._cond.wait(timeout=1.0)
            self.waited_s += time.perf_counter() - t0
            self._raise_if_failed()

    def drain(self) -> None:
        """Wait until fewer than one scan's updates are due (the end of Stage II)."""
        with self._cond:
            while self._due() >= self.learner.scan_chunk and self._error is None and self._ready():
                self._cond.wait(timeout=1.0)
            while self._busy:
                self._cond.wait(timeout=1.0)
            self._raise_if_failed()

    @contextmanager
    def paused(self) -> Iterator[None]:
        """No update runs inside this block (the one in progress finishes first)."""
        with self._cond:
            self._paused += 1
            while self._busy:
                self._cond.wait(timeout=1.0)
        try:
            yield
        finally:
            with self._cond:
                self._paused -= 1
                self._cond.notify_all()
        self._raise_if_failed()

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join()

    def __enter__(self) -> BackgroundUpdates:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the thread --

    def _due(self) -> float:
        return self.learner._pending_updates

    def _ready(self) -> bool:
        return len(self.learner.buffers.replay) > 0

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise RuntimeError("the update thread failed") from self._error

    def _run(self) -> None:
        learner = self.learner
        try:
            while True:
                with self._cond:
                    while not self._stop and (
                        self._paused or self._due() < learner.scan_chunk or not self._ready()
                    ):
                        self._cond.wait()
                    if self._stop:
                        return
                    learner._pending_updates -= learner.scan_chunk
                    self._busy = True
                try:
                    learner.update(learner.scan_chunk)
                finally:
                    with self._cond:
                        self._busy = False
                        self._cond.notify_all()
        except BaseException as exc:  # reported to the environment's thread
            with self._cond:
                self._error = exc
                self._cond.notify_all()
