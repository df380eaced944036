"""What a task brings to the FR3 environment: scene, randomisation, success, scripted expert."""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from mori.control.trajectory import WorkspaceBox


@dataclass(frozen=True)
class SimView:
    """Read access to the simulation for a task's detector and its scripted expert."""

    model: mujoco.MjModel
    data: mujoco.MjData
    tcp_pos: np.ndarray
    """TCP position, m (world = robot base)."""
    tcp_rot: np.ndarray
    """TCP orientation, (3, 3)."""
    gripper_width: float


ACTION_TRANSLATION = 0.02
"""m per unit of the default ActionScale (the experts' actions assume it)."""
ACTION_ROTATION = 0.1
"""rad per unit of the default ActionScale."""
R_DOWN = np.diag([1.0, -1.0, -1.0])
"""The TCP pointing down, fingers closing along the world y axis (the home orientation)."""


def rotation_to_down(view: SimView, yaw: float) -> np.ndarray:
    """The rotation vector (world frame, rad) that turns the hand to point down at ``yaw``
    about the world z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    R_goal = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_DOWN
    return pin.log3(R_goal @ view.tcp_rot.T)


def toward(
    view: SimView,
    target,
    *,
    grip: float,
    yaw: float = 0.0,
    max_step: float = ACTION_TRANSLATION,
    gain: float = 1.0,
    rng: np.random.Generator | None = None,
    noise: float = 0.0,
) -> np.ndarray:
    """The 7-D action that moves the TCP toward ``target`` by at most ``max_step`` per step,
    turns it to point down at ``yaw`` about the world z axis, and commands the gripper.

    ``gain`` is the share of the remaining error (position and orientation) asked for in one
    step. The controller adds each action to its target, which the arm follows a step or so
    late, so at ``gain`` 1 a hand that arrives at speed overshoots and rings: from rest 8-12 cm
    away, up to 0.9 cm over and 6-8 steps to settle within 6 mm (0.3 cm and 4-5 at 0.5);
    in towel_fold's descent onto a vertex near the floor (scene 107) it swung +-2.5 cm, the
    hand's pitch rocking with it, for 20 steps and more."""
    a = np.zeros(7)
    a[:3] = np.clip(gain * (np.asarray(target) - view.tcp_pos) / max_step, -1, 1) * (
        max_step / ACTION_TRANSLATION
    )
    a[3:6] = np.clip(gain * rotation_to_down(view, yaw) / ACTION_ROTATION, -1, 1)
    a[6] = grip
    if noise > 0 and rng is not None:
        a[:6] += rng.normal(0.0, noise, 6)
    return np.clip(a, -1, 1)


class Task(abc.ABC):
    """A manipulation task on the simulated FR3."""

    name: str = "task"
    max_steps: int = 200
    """Policy steps before the episode is truncated."""
    workspace: WorkspaceBox = WorkspaceBox()
    object_state_dim: int = 0

    @abc.abstractmethod
    def add_to_scene(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies to the scene (a scene addition)."""

    def bind(self, model: mujoco.MjModel) -> None:  # noqa: B027 - optional hook
        """Look up ids in the compiled model (called once after compiling)."""

    @abc.abstractmethod
    def randomize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator):
        """Place the task's objects for a new episode (after the robot has been reset)."""

    def after_step(self, view: SimView) -> None:  # noqa: B027 - optional hook
        """Mechanics the simulator does not model, run after each policy step's control ticks
        (the towel's pinch grasp); the next step's physics sees what it changed."""

    @abc.abstractmethod
    def object_state(self, view: SimView) -> np.ndarray:
        """The privileged object state in the observation, (object_state_dim,)."""

    @abc.abstractmethod
    def success(self, view: SimView) -> bool:
        """The task's success detector."""

    stages: tuple[str, ...] = ("start", "success")
    """The task's sub-goals in order, the first the scene at reset and the last success: a
    failed episode is known by the furthest it reached (:meth:`stage`, the failure probe)."""

    def progress(self, view: SimView) -> int:
        """The index in :attr:`stages` of the furthest sub-goal short of success the scene
        shows (0: none). A task with stages between start and success overrides this."""
        return 0

    def stage(self, view: SimView, success: bool | None = None) -> int:
        """The index in :attr:`stages` of the furthest sub-goal the scene now shows;
        ``success``: the detector's verdict on this scene, where the caller has it."""
        done = self.success(view) if success is None else success
        return len(self.stages) - 1 if done else self.progress(view)

    @abc.abstractmethod
    def expert(self, rng: np.random.Generator, noise: float = 0.0) -> ScriptedExpert:
        """A fresh scripted expert for one episode."""


@dataclass(frozen=True)
class Aim:
    """Where an expert's last action heads: what a person correcting the robot aims at."""

    position: np.ndarray
    """Target TCP position, m."""
    yaw: float
    """Target yaw of the down-pointing hand about world z, rad."""
    grip: float
    """Gripper command (>= 0.5 open, <= -0.5 close, else hold)."""
    max_step: float
    """m per step the expert allows itself toward it (small where it moves carefully)."""


class ScriptedExpert(abc.ABC):
    """A privileged-state controller that solves its task: action = expert(view)."""

    aim: Aim | None = None
    """Where the last action headed (set by :meth:`aim_at`); None before the first action or
    when the last one was not a move toward a point."""
    rng: np.random.Generator | None = None
    noise: float = 0.0
    """Std of the Gaussian noise on the delta pose of every action (0: none)."""
    gain: float = 1.0
    """Share of the remaining error asked for per step (:func:`toward`)."""

    def aim_at(
        self,
        view: SimView,
        target,
        *,
        grip: float,
        yaw: float = 0.0,
        max_step: float = ACTION_TRANSLATION,
    ) -> np.ndarray:
        """:func:`toward` with the expert's own noise and gain, remembering the aim."""
        self.aim = Aim(np.asarray(target, dtype=float).copy(), float(yaw), float(grip), max_step)
        return toward(
            view,
            target,
            grip=grip,
            yaw=yaw,
            max_step=max_step,
            gain=self.gain,
            rng=self.rng,
            noise=self.noise,
        )

    @abc.abstractmethod
    def __call__(self, view: SimView) -> np.ndarray:
        """The 7-D action (delta pose in [-1, 1]^6, gripper command) for the current state."""

    def sync(self, view: SimView) -> None:  # noqa: B027 - optional hook
        """Move on to the sub-goal the scene shows, however the robot got there.

        An expert whose phases end on events it must see (a hook reached at one point) stays
        behind when someone else does a sub-goal by another path; a person watching reads the
        stage off the scene (the drawer is open, the block is in the hand). The simulated human
        calls this while it watches. The default changes nothing."""
