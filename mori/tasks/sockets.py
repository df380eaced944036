"""Insert Two Sockets: a two-pin and a three-pin plug, each into its fixed socket.

Scene: two holders on the left (y > 0) each holding a plug, its pins hanging in a wide pocket,
the plug's position uniformly within +-1 cm of its nominal place (a random direction and size);
two fixed sockets on the right (y < 0) with square 6 mm holes for the 4 mm square pins, 1 mm of
clearance on every side, 20 mm deep (the 18 mm pins seat with the body on the face).

Success: both plugs seated: each plug's body within 2 mm of its socket's top face, its pins over
their holes (1.5 mm), i.e. inserted to depth.

The scripted expert takes the plugs one after the other: grasp from above, lift, align the plug
(its privileged pose, not the hand's) over the socket, descend to just above the holes, come down
onto the face and correct the alignment with the pins' tips resting lightly on it, then press down
slowly until seated; release and lift. It never waits in the air: every label over the socket
points down (a hover held while aligning taught the BC expert to stand still there).
"""

from __future__ import annotations

import itertools
import math

import mujoco
import numpy as np

from mori.control.trajectory import WorkspaceBox
from mori.drivers.mujoco_scene import add_box_geom as _box
from mori.tasks.base import ACTION_TRANSLATION, ScriptedExpert, SimView, Task

PIN_HALF = 0.002
"""Half side of a square pin, m (4 mm pins)."""
HOLE_HALF = 0.003
"""Half side of a socket hole, m (6 mm: 1 mm clearance per side)."""
PIN_LENGTH = 0.018
HOLE_DEPTH = 0.02
BODY_HALF = (0.012, 0.015, 0.015)
PLUGS = {
    "plug2": ((0.0, -0.008), (0.0, 0.008)),
    "plug3": ((0.006, -0.008), (0.006, 0.008), (-0.008, 0.0)),
}
"""Pin (x, y) offsets of each plug in its body frame, m."""
HOLDERS = {"plug2": (0.45, 0.16), "plug3": (0.55, 0.16)}
SOCKETS = {"plug2": (0.45, -0.16), "plug3": (0.55, -0.16)}
TOP_Z = 0.06
"""Height of the holders' and sockets' top faces, m."""
POCKET_HALF = 0.024
HELD_WIDTH = 2 * BODY_HALF[1] + 0.006
"""Finger opening below which the closing fingers hold a plug's body, m."""
HOLD_RADIUS = 0.03
"""Distance from the TCP within which a held plug is still in the hand, m."""
POSITION_ERROR = 0.01
SEATED_TOL = 0.002
ALIGN_TOL = 0.0015
FACE_PRESS = 0.0015
"""How far below the pins' contact with the face the expert aims while it aligns, m: a light
press (the impedance's stiffness times this) that lets the plug slide."""
ALIGN_FEATURE_RANGE = 0.01
"""Saturation of the misalignment in the observation, m."""


def _plate_with_holes(body, prefix: str, half: float, holes, top: float, depth: float, rgba):
    """A square plate (side 2 half, top face at ``top``) with square holes ``depth`` deep, as a
    grid of boxes around the holes, over a floor plate."""
    xs = sorted({-half, half, *(x + s * HOLE_HALF for x, _ in holes for s in (-1, 1))})
    ys = sorted({-half, half, *(y + s * HOLE_HALF for _, y in holes for s in (-1, 1))})
    n = 0
    for x0, x1 in itertools.pairwise(xs):
        for y0, y1 in itertools.pairwise(ys):
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            if any(abs(cx - hx) < HOLE_HALF and abs(cy - hy) < HOLE_HALF for hx, hy in holes):
                continue
            _box(
                body,
                f"{prefix}_cell{n}",
                (cx, cy, top - depth / 2),
                (0.5 * (x1 - x0), 0.5 * (y1 - y0), depth / 2),
                rgba,
            )
            n += 1
    floor = top - depth
    _box(body, f"{prefix}_floor", (0, 0, floor / 2), (half, half, floor / 2), rgba)


class SocketsTask(Task):
    name = "sockets"
    max_steps = 400
    workspace = WorkspaceBox(low=(0.3, -0.3, 0.02), high=(0.7, 0.3, 0.5))
    object_state_dim = 2 * (3 + 3 + 2)
    """Per plug (two-pin first): its position, its position relative to the TCP, and its
    misalignment over its socket in the plane, saturated at +-ALIGN_FEATURE_RANGE."""

    def add_to_scene(self, spec: mujoco.MjSpec) -> None:
        grey, white, blue = (0.5, 0.5, 0.5, 1.0), (0.9, 0.9, 0.85, 1.0), (0.2, 0.3, 0.8, 1.0)
        for name, pins in PLUGS.items():
            hx, hy = HOLDERS[name]
            holder = spec.worldbody.add_body(name=f"{name}_holder", pos=[hx, hy, 0.0])
            # A frame around a wide pocket whose floor carries the plug on its pin tips.
            w, h = 0.045, POCKET_HALF
            floor = TOP_Z - PIN_LENGTH
            _box(holder, f"{name}_holder_floor", (0, 0, floor / 2), (h, h, floor / 2), grey)
            for i, (cx, cy, sx, sy) in enumerate(
                ((0, h + (w - h) / 2, w, (w - h) / 2), (0, -h - (w - h) / 2, w, (w - h) / 2),
                 (h + (w - h) / 2, 0, (w - h) / 2, h), (-h - (w - h) / 2, 0, (w - h) / 2, h))
            ):  # fmt: skip
                _box(
                    holder, f"{name}_holder_rim{i}", (cx, cy, TOP_Z / 2), (sx, sy, TOP_Z / 2), grey
                )
            sx, sy = SOCKETS[name]
            socket = spec.worldbody.add_body(name=f"{name}_socket", pos=[sx, sy, 0.0])
            _plate_with_holes(socket, f"{name}_socket", 0.03, pins, TOP_Z, HOLE_DEPTH, white)
            plug = spec.worldbody.add_body(name=name, pos=[hx, hy, TOP_Z + BODY_HALF[2]])
            plug.add_freejoint(name=f"{name}_free")
            _box(plug, f"{name}_body", (0, 0, 0), BODY_HALF, blue, mass=0.04, condim=4,
                 friction=[1.2, 0.01, 0.001])  # fmt: skip
            for i, (px, py) in enumerate(pins):
                _box(
                    plug,
                    f"{name}_pin{i}",
                    (px, py, -BODY_HALF[2] - PIN_LENGTH / 2),
                    (PIN_HALF, PIN_HALF, PIN_LENGTH / 2),
                    (0.8, 0.7, 0.2, 1.0),
                    mass=0.002,
                    friction=[0.3, 0.005, 0.0001],
                )

    def bind(self, model: mujoco.MjModel) -> None:
        self._qadr = {n: int(model.jnt_qposadr[model.joint(f"{n}_free").id]) for n in PLUGS}

    def randomize(self, model, data, rng: np.random.Generator) -> None:
        for name, a in self._qadr.items():
            angle = rng.uniform(0, 2 * math.pi)
            r = POSITION_ERROR * math.sqrt(rng.uniform())
            hx, hy = HOLDERS[name]
            data.qpos[a : a + 3] = (
                hx + r * math.cos(angle),
                hy + r * math.sin(angle),
                TOP_Z + BODY_HALF[2] + 1e-4,
            )
            data.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        data.qvel[:] = 0.0

    def plug_pos(self, data, name: str) -> np.ndarray:
        a = self._qadr[name]
        return data.qpos[a : a + 3].copy()

    def seated(self, data, name: str) -> bool:
        p = self.plug_pos(data, name)
        sx, sy = SOCKETS[name]
        depth_ok = abs(p[2] - (TOP_Z + BODY_HALF[2])) < SEATED_TOL
        return bool(depth_ok and math.hypot(p[0] - sx, p[1] - sy) < ALIGN_TOL)

    def object_state(self, view: SimView) -> np.ndarray:
        # The relative terms are what the grasp and the insertion act on: the observation's
        # per-dimension normalisation scales absolute positions by the plugs' travel (decimetres),
        # under which a 6 mm grasp offset or the 0.6 mm alignment is a rounding error; saturated,
        # the misalignment keeps millimetre resolution where it matters.
        parts = []
        for name in PLUGS:
            p = self.plug_pos(view.data, name)
            misalignment = np.clip(p[:2] - SOCKETS[name], -ALIGN_FEATURE_RANGE, ALIGN_FEATURE_RANGE)
            parts += [p, p - view.tcp_pos, misalignment]
        return np.concatenate(parts)

    def success(self, view: SimView) -> bool:
        return all(self.seated(view.data, n) for n in PLUGS)

    stages = ("start", "a plug held", "one seated", "the second held", "both seated")

    def holds(self, view: SimView, name: str) -> bool:
        """Plug ``name`` in the closed fingers (within ``HOLD_RADIUS`` of the TCP)."""
        near = np.linalg.norm(view.tcp_pos - self.plug_pos(view.data, name)) <= HOLD_RADIUS
        return bool(near and view.gripper_width < HELD_WIDTH)

    def progress(self, view: SimView) -> int:
        seated = [n for n in PLUGS if self.seated(view.data, n)]
        held = any(self.holds(view, n) for n in PLUGS if n not in seated)
        return min(2 * len(seated) + held, len(self.stages) - 1)

    def expert(self, rng: np.random.Generator, noise: float = 0.0) -> ScriptedExpert:
        return SocketsExpert(self, rng, noise)


class SocketsExpert(ScriptedExpert):
    """Per plug: above it, down, grasp, lift, over the socket, onto the face, align, insert,
    release, lift."""

    LIFT_Z = 0.2

    def __init__(self, task: SocketsTask, rng: np.random.Generator, noise: float) -> None:
        self.task, self.rng, self.noise = task, rng, noise
        self.order = list(PLUGS)
        self.plug = 0
        self.phase = 0
        self.wait = 0
        self.offset = np.zeros(3)
        """TCP minus plug position, measured after the grasp."""

    def _toward(self, view: SimView, target, grip: float, per_unit: float | None = None):
        step = per_unit if per_unit is not None else ACTION_TRANSLATION
        return self.aim_at(view, target, grip=grip, max_step=step)

    def sync(self, view: SimView) -> None:
        """The stage the scene shows: the first plug not yet seated (after letting go of the
        one just seated); grasp it (0-2) while it is not in the closed fingers, carry and
        insert it (2-7) once it is. Phase 0 ("above the plug") ends wherever the hand came
        down into the column over the plug, not only at the expert's waypoint."""
        t, data, tcp = self.task, view.data, view.tcp_pos
        unseated = [i for i, name in enumerate(self.order) if not t.seated(data, name)]
        k = unseated[0] if unseated else len(self.order)
        letting_go = self.plug == k - 1 and self.phase in (8, 9)
        if self.plug != k and not letting_go:
            self.plug, self.phase = k, 0
        if self.plug != k or k >= len(self.order):
            return
        plug = t.plug_pos(data, self.order[k])
        if t.holds(view, self.order[k]):
            if self.phase not in range(2, 8):
                self.phase, self.offset = 3, tcp - plug
            return
        if self.phase not in (0, 1, 2):
            self.phase = 0
        over_plug = math.hypot(tcp[0] - plug[0], tcp[1] - plug[1]) < 0.01
        if self.phase == 0 and over_plug and tcp[2] < self.LIFT_Z:
            self.phase = 1

    def __call__(self, view: SimView) -> np.ndarray:
        close, open_ = -1.0, 1.0
        while True:
            if self.plug >= len(self.order):
                return self._toward(view, (0.5, 0.0, 0.3), open_)
            name = self.order[self.plug]
            plug = self.task.plug_pos(view.data, name)
            sx, sy = SOCKETS[name]
            grasp_z = plug[2] + 0.004
            ph = self.phase
            if ph == 0:  # above the plug
                target = (plug[0], plug[1], self.LIFT_Z)
                if np.linalg.norm(np.asarray(target) - view.tcp_pos) < 0.01:
                    self.phase = 1
                    continue
                return self._toward(view, target, open_)
            if ph == 1:  # down to the body
                target = (plug[0], plug[1], grasp_z)
                if np.linalg.norm(np.asarray(target) - view.tcp_pos) < 0.004:
                    self.phase, self.wait = 2, 0
                    continue
                return self._toward(view, target, open_)
            if ph == 2:  # grasp
                self.wait += 1
                if self.wait > 8:
                    self.offset = view.tcp_pos - plug
                    self.phase = 3
                    continue
                return self._toward(view, (plug[0], plug[1], grasp_z), close)
            if ph == 3:  # lift
                target = (view.tcp_pos[0], view.tcp_pos[1], self.LIFT_Z)
                if view.tcp_pos[2] > self.LIFT_Z - 0.01:
                    self.phase = 4
                    continue
                return self._toward(view, target, close)
            # From here on, targets are for the plug; the TCP goes where the plug must go plus
            # the grasp offset, corrected by where the plug actually is.
            correction = view.tcp_pos - plug - self.offset
            contact = TOP_Z + BODY_HALF[2] + PIN_LENGTH  # the pins' tips on the face
            hover = contact + 0.004
            seated = TOP_Z + BODY_HALF[2] - 0.001
            off = math.hypot(plug[0] - sx, plug[1] - sy)  # the plug's misalignment in the plane
            entered = plug[2] < contact - 0.001  # the pins in the holes
            if ph == 4:  # over the socket
                target = np.array([sx, sy, self.LIFT_Z]) + self.offset + correction
                if off < 0.003:
                    self.phase = 5
                    continue
                return self._toward(view, target, close)
            if ph == 5:  # down to just above the holes
                target = np.array([sx, sy, hover]) + self.offset + correction
                if plug[2] < hover + 0.002:
                    self.phase = 6
                    continue
                return self._toward(view, target, close)
            if ph == 6:  # fine alignment, the pins' tips resting lightly on the face
                # Never a standstill: a hover held while aligning taught a fit that averages
                # "hold" and "press" into stopping aligned above the holes (docs/results.md,
                # "The sockets' late collapse"). Lowered onto the face, the pins drop in by
                # themselves once aligned, and every label here points down.
                target = np.array([sx, sy, contact - FACE_PRESS]) + self.offset + correction
                if entered or off < 0.0006:
                    self.phase = 7
                    continue
                return self._toward(view, target, close, per_unit=0.004)
            if ph == 7:  # press in, slowly, keeping the alignment
                target = np.array([sx, sy, seated]) + self.offset + correction
                if self.task.seated(view.data, name):
                    self.phase, self.wait = 8, 0
                    continue
                if not entered and off > 0.001:  # knocked off: pressing the face, not the holes
                    self.phase = 6
                    continue
                return self._toward(view, target, close, per_unit=0.005)
            if ph == 8:  # release
                self.wait += 1
                if self.wait > 6:
                    self.phase = 9
                    continue
                return self._toward(view, view.tcp_pos, open_)
            if ph == 9:  # lift away
                target = (view.tcp_pos[0], view.tcp_pos[1], self.LIFT_Z)
                if view.tcp_pos[2] > self.LIFT_Z - 0.01:
                    self.plug += 1
                    self.phase = 0
                    continue
                return self._toward(view, target, open_)
