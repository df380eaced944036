"""Place Block in Drawer: open the drawer, put the block in it, close the drawer.

Scene (world = robot base, +x ahead): a cabinet on the floor at x in [0.53, 0.73] with a
drawer that slides toward the robot (joint ``drawer_slide``, 0 closed, -0.14 fully open) and a
bar handle 7 cm in front of its face; a 4 cm block lies on the cabinet's top, its centre
uniformly in a 5 cm x 5 cm square, its yaw uniform in [-pi/4, pi/4).

Success: the block's centre is inside the drawer's box (in the drawer's frame, below its rim)
and the drawer is closed (opening < 1 cm).

The scripted expert hooks its closed fingers behind the handle bar and pulls the drawer open,
grasps the block from above (yaw aligned with its faces), drops it into the open drawer, and
pushes the bar back to close it.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from mori.control.trajectory import WorkspaceBox
from mori.drivers.mujoco_scene import add_box_geom as _box
from mori.tasks.base import R_DOWN, ScriptedExpert, SimView, Task

CABINET_FRONT_X = 0.53
CABINET_DEPTH = 0.20
CABINET_HALF_Y = 0.12
CABINET_HEIGHT = 0.14
WALL = 0.01
DRAWER_Z = 0.01
"""Height of the drawer body's origin (its bottom) above the floor, m."""
DRAWER_DEPTH = 0.18
DRAWER_HALF_Y = 0.105
DRAWER_WALL = 0.008
DRAWER_RIM = 0.10
"""Height of the drawer's walls above its bottom, m."""
DRAWER_OPEN = 0.14
HANDLE_OUT = 0.07
"""Distance of the handle bar's axis in front of the drawer's face, m: room for the closed
fingers behind the bar with the palm, 2.5 cm deep, clear of the face (see ``HOOK_BEHIND``)."""
HANDLE_Z = 0.05
"""Handle bar height above the drawer's origin, m."""
BAR_HALF = 0.006
BLOCK_HALF = 0.02
BLOCK_CENTER = (0.63, 0.0)
BLOCK_AREA = 0.05
"""Side of the square the block's centre is drawn from, m."""
CLOSED_TOL = 0.01
SAFE_Z = 0.22
"""TCP height at which the hand clears the drawer and the cabinet, m."""
HOOK_BEHIND = BAR_HALF + 0.0225
"""Where the expert hooks, TCP x behind the bar's axis, m. The finger pads (+-1 cm about the
TCP) clear the bar from 1.6 cm behind its axis, the palm (+-2.5 cm, from 4.3 cm above the TCP)
clears the face up to 4.5 cm; hooking from 12 mm short of this to 12 mm past it, the
expert opens the drawer (3 seeded episodes at each 4 mm)."""
PREGRASP_Z = 0.1
"""TCP height above the block's centre from which the hand descends onto it, m."""
OPEN_ENOUGH = DRAWER_OPEN - 0.02
"""Opening at which the expert lets go of the handle and turns to the block, m."""
GRIPPED_WIDTH = 2 * BLOCK_HALF + 0.006
"""Finger opening below which the closing fingers hold the block, m."""
CARRY_RADIUS = 0.03
"""Distance from the TCP within which a held block is still in the hand, m."""
PHASE_HOPS = 24
"""Most phase changes the expert makes for one state (twice its 12 phases)."""


def yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def square_yaw(q_wxyz: np.ndarray) -> float:
    """Yaw of the cube's side faces, wrapped to its 90-degree symmetry, [-pi/4, pi/4), on
    whichever face it rests: the heading of a body axis other than the most upright one. A
    cube that tipped over onto another face has the yaw its faces show, not its quaternion's
    twist about z (which is that only while it stands on its first face)."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(q_wxyz, dtype=np.float64))
    R = R.reshape(3, 3)
    side = (int(np.argmax(np.abs(R[2]))) + 1) % 3
    return _quarter_wrapped(math.atan2(R[1, side], R[0, side]))


def _quarter_wrapped(angle: float) -> float:
    """``angle`` wrapped to a square's symmetry, [-pi/4, pi/4)."""
    return (angle + math.pi / 4) % (math.pi / 2) - math.pi / 4


def grasp_yaw_error(block_yaw: float, view: SimView) -> float:
    """Turn about world z that aligns the pointing-down hand with the block's faces
    (``block_yaw``: :func:`square_yaw`)."""
    return _quarter_wrapped(block_yaw - yaw_of(view.tcp_rot @ R_DOWN.T))


class DrawerTask(Task):
    name = "drawer"
    max_steps = 300
    workspace = WorkspaceBox(low=(0.28, -0.25, 0.03), high=(0.75, 0.25, 0.5))
    object_state_dim = 3 + 1 + 3 + 3 + 3
    """Block position, drawer opening, handle-bar position; then the block and the bar relative
    to the TCP (what a policy must otherwise learn to subtract from 20 demonstrations).

    Not the block's yaw, which the cameras do not show either (docs/vision.md) and the grasp
    does not need (the expert grasping at the hand's yaw 0, never turning, wins 30 of 30 noisy
    episodes): without it the preset ends at 0.60 over four seeds at 20k (48 of 80 final
    episodes), with it as (cos 4 psi, sin 4 psi) and the grasp yaw error at 0.475 (38 of 80),
    docs/results.md, "The drawer's state policy without the block's yaw". Not its quaternion
    either: a cube knocked onto another face changes it by up to 2 with no change a policy
    should answer to. The scripted expert reads the yaw from the scene (:func:`square_yaw`)."""

    def add_to_scene(self, spec: mujoco.MjSpec) -> None:
        wood, dark = (0.6, 0.45, 0.3, 1.0), (0.3, 0.3, 0.3, 1.0)
        cab = spec.worldbody.add_body(name="cabinet", pos=[CABINET_FRONT_X, 0.0, 0.0])
        d, hy, h = CABINET_DEPTH, CABINET_HALF_Y, CABINET_HEIGHT
        _box(cab, "cabinet_bottom", (d / 2, 0, WALL / 2), (d / 2, hy, WALL / 2), wood)
        _box(cab, "cabinet_top", (d / 2, 0, h - WALL / 2), (d / 2, hy, WALL / 2), wood)
        _box(cab, "cabinet_back", (d - WALL / 2, 0, h / 2), (WALL / 2, hy, h / 2), wood)
        for side, y in (("left", hy - WALL / 2), ("right", -hy + WALL / 2)):
            _box(cab, f"cabinet_{side}", (d / 2, y, h / 2), (d / 2, WALL / 2, h / 2), wood)
        drawer = spec.worldbody.add_body(name="drawer", pos=[CABINET_FRONT_X, 0.0, DRAWER_Z])
        drawer.add_joint(
            name="drawer_slide",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[1.0, 0.0, 0.0],
            range=[-DRAWER_OPEN, 0.0],
            damping=5.0,
            frictionloss=0.5,
            armature=0.05,
        )
        w, dd, dy, rim = DRAWER_WALL, DRAWER_DEPTH, DRAWER_HALF_Y, DRAWER_RIM
        _box(drawer, "drawer_bottom", (dd / 2, 0, w / 2), (dd / 2, dy, w / 2), wood, mass=0.3)
        _box(
            drawer,
            "drawer_front",
            (w / 2, 0, rim / 2 + 0.005),
            (w / 2, dy, rim / 2 + 0.005),
            wood,
            mass=0.1,
        )
        _box(drawer, "drawer_back", (dd - w / 2, 0, rim / 2), (w / 2, dy, rim / 2), wood, mass=0.1)
        for side, y in (("left", dy - w / 2), ("right", -dy + w / 2)):
            _box(
                drawer,
                f"drawer_{side}",
                (dd / 2, y, rim / 2),
                (dd / 2, w / 2, rim / 2),
                wood,
                mass=0.1,
            )
        _box(
            drawer,
            "handle_bar",
            (-HANDLE_OUT, 0, HANDLE_Z),
            (BAR_HALF, 0.05, BAR_HALF),
            dark,
            mass=0.02,
        )
        for side, y in (("left", 0.05), ("right", -0.05)):
            _box(
                drawer,
                f"handle_post_{side}",
                (-HANDLE_OUT / 2, y, HANDLE_Z),
                (HANDLE_OUT / 2, BAR_HALF, BAR_HALF),
                dark,
                mass=0.01,
            )
        block = spec.worldbody.add_body(
            name="block", pos=[*BLOCK_CENTER, CABINET_HEIGHT + BLOCK_HALF]
        )
        block.add_freejoint(name="block_free")
        _box(
            block,
            "block_geom",
            (0, 0, 0),
            (BLOCK_HALF,) * 3,
            (0.8, 0.2, 0.2, 1.0),
            mass=0.05,
            condim=4,
            friction=[1.0, 0.01, 0.001],
        )

    def bind(self, model: mujoco.MjModel) -> None:
        self._slide = model.joint("drawer_slide")
        self._slide_qadr = int(model.jnt_qposadr[self._slide.id])
        self._block = model.body("block")
        self._block_qadr = int(model.jnt_qposadr[model.joint("block_free").id])
        self._drawer_body = model.body("drawer").id
        self._bar = model.geom("handle_bar").id

    def randomize(self, model, data, rng: np.random.Generator) -> None:
        data.qpos[self._slide_qadr] = 0.0
        x = BLOCK_CENTER[0] + rng.uniform(-BLOCK_AREA / 2, BLOCK_AREA / 2)
        y = BLOCK_CENTER[1] + rng.uniform(-BLOCK_AREA / 2, BLOCK_AREA / 2)
        yaw = rng.uniform(-math.pi / 4, math.pi / 4)
        a = self._block_qadr
        data.qpos[a : a + 3] = (x, y, CABINET_HEIGHT + BLOCK_HALF + 0.001)
        data.qpos[a + 3 : a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        data.qvel[:] = 0.0

    # -- state --

    def opening(self, data) -> float:
        """How far the drawer is open, m (>= 0)."""
        return float(-data.qpos[self._slide_qadr])

    def block_pose(self, data) -> tuple[np.ndarray, np.ndarray]:
        a = self._block_qadr
        return data.qpos[a : a + 3].copy(), data.qpos[a + 3 : a + 7].copy()

    def bar_pos(self, data) -> np.ndarray:
        return data.geom_xpos[self._bar].copy()

    def object_state(self, view: SimView) -> np.ndarray:
        p, _ = self.block_pose(view.data)
        bar = self.bar_pos(view.data)
        tcp = view.tcp_pos
        return np.r_[p, self.opening(view.data), bar, p - tcp, bar - tcp]

    def block_in_drawer(self, data) -> bool:
        p, _ = self.block_pose(data)
        origin = np.array([CABINET_FRONT_X - self.opening(data), 0.0, DRAWER_Z])
        x, y, z = p - origin
        w = DRAWER_WALL
        return bool(w < x < DRAWER_DEPTH - w and abs(y) < DRAWER_HALF_Y - w and w < z < DRAWER_RIM)

    def success(self, view: SimView) -> bool:
        return self.block_in_drawer(view.data) and self.opening(view.data) < CLOSED_TOL

    stages = ("start", "drawer open", "block held", "block in drawer", "drawer closed")

    def block_held(self, view: SimView) -> bool:
        """The block in the closed fingers (within ``CARRY_RADIUS`` of the TCP)."""
        block_p, _ = self.block_pose(view.data)
        near = np.linalg.norm(block_p - view.tcp_pos) <= CARRY_RADIUS
        return bool(near and view.gripper_width < GRIPPED_WIDTH)

    def progress(self, view: SimView) -> int:
        if self.block_in_drawer(view.data):
            return 3
        if self.block_held(view):
            return 2
        return 1 if self.opening(view.data) > OPEN_ENOUGH else 0

    def expert(self, rng: np.random.Generator, noise: float = 0.0) -> ScriptedExpert:
        return DrawerExpert(self, rng, noise)


def behind_bar(tcp: np.ndarray, bar: np.ndarray) -> bool:
    """The fingertips are down behind the handle's bar, where pulling opens the drawer."""
    return bool(tcp[2] <= bar[2] + 0.02 and tcp[0] >= bar[0] + BAR_HALF + 0.004)


def funnel_height(low: float, high: float, error: float, start: float, width: float) -> float:
    """Target height that falls from ``high`` to ``low`` as a horizontal ``error`` closes from
    ``start + width`` to ``start``: the descent is a continuous function of the state."""
    return low + (high - low) * float(np.clip((error - start) / width, 0.0, 1.0))


class DrawerExpert(ScriptedExpert):
    """A sequence of feedback laws on privileged state (see the module docstring).

    Written to be imitated: each phase's action is a continuous function of what the policy
    observes, and each phase ends on an observed event (a height reached, the gripper's width),
    never on a timer or at a standstill. Where the expert would stop at a waypoint and then turn,
    a learned copy blends "stop" with "go on" near the switch and stalls there; so approaches
    descend along funnels (lower as the horizontal error closes), the gripper starts to close
    while the hand still descends, and the hand rises slowly while it lets go.
    """

    def __init__(self, task: DrawerTask, rng: np.random.Generator, noise: float) -> None:
        self.task, self.rng, self.noise = task, rng, noise
        self.phase = 0
        self.yaw = 0.0

    def _toward(self, view: SimView, target, yaw: float, grip: float) -> np.ndarray:
        return self.aim_at(view, target, grip=grip, yaw=yaw)

    def sync(self, view: SimView) -> None:
        """The stage the scene shows: hook and pull (0-1) while the drawer is short of open,
        grasp (2-4) once it is open, carry (5-6) with the block in the closed fingers, place and
        close (6-11) once the block is in the drawer. The phase moves to a stage's first phase
        only when it is outside that stage; within one, the expert's own events order it."""
        t, data = self.task, view.data
        # the task's own stages (the failure probe's), each a span of the expert's phases
        reached = t.progress(view)
        if reached == 3:  # block in drawer
            stage, first = range(6, 12), 7
        elif reached == 2:  # block held
            stage, first = (5, 6), 5
        elif reached == 1:  # drawer open
            stage, first = (2, 3, 4), 2
        else:
            stage, first = (0, 1), 0
            tcp, opening = view.tcp_pos, t.opening(data)
            # Pulling with the fingers behind the bar is phase 1 (its own "still hooked" test),
            # wherever the hand went down behind it.
            if self.phase == 0 and opening > 0.005 and behind_bar(tcp, t.bar_pos(data)):
                self.phase = 1
        if self.phase not in stage:
            self.phase = first

    def __call__(self, view: SimView) -> np.ndarray:
        t, data = self.task, view.data
        bar = t.bar_pos(data)
        block_p, block_q = t.block_pose(data)
        opening = t.opening(data)
        tcp = view.tcp_pos
        hook_x = bar[0] + HOOK_BEHIND
        push_x = bar[0] - BAR_HALF - 0.012  # in front of the bar
        drop_x = CABINET_FRONT_X - opening + 0.07
        grasp_z = block_p[2] - 0.01  # below where the fingers rest: never a standstill
        close, open_ = -1.0, 1.0
        for _ in range(PHASE_HOPS):
            ph = self.phase
            if ph == 0:  # over the gap behind the bar and down into it, fingers closed
                # Coming from the robot's side the hand passes over the bar: a shortfall counts
                # 1.5 times, so the fingers are above the bar (TCP 1.7 cm over its axis) until
                # they are past it.
                short = hook_x - tcp[0]
                err = float(np.hypot(1.5 * short if short > 0 else short, tcp[1]))
                z = funnel_height(bar[2] - 0.004, bar[2] + 0.08, err, 0.008, 0.03)
                if err < 0.01 and tcp[2] < bar[2] + 0.004:
                    self.phase = 1
                    continue
                return self._toward(view, (hook_x, 0.0, z), 0.0, close)
            if ph == 1:  # pull the drawer open
                if opening > OPEN_ENOUGH:
                    self.phase = 2
                    continue
                # Slipped off the bar (fingertips above its top, or in front of its back):
                # pulling on from there would push the bar shut, so hook it again.
                if not behind_bar(tcp, bar):
                    self.phase = 0
                    continue
                # A little above the bar's axis: a copy that overshoots the descent is lifted
                # back rather than sliding under the bar.
                return self._toward(view, (hook_x - 0.03, 0.0, bar[2] + 0.003), 0.0, close)
            if ph == 2:  # up and away from the handle, above the height of the pre-grasp
                # From above it, the approach and the descent onto the block both move down:
                # climbing to it and then descending through the same heights would give a
                # learned policy two opposite actions in one state to average.
                lift = max(bar[2] + 0.12, block_p[2] + PREGRASP_Z + 0.03)
                if tcp[2] > lift:
                    self.phase = 3
                    continue
                return self._toward(view, (tcp[0], 0.0, lift + 0.02), 0.0, close)
            if ph == 3:  # over the block, yaw aligned, open; down as both errors close
                self.yaw = square_yaw(block_q)
                err = float(np.hypot(*(tcp[:2] - block_p[:2])))
                yaw_err = abs(grasp_yaw_error(self.yaw, view))
                z = funnel_height(
                    grasp_z, block_p[2] + PREGRASP_Z, max(err, 0.1 * yaw_err), 0.006, 0.03
                )
                # Close from the block's top down: a region the hand passes through at speed,
                # not a point where it would have to stop; with the fingers open around it.
                opened = view.gripper_width >= GRIPPED_WIDTH
                if err < 0.01 and tcp[2] < block_p[2] + BLOCK_HALF and opened:
                    self.phase = 4
                    continue
                return self._toward(view, (block_p[0], block_p[1], z), self.yaw, open_)
            if ph == 4:  # close on it, still pressing down to the grasp height
                if view.gripper_width < GRIPPED_WIDTH:
                    # Closed: on the block (carry it), or on nothing (open, and again).
                    held = np.linalg.norm(block_p - tcp) <= CARRY_RADIUS
                    self.phase = 5 if held else 3
                    continue
                return self._toward(view, (block_p[0], block_p[1], grasp_z), self.yaw, close)
            if ph in (5, 6) and np.linalg.norm(block_p - tcp) > CARRY_RADIUS:
                self.phase = 3  # the block slipped while carried: grasp it again
                continue
            if ph == 5:  # lift
                if tcp[2] > CABINET_HEIGHT + 0.1:
                    self.phase = 6
                    continue
                return self._toward(view, (tcp[0], tcp[1], CABINET_HEIGHT + 0.12), self.yaw, close)
            if ph == 6:  # over the open drawer and down into it
                err = float(np.hypot(tcp[0] - drop_x, tcp[1]))
                low = DRAWER_Z + 0.06
                z = funnel_height(low - 0.01, CABINET_HEIGHT + 0.1, err, 0.008, 0.04)
                if err < 0.01 and tcp[2] < low:
                    self.phase = 7
                    continue
                return self._toward(view, (drop_x, 0.0, z), 0.0, close)
            if ph == 7:  # let go, rising slowly
                if view.gripper_width > 2 * BLOCK_HALF + 0.02:
                    self.phase = 8
                    continue
                return self._toward(view, (tcp[0], 0.0, tcp[2] + 0.004), 0.0, open_)
            if ph == 8:  # straight up, well clear of the drawer's walls
                if tcp[2] > SAFE_Z - 0.02:
                    self.phase = 9
                    continue
                return self._toward(view, (tcp[0], 0.0, SAFE_Z), 0.0, open_)
            if ph == 9:  # over to the front of the bar and down to it, fingers closed
                err = abs(tcp[0] - push_x) + abs(tcp[1])
                z = funnel_height(bar[2], SAFE_Z, err, 0.005, 0.03)
                if err < 0.008 and tcp[2] < bar[2] + 0.006:
                    self.phase = 10
                    continue
                return self._toward(view, (push_x, 0.0, z), 0.0, close)
            if ph == 10:  # push it shut
                if opening < 0.002:
                    self.phase = 11
                    continue
                return self._toward(view, (push_x + 0.03, 0.0, bar[2]), 0.0, close)
            if opening >= CLOSED_TOL:  # pulled open again (by a policy it handed over to)
                self.phase = 9
                continue
            # retreat
            return self._toward(view, (push_x - 0.05, 0.0, bar[2] + 0.1), 0.0, close)
        # Each phase's exit test contradicts the entry tests of the phases that lead back to
        # it, so a state moves through each phase at most once; a cycle is a bug to report.
        raise RuntimeError(f"DrawerExpert: the phases cycle in one state (at phase {ph})")
