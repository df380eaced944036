"""The FR3 node: the 1 kHz loop beside the robot, served over Zenoh.

Key expressions (``<name>`` defaults to ``fr3``), every payload a :mod:`mori.net.codec` message:

- ``mori/arm/<name>/state``: :class:`ArmStateMsg`, published at ``state_hz`` (100 Hz);
- ``mori/arm/<name>/status``: :class:`StatusMsg` (mode, lease holder, counters), ``status_hz``;
- ``mori/arm/<name>/target``: :class:`TargetMsg` from the lease holder, latest wins;
- ``mori/arm/<name>/gripper/target``: :class:`GripperTargetMsg`;
- ``mori/arm/<name>/cmd/<command>``: a queryable per command (acquire, release, enable, stop,
  recover, home) taking a :class:`CommandMsg`, answering a :class:`CommandReply`;
- ``mori/arm/<name>/lease/<client id>``: the client's liveliness token (its session's life);
- ``mori/arm/<name>/scene/state``: :class:`SceneStateMsg`, the task's object state and success
  detector, at ``state_hz`` with the state (a simulated node serving a task; on the real arm a
  perception process publishes it);
- ``mori/arm/<name>/scene/reset``: a queryable taking a :class:`SceneResetMsg` (seed) from the
  lease holder: a new episode's scene, drawn as :meth:`mori.envs.fr3_env.Fr3Env.reset` draws
  it, the arm at home, the node stopped (``enable`` to move).

Everything Zenoh delivers is polled from FIFO channels inside the loop, a bounded number per
tick (no Python callbacks on Zenoh threads: pylibfranka's ``readOnce`` holds the GIL while it
waits; a full channel makes Zenoh wait, so nothing that arrives is lost uncounted). The lease
is a key drawn at ``acquire`` and returned only in its reply: a target, gripper target,
command or scene reset is the holder's only with its id, a valid MAC under that key and a new
sequence number (see docs/arm-node.md for the threat model). A target is accepted only from
the holder, in the ready/tracking/holding modes, within ``max_step`` of the previous target,
``max_lead`` of the measured pose, the workspace box; targets faster than ``max_target_hz``
wait for the next slot (the newest wins, the superseded ones are counted as ``rate``); every
message received is counted, as accepted or by the reason it was refused, in the status.
With no accepted target for ``hold_after_ms`` the node holds the measured pose; for
``stop_after_ms`` it stops (targets refused until ``enable``). A lost lease makes it hold at
once (and stop on time).
"""

from __future__ import annotations

import gc
import secrets
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar

import mujoco
import numpy as np
import pinocchio as pin
import zenoh
from gymnasium.utils import seeding

from mori.control.controller import CartesianController, ControllerConfig
from mori.control.loop import realtime_section
from mori.control.model import Fr3Model
from mori.control.rotations import rotation_to_quat_xyzw
from mori.control.trajectory import WorkspaceBox
from mori.description import fr3
from mori.drivers.mujoco_driver import MujocoDriver
from mori.drivers.mujoco_scene import build_scene
from mori.errors import ConfigError
from mori.net.codec import (
    COMMANDS,
    LEASE_KEY_SIZE,
    MODES,
    STATUS_COUNTERS,
    ArmStateMsg,
    CommandMsg,
    CommandReply,
    DecodeError,
    GripperTargetMsg,
    SceneResetMsg,
    SceneStateMsg,
    StatusMsg,
    TargetMsg,
    authentic,
)
from mori.tasks.base import SimView, Task

IDLE, READY, TRACKING, HOLDING, STOPPED, FAULT = range(len(MODES))
ENABLED = (READY, TRACKING, HOLDING)


def arm_keys(name: str) -> dict[str, str]:
    base = f"mori/arm/{name}"
    return {
        "state": f"{base}/state",
        "status": f"{base}/status",
        "target": f"{base}/target",
        "gripper": f"{base}/gripper/target",
        "cmd": f"{base}/cmd",
        "lease": f"{base}/lease",
        "scene": f"{base}/scene/state",
        "reset": f"{base}/scene/reset",
    }


@dataclass(frozen=True)
class NodeConfig:
    name: str = "fr3"
    state_hz: float = 100.0
    status_hz: float = 10.0
    hold_after_ms: float = 200.0
    stop_after_ms: float = 1000.0
    max_step_m: float = 0.05
    """Largest distance between consecutive targets."""
    max_step_rad: float = 0.3
    max_lead_m: float = 0.10
    """Largest distance of a target from the measured TCP."""
    max_lead_rad: float = 0.6
    max_target_hz: float = 250.0
    max_seq_jump: int = 2**32
    """A holder's message whose sequence number jumps further than this past the last is
    refused (``range``) and does not advance the sequence: one corrupt number cannot make
    every later message a replay."""
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    pacing: str = "spin"
    """spin: busy-wait each 1 ms deadline (one core, microsecond jitter); sleep: time.sleep
    (shared machines, tests; ~0.1-1 ms jitter)."""

    def __post_init__(self) -> None:
        if self.pacing not in ("spin", "sleep"):
            raise ConfigError(f"pacing must be spin or sleep, got {self.pacing!r}")
        if not 0 < self.hold_after_ms <= self.stop_after_ms:
            raise ConfigError("0 < hold_after_ms <= stop_after_ms is required")


class ControlledBackend:
    """What every backend shares: our Cartesian controller on the arm, and the home pose.

    The backend interface of :class:`ArmNode`: ``dt``, ``paced`` (the robot's own clock paces
    ``tick``), ``fault`` (the reason the robot stopped itself, or None), ``recover()``,
    ``tick()``, ``pose``, ``set_target``, ``hold``, ``home_pose``, ``move_gripper``, ``close``.
    """

    def __init__(self, workspace: WorkspaceBox) -> None:
        self.controller = CartesianController(ControllerConfig(workspace=workspace))
        home = Fr3Model()
        home.update(fr3.Q_HOME, np.zeros(7))
        self._home = (home.p_tcp.copy(), home.R_tcp.copy())

    @property
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.controller.model
        return m.p_tcp, m.R_tcp

    def set_target(self, p: np.ndarray, R: np.ndarray) -> bool:
        return self.controller.set_target(p, R)

    def hold(self) -> None:
        p, R = self.pose
        self.controller.set_target(p.copy(), R.copy())

    def home_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._home

    lost_cycles = 0
    """Robot cycles the loop missed (a robot that keeps its own clock; the simulated arm's
    clock is the loop, so it misses none)."""

    serves_scene = False
    """True for a backend that simulates a task's scene (``scene_state``, ``reset(seed)``)."""

    def scene_state(self) -> tuple[np.ndarray, bool] | None:
        """(the task's object state, its success detector); None without a simulated scene."""
        return None


class SimBackend(ControlledBackend):
    """The MuJoCo FR3 with our controller, one 1 ms tick per call (the real arm's is
    :class:`mori.node.franka_backend.FrankaBackend`); with a ``task``, its scene too."""

    dt = 0.001
    paced = False
    fault: str | None = None
    """The simulated arm has no reflexes of its own (the environment's are in Fr3Env)."""
    STEP_TICKS = 100
    """Ticks between the task's ``after_step`` calls: one 10 Hz policy step, as in Fr3Env."""

    def __init__(self, workspace: WorkspaceBox, task: Task | None = None) -> None:
        self.task = task
        self.serves_scene = task is not None
        model = build_scene([] if task is None else [task.add_to_scene])
        if task is not None:
            task.bind(model)
        self.driver = MujocoDriver(model)
        super().__init__(workspace)
        self._rng = np.random.default_rng()
        self._ticks = 0
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """The arm at home, fingers open; with a task, its scene drawn from ``seed`` by the
        generator gymnasium's ``reset(seed=...)`` makes (the same scene as Fr3Env's)."""
        drv = self.driver
        drv.reset(fr3.Q_HOME, fr3.GRIPPER_MAX_WIDTH)
        if self.task is not None:
            if seed is not None:
                self._rng, _ = seeding.np_random(seed)
            self.task.randomize(drv.model, drv.data, self._rng)
            mujoco.mj_forward(drv.model, drv.data)
        s = drv.read()
        self.controller.reset(s.q, s.dq, s.time)
        self.tau = np.zeros(7)

    def tick(self):
        s = self.driver.read()
        self.tau = self.controller.tick(s.time, s.q, s.dq)
        self.driver.write(self.tau)
        self._ticks += 1
        if self.task is not None and self._ticks % self.STEP_TICKS == 0:
            self.task.after_step(self.view())
        return s

    def view(self) -> SimView:
        drv = self.driver
        p, R = drv.tcp_pose()
        return SimView(drv.model, drv.data, p, R, drv.read().gripper_width)

    def scene_state(self) -> tuple[np.ndarray, bool] | None:
        if self.task is None:
            return None
        view = self.view()
        return self.task.object_state(view), bool(self.task.success(view))

    def move_gripper(self, width: float) -> None:
        self.driver.move_gripper(width)

    def recover(self) -> None:
        """Nothing to recover from."""

    def close(self) -> None:
        self.controller.close()
        self.driver.close()


class ArmNode:
    PERIOD_WINDOW = 600_000
    """Loop periods kept for ``run``'s percentiles: the last 10 minutes."""
    INPUTS: ClassVar[dict[str, tuple[int, int]]] = {
        "target": (256, 8), "gripper": (64, 4), "cmd": (32, 2), "reset": (8, 1),
        "lease": (256, 8),
    }  # fmt: skip
    """Per input: its FIFO's depth and the most messages one tick handles. A full FIFO makes
    Zenoh wait (backpressure to the senders) rather than drop: every message that reaches the
    node is handled and counted, and a flood costs each tick a bounded time."""
    MAX_LIVE_CLIENTS = 1024
    """Lease tokens the node keeps; beyond them a token is refused (``range``)."""
    STREAMS = ("target", "gripper", "command")
    """The holder's sequence numbers, one per kind (scene resets are in ``command``)."""

    def __init__(self, backend, session: zenoh.Session, config: NodeConfig | None = None):
        self.backend = backend
        self.config = cfg = config or NodeConfig()
        self.keys = k = arm_keys(cfg.name)
        fifo = zenoh.handlers.FifoChannel
        depth = {name: depth for name, (depth, _) in self.INPUTS.items()}
        self._targets = session.declare_subscriber(k["target"], fifo(depth["target"]))
        self._gripper = session.declare_subscriber(k["gripper"], fifo(depth["gripper"]))
        self._commands = session.declare_queryable(f"{k['cmd']}/*", fifo(depth["cmd"]))
        self._leases = session.liveliness().declare_subscriber(
            f"{k['lease']}/*", fifo(depth["lease"])
        )
        self._resets = session.declare_queryable(k["reset"], fifo(depth["reset"]))
        self._state_pub = session.declare_publisher(k["state"])
        self._status_pub = session.declare_publisher(k["status"])
        self._scene_pub = session.declare_publisher(k["scene"])
        self.counters = dict.fromkeys(STATUS_COUNTERS, 0)
        self.mode = IDLE
        self.holder = 0
        self._key = secrets.token_bytes(LEASE_KEY_SIZE)
        """The lease key: drawn at each acquire, known to the holder alone."""
        self._seq = dict.fromkeys(self.STREAMS, 0)
        self.live_clients: set[int] = set()
        self._last_target_t = -np.inf
        self._last_accept_t = -np.inf
        self._target_p: np.ndarray | None = None
        self._target_R: np.ndarray | None = None
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        self._min_interval = 1.0 / cfg.max_target_hz
        self._state_seq = 0
        self._status_seq = 0
        self._last_error_print = -np.inf
        self.ticks = 0
        # The loop's latest periods (a node runs for hours: 1 kHz into a list grew by 117 MB
        # an hour, measured; the window holds ~19 MB).
        self.periods: deque[float] = deque(maxlen=self.PERIOD_WINDOW)

    # -- one tick --

    def step(self, now: float) -> None:
        self._drain("lease", self._leases, self._lease_sample)
        self._drain("cmd", self._commands, self._answer, self._command_query, now)
        self._drain("reset", self._resets, self._answer, self._reset_query, now)
        self._drain("target", self._targets, self._target_sample)
        self._apply_pending(now)
        self._drain("gripper", self._gripper, self._gripper_sample)
        self._timeouts(now)
        s = self.backend.tick()
        if self.backend.fault is not None and self.mode != FAULT:
            self.mode = FAULT  # the robot stopped itself (a reflex); recover, then enable
        self.ticks += 1
        if self.ticks % max(1, round(1000 / self.config.state_hz)) == 0:
            self._publish_state(s)
        if self.ticks % max(1, round(1000 / self.config.status_hz)) == 0:
            self._publish_status(now)

    COLLECT_EVERY_TICKS = 1000
    """Ticks between two garbage collections in the loop. The collector's own schedule ran a
    full collection of the start-up's objects mid-motion: 78-81 ms without a tick on the
    2-core development VM, a communication reflex on the FR3 (franka-sim) in nearly every
    first circle of test_franka_sim. Frozen at start (``realtime_section``), a collection
    sees only what the loop made since: 0.04-0.15 ms, measured there."""

    def run(self, duration_s: float | None = None) -> dict:
        """The paced 1 kHz loop until ``duration_s`` (forever if None) or KeyboardInterrupt;
        the period percentiles are over its last ``PERIOD_WINDOW`` ticks."""
        with realtime_section():
            return self._run(duration_s)

    def _run(self, duration_s: float | None) -> dict:
        spin = self.config.pacing == "spin"
        # A robot that paces the loop itself (its readOnce blocks until the next state).
        robot_paced = self.backend.paced
        t0 = time.monotonic()
        deadline = t0
        last = t0
        try:
            while duration_s is None or time.monotonic() - t0 < duration_s:
                if self.ticks % self.COLLECT_EVERY_TICKS == 0:
                    gc.collect()  # the cycles the loop made (a node runs for hours)
                deadline += self.backend.dt
                now = time.monotonic()
                if robot_paced:
                    if self.backend.fault is not None:
                        time.sleep(self.backend.dt)  # the robot stopped: it paces nothing now
                elif now < deadline:
                    if spin:
                        while time.monotonic() < deadline:
                            pass
                    else:
                        time.sleep(deadline - now)
                elif now - deadline > 0.05:  # fell far behind (a stall): do not burst
                    deadline = now
                now = time.monotonic()
                self.periods.append(now - last)
                last = now
                self.step(now)
        except KeyboardInterrupt:
            pass
        elapsed = time.monotonic() - t0
        p = np.asarray(self.periods)[1:] * 1e3
        return {
            "ticks": self.ticks,
            "rate_hz": self.ticks / elapsed if elapsed > 0 else 0.0,
            "period_ms_p50": float(np.percentile(p, 50)) if p.size else None,
            "period_ms_p99": float(np.percentile(p, 99)) if p.size else None,
            "counters": dict(self.counters),
            "mode": MODES[self.mode],
        }

    # -- inputs: each message received is counted once, as accepted or by why it was not --

    def _count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n  # the status saturates them on the wire (StatusMsg.encode)

    def _count_refused(self, exc: DecodeError) -> None:
        self._count(exc.reason if exc.reason in self.counters else "malformed")

    def _drain(self, name: str, channel, handle, *args) -> None:
        """``handle(message, *args)`` for up to the input's per-tick budget of waiting
        messages; no input may end the node (a handler that raises is counted as ``errors``,
        reported and survived)."""
        for _ in range(self.INPUTS[name][1]):
            item = channel.try_recv()
            if item is None:
                return
            self._count("received")
            try:
                handle(item, *args)
            except Exception as exc:
                self._count("errors")
                if time.monotonic() - self._last_error_print > 1.0:
                    self._last_error_print = time.monotonic()
                    print(f"mori node: a {name} message raised {exc!r}", file=sys.stderr)

    def _authentic(self, stream: str, client: int, seq: int, data: bytes) -> bool:
        """The holder's message, signed with the lease key, with a sequence number above the
        stream's last by at most ``max_seq_jump``; advances the stream's sequence. Otherwise
        counts why not (only the holder can advance its sequence: nothing another peer sends
        can make the holder's next message a replay)."""
        if self.holder == 0 or client != self.holder:
            self._count("not_holder")
            return False
        if not authentic(self._key, data):
            self._count("forged")
            return False
        last = self._seq[stream]
        if seq <= last:
            self._count("replayed")
            return False
        if seq - last > self.config.max_seq_jump:
            self._count("range")
            return False
        if seq > last + 1:
            self._count("dropped", seq - last - 1)
        self._seq[stream] = seq
        return True

    def _lease_sample(self, sample) -> None:
        chunk = str(sample.key_expr).rsplit("/", 1)[1]
        client = int(chunk) if chunk.isascii() and chunk.isdigit() else 0
        if not 0 < client < 2**32:
            self._count("malformed")
        elif sample.kind == zenoh.SampleKind.PUT:
            if client in self.live_clients or len(self.live_clients) < self.MAX_LIVE_CLIENTS:
                self.live_clients.add(client)
                self._count("tokens")
            else:
                self._count("range")
        else:
            self.live_clients.discard(client)
            self._count("tokens")
            if client == self.holder:
                self._lease_lost()

    def _end_lease(self) -> None:
        self.holder = 0
        self._key = secrets.token_bytes(LEASE_KEY_SIZE)  # what the old holder knew is void
        self._drop_pending()

    def _lease_lost(self) -> None:
        self._end_lease()
        if self.mode in (TRACKING, READY):
            self.backend.hold()
            self.mode = HOLDING

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self._pending = None
            self._count("not_enabled")  # the node left tracking before it could be applied

    def _refuse(self, reason: str, text: str) -> CommandReply:
        self._count(reason)
        return CommandReply(False, self.mode, text)

    def _answer(self, query, handle, now: float) -> None:
        """Answer one query with ``handle(payload, key, now) -> CommandReply``; a payload that
        does not decode is refused, counted and answered with the reason."""
        try:
            data = query.payload.to_bytes() if query.payload is not None else b""
            try:
                reply = handle(data, str(query.key_expr), now)
            except DecodeError as exc:
                self._count_refused(exc)
                reply = CommandReply(False, self.mode, str(exc))
            query.reply(query.key_expr, reply.encode())
        finally:
            query.drop()

    def _command_query(self, data: bytes, key: str, now: float) -> CommandReply:
        cmd = CommandMsg.decode(data)
        name = COMMANDS[cmd.command]
        if key != f"{self.keys['cmd']}/{name}":
            return self._refuse("malformed", f"a {name} command sent to {key}")
        if name == "acquire":
            return self._acquire(cmd.client)
        if not self._authentic("command", cmd.client, cmd.seq, data):
            return CommandReply(False, self.mode, "not the lease holder's command")
        return self._command(name, now)

    def _acquire(self, client: int) -> CommandReply:
        if client == 0:
            return self._refuse("range", "client id 0 names no client")
        if self.holder != 0:
            return self._refuse("not_holder", f"the lease is held by {self.holder}")
        if client not in self.live_clients:
            return self._refuse("not_holder", "no liveliness token from this client yet")
        self.holder = client
        self._key = secrets.token_bytes(LEASE_KEY_SIZE)
        self._seq = dict.fromkeys(self.STREAMS, 0)
        if self.mode == IDLE:
            self.mode = STOPPED
        self._count("accepted")
        return CommandReply(True, self.mode, "acquired; enable to move", self._key)

    def _command(self, name: str, now: float) -> CommandReply:
        """An authenticated command of the holder."""
        if name == "release":
            self.backend.hold()
            self._end_lease()
            self.mode = IDLE
        elif name == "stop":
            self.backend.hold()
            self._drop_pending()
            self.mode = STOPPED
        elif name == "enable":
            if self.mode == FAULT:
                return self._refuse("not_enabled", "recover from the fault first")
            self.backend.hold()
            self._target_p, self._target_R = None, None
            self._last_target_t = now
            self.mode = READY
        elif name == "recover":
            if self.mode == FAULT:
                reason = self.backend.fault or "a fault"
                try:
                    self.backend.recover()
                except Exception as exc:  # the robot refused: stay in the fault, say why
                    return self._refuse("errors", f"recovery failed: {exc}")
                self.mode = STOPPED
                self._count("accepted")
                return CommandReply(True, self.mode, f"recovered from {reason}")
        elif name == "home":
            if self.mode not in ENABLED:
                return self._refuse("not_enabled", "enable first")
            p, R = self.backend.home_pose()
            self.backend.set_target(p, R)
            self._target_p, self._target_R = p.copy(), R.copy()
            self._last_target_t = now
            self.mode = TRACKING
        self._count("accepted")
        return CommandReply(True, self.mode, name)

    def _reset_query(self, data: bytes, key: str, now: float) -> CommandReply:
        msg = SceneResetMsg.decode(data)
        if not self._authentic("command", msg.client, msg.seq, data):
            return CommandReply(False, self.mode, "only the lease holder may reset the scene")
        if not self.backend.serves_scene:
            return self._refuse("range", "this node serves no simulated scene")
        if self.mode == FAULT:
            return self._refuse("not_enabled", "recover from the fault first")
        self.backend.reset(seed=msg.seed)
        self._drop_pending()
        self._target_p, self._target_R = None, None
        self.mode = STOPPED
        self._count("accepted")
        return CommandReply(True, self.mode, f"scene reset (seed {msg.seed}); enable to move")

    def _target_sample(self, sample) -> None:
        checked = self._check_target(sample.payload.to_bytes())
        if checked is not None:
            if self._pending is not None:
                self._count("rate")  # superseded before it could be applied
            self._pending = checked

    def _apply_pending(self, now: float) -> None:
        # The rate limit delays the newest target to the next free slot; it never loses it.
        if self._pending is not None and now - self._last_accept_t >= self._min_interval:
            p, R = self._pending
            self._pending = None
            if self.backend.set_target(p, R):
                self._count("accepted")
                self._target_p, self._target_R = p, R
                self._last_target_t = self._last_accept_t = now
                self.mode = TRACKING
            else:
                self._count("range")

    def _check_target(self, data: bytes):
        try:
            msg = TargetMsg.decode(data)
        except DecodeError as exc:
            self._count_refused(exc)
            return None
        if not self._authentic("target", msg.client, msg.seq, data):
            return None
        if self.mode not in ENABLED:
            self._count("not_enabled")
            return None
        p = np.asarray(msg.pos, float)
        x, y, z, w = msg.quat
        R = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
        ws = self.config.workspace
        if not ws.contains(p):
            self._count("workspace")
            return None
        p_meas, R_meas = self.backend.pose
        ref_p = p_meas if self._target_p is None else self._target_p
        ref_R = R_meas if self._target_R is None else self._target_R
        cfg = self.config
        if (
            np.linalg.norm(p - ref_p) > cfg.max_step_m
            or np.linalg.norm(pin.log3(R @ ref_R.T)) > cfg.max_step_rad
        ):
            self._count("step")
            return None
        if (
            np.linalg.norm(p - p_meas) > cfg.max_lead_m
            or np.linalg.norm(pin.log3(R @ R_meas.T)) > cfg.max_lead_rad
        ):
            self._count("lead")
            return None
        return p, R

    def _gripper_sample(self, sample) -> None:
        data = sample.payload.to_bytes()
        try:
            msg = GripperTargetMsg.decode(data)
        except DecodeError as exc:
            self._count_refused(exc)
            return
        if not self._authentic("gripper", msg.client, msg.seq, data):
            return
        if self.mode not in ENABLED:
            self._count("not_enabled")
            return
        self.backend.move_gripper(msg.width)
        self._count("accepted")

    def _timeouts(self, now: float) -> None:
        if self.mode not in ENABLED:
            return
        quiet_ms = (now - self._last_target_t) * 1e3
        if quiet_ms > self.config.stop_after_ms:
            self.backend.hold()
            self._drop_pending()
            self.mode = STOPPED
        elif quiet_ms > self.config.hold_after_ms and self.mode != HOLDING:
            self.backend.hold()
            self._target_p, self._target_R = None, None
            self.mode = HOLDING

    # -- outputs --

    def _publish_state(self, s) -> None:
        p, R = self.backend.pose
        self._state_seq += 1
        msg = ArmStateMsg(
            self.mode,
            self.holder,
            self._state_seq,
            float(s.time),
            tuple(float(v) for v in s.q),
            tuple(float(v) for v in s.dq),
            tuple(float(v) for v in self.backend.tau),
            tuple(float(v) for v in p),
            tuple(float(v) for v in rotation_to_quat_xyzw(R)),
            float(s.gripper_width),
            tuple(float(v) for v in s.tau_ext),
        )
        self._state_pub.put(msg.encode())
        scene = self.backend.scene_state() if self.backend.serves_scene else None
        if scene is not None:
            values, success = scene
            self._scene_pub.put(
                SceneStateMsg(
                    self._state_seq, float(s.time), success, tuple(float(v) for v in values)
                ).encode()
            )

    def _publish_status(self, now: float) -> None:
        self.counters["lost_cycles"] = self.backend.lost_cycles
        self._status_seq += 1
        msg = StatusMsg(
            self.mode,
            self.holder,
            self._status_seq,
            now,
            tuple(self.counters[k] for k in STATUS_COUNTERS),
        )
        self._status_pub.put(msg.encode())

    def close(self) -> None:
        for handle in (self._targets, self._gripper, self._commands, self._resets, self._leases):
            handle.undeclare()
        for pub in (self._state_pub, self._status_pub, self._scene_pub):
            pub.undeclare()
        self.backend.close()
