"""A towel as a MuJoCo flex, the hand's pinch grasp on it, and measures of its shape.

The towel is a ``grid`` flexcomp of ``count x count`` vertices (dim 2, one body with three slide
joints per vertex), kept in shape by edge equality constraints (inextensible edges, no bending
stiffness: a limp towel) under the scene's ``implicitfast`` integrator. MuJoCo 4.0 integrates flex
*elasticity* (``young``) only with the ``Euler`` or ``discrete`` integrators; tried with Euler
at 1 ms (stretch and bending, 2 mm thick), 1e5 Pa let a pinched towel bunch into a ball and 1e6 Pa
diverged, so the constraint model it is. Costs, measured on the 2-core VM with the FR3
in the scene (``mj_step`` at 1 ms): 5 x 5 vertices ~75-90 us, 9 x 9 ~375-600 us; so 5 x 5, whose
4 x 4 cells still fold in half twice along vertex lines.

Contacts: the towel touches the floor, the box and the lid (contact bit 2), not the arm or the
fingers, and not itself (self-collision would double the cost; folded layers then lie in one
plane, which the shape measures below, all in the table's plane, do not need).

Grasping is a documented approximation, *weld-on-pinch*: when the fingers close (their width
falls below ``PINCH_WIDTH``), the towel vertex nearest the TCP within the pads' reach, and the
towel-edge vertices lying with it (a fold's stacked edges; the interior of a lower layer is
covered by the upper one), are connected to the hand by an equality constraint
made at that instant (so the vertex keeps its offset); opening the fingers past
``RELEASE_WIDTH`` lets go. Contact-only pinching of a 2-D flex between the pads was not
attempted: with no thickness to squeeze, it needs a finer mesh than this budget allows.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from mori.description import fr3

TOWEL_CONTACT_BIT = 2
"""contype/conaffinity bit the towel shares with what it may touch."""
PINCH_RADIUS_XY = 0.015
"""m from the TCP, in the table's plane, within which closing fingers take hold of a vertex:
the pads' reach, less than the vertex spacing, so one vertex per layer of cloth."""
PINCH_RADIUS_Z = 0.025
"""m above or below the TCP (the pads reach 11 mm below it)."""
PINCH_PATCH = 0.012
"""m: with the nearest vertex in reach, the pads take every towel-edge vertex this close to it
(the stacked edges of a fold), and no other."""
PINCH_WIDTH = 0.01
"""Finger opening, m, below which a closing hand pinches."""
RELEASE_WIDTH = 0.02
"""Finger opening, m, above which it lets go."""
PICK_ABOVE = 0.011
"""TCP height above a vertex when pinching it, m (the pads reach 11 mm below the TCP)."""
PICK_MIN_Z = 0.013
"""Lowest TCP height when pinching, m: the fingertips stay off the floor."""


@dataclass(frozen=True)
class TowelSpec:
    """A square towel lying flat: ``count x count`` vertices over ``size x size`` metres."""

    name: str = "towel"
    size: float = 0.2
    count: int = 5
    mass: float = 0.05
    radius: float = 0.003
    friction: float = 1.0

    @property
    def spacing(self) -> float:
        return self.size / (self.count - 1)


def let_floor_touch_towel(spec: mujoco.MjSpec) -> None:
    """The scene's floor also collides with the towel."""
    floor = spec.geom("floor")
    floor.conaffinity |= TOWEL_CONTACT_BIT


def add_towel(spec: mujoco.MjSpec, towel: TowelSpec, center_xy) -> None:
    """The towel, flat on the floor, centred at ``center_xy`` (its grid along x and y)."""
    root = spec.worldbody.add_body(
        name=f"{towel.name}_root", pos=[center_xy[0], center_xy[1], towel.radius]
    )
    flex = root.make_flex(
        towel.name,
        type="grid",
        dim=2,
        count=[towel.count, towel.count, 1],
        spacing=[towel.spacing] * 3,
        radius=towel.radius,
        mass=towel.mass,
        equality=1,  # edge equality constraints: inextensible
    )
    flex.friction = [towel.friction, 0.005, 0.0001]
    flex.condim = 3
    flex.contype = TOWEL_CONTACT_BIT
    flex.conaffinity = TOWEL_CONTACT_BIT
    flex.selfcollide = mujoco.mjtFlexSelf.mjFLEXSELF_NONE
    flex.rgba = [0.85, 0.85, 0.95, 1.0]
    # One connect constraint per vertex, off until a pinch: vertex -> hand.
    hand = f"{fr3.PREFIX}hand"
    for k in range(towel.count**2):
        spec.add_equality(
            name=f"{towel.name}_pinch_{k}",
            type=mujoco.mjtEq.mjEQ_CONNECT,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1=f"{towel.name}_{k}",
            name2=hand,
            active=False,
        )


class Towel:
    """A compiled towel: its vertices, and the pinch grasp on them."""

    def __init__(self, model: mujoco.MjModel, towel: TowelSpec) -> None:
        self.spec = towel
        flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, towel.name)
        adr, num = int(model.flex_vertadr[flex]), int(model.flex_vertnum[flex])
        self._verts = slice(adr, adr + num)
        self._bodies = model.flex_vertbodyid[adr : adr + num].copy()
        self._eq = np.array([model.equality(f"{towel.name}_pinch_{k}").id for k in range(num)])
        self._hand = model.body(f"{fr3.PREFIX}hand").id
        n = towel.count
        # Grid index (i along x, j along y) of each vertex: flexcomp numbers a grid x-major.
        ij = np.array([(k // n, k % n) for k in range(num)])
        self._ij = {tuple(v): k for k, v in enumerate(ij)}
        self._boundary = np.any((ij == 0) | (ij == n - 1), axis=1)
        self._pinching = False
        rest = mujoco.MjData(model)
        mujoco.mj_kinematics(model, rest)
        self._made_at = rest.xpos[self._bodies].copy()  # the vertices where qpos is 0

    def vertex(self, i: int, j: int) -> int:
        """Index of the vertex at grid position (i along x, j along y)."""
        return self._ij[(i, j)]

    @property
    def corners(self) -> tuple[int, int, int, int]:
        """The four corners: (0, 0), (n-1, 0), (0, n-1), (n-1, n-1)."""
        m = self.spec.count - 1
        return (self.vertex(0, 0), self.vertex(m, 0), self.vertex(0, m), self.vertex(m, m))

    def positions(self, data: mujoco.MjData) -> np.ndarray:
        """Vertex positions, (n*n, 3), world frame."""
        return data.flexvert_xpos[self._verts].copy()

    def set_positions(self, model: mujoco.MjModel, data: mujoco.MjData, positions) -> None:
        """Put the vertices at ``positions`` (n*n, 3), at rest, and let go of them (call
        ``mujoco.mj_forward`` before reading them back)."""
        shift = np.asarray(positions, float) - self._made_at
        for b, d in zip(self._bodies, shift, strict=True):
            for jnt in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                data.qpos[model.jnt_qposadr[jnt]] = model.jnt_axis[jnt] @ d
                data.qvel[model.jnt_dofadr[jnt]] = 0.0
        data.eq_active[self._eq] = 0
        self._pinching = False

    def place(self, model: mujoco.MjModel, data: mujoco.MjData, offset_xy) -> None:
        """Lay the towel flat where it was made, shifted by ``offset_xy``."""
        self.set_positions(model, data, self._made_at + (offset_xy[0], offset_xy[1], 0.0))

    def pick_point(self, data: mujoco.MjData, vertices) -> np.ndarray:
        """Where the TCP closes to pinch ``vertices``: above their mean when one pinch takes
        them all (each within ``PINCH_PATCH`` of the first), else above the first (the mean of
        a stack that came apart lies out of the pads' reach of every one); fingertips clear of
        the floor."""
        x = self.positions(data)[list(vertices)]
        together = bool(np.all(np.linalg.norm(x[:, :2] - x[0, :2], axis=1) < PINCH_PATCH))
        p = x.mean(axis=0) if together else x[0]
        return np.array([p[0], p[1], max(p[2] + PICK_ABOVE, PICK_MIN_Z)])

    def holds_any(self, data: mujoco.MjData, vertices) -> bool:
        return bool(np.any(data.eq_active[self._eq[list(vertices)]]))

    # -- the pinch --

    def pinched(self, data: mujoco.MjData) -> np.ndarray:
        """Indices of the vertices the hand holds."""
        return np.flatnonzero(data.eq_active[self._eq])

    def update_pinch(
        self, model: mujoco.MjModel, data: mujoco.MjData, tcp_pos, width: float
    ) -> None:
        """Take hold as the fingers close past ``PINCH_WIDTH``; let go past ``RELEASE_WIDTH``."""
        if width > RELEASE_WIDTH:
            if self._pinching:
                data.eq_active[self._eq] = 0
            self._pinching = False
            return
        if width >= PINCH_WIDTH or self._pinching:
            return
        self._pinching = True  # closed: a later touch of closed fingers takes nothing
        x = self.positions(data)
        d = x - np.asarray(tcp_pos)
        reach = (np.linalg.norm(d[:, :2], axis=1) < PINCH_RADIUS_XY) & (
            np.abs(d[:, 2]) < PINCH_RADIUS_Z
        )
        if not reach.any():
            return
        # The pads close on the nearest vertex in reach, and on the edges of other layers that
        # lie along with it (a fold's stacked corners); a lower layer's interior is covered.
        nearest = np.flatnonzero(reach)[np.argmin(np.linalg.norm(d[reach], axis=1))]
        near = reach & (np.linalg.norm(x - x[nearest], axis=1) < PINCH_PATCH) & self._boundary
        near[nearest] = True
        R_hand = data.xmat[self._hand].reshape(3, 3)
        p_hand = data.xpos[self._hand]
        for k in np.flatnonzero(near):
            e = self._eq[k]
            # Anchors: the vertex body's origin, and where it is now in the hand's frame.
            model.eq_data[e, 0:3] = 0.0
            model.eq_data[e, 3:6] = R_hand.T @ (data.xpos[self._bodies[k]] - p_hand)
            data.eq_active[e] = 1


# -- shape measures (world xy, the table's plane) --


def footprint_area(xy: np.ndarray) -> float:
    """Area of the convex hull of points in the plane, m^2 (0 for degenerate sets)."""
    try:
        return float(ConvexHull(np.asarray(xy, float)[:, :2]).volume)
    except QhullError:
        return 0.0


def max_pairwise_distance(points: np.ndarray) -> float:
    p = np.asarray(points, float)
    return float(np.max(np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)))
