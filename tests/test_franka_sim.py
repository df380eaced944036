"""`mori node --backend franka` against the real libfranka protocol, two peers:

- franka-sim, a MuJoCo server of the FR3's network protocol that enforces its communication and
  motion limits and raises its reflexes (it pins numpy 1.26 and mujoco < 3.3);
- franky-sim, a permissive one (no limits; it reports tau_J with gravity and the hand's TCP as
  O_T_EE, where franka-sim reports neither): the node must not depend on either quirk.

Each lives in its own virtual environment, found at $MORI_FRANKA_SIM_PYTHON or
.franka-sim-venv/bin/python and $MORI_FRANKY_SIM or .franky-sim-venv/bin/franky-sim (`.ci/run`
creates them from PyPI); without one, or without pylibfranka here, its tests are skipped and say
why. libfranka always uses port 1337, so the tests share one server at a time.
"""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mori.description import fr3_mjcf
from mori.drivers.gripper import FrankaHandGripper
from mori.net.codec import REFUSALS, STATUS_COUNTERS
from mori.net.zenoh_session import free_port, open_session
from mori.node.arm_client import ZenohArm
from mori.node.franka_backend import FrankaBackend

ROOT = Path(__file__).resolve().parents[1]
FRANKA_SIM = Path(os.environ.get("MORI_FRANKA_SIM_PYTHON", ROOT / ".franka-sim-venv/bin/python"))
FRANKY_SIM = Path(os.environ.get("MORI_FRANKY_SIM", ROOT / ".franky-sim-venv/bin/franky-sim"))

# One server on the fixed libfranka port; and the 1 kHz loops run with the machine to themselves.
pytestmark = [pytest.mark.xdist_group("franka-sim"), pytest.mark.realtime]


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _raised_priority() -> None:
    # Like the node, the simulated robot keeps its 1 kHz under the other tests' load where
    # the machine allows it (CI runs as root; elsewhere this is a no-op).
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
    except OSError:
        pass


def _start(name: str) -> subprocess.Popen:
    if name == "franka-sim":
        if not FRANKA_SIM.exists():
            pytest.skip(f"franka-sim is not installed at {FRANKA_SIM}")
        cmd = [str(FRANKA_SIM), str(ROOT / "tests/peers/franka_sim_server.py"), "1337", "--gripper"]
        ready = "ready"
    else:
        if not FRANKY_SIM.exists():
            pytest.skip(f"franky-sim is not installed at {FRANKY_SIM}")
        cmd = [str(FRANKY_SIM), "-s", "mujoco", "--hostname", "127.0.0.1"]
        ready = "Connect to the server"
    env = {**os.environ, "FR3_MJCF": str(fr3_mjcf())}
    proc = subprocess.Popen(
        cmd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=_raised_priority,
    )
    # It announces itself within seconds (or exits: the loop ends at end of output).
    if not any(ready in line for line in proc.stdout):
        _stop(proc)
        pytest.skip(f"{name} did not start")
    # Keep its output flowing (a full pipe would block the server).
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    time.sleep(1.0)  # it announces itself before it listens
    return proc


@pytest.fixture(scope="module", params=["franka-sim", "franky-sim"])
def peer(request, machine_alone):
    # machine_alone before the peer starts: module fixtures are set up before the autouse one
    # that would otherwise take the machine, so the peer ran beside other tests.
    pytest.importorskip("pylibfranka", reason="pylibfranka is not installed (mori[franka])")
    proc = _start(request.param)
    yield request.param
    _stop(proc)


@pytest.fixture
def node(peer):
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-P", "-m", "mori.tools.cli", "node", "--backend", "franka",
         "--robot-ip", "127.0.0.1", "--port", str(port),
         "--gripper", "franka" if peer == "franka-sim" else "none"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    line = proc.stdout.readline()
    assert "serving" in line, proc.stderr.read()
    yield proc, port
    _stop(proc)


@contextlib.contextmanager
def _enabled_arm(port):
    """A client of the node on ``port`` holding its lease, the arm enabled."""
    session = open_session(connect=port)
    arm = ZenohArm(session)
    try:
        arm.wait_state(10)
        assert arm.acquire().ok and arm.command("enable").ok
        yield arm
    finally:
        arm.close()
        session.close()


def _fresh(arm):
    """The arm's state as it is now, not as the last poll left it (states come at ~70 Hz)."""
    time.sleep(0.1)
    return arm.poll()


def _fault_reason(arm) -> str:
    """Why the node is in a fault (its recover reply names the robot's reason)."""
    return arm.command("recover", timeout_s=10.0).text if arm.mode == "fault" else arm.mode


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


STARVED_SHARE = 0.01
"""The share of the robot's cycles the node may miss in a measurement.

Each missed cycle the robot holds the last torque, and the impedance loop, its damping a
cycle late, rings. On this 2-core VM with the test's processes throttled by a cgroup quota
(counts from the robot's success rate; on the machine alone none in a circle, 2.4 mm, and
none in the move after the stall):

- 0.7 of a CPU: 276 of ~11,000 cycles missed in the circle, largest error 2.5 mm; 22 of ~700
  in the move after the stall, 3 mm off;
- 0.5 of a CPU: 907 and 938 missed in two circles, 3.0 and 2.5 cm; 17 of ~700 in the move
  after the stall, 6.4 mm past its target (CI's failures, on a machine twice as slow as this
  one: 2.8 cm and 6.4 mm).

The error follows how the misses bunch more than how many there are, so above this share a
result out of bounds is the machine's, not the node's: measured once more (the circle) or
skipped with the count, never passed. At or below it the bounds must hold."""


NODE_CPU_PER_CYCLE = 0.6e-3
"""The CPU time the node's process may use per robot cycle it answers, s. Measured 0.18-0.20
ms in a circle on this VM (both peers, three training runs on the cores; 0.18 ms under a
0.5-CPU quota as well). CPU time, unlike the cycles missed, is the node's own whatever the
machine does, so a node grown too slow for the 1 kHz loop fails here rather than hiding
behind the skip for a starved machine (a 0.7 ms busy wait added to each tick: 0.64 and 0.69
ms, 1.5% and 1.9% of the cycles missed). 0.6 ms leaves a CPU twice as slow as this one its
margin."""


def _cycles(seconds: float) -> float:
    """The robot's cycles in ``seconds`` (it runs at 1 kHz whether the node keeps up or not)."""
    return seconds / FrankaBackend.dt


def _starved(lost: int, seconds: float) -> bool:
    return lost > STARVED_SHARE * _cycles(seconds)


def _cpu_seconds(pid: int) -> float:
    """The CPU time a process has used, all its threads, user and system, s (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _counters(arm) -> dict[str, int]:
    """The node's counters from the next status received (waiting no longer than that: the
    node holds after 200 ms without a target)."""
    seq = arm.status.seq if arm.status is not None else -1
    _wait(lambda: arm.poll() is not None and arm.status is not None and arm.status.seq > seq)
    return dict(zip(STATUS_COUNTERS, arm.status.counters, strict=True))


def _lost_cycles(arm) -> int:
    """The node's count of missed robot cycles, from the next status received."""
    return _counters(arm)["lost_cycles"]


@dataclass(frozen=True)
class Circle:
    mode: str
    """The node's mode at the end."""
    t: float
    """When it ended, s."""
    errors: list[float]
    """Tracking errors after the first 1 s, m."""
    lost: int
    """Robot cycles the node missed meanwhile."""
    seconds: float
    """How long that was."""
    node_cpu: float
    """CPU time the node's process used meanwhile, s."""
    send_gap: float
    """The longest time between two of the client's targets, s (the node holds after 0.2 s)."""
    refused: dict[str, int]
    """The node's refusals meanwhile, by reason (none zero)."""
    robot_seconds: float
    """The robot's own clock meanwhile, s. Reported, not judged: a simulated robot runs behind
    wall time even on a machine left to it (franka-sim 0.59-0.68 of it in a circle, franky-sim
    0.81-0.82, on the 2-core development VM), so no share of it marks a starved one."""

    @property
    def cpu_per_cycle(self) -> float:
        """The node's CPU time per robot cycle it answered, s."""
        return self.node_cpu / max(1.0, _cycles(self.seconds) - self.lost)

    @property
    def max_error(self) -> float:
        return float(np.max(self.errors)) if self.errors else np.inf

    def __str__(self) -> str:
        error = f"largest error {self.max_error:.4f} m" if self.errors else "no error measured"
        return (
            f"{self.lost} robot cycles missed in {self.seconds:.1f} s, node CPU "
            f"{self.cpu_per_cycle * 1e3:.2f} ms per cycle, client's longest gap "
            f"{self.send_gap * 1e3:.0f} ms, robot clock {self.robot_seconds:.1f} s ({self.mode}, "
            f"{error}, refused {self.refused})"
        )

    @property
    def late_delivery(self) -> bool:
        """The node held with every target that reached it accepted, or superseded by a later
        one delivered with it (``rate``): the client sent within 150 ms, so 200 ms passed
        between two deliveries on loopback, the Zenoh threads of one side descheduled that
        long. A target the node refused for its own reasons (step, lead, workspace) is not."""
        return self.mode == "holding" and set(self.refused) <= {"rate"}

    @property
    def starved(self) -> bool:
        """The machine, not the node, broke the loop: it took the node's CPU (robot cycles
        lost), or the client's, past the node's hold timeout (then holding is right), or
        delayed the targets on the way that long."""
        return _starved(self.lost, self.seconds) or self.send_gap > 0.15 or self.late_delivery

    @property
    def node_result(self) -> bool:
        """A result the node alone answers for: tracked within 1 cm, or failed unstarved."""
        if self.mode == "tracking" and self.max_error < 0.01:
            return True
        return not self.starved


def _track_circle(arm, node_pid: int, start: np.ndarray) -> Circle:
    """One period (10 s) of a 4 cm circle in the y-z plane at 0.1 Hz, targets at 50 Hz, from
    ``start`` (the TCP position, base frame; the arm is brought there first).

    The circle advances per target sent, not by the clock: a client scheduled late sends the
    next point of the circle, not a jump (the node's tracking is what is measured)."""
    _fresh(arm)
    p_now, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
    p0 = start
    approach = iter(np.linspace(p_now, p0, 1 + int(np.linalg.norm(p0 - p_now) / 1e-3)))

    def tracking() -> bool:  # the node tracks from its first target (after a recovery, later)
        arm.send_target(next(approach, p0), q0)  # back to the start at 5 cm/s
        time.sleep(0.02)
        arm.poll()
        return arm.mode == "tracking" and np.linalg.norm(arm.tcp_pos - p0) < 3e-3

    _wait(tracking, timeout=10.0)
    before, t0, cpu0 = _counters(arm), time.monotonic(), _cpu_seconds(node_pid)
    robot_t0 = arm.state.time
    errors, send_gap, sent_at = [], 0.0, time.monotonic()
    for k in range(550):
        t = 0.02 * k
        w = 2 * np.pi * 0.1 * t
        target = p0 + 0.04 * np.array([0.0, np.sin(w), 1.0 - np.cos(w)])
        arm.send_target(target, q0)
        send_gap, sent_at = max(send_gap, time.monotonic() - sent_at), time.monotonic()
        time.sleep(0.02)
        arm.poll()
        if t > 1.0:
            errors.append(np.linalg.norm(arm.tcp_pos - target))
        if arm.mode != "tracking":
            break
    after = _counters(arm)
    cpu = _cpu_seconds(node_pid) - cpu0
    lost = after["lost_cycles"] - before["lost_cycles"]
    refused = {k: after[k] - before[k] for k in REFUSALS if after[k] > before[k]}
    seconds, robot_seconds = time.monotonic() - t0, arm.state.time - robot_t0
    return Circle(arm.mode, t, errors, lost, seconds, cpu, send_gap, refused, robot_seconds)


CIRCLES = 3
"""Circles the tracking test may run: one the machine broke is measured once more."""


def test_the_node_tracks_a_target_sequence_without_a_reflex(node):
    proc, port = node
    with _enabled_arm(port) as arm:
        # Every circle starts where the first did: one a reflex cut short left the arm up to
        # 8 cm higher, and a circle from there rose out of the node's workspace box (CI's
        # failure: holding at 4.7 s, 10 targets refused for the workspace).
        _fresh(arm)
        start = arm.tcp_pos.copy()
        broken = []  # the circles the machine broke, as they ended
        for _ in range(CIRCLES):
            c = _track_circle(arm, proc.pid, start)
            if c.mode == "fault":
                # 20 command cycles lost in a row: on this 2-core VM the three Python processes
                # of the loop (server, node, client) are sometimes descheduled that long. (In
                # nearly every first circle until f77128e it was the node's own garbage
                # collector, 80 ms: docs/arm-node.md.)
                reason = _fault_reason(arm)
                assert "communication_constraints_violation" in reason, (
                    f"the node left tracking at {c.t:.1f} s: {reason}; {c}"
                )
                assert arm.command("enable").ok
            elif c.node_result:
                break
            broken.append(str(c))
            warnings.warn(f"circle {len(broken)}: {c}; tracking once more", stacklevel=1)
        assert c.cpu_per_cycle < NODE_CPU_PER_CYCLE, f"the node is too slow: {c}"
        if c.mode == "fault" or not c.node_result:  # a fault here is the machine's (above)
            pytest.skip(f"this machine took the loop's CPU {CIRCLES} times: {broken}")
        assert c.mode == "tracking", (
            f"the node left tracking at {c.t:.1f} s: {_fault_reason(arm)}; {c}; "
            f"circles the machine broke before: {broken}"
        )
        assert arm.status.counter("accepted") > 400
        # Tracking lags a moving target by tens of ms; it stays within 1 cm.
        assert c.max_error < 0.01, f"tracking error over 1 cm: {c}"


def test_a_stalled_loop_raises_the_reflex_and_the_node_recovers(peer, node):
    if peer != "franka-sim":
        pytest.skip(f"{peer} enforces no communication limits: a stall raises no reflex")
    proc, port = node
    with _enabled_arm(port) as arm:
        # Freeze the node's process for 0.3 s: hundreds of lost command cycles.
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGCONT)
        _wait(lambda: arm.poll() and arm.mode == "fault")
        assert not arm.command("enable").ok  # recover first
        reply = arm.command("recover", timeout_s=10.0)
        assert reply.ok and "communication_constraints_violation" in reply.text, reply.text
        assert arm.command("enable").ok
        for attempt in (1, 2):
            _fresh(arm)  # the arm may have settled while the node was in the fault
            p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat
            lost1, t1 = _lost_cycles(arm), time.monotonic()
            for k in range(35):  # moving again: 2.5 cm along x, then holding the end target
                arm.send_target(p0 + [0.001 * min(k + 1, 25), 0, 0], q0)
                time.sleep(0.02)
            # The target's stream goes on until the mode is read: the node holds 0.2 s after
            # the last one, and a loaded machine can take that long between two calls here.
            arm.send_target(p0 + [0.025, 0, 0], q0)
            arm.poll()
            if arm.mode != "fault":
                break
            # A second reflex while moving: on this 2-core VM the loop's processes are
            # sometimes descheduled 20 cycles in a row (see the circle above); recover and
            # move once more, and only a reflex of another kind, or two, is not the node's.
            reason = _fault_reason(arm)
            assert "communication_constraints_violation" in reason, reason
            assert arm.command("enable").ok
            if attempt == 2:
                pytest.skip(f"this machine took the loop's CPU twice after the recovery: {reason}")
        assert arm.mode == "tracking", _fault_reason(arm)
        moved, lost = arm.tcp_pos - p0, _lost_cycles(arm) - lost1
        seconds = time.monotonic() - t1
        if not np.allclose(moved, [0.025, 0, 0], atol=0.004) and _starved(lost, seconds):
            pytest.skip(
                f"this machine took the loop's CPU: {lost} robot cycles missed in {seconds:.1f} s "
                f"(moved {moved} m)"
            )
        np.testing.assert_allclose(moved, [0.025, 0, 0], atol=0.004)


def test_a_short_freeze_is_counted_as_missed_cycles_without_a_reflex(peer, node):
    if peer != "franka-sim":
        pytest.skip(f"{peer} enforces no communication limits: nothing to stay under")
    proc, port = node
    with _enabled_arm(port) as arm:
        lost0, t0 = _lost_cycles(arm), time.monotonic()
        # Freeze the node's process for 8 ms: fewer cycles than the 20 in a row of the reflex.
        os.kill(proc.pid, signal.SIGSTOP)
        frozen_from = time.monotonic()
        time.sleep(0.008)
        frozen_s = time.monotonic() - frozen_from
        os.kill(proc.pid, signal.SIGCONT)
        lost = _lost_cycles(arm) - lost0
        window_s = time.monotonic() - t0
        if arm.mode == "fault":  # this process was descheduled between the two signals
            reason = _fault_reason(arm)
            assert "communication_constraints_violation" in reason, reason
            pytest.skip(
                f"the freeze outlasted 20 cycles: {frozen_s * 1e3:.1f} ms "
                f"({lost} counted before the reflex)"
            )
        # 8 ms frozen: the robot's success rate saw 6-7 of its cycles go unanswered (its own
        # clock runs a little behind wall time), measured 6, 6, 6, 7 with three training runs
        # on the cores and 7, 7 without. The count is a total, not a run: on a loaded machine
        # the cycles lost around the freeze add to it (23 once in CI, with no reflex), so the
        # bound above is the robot's 1 kHz clock over the whole window, not the reflex's 20.
        assert lost >= 4, f"{lost} cycles counted for a {frozen_s * 1e3:.1f} ms freeze"
        assert lost <= 1000 * window_s + 2, (lost, window_s)


def test_the_node_drives_the_franka_hand(peer, node):
    if peer != "franka-sim":
        pytest.skip(f"the hand is served by franka-sim's gripper server, not {peer}'s")
    _, port = node
    with _enabled_arm(port) as arm:
        _fresh(arm)
        p0, q0 = arm.tcp_pos.copy(), arm.state.tcp_quat

        def width_reaches(width):  # the arm is told to stay put meanwhile (or it would stop)
            arm.send_target(p0, q0)
            return arm.poll() and abs(arm.state.gripper_width - width) < 2e-3

        arm.move_gripper(0.03)  # opening (or narrowing) is a move
        _wait(lambda: width_reaches(0.03), timeout=15.0)
        arm.move_gripper(0.0)  # closing is a grasp; on nothing it closes fully
        _wait(lambda: width_reaches(0.0), timeout=15.0)
        assert arm.mode == "tracking", _fault_reason(arm)


def _settle(hand, width, seconds=15.0):
    """The hand's state once it reports ``width`` (within 1 mm) and no running command."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        state = hand.state()
        if not state.busy and abs(state.width - width) < 1e-3:
            return state
        time.sleep(0.05)
    return hand.state()


def test_the_franka_hand_moves_and_grasps_without_blocking_the_caller(peer):
    if peer != "franka-sim":
        pytest.skip(f"the hand is tested against franka-sim's gripper server, not {peer}'s")
    hand = FrankaHandGripper("127.0.0.1")
    try:
        t0 = time.monotonic()
        hand.move(0.03, speed=0.1)
        # The blocking libfranka call runs in a child: the call returns long before the move
        # (from 0 or 8 cm to 3 cm at 0.1 m/s, 0.3-0.5 s) ends; 10 ms was once exceeded with
        # the 2 cores loaded.
        assert time.monotonic() - t0 < 0.1
        state = _settle(hand, 0.03)
        assert state.width == pytest.approx(0.03, abs=1e-3) and state.error is None
        hand.grasp(0.0, speed=0.05, force=20.0)
        state = _settle(hand, 0.0)
        assert state.width == pytest.approx(0.0, abs=1e-3) and state.grasped
    finally:
        hand.close()
