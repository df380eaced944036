"""The FR3 gymnasium environment: a 10 Hz policy over the 1 kHz controller on an arm backend.

Action (7,), in [-1, 1]: a delta end-effector pose [dx, dy, dz, drx, dry, drz] (scaled by the
controller's ``ActionScale``: 2 cm and 0.1 rad per unit by default, clipped to the task's
workspace box) and a gripper command (>= 0.5 open, <= -0.5 close, else hold).

Observation (a Dict of Boxes, base frame, SI units):

- ``tcp_pos`` (3,) m; ``tcp_quat`` (4,) xyzw; ``tcp_vel`` (6,) [v; omega] m/s, rad/s;
- ``gripper_width`` (1,) m;
- ``wrench`` (6,) N, Nm: the external wrench at the TCP estimated from tau_ext;
- ``object`` (k,) the task's privileged object state (simulation only; absent with
  ``privileged=False``, as on a real arm);
- one ``(128, 128, 3)`` uint8 image per configured camera (``cameras=("wrist", "side")``),
  rendered offscreen (set ``MUJOCO_GL=egl`` or ``osmesa`` before MuJoCo is imported).

Episodes end on success (terminated), the task's step limit (truncated) or a safety stop
(terminated): a non-finite state or torque, or a reflex where the real FR3 would stop itself (a
joint beyond its velocity limit, the TCP 5 cm outside the workspace box; ``info["reflex"]``);
``info["end"]`` says which, ``info["is_success"]`` whether it succeeded.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from mori.control import kernels
from mori.control.controller import CartesianController, ControllerConfig
from mori.control.rotations import rotation_to_quat_xyzw
from mori.control.torque_qp import TorqueQpConfig
from mori.description import fr3
from mori.drivers.mujoco_driver import MujocoDriver
from mori.drivers.mujoco_scene import build_scene
from mori.errors import ConfigError
from mori.tasks.base import SimView, Task

CAMERAS = ("wrist", "side", "overview")


def _look_at(pos, target) -> list[float]:
    """MuJoCo ``xyaxes`` of a camera at ``pos`` looking at ``target`` with world z up."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return [*x, *y]


def add_cameras(spec: mujoco.MjSpec) -> None:
    """A wrist camera on the hand looking past the fingers, a side camera looking across the
    workspace along +y, and an overview camera from above the robot's other side: the side
    camera alone sees y only as depth (the drawer block's y read from its frames with R^2 0.3,
    docs/vision.md)."""
    hand = spec.body(f"{fr3.PREFIX}hand")
    # Camera frames look along their -z: flip the hand's z, tilt 20 degrees toward the fingers.
    tilt = np.deg2rad(20.0)
    hand.add_camera(
        name="wrist",
        pos=[0.08, 0.0, 0.02],
        xyaxes=[0.0, -1.0, 0.0, -np.cos(tilt), 0.0, -np.sin(tilt)],
        fovy=70.0,
    )
    spec.worldbody.add_camera(
        name="side", pos=[0.5, -0.5, 0.4], xyaxes=_look_at([0.5, -0.5, 0.4], [0.5, 0.0, 0.1])
    )
    overview = [0.4, 0.32, 0.5]
    spec.worldbody.add_camera(
        name="overview", pos=overview, xyaxes=_look_at(overview, [0.55, 0.0, 0.08]), fovy=65.0
    )


REFLEX_VELOCITY_FACTOR = 1.0
"""A joint above this fraction of its velocity limit ends the episode (the FR3's
joint_velocity_violation reflex)."""
REFLEX_WORKSPACE_MARGIN = 0.05
"""m the TCP may be outside the workspace box (pushed, or in transit) before a safety stop."""

GRIPPER_OPEN_WIDTH = fr3.GRIPPER_MAX_WIDTH
GRIPPER_CLOSED_WIDTH = 0.0


def observation_space(
    task: Task, cameras: tuple[str, ...] = (), image_size: int = 128, privileged: bool = True
):
    """The Dict observation space of a task on the FR3 (see the module docstring)."""
    box, inf = gym.spaces.Box, np.inf
    objects = {"object": box(-inf, inf, (task.object_state_dim,), np.float32)}
    return gym.spaces.Dict(
        {
            "tcp_pos": box(-inf, inf, (3,), np.float32),
            "tcp_quat": box(-1.0, 1.0, (4,), np.float32),
            "tcp_vel": box(-inf, inf, (6,), np.float32),
            "gripper_width": box(0.0, 0.1, (1,), np.float32),
            "wrench": box(-inf, inf, (6,), np.float32),
            **(objects if privileged else {}),
            **{f"image_{c}": box(0, 255, (image_size, image_size, 3), np.uint8) for c in cameras},
        }
    )


def arm_observation(
    model, q: np.ndarray, dq: np.ndarray, tau_ext: np.ndarray, gripper_width: float
) -> dict[str, np.ndarray]:
    """The arm's part of the observation from a measured state, through the Pinocchio model
    (:class:`mori.control.model.Fr3Model`, updated here)."""
    model.update(q, dq)
    J = model.J
    # External wrench at the TCP from tau_ext = J^T F (damped least squares).
    wrench = np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), J @ tau_ext)
    return {
        "tcp_pos": model.p_tcp.astype(np.float32),
        "tcp_quat": rotation_to_quat_xyzw(model.R_tcp).astype(np.float32),
        "tcp_vel": (J @ dq).astype(np.float32),
        "gripper_width": np.array([gripper_width], np.float32),
        "wrench": wrench.astype(np.float32),
    }


def gripper_width_command(command: float) -> float | None:
    """The finger width a gripper command asks for: open (>= 0.5), close (<= -0.5), or None
    to hold (in between, or not finite)."""
    if not np.isfinite(command):
        return None
    if command >= 0.5:
        return GRIPPER_OPEN_WIDTH
    if command <= -0.5:
        return GRIPPER_CLOSED_WIDTH
    return None


def step_outcome(
    obs: dict, success: bool, detector: bool, safety: bool, steps: int, max_steps: int
) -> tuple[float, bool, bool, dict[str, Any]]:
    """(reward, terminated, truncated, info) of one step: success ends the episode, so does a
    safety stop (or a non-finite observation), the step limit truncates it."""
    if not all(np.all(np.isfinite(v)) for v in obs.values()):
        safety = True
    end = "success" if success else "safety_stop" if safety else None
    truncated = end is None and steps >= max_steps
    if truncated:
        end = "time_limit"
    info: dict[str, Any] = {"is_success": success, "end": end, "detector_success": detector}
    return float(success), success or safety, truncated, info


class Fr3Env(gym.Env):
    """A task on the simulated FR3 behind the gymnasium API."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self,
        task: Task,
        *,
        controller: ControllerConfig | None = None,
        policy_hz: float = 10.0,
        settle_ticks: int = 100,
        cameras: tuple[str, ...] = (),
        image_size: int = 128,
        privileged: bool = True,
        success_classifier: Callable[[dict], bool] | None = None,
    ) -> None:
        """``privileged=False`` leaves the task's object state out of the observation (what a
        real FR3 and its cameras observe; the task's detector and scripted expert still read the
        simulation). ``success_classifier`` (e.g. a trained
        :class:`mori.learning.reward.SuccessClassifier`) replaces the task's detector as the
        reward and the success signal, as on the real arm; ``info["detector_success"]`` still
        reports the detector's verdict in simulation."""
        self.task = task
        self.success_classifier = success_classifier
        unknown = set(cameras) - set(CAMERAS)
        if unknown:
            raise ConfigError(f"unknown cameras {sorted(unknown)}; known: {sorted(CAMERAS)}")
        self.cameras = tuple(cameras)
        model = build_scene([task.add_to_scene, add_cameras])
        task.bind(model)
        self.driver = MujocoDriver(model)
        # The simulation runs in lockstep, not against a 1 ms deadline: without OSQP's wall-time
        # bound a seeded episode is the same on a loaded machine as on an idle one.
        cfg = controller or ControllerConfig(
            workspace=task.workspace, qp=TorqueQpConfig(time_budget_s=None)
        )
        self.controller = CartesianController(cfg)
        self.ticks_per_step = round(1.0 / (policy_hz * self.driver.dt))
        self.settle_ticks = settle_ticks
        self.privileged = privileged
        self.observation_space = observation_space(task, self.cameras, image_size, privileged)
        self._renderer = (
            mujoco.Renderer(self.driver.model, image_size, image_size) if self.cameras else None
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self._steps = 0
        self.extra_steps = 0
        """Steps this episode may run past the task's limit (a person's time, set by
        :class:`mori.hil.intervention.InterventionWrapper`); 0 again at every reset."""
        self._gripper_target = GRIPPER_OPEN_WIDTH
        box = self.controller.config.workspace
        self._reflex_dq_max = fr3.DQ_MAX * REFLEX_VELOCITY_FACTOR
        self._reflex_lo = np.asarray(box.low, float) - REFLEX_WORKSPACE_MARGIN
        self._reflex_hi = np.asarray(box.high, float) + REFLEX_WORKSPACE_MARGIN
        self.reflexes: dict[str, int] = {}
        """Safety stops by reason since construction."""
        self._telemetry: Callable[[dict], None] | None = None
        self._telemetry_every = 10

    # -- gymnasium API --

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        drv = self.driver
        drv.reset(fr3.Q_HOME, GRIPPER_OPEN_WIDTH)
        self._gripper_target = GRIPPER_OPEN_WIDTH
        self.task.randomize(drv.model, drv.data, self.np_random)
        mujoco.mj_forward(drv.model, drv.data)
        state = drv.read()
        self.controller.reset(state.q, state.dq, state.time)
        self._run_ticks(self.settle_ticks)
        self._steps = self.extra_steps = 0
        return self._observation(), {"is_success": False, "end": None, "detector_success": False}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {a.shape}")
        self.controller.apply_action(a[:6])  # refuses (and counts) a non-finite pose part
        width = gripper_width_command(a[6])
        if width is not None:
            self._gripper_target = width
        if np.isfinite(a[6]):
            self.driver.move_gripper(self._gripper_target)
        bad_before = self.controller.counters.bad_states + self.driver.refused_torques
        reflex = self._run_ticks(self.ticks_per_step)
        self._steps += 1
        view = self.view()
        self.task.after_step(view)
        detector = self.task.success(view)
        safety = self.controller.counters.bad_states + self.driver.refused_torques > bad_before
        safety = safety or reflex is not None
        obs = self._observation()
        success = detector if self.success_classifier is None else self.success_classifier(obs)
        reward, terminated, truncated, info = step_outcome(
            obs, success, detector, safety, self._steps, self.task.max_steps + self.extra_steps
        )
        info["stage"] = self.task.stage(view, detector)  # how far it is: the failure probe
        if reflex is not None:
            info["reflex"] = reflex
            self.reflexes[reflex] = self.reflexes.get(reflex, 0) + 1
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.controller.close()
        self.driver.close()

    def render_camera(self, name: str) -> np.ndarray:
        """The current (H, W, 3) uint8 frame of camera ``name``."""
        if self._renderer is None:
            raise ConfigError("this environment was made without cameras")
        self._renderer.update_scene(self.driver.data, camera=name)
        return self._renderer.render().copy()

    def clock(self) -> float:
        """The environment's time: the simulated time, s."""
        return float(self.driver.data.time)

    def joint_positions(self) -> np.ndarray:
        """The arm's measured joint positions, rad (7,)."""
        return self.driver.read().q.copy()

    def arm_points(self) -> np.ndarray:
        """The arm at the last observation, base to TCP (see ``Fr3Model.arm_points``)."""
        return self.controller.model.arm_points()

    # -- helpers --

    def set_telemetry(self, sink: Callable[[dict], None] | None, every: int = 10) -> None:
        """Call ``sink`` every ``every`` controller ticks with the 1 kHz loop's state
        (reference and measured TCP position, commanded torque, QP counters); None stops it."""
        if every < 1:
            raise ConfigError(f"telemetry decimation must be >= 1, got {every}")
        self._telemetry, self._telemetry_every = sink, every

    def _run_ticks(self, n: int) -> str | None:
        """``n`` controller ticks; stops early, returning the reflex's name, where the real
        FR3 would stop itself: a joint faster than its velocity limit, or the TCP more than
        ``REFLEX_WORKSPACE_MARGIN`` outside the controller's workspace box."""
        drv, ctl = self.driver, self.controller
        sink = self._telemetry
        dq_max, lo, hi = self._reflex_dq_max, self._reflex_lo, self._reflex_hi
        for _ in range(n):
            s = drv.read_motion()  # tau_ext is computed for observations only (10 Hz)
            tau = ctl.tick(s.time, s.q, s.dq)
            # Checked before the torque is written: a reflex commands nothing more.
            reflex = kernels.reflex_code(s.dq, dq_max, ctl.model.p_tcp, lo, hi)
            if reflex:
                return "joint_velocity_violation" if reflex == 1 else "workspace_violation"
            drv.write(tau)
            if sink is not None and ctl.counters.ticks % self._telemetry_every == 0:
                qp = ctl.qp.stats
                sink(
                    {
                        "t": s.time,
                        "p_ref": ctl.smoother.p_ref.copy(),
                        "p_meas": ctl.model.p_tcp.copy(),
                        "tau": tau.copy(),
                        "qp": {
                            "status": qp.last_status,
                            "box_optimal": qp.box_optimal,
                            "inexact": qp.inexact,
                            "fallbacks": qp.fallbacks,
                        },
                    }
                )
        return None

    def view(self) -> SimView:
        p, R = self.driver.tcp_pose()
        return SimView(self.driver.model, self.driver.data, p, R, self.driver.read().gripper_width)

    def _observation(self) -> dict[str, np.ndarray]:
        s = self.driver.read()
        return {
            **arm_observation(self.controller.model, s.q, s.dq, s.tau_ext, s.gripper_width),
            **(
                {"object": self.task.object_state(self.view()).astype(np.float32)}
                if self.privileged
                else {}
            ),
            **{f"image_{c}": self.render_camera(c) for c in self.cameras},
        }
