"""Put Towel in Lidded Box: lift the lid off a fixed box by its handle, put the towel in the box,
put the lid back.

Scene (world = robot base, +x ahead): a fixed open box on the floor centred at (0.60, 0.12)
(outer 17 x 17 cm, 7 cm high, 15 x 15 cm inside) closed by a free lid, a 19 x 19 cm plate with a
bar handle along x on top; a 12 cm square towel (a 5 x 5 vertex flex, see
:mod:`mori.tasks.cloth`) lies flat beside it, its centre uniform in a 3 cm x 3 cm square around
(0.55, -0.14). The lid is set down on the floor in front of the box, at (0.40, 0.12).

Success: at least 90% of the towel's vertices are inside the box (within its inner walls, below
its rim) and the lid is closed (its centre within 1.5 cm of the box's axis in the plane, its
height within 6 mm of resting on the walls, tilted less than 5 degrees).

The scripted expert grasps the handle from above and sets the lid down in front of the box,
pinches the towel at its centre vertex and lets it drop into the box from above the rim, then
carries the lid back by its handle and sets it on the box.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from mori.control.trajectory import WorkspaceBox
from mori.drivers.mujoco_scene import add_box_geom as _box
from mori.tasks.base import ScriptedExpert, SimView, Task
from mori.tasks.cloth import TOWEL_CONTACT_BIT, Towel, TowelSpec, add_towel, let_floor_touch_towel
from mori.tasks.towel_moves import Move, MoveExpert

BOX_XY = (0.60, 0.12)
BOX_HALF = 0.085
"""Outer half side of the box, m."""
BOX_WALL = 0.01
BOX_HEIGHT = 0.07
INNER_HALF = BOX_HALF - BOX_WALL
LID_HALF = (0.095, 0.095, 0.006)
HANDLE_HALF = (0.03, 0.007, 0.007)
HANDLE_RISE = 0.025
"""Height of the handle bar's axis above the lid plate's top, m."""
LID_REST_Z = BOX_HEIGHT + LID_HALF[2]
"""Height of the lid's centre when it rests on the walls, m."""
LID_ASIDE_XY = (0.40, 0.12)
TOWEL = TowelSpec(name="towel", size=0.12, count=5)
TOWEL_CENTER = (0.55, -0.14)
TOWEL_AREA = 0.03
"""Side of the square the towel's centre is drawn from, m."""
INSIDE_FRACTION = 0.9
LID_XY_TOL = 0.015
LID_Z_TOL = 0.006
LID_TILT_TOL = math.radians(5.0)
HANDLE_REACH = 0.02
"""m between the TCP and the handle's centre within which closed fingers hold it."""
HANDLE_GRIP_WIDTH = 2 * HANDLE_HALF[1] + 0.006
"""Finger width below which fingers around the handle are closed on it, m."""
DROP_Z = 0.16
"""TCP height over the box where the towel is let go (it hangs 6 cm below the pinch), m."""


class TowelBoxTask(Task):
    name = "towel_box"
    max_steps = 450
    workspace = WorkspaceBox(low=(0.28, -0.25, 0.012), high=(0.75, 0.3, 0.5))
    object_state_dim = 3 + 4 + 3 + 3 + 3 + 3 + 1 + 1
    """Lid position and quaternion (xyzw), the handle relative to the TCP, the towel's centroid
    and its centre vertex, that vertex relative to the TCP, the fraction of the towel inside the
    box, and how many vertices the hand holds."""

    def add_to_scene(self, spec: mujoco.MjSpec) -> None:
        let_floor_touch_towel(spec)
        wood, dark = (0.55, 0.4, 0.3, 1.0), (0.3, 0.3, 0.3, 1.0)
        touch = {"contype": 1, "conaffinity": 1 | TOWEL_CONTACT_BIT}
        box = spec.worldbody.add_body(name="box", pos=[*BOX_XY, 0.0])
        h, w, z = BOX_HALF, BOX_WALL, BOX_HEIGHT
        _box(box, "box_bottom", (0, 0, w / 2), (h, h, w / 2), wood, **touch)
        for name, c, half in (
            ("box_front", (-h + w / 2, 0), (w / 2, h)),
            ("box_back", (h - w / 2, 0), (w / 2, h)),
            ("box_left", (0, h - w / 2), (h, w / 2)),
            ("box_right", (0, -h + w / 2), (h, w / 2)),
        ):
            _box(box, name, (*c, z / 2), (*half, z / 2), wood, **touch)
        lid = spec.worldbody.add_body(name="lid", pos=[*BOX_XY, LID_REST_Z])
        lid.add_freejoint(name="lid_free")
        _box(lid, "lid_plate", (0, 0, 0), LID_HALF, wood, mass=0.1, **touch)
        top = LID_HALF[2]
        _box(
            lid,
            "lid_handle",
            (0, 0, top + HANDLE_RISE),
            HANDLE_HALF,
            dark,
            mass=0.01,
            condim=4,
            friction=[1.0, 0.01, 0.001],
            **touch,
        )
        post = (0.006, 0.006, HANDLE_RISE / 2)
        for side, x in (("front", -0.024), ("back", 0.024)):
            _box(lid, f"lid_post_{side}", (x, 0, top + HANDLE_RISE / 2), post, dark, mass=0.005)
        add_towel(spec, TOWEL, TOWEL_CENTER)

    def bind(self, model: mujoco.MjModel) -> None:
        self.towel = Towel(model, TOWEL)
        self._lid_qadr = int(model.jnt_qposadr[model.joint("lid_free").id])
        self._lid_dadr = int(model.jnt_dofadr[model.joint("lid_free").id])
        self._handle = model.geom("lid_handle").id
        h = TOWEL.count // 2
        self.center = self.towel.vertex(h, h)

    def randomize(self, model, data, rng: np.random.Generator) -> None:
        a, d = self._lid_qadr, self._lid_dadr
        data.qpos[a : a + 7] = (*BOX_XY, LID_REST_Z, 1.0, 0.0, 0.0, 0.0)
        data.qvel[d : d + 6] = 0.0
        self.towel.place(model, data, rng.uniform(-TOWEL_AREA / 2, TOWEL_AREA / 2, 2))

    def after_step(self, view: SimView) -> None:
        self.towel.update_pinch(view.model, view.data, view.tcp_pos, view.gripper_width)

    # -- state --

    def lid_pose(self, data) -> tuple[np.ndarray, np.ndarray]:
        a = self._lid_qadr
        return data.qpos[a : a + 3].copy(), data.qpos[a + 3 : a + 7].copy()

    def handle_pos(self, data) -> np.ndarray:
        return data.geom_xpos[self._handle].copy()

    def inside_fraction(self, data) -> float:
        x = self.towel.positions(data)
        rel = x[:, :2] - np.asarray(BOX_XY)
        inside = np.all(np.abs(rel) < INNER_HALF, axis=1) & (x[:, 2] < BOX_HEIGHT)
        return float(inside.mean())

    def box_measures(self, data) -> dict[str, float]:
        """Towel fraction inside, lid offset in the plane (m), height error (m), tilt (rad)."""
        p, q = self.lid_pose(data)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        return {
            "inside": self.inside_fraction(data),
            "lid_xy": float(np.linalg.norm(p[:2] - np.asarray(BOX_XY))),
            "lid_z": float(abs(p[2] - LID_REST_Z)),
            "lid_tilt": float(math.acos(np.clip(R[8], -1.0, 1.0))),
        }

    def lid_off(self, data) -> bool:
        """The lid covers none of the box's opening."""
        p, _ = self.lid_pose(data)
        return bool(np.max(np.abs(p[:2] - np.asarray(BOX_XY))) > INNER_HALF + LID_HALF[0])

    def towel_in(self, data) -> bool:
        """Enough of the towel inside, let go of."""
        inside = self.inside_fraction(data) >= INSIDE_FRACTION
        return inside and len(self.towel.pinched(data)) == 0

    def lid_closed(self, data) -> bool:
        m = self.box_measures(data)
        return m["lid_xy"] < LID_XY_TOL and m["lid_z"] < LID_Z_TOL and m["lid_tilt"] < LID_TILT_TOL

    def object_state(self, view: SimView) -> np.ndarray:
        p, q = self.lid_pose(view.data)
        x = self.towel.positions(view.data)
        c = x[self.center]
        return np.r_[
            p,
            q[1:],
            q[0],
            self.handle_pos(view.data) - view.tcp_pos,
            x.mean(axis=0),
            c,
            c - view.tcp_pos,
            self.inside_fraction(view.data),
            len(self.towel.pinched(view.data)),
        ]

    def success(self, view: SimView) -> bool:
        return self.inside_fraction(view.data) >= INSIDE_FRACTION and self.lid_closed(view.data)

    stages = ("start", "lid off", "towel in", "lid on")

    def progress(self, view: SimView) -> int:
        if self.towel_in(view.data):
            return 2
        return 1 if self.lid_off(view.data) else 0

    def expert(self, rng: np.random.Generator, noise: float = 0.0) -> ScriptedExpert:
        t = self.towel
        handle_above_lid = LID_HALF[2] + HANDLE_RISE

        def lid_holding(view: SimView) -> bool:
            # The bar between the pads keeps them apart; closed on nothing they meet.
            return view.gripper_width > 0.006

        def handle_at(xy) -> np.ndarray:
            return np.array([xy[0], xy[1], LID_HALF[2] + handle_above_lid + 0.004])

        def lid_in_hand(view: SimView) -> bool:
            near = np.linalg.norm(view.tcp_pos - self.handle_pos(view.data)) < HANDLE_REACH
            return bool(near and lid_holding(view) and view.gripper_width < HANDLE_GRIP_WIDTH)

        def lid_off(view: SimView) -> bool:
            return self.lid_off(view.data) and not lid_in_hand(view)

        moves = (
            Move(  # the lid off the box, onto the floor in front of it
                pick=lambda view: self.handle_pos(view.data),
                place=lambda view: handle_at(LID_ASIDE_XY),
                holding=lid_holding,
                travel_z=BOX_HEIGHT + 0.12,
                done=lambda view: lid_off(view) or self.towel_in(view.data),
                in_hand=lid_in_hand,
            ),
            Move(  # the towel, pinched at its centre, into the box
                pick=lambda view: t.pick_point(view.data, (self.center,)),
                place=lambda view: np.array([*BOX_XY, DROP_Z]),
                holding=lambda view: t.holds_any(view.data, (self.center,)),
                travel_z=DROP_Z + 0.04,
                done=lambda view: self.towel_in(view.data),
            ),
            Move(  # the lid back on
                pick=lambda view: self.handle_pos(view.data),
                place=lambda view: np.array([*BOX_XY, LID_REST_Z + handle_above_lid + 0.004]),
                holding=lid_holding,
                travel_z=BOX_HEIGHT + 0.12,
                done=lambda view: self.success(view) and not lid_in_hand(view),
                in_hand=lid_in_hand,
            ),
        )
        return MoveExpert(moves, rng, noise)
