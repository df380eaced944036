"""Grippers behind one asynchronous interface: the CANopen CiA 402 gripper against a simulated
drive on python-can's virtual bus, and the simulated Franka Hand."""

import time
import uuid

import canopen
import numpy as np
import pytest
from cia402_device import ENABLED, SimulatedCia402Drive

from mori.drivers.gripper import (
    CW_ENABLE,
    CW_NEW_SETPOINT,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    Cia402Config,
    Cia402Gripper,
    SimGripper,
)
from mori.drivers.mujoco_driver import MujocoDriver
from mori.drivers.mujoco_scene import build_scene
from mori.errors import ConfigError


@pytest.fixture
def cia402():
    channel = f"mori-{uuid.uuid4().hex[:8]}"  # a private virtual bus
    drive = SimulatedCia402Drive(channel, node_id=3, position=80_000)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    gripper = Cia402Gripper(network, Cia402Config(node_id=3))
    yield drive, gripper
    gripper.close()
    network.disconnect()
    drive.close()


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


def test_the_cia402_gripper_enables_the_drive_and_moves_in_profile_position_mode(cia402):
    drive, gripper = cia402
    assert drive.state == ENABLED and drive.mode == 1
    assert drive.controlwords[:3] == [CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE]
    assert gripper.state().width == pytest.approx(0.08)
    t0 = time.monotonic()
    gripper.move(0.05, speed=0.1)
    assert time.monotonic() - t0 < 0.005  # asynchronous: the caller's loop never waits
    assert gripper.state().busy
    _wait(lambda: not gripper.state().busy)
    s = gripper.state()
    assert s.width == pytest.approx(0.05, abs=1e-5) and s.error is None and not s.grasped
    # The setpoint was taken on a rising new-setpoint bit at the commanded profile velocity.
    assert drive.velocity == 100_000 and drive.target == 50_000
    assert drive.controlwords[-2:] == [CW_ENABLE | CW_NEW_SETPOINT, CW_ENABLE]
    # 3 cm at 0.1 m/s: about 0.3 s of motion.
    assert drive.position == pytest.approx(50_000, abs=1)


def test_a_grasp_stalls_on_the_object_and_holds_it(cia402):
    drive, gripper = cia402
    drive.object_counts = 40_000  # a 4 cm object between the fingers
    gripper.grasp(0.0, speed=0.1)
    _wait(lambda: not gripper.state().busy)
    s = gripper.state()
    assert s.grasped and s.width == pytest.approx(0.04, abs=1e-4) and s.error is None


def test_a_newer_command_supersedes_a_queued_one_and_bad_commands_are_refused(cia402):
    _, gripper = cia402
    gripper.move(0.02, speed=0.05)
    gripper.move(0.07, speed=0.05)  # queued behind the first, replacing any not yet started
    _wait(lambda: not gripper.state().busy)
    assert gripper.state().width == pytest.approx(0.07, abs=1e-5)
    for width, speed in ((-0.01, 0.1), (0.09, 0.1), (0.04, 0.0), (np.nan, 0.1)):
        with pytest.raises(ConfigError):
            gripper.move(width, speed)


def test_the_simulated_hand_behind_the_same_interface():
    driver = MujocoDriver(build_scene())
    hand = SimGripper(driver)
    hand.move(0.03, speed=0.1)
    for _ in range(1500):
        driver.write(np.zeros(7))
    assert hand.state().width == pytest.approx(0.03, abs=2e-3)
    driver.close()


def test_the_node_builds_its_canopen_gripper_from_the_command_line():
    from mori.tools.cli import build_parser, node_canopen_gripper

    channel = f"mori-{uuid.uuid4().hex[:8]}"
    drive = SimulatedCia402Drive(channel, node_id=5, position=80_000)
    args = build_parser().parse_args(
        ["node", "--backend", "franka", "--gripper", "canopen", "--can-interface", "virtual",
         "--can-channel", channel, "--can-node", "5"]
    )  # fmt: skip
    gripper = node_canopen_gripper(args)
    try:
        assert drive.state == ENABLED
        gripper.move(0.06, speed=0.1)
        _wait(lambda: not gripper.state().busy)
        assert gripper.state().width == pytest.approx(0.06, abs=1e-5) and drive.target == 60_000
    finally:
        gripper.close()
        drive.close()
    # The network went with the gripper; a drive that never answers is a one-line error.
    assert gripper._own_network is None
    args.can_node = 9
    with pytest.raises(ConfigError, match="--gripper none"):
        node_canopen_gripper(args)
