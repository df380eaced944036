"""`ZenohFr3Env`: a task on an FR3 served by `mori node`, through Zenoh (``--arm zenoh://``).

The same observations, actions and episode ends as :class:`mori.envs.fr3_env.Fr3Env`, so a
policy, the learner and the intervention wrapper cannot tell the two apart; what differs is
where things run. The 1 kHz controller and ruckig run in the node; this environment turns each
delta-pose action into an absolute TCP target
(:class:`mori.control.trajectory.DeltaPoseTargets`, the same clipping as in-process), sends it,
and waits one policy period of the node's clock for the arm to move. The arm's observation is
computed here from the node's measured q, dq and tau_ext with our Pinocchio model. The task's
object state and success come from the node's scene topic: a simulated node serving the task
(``mori node --backend sim --task drawer``) publishes them from its scene and resets it per
episode; on the real arm a perception process would publish the same message, and an
environment without it refuses to start."""

from __future__ import annotations

import time
from pathlib import Path
from typing import ClassVar
from urllib.parse import urlparse

import gymnasium as gym
import numpy as np
import pinocchio as pin

from mori.control.model import Fr3Model
from mori.control.rotations import rotation_to_quat_xyzw
from mori.control.trajectory import ActionScale, DeltaPoseTargets
from mori.envs.fr3_env import (
    arm_observation,
    gripper_width_command,
    observation_space,
    step_outcome,
)
from mori.errors import ConfigError, DriverError
from mori.net.codec import MODES
from mori.net.zenoh_session import PEER_TIMEOUT_S, open_session
from mori.node.arm_client import ZenohArm
from mori.tasks.base import Task

LOOPBACK = ("127.0.0.1", "localhost")


def parse_arm_url(url: str) -> tuple[str, int, str]:
    """``zenoh://HOST:PORT/NAME`` -> (host, port, name); NAME defaults to ``fr3``."""
    u = urlparse(url)
    if u.scheme != "zenoh" or not u.hostname or u.port is None:
        raise ConfigError(f"--arm {url!r}: expected zenoh://HOST:PORT/NAME")
    name = u.path.strip("/") or "fr3"
    if "/" in name or "*" in name:
        raise ConfigError(f"--arm {url!r}: the arm's name is one key segment")
    return u.hostname, u.port, name


def check_arm_url(url: str, zenoh_config: str = "") -> tuple[str, int, str]:
    """:func:`parse_arm_url`, and an arm on another machine needs a Zenoh file (the
    deployment's authentication, see ``configs/zenoh-arm-node.json5``)."""
    host, port, name = parse_arm_url(url)
    if host not in LOOPBACK and not zenoh_config:
        raise ConfigError(
            f"--arm {url}: an arm on another machine needs a Zenoh configuration with "
            "authentication (run.zenoh_config; see configs/zenoh-arm-node.json5)"
        )
    return host, port, name


def open_arm_session(url: str, zenoh_config: str = ""):
    """The client session for ``url``: loopback only unless a Zenoh file says otherwise."""
    _, port, _ = check_arm_url(url, zenoh_config)
    if zenoh_config:
        return open_session(config_file=Path(zenoh_config), require_peer_s=PEER_TIMEOUT_S)
    return open_session(connect=port, require_peer_s=PEER_TIMEOUT_S)


class ZenohFr3Env(gym.Env):
    """A task on an FR3 node behind the gymnasium API (see the module docstring)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self,
        task: Task,
        url: str,
        *,
        session=None,
        zenoh_config: str = "",
        policy_hz: float = 10.0,
        settle_s: float = 0.1,
        scale: ActionScale | None = None,
        timeout_s: float = 5.0,
    ) -> None:
        self.task = task
        _, _, name = parse_arm_url(url)
        self._own_session = session is None
        self.session = session if session is not None else open_arm_session(url, zenoh_config)
        self.arm = ZenohArm(self.session, name)
        self.period = 1.0 / policy_hz
        self.settle_s = settle_s
        self.timeout_s = timeout_s
        self.targets = DeltaPoseTargets(scale, task.workspace)
        self.model = Fr3Model()
        self.observation_space = observation_space(task)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self._steps = 0
        self.extra_steps = 0
        """Steps this episode may run past the task's limit (a person's time, set by
        :class:`mori.hil.intervention.InterventionWrapper`); 0 again at every reset."""
        self._gripper_target: float | None = None
        self.reflexes: dict[str, int] = {}
        self.reenabled = 0
        """Times the node had stopped (targets paused past its stop_after_ms, e.g. during a
        long learner update) and this environment enabled it again."""
        try:
            self.arm.wait_state(timeout_s)
            reply = self.arm.acquire(timeout_s)
            if not reply.ok:
                raise DriverError(f"the arm node refused the lease: {reply.text}")
        except BaseException:
            self.close()
            raise

    # -- gymnasium API --

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # A given seed draws the scene Fr3Env draws from it; without one, a seed from this
        # environment's generator (so a seeded first reset seeds every later one).
        episode_seed = seed if seed is not None else int(self.np_random.integers(2**63))
        reply = self.arm.reset_scene(episode_seed, self.timeout_s)
        if not reply.ok:
            raise DriverError(
                f"the arm node cannot reset a scene ({reply.text}): serve the task with "
                f"`mori node --backend sim --task {self.task.name}`"
            )
        self._command("enable")
        self._gripper_target = None
        # Enabled: published after the reset (its clock restarted with the scene).
        t0 = self._fresh_state(("ready", "tracking", "holding")).time
        state = self._wait_until(t0 + self.settle_s)
        p, R = self._measured_pose(state)
        self.targets.reset(p, R)
        self._steps = self.extra_steps = 0
        return self._observation(), {"is_success": False, "end": None, "detector_success": False}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {a.shape}")
        state = self.arm.poll()
        if MODES[state.mode] == "stopped":
            self._command("enable")
            self.reenabled += 1
            self.targets.reset(*self._measured_pose(state))
        p, R = self._measured_pose(state)
        # A refused (non-finite) pose part leaves the target where it is; it is still sent,
        # so the node keeps tracking instead of holding.
        self.targets.apply(a[:6], p, R)
        self.arm.send_target(self.targets.p, rotation_to_quat_xyzw(self.targets.R))
        width = gripper_width_command(a[6])
        if width is not None and width != self._gripper_target:
            self.arm.move_gripper(width)  # the hand takes a command, not a stream
            self._gripper_target = width
        state = self._wait_until(state.time + self.period)
        self._steps += 1
        obs = self._observation()
        success = bool(self.arm.scene.success)
        fault = MODES[state.mode] == "fault"
        reward, terminated, truncated, info = step_outcome(
            obs, success, success, fault, self._steps, self.task.max_steps + self.extra_steps
        )
        if fault:
            info["reflex"] = "fault"
            self.reflexes["fault"] = self.reflexes.get("fault", 0) + 1
        return obs, reward, terminated, truncated, info

    def clock(self) -> float:
        """The node's time, s (simulated time on a simulated node)."""
        return 0.0 if self.arm.state is None else float(self.arm.state.time)

    def joint_positions(self) -> np.ndarray | None:
        """The arm's joint positions in the node's newest state, rad (7,); None before one."""
        return None if self.arm.state is None else np.array(self.arm.state.q, float)

    def arm_points(self) -> np.ndarray:
        """The arm at the last observation, base to TCP (see ``Fr3Model.arm_points``)."""
        return self.model.arm_points()

    def close(self) -> None:
        arm = getattr(self, "arm", None)
        if arm is not None:
            try:
                if arm.holds_lease:
                    arm.command("release", timeout_s=1.0)
            except DriverError:
                pass  # the node is gone; the lease goes with the session
            arm.close()
            self.arm = None
        if self._own_session and getattr(self, "session", None) is not None:
            self.session.close()
            self.session = None

    # -- helpers --

    def _command(self, name: str) -> None:
        reply = self.arm.command(name, timeout_s=self.timeout_s)
        if not reply.ok:
            raise DriverError(f"the arm node refused {name!r}: {reply.text}")

    def _fresh_state(self, modes: tuple[str, ...] = MODES):
        """The first state published after now in one of ``modes``."""
        seq = -1 if self.arm.poll() is None else self.arm.state.seq
        deadline = time.monotonic() + self.timeout_s
        while (
            self.arm.poll() is None
            or self.arm.state.seq <= seq
            or MODES[self.arm.state.mode] not in modes
        ):
            if time.monotonic() > deadline:
                raise DriverError("the arm node stopped publishing its state")
            time.sleep(0.001)
        return self.arm.state

    def _wait_until(self, node_time: float):
        """Poll until the node's clock reaches ``node_time`` and the scene state of that
        moment has arrived; returns the state."""
        deadline = time.monotonic() + self.timeout_s + (node_time - self.clock())
        while True:
            state = self.arm.poll()
            scene = self.arm.scene
            if (
                state is not None
                and state.time >= node_time - 1e-6
                and scene is not None
                and scene.seq >= state.seq
            ):
                if len(scene.values) != self.task.object_state_dim:
                    raise DriverError(
                        f"the node's scene has {len(scene.values)} values; task "
                        f"{self.task.name} has {self.task.object_state_dim}: another task?"
                    )
                return state
            if time.monotonic() > deadline:
                raise DriverError(
                    "no state and scene state from the arm node "
                    f"(scene: {'none' if scene is None else scene.seq}): is it serving the task?"
                )
            time.sleep(0.001)

    @staticmethod
    def _measured_pose(state) -> tuple[np.ndarray, np.ndarray]:
        x, y, z, w = state.tcp_quat
        R = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
        return np.asarray(state.tcp_pos, float), R

    def _observation(self) -> dict[str, np.ndarray]:
        s = self.arm.state
        return {
            **arm_observation(
                self.model,
                np.asarray(s.q),
                np.asarray(s.dq),
                np.asarray(s.tau_ext),
                s.gripper_width,
            ),
            "object": np.asarray(self.arm.scene.values, np.float32),
        }
