"""Double-Fold the Towel: fold a flat towel in half, then in half again.

Scene (world = robot base, +x ahead): a 20 cm square towel (a 5 x 5 vertex flex, see
:mod:`mori.tasks.cloth`) lies flat on the floor, its sides along x and y (the orientation is
fixed), its centre uniform in a 4 cm square (+-2 cm in x and y) around (0.52, 0.0).

Success, from the vertices (grid index i along x, j along y, corners (0,0), (4,0), (0,4), (4,4)):

- *corner correspondence*: folding the i = 4 edge onto the i = 0 edge and then the j = 4 edge
  onto the j = 0 edge puts all four corners on one point; their largest pairwise distance is
  below ``CORNER_TOL`` (4 cm, a fifth of the side);
- *footprint*: the area of the convex hull of the vertices in the table's plane is between
  ``FOOTPRINT_RANGE`` (0.15 and 0.40) of the flat area (a quarter, 0.25, when folded exactly; a
  single fold leaves 0.5 and corners a side apart);
- *let go*: the hand holds no vertex and none is higher than 8 cm (a limp, inextensible coarse
  towel keeps ridges of a few cm along its folds; higher, something still lifts it).

The scripted expert makes five pinch-and-carry moves, each swinging what it holds over the fold
line on a half circle: corner (4,0) onto (0,0), corner (4,4) onto (0,4) and the edge's middle
(4,2) onto (0,2) (the first fold), then the stacked corners at (0,4) onto (0,0) and the fold's
end (2,4) onto (2,0) (the second); then,
while the corners are more than 2 cm apart, up to three corrective moves, each carrying the corner
farthest from the others onto their mean.
"""

from __future__ import annotations

import numpy as np

from mori.control.trajectory import WorkspaceBox
from mori.tasks.base import ScriptedExpert, SimView, Task
from mori.tasks.cloth import (
    Towel,
    TowelSpec,
    add_towel,
    footprint_area,
    let_floor_touch_towel,
    max_pairwise_distance,
)
from mori.tasks.towel_moves import Move, MoveExpert, fold_arc

TOWEL = TowelSpec(name="towel", size=0.2, count=5)
CENTER = (0.52, 0.0)
POSITION_NOISE = 0.02
"""Half side of the square the towel's centre is drawn from, m."""
CORNER_TOL = 0.04
FOOTPRINT_RANGE = (0.15, 0.40)
REST_HEIGHT = 0.08
PLACE_ABOVE = 0.015
"""TCP height above the target vertex where a carried corner is let go, m."""
PLACED_TOL = 0.025
"""m in the table's plane within which a carried vertex lies on its target (half the 5 cm
between vertices): the move is done, whoever made it."""


def _folded_twice(f: dict[str, float]) -> bool:
    """All four corners on one point and a quarter's footprint (:meth:`fold_measures`)."""
    lo, hi = FOOTPRINT_RANGE
    return f["corner_spread"] < CORNER_TOL and lo <= f["footprint_ratio"] <= hi


class TowelFoldTask(Task):
    name = "towel_fold"
    max_steps = 400
    workspace = WorkspaceBox(low=(0.28, -0.25, 0.012), high=(0.75, 0.25, 0.5))
    object_state_dim = 4 * 3 + 4 * 3 + 3 + 4 * 3 + 1
    """The four corners, the four edge midpoints and the centre vertex; the corners relative to
    the TCP; how many vertices the hand holds."""

    def add_to_scene(self, spec) -> None:
        let_floor_touch_towel(spec)
        add_towel(spec, TOWEL, CENTER)

    def bind(self, model) -> None:
        self.towel = Towel(model, TOWEL)
        m, h = TOWEL.count - 1, TOWEL.count // 2
        v = self.towel.vertex
        self.midpoints = (v(h, 0), v(m, h), v(h, m), v(0, h))
        self.center = v(h, h)

    def randomize(self, model, data, rng: np.random.Generator) -> None:
        offset = rng.uniform(-POSITION_NOISE, POSITION_NOISE, 2)
        self.towel.place(model, data, offset)

    def after_step(self, view: SimView) -> None:
        self.towel.update_pinch(view.model, view.data, view.tcp_pos, view.gripper_width)

    # -- state --

    def object_state(self, view: SimView) -> np.ndarray:
        x = self.towel.positions(view.data)
        corners = x[list(self.towel.corners)]
        return np.r_[
            corners.ravel(),
            x[list(self.midpoints)].ravel(),
            x[self.center],
            (corners - view.tcp_pos).ravel(),
            len(self.towel.pinched(view.data)),
        ]

    def fold_measures(self, data) -> dict[str, float]:
        """Corner spread (m), footprint / flat area, highest vertex (m), vertices held."""
        x = self.towel.positions(data)
        return {
            "corner_spread": max_pairwise_distance(x[list(self.towel.corners), :2]),
            "footprint_ratio": footprint_area(x[:, :2]) / TOWEL.size**2,
            "max_height": float(x[:, 2].max()),
            "held": float(len(self.towel.pinched(data))),
        }

    def success(self, view: SimView) -> bool:
        f = self.fold_measures(view.data)
        return bool(_folded_twice(f) and f["max_height"] < REST_HEIGHT and f["held"] == 0)

    stages = ("start", "folded once", "folded twice", "let go")

    def progress(self, view: SimView) -> int:
        """Once: the i = 4 edge's corners each within ``CORNER_TOL`` of the i = 0 edge's (in
        the table's plane); twice: the success's corner and footprint tests."""
        if _folded_twice(self.fold_measures(view.data)):
            return 2
        x = self.towel.positions(view.data)[:, :2]
        c00, c40, c04, c44 = (x[k] for k in self.towel.corners)
        return int(max(np.linalg.norm(c40 - c00), np.linalg.norm(c44 - c04)) < CORNER_TOL)

    def expert(self, rng: np.random.Generator, noise: float = 0.0) -> ScriptedExpert:
        t, m, h = self.towel, TOWEL.count - 1, TOWEL.count // 2
        v = t.vertex

        def carry(pick: tuple[int, ...], onto: int) -> Move:
            def lies_on_it(view: SimView) -> bool:
                x = t.positions(view.data)[:, :2]
                near = np.linalg.norm(x[list(pick)] - x[onto], axis=1) < PLACED_TOL
                return bool(near.all()) and len(t.pinched(view.data)) == 0

            return Move(
                pick=lambda view: t.pick_point(view.data, pick),
                place=lambda view: t.positions(view.data)[onto] + (0.0, 0.0, PLACE_ABOVE),
                holding=lambda view: t.holds_any(view.data, pick),
                travel_z=0.12,
                path=fold_arc,
                done=lies_on_it,
            )

        moves = (
            # First fold: the i = m edge onto the i = 0 edge, its corners, then its middle (a
            # limp edge carried by its corners alone sags back between them).
            carry((v(m, 0),), v(0, 0)),
            carry((v(m, m),), v(0, m)),
            carry((v(m, h),), v(0, h)),
            # Second fold: the j = m edge (two layers now) onto the j = 0 edge.
            carry((v(0, m), v(m, m)), v(0, 0)),
            carry((v(h, m),), v(h, 0)),
        )

        def straighten(view: SimView) -> Move | None:
            """The corner farthest from the others, onto their mean, while they disagree."""
            x = t.positions(view.data)
            corners = list(t.corners)
            c = x[corners, :2]
            if max_pairwise_distance(c) < CORNER_TOL / 2:
                return None
            out = int(np.argmax(np.linalg.norm(c[:, None] - c[None], axis=-1).sum(axis=1)))
            rest = [corners[i] for i in range(4) if i != out]
            return Move(
                pick=lambda view: t.pick_point(view.data, (corners[out],)),
                place=lambda view: (
                    t.positions(view.data)[rest].mean(axis=0) + (0.0, 0.0, PLACE_ABOVE)
                ),
                holding=lambda view: t.holds_any(view.data, (corners[out],)),
                travel_z=0.06,
            )

        return MoveExpert(moves, rng, noise, more=straighten)
