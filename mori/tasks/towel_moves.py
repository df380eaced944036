"""Scripted pick-carry-place moves, the building block of the towel tasks' experts.

A move closes the fingers as it arrives at a pick point, carries what it holds through waypoints
(by default up to a travel height, across, and down) and opens them at a place point, rising.
The pick point is read from the simulation every step until the fingers close (a towel moves);
the waypoints and the place point are fixed when the carry starts (a place point read off a
towel would otherwise move with whatever the hand drags along). A move whose object slipped away
starts again from above the pick point.

A move may say how its result looks (``done``): :meth:`MoveExpert.sync` then reads the stage off
the scene, as the person judging a policy does (the lid is off, the corner is folded over).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mori.tasks.base import ScriptedExpert, SimView

Point = Callable[[SimView], np.ndarray]

CLOSE, OPEN = -1.0, 1.0
SUBPHASES = 6
"""above the pick point, down, close, carry through the waypoints, open, up."""
Path = Callable[[np.ndarray, np.ndarray, float], Sequence[np.ndarray]]


def over_the_top(start: np.ndarray, place: np.ndarray, travel_z: float) -> list[np.ndarray]:
    """Up to ``travel_z``, across, down: the default carry."""
    return [np.array([start[0], start[1], travel_z]), np.array([place[0], place[1], travel_z])]


def fold_arc(start: np.ndarray, place: np.ndarray, travel_z: float, n: int = 8) -> list:
    """A half circle in the vertical plane through both points, about their midpoint: a held
    corner of cloth swung over its fold line keeps the cloth between them slack instead of
    dragging the rest of the towel along (its radius is 0.9 of half their distance)."""
    mid = (start + place) / 2
    half = (start - place) / 2
    half[2] = 0.0
    r = np.linalg.norm(half)
    u = half / max(r, 1e-9)
    r *= 0.9
    return [
        np.array([*(mid[:2] + r * np.cos(th) * u[:2]), start[2] + r * np.sin(th)])
        for th in np.linspace(0.0, np.pi, n + 2)[1:-1]
    ]


@dataclass(frozen=True)
class Move:
    """One pick-carry-place: TCP positions where the fingers close and open."""

    pick: Point
    place: Point
    holding: Callable[[SimView], bool]
    """Whether the hand still holds what it picked (checked while carrying)."""
    travel_z: float = 0.12
    """TCP height, m, on the way from the pick point to the place point."""
    path: Path = over_the_top
    """The waypoints from the pick point to the place point (both excluded), from the TCP's
    position, the place point and ``travel_z``."""
    approach: float = 0.06
    """m above the pick point from which the TCP descends onto it."""
    close_steps: int = 8
    """Policy steps the fingers take to close (0.08 m at 0.1 m/s is 0.8 s)."""
    open_steps: int = 5
    done: Callable[[SimView], bool] | None = None
    """Whether the scene shows this move's result, let go of (whoever made it); None: only the
    expert's own steps end the move."""
    in_hand: Callable[[SimView], bool] | None = None
    """Whether the closed fingers have what this move picks, anywhere; None: ``holding``
    (which the expert checks only while it carries)."""


class MoveExpert(ScriptedExpert):
    """Runs ``moves`` in order, then asks ``more`` for corrective moves (up to ``max_more``)
    until it has none; ``phase`` counts sub-steps over the whole task."""

    POS_TOL = 0.006
    gain = 0.5
    """:func:`mori.tasks.base.toward`'s: a hand that rings about its pick point closes a vertex
    spacing's fraction off it. The towel_fold expert within the time limit at 284904c, 30
    scenes clean and 30 with action noise 0.1: 51 of 60 at 0.5, 46 at 1 (docs/results.md,
    "The towel experts' moves")."""
    CLOSE_FROM = 0.02
    """m above the pick point from which the fingers close as the hand descends. Written to be
    imitated: closed only once there, the close is one state among the descent's open ones
    (a learned copy then stands at the pick point with open fingers, towel_fold at 284904c);
    closing while still descending makes it a stretch of the path, as the drawer expert's."""
    RISE = 0.01
    """m above the hand it aims at while it lets go: a release that moves on, not a stop."""
    MAX_TRIES = 3
    """Picks of one move that come up empty (or slip) before the expert goes on without it (a
    point the pads cannot take stays so; the corrective moves may mend what it left undone)."""
    COLUMN_RADIUS = 0.01
    """m from the vertical through the pick point within which the hand counts as over it."""

    def __init__(
        self,
        moves: Sequence[Move],
        rng: np.random.Generator,
        noise: float,
        more: Callable[[SimView], Move | None] | None = None,
        max_more: int = 3,
    ) -> None:
        self.moves = tuple(moves)
        self.more, self.max_more = more, max_more
        self.rng, self.noise = rng, noise
        self.phase = 0
        self.wait = 0
        self.waypoints: tuple[np.ndarray, ...] = ()
        self.waypoint = 0
        self.close_at: np.ndarray | None = None
        self.tries: dict[int, int] = {}
        """Empty picks and slips per move."""

    def _toward(self, view: SimView, target, grip: float) -> np.ndarray:
        return self.aim_at(view, target, grip=grip)

    def _at(self, view: SimView, target, tol: float | None = None) -> bool:
        return bool(np.linalg.norm(np.asarray(target) - view.tcp_pos) < (tol or self.POS_TOL))

    def _next(self) -> None:
        self.phase += 1
        self.wait = 0
        self.waypoint = 0

    def _start_carry(self, view: SimView, mv: Move) -> None:
        self.phase = self.phase // SUBPHASES * SUBPHASES + 3
        self.wait = self.waypoint = 0
        place = np.asarray(mv.place(view), float)
        self.waypoints = (*mv.path(view.tcp_pos.copy(), place, mv.travel_z), place)

    def sync(self, view: SimView) -> None:
        """Forward only: past the moves whose result the scene shows (unless the expert is
        letting go of the one it just made), then, within a move, on to the carry when the
        closed fingers already have what it picks, and down onto the pick point when the hand
        came into the column over it another way. A result read off a limp towel is
        approximate, so the expert is never sent back to a move it has made itself."""
        k, sub = divmod(self.phase, SUBPHASES)
        ahead = k
        while ahead < len(self.moves) and (done := self.moves[ahead].done) and done(view):
            ahead += 1
        if ahead > k and sub < 4:
            self.phase, self.wait, self.waypoint = ahead * SUBPHASES, 0, 0
            k, sub = ahead, 0
        if k >= len(self.moves) or sub > 1:
            return
        mv = self.moves[k]
        if (mv.in_hand or mv.holding)(view):
            self._start_carry(view, mv)
            return
        pick, p = mv.pick(view), view.tcp_pos
        over = np.hypot(*(p[:2] - pick[:2])) < self.COLUMN_RADIUS
        if sub == 0 and over and p[2] < pick[2] + mv.approach + 0.01:
            self._next()

    def __call__(self, view: SimView) -> np.ndarray:
        while True:
            k, sub = divmod(self.phase, SUBPHASES)
            if k >= len(self.moves) and self.more is not None and self.max_more > 0:
                extra = self.more(view)
                if extra is not None:  # a new tuple: copies of this expert keep their own
                    self.moves, self.max_more = (*self.moves, extra), self.max_more - 1
                    continue
                self.more = None
            if k >= len(self.moves):  # done: up and out of the way, fingers open
                p = view.tcp_pos
                return self._toward(view, (p[0], p[1], self.moves[-1].travel_z), OPEN)
            mv = self.moves[k]
            p = view.tcp_pos
            if sub == 3 and not mv.holding(view):  # it slipped: pick it again, or give up
                self.tries[k] = self.tries.get(k, 0) + 1
                given_up = self.tries[k] >= self.MAX_TRIES
                self.phase, self.wait = (k + given_up) * SUBPHASES, 0
                continue
            if sub == 0:  # above the pick point, open
                pick = mv.pick(view)
                target = (pick[0], pick[1], pick[2] + mv.approach)
                if self._at(view, target, 0.01):
                    self._next()
                    continue
                return self._toward(view, target, OPEN)
            if sub == 1:  # down onto it, the fingers closing over the last CLOSE_FROM
                target = mv.pick(view)
                if self._at(view, target):  # on to the close, its steps so far kept in wait
                    self.phase += 1
                    self.close_at = np.asarray(target, float)
                    continue
                near = p[2] - target[2] < self.CLOSE_FROM
                self.wait += int(near)
                return self._toward(view, target, CLOSE if near else OPEN)
            if sub == 2:  # close on the pick point (the hand arrives moving: held where it
                # is, it would drift a vertex spacing's fraction on and pinch a neighbour)
                self.wait += 1
                if self.wait > mv.close_steps:
                    self._start_carry(view, mv)
                    continue
                return self._toward(view, p if self.close_at is None else self.close_at, CLOSE)
            if sub == 3:  # carry: through the waypoints, the last one the place point
                target = self.waypoints[self.waypoint]
                last = self.waypoint == len(self.waypoints) - 1
                if self._at(view, target, None if last else 0.012):
                    if last:
                        self._next()
                    else:
                        self.waypoint += 1
                    continue
                return self._toward(view, target, CLOSE)
            if sub == 4:  # let go, rising slowly
                self.wait += 1
                if self.wait > mv.open_steps:
                    self._next()
                    continue
                return self._toward(view, p + (0.0, 0.0, self.RISE), OPEN)
            # sub == 5: straight up
            target = (p[0], p[1], mv.travel_z)
            if p[2] > mv.travel_z - 0.015:
                self._next()
                continue
            return self._toward(view, target, OPEN)
