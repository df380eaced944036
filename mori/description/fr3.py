"""The FR3 + Franka Hand parameter table: the one source of both shipped model files.

Numbers are the manufacturer's published parameters (franka_description, the FCI joint-limit
tables, libfranka's rate limiting) as collected in ``shared/fr3.md``. The MJCF for MuJoCo and the
URDF for Pinocchio are written from this table by :mod:`mori.description.writers`, so the
simulator and the controller cannot drift apart.

This module is the bottom layer of the package: it imports only numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PREFIX = "fr3_"
"""Name prefix of every joint, body and frame (franka-sim reads it off ``fr3_joint1``)."""


@dataclass(frozen=True)
class Inertial:
    """Rigid-body inertia about the centre of mass, in the link frame."""

    mass: float
    """kg"""
    com: tuple[float, float, float]
    """Centre of mass in the link frame, m."""
    inertia: tuple[float, float, float, float, float, float]
    """(Ixx, Iyy, Izz, Ixy, Ixz, Iyz) about the CoM, kg m^2."""


@dataclass(frozen=True)
class Capsule:
    """A collision capsule between two points of the link frame."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class Link:
    name: str
    inertial: Inertial
    capsules: tuple[Capsule, ...] = ()


@dataclass(frozen=True)
class ArmJoint:
    """A revolute arm joint about its local z axis, placed in the parent link frame."""

    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    q_min: float
    q_max: float
    dq_max: float
    tau_max: float
    armature: float
    damping: float
    frictionloss: float


PI = float(np.pi)

LINKS: tuple[Link, ...] = (
    Link(
        "link0",
        Inertial(2.3966, (-0.0172, 0.0004, 0.0745), (0.009, 0.0115, 0.0085, 0.0, 0.002, 0.0)),
        (Capsule((-0.02, 0.0, 0.03), (-0.02, 0.0, 0.14), 0.08),),
    ),
    Link(
        "link1",
        Inertial(
            2.9274653454,
            (0.0000004128, -0.0181251324, -0.0386035970),
            (0.0239273165, 0.0224821613, 0.0063500983, 0.0000133179, -0.0001140477, -0.0019950321),
        ),
        (Capsule((0.0, 0.0, -0.19), (0.0, 0.0, -0.03), 0.06),),
    ),
    Link(
        "link2",
        Inertial(
            2.9355370338,
            (0.0031828864, -0.0743221644, 0.0088146084),
            (0.0419389463, 0.0251451489, 0.0617021447, 0.0002025733, 0.0040777842, -0.0042252158),
        ),
        (Capsule((0.0, -0.03, 0.0), (0.0, -0.22, 0.0), 0.06),),
    ),
    Link(
        "link3",
        Inertial(
            2.2449013699,
            (0.0407015686, -0.0048200565, -0.0289730823),
            (0.0241014255, 0.0197405327, 0.0190444945, 0.0024046946, -0.0028562693, -0.0021042127),
        ),
        (Capsule((0.0, 0.0, -0.10), (0.0825, 0.0, -0.02), 0.055),),
    ),
    Link(
        "link4",
        Inertial(
            2.6155955791,
            (-0.0459100965, 0.0630492960, -0.0085187868),
            (0.0345299832, 0.0288816219, 0.0412547117, 0.0132255227, 0.0101514300, -0.0009762834),
        ),
        (Capsule((0.0, 0.0, 0.02), (-0.0825, 0.10, 0.0), 0.055),),
    ),
    Link(
        "link5",
        Inertial(
            2.3271207594,
            (-0.0016039605, 0.0292536262, -0.0972965990),
            (0.0516102785, 0.0478772971, 0.0164236256, -0.0057151734, -0.0035673168, 0.0106739851),
        ),
        (Capsule((0.0, 0.03, -0.23), (0.0, 0.07, -0.06), 0.05),),
    ),
    Link(
        "link6",
        Inertial(
            1.8170376524,
            (0.0597131221, -0.0410294666, -0.0101692726),
            (0.0054123336, 0.0140583295, 0.0160808179, 0.0061934564, 0.0014219289, -0.0013140754),
        ),
        (Capsule((0.0, 0.0, -0.02), (0.088, 0.0, 0.0), 0.05),),
    ),
    Link(
        "link7",
        Inertial(
            0.6271432862,
            (0.0045225817, 0.0086261921, -0.0161633251),
            (0.0002109239, 0.0001771857, 0.0000599319, -0.0000243330, 0.0000456448, 0.0000874407),
        ),
        (Capsule((0.0, 0.0, -0.01), (0.0, 0.0, 0.07), 0.045),),
    ),
)

_ARMATURE = (0.195, 0.195, 0.195, 0.195, 0.074, 0.074, 0.074)
_FRICTIONLOSS = (1.137, 0.763, 0.44, 0.248, 0.248, 0.248, 0.248)

_JOINT_ORIGINS = (
    ((0.0, 0.0, 0.333), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-PI / 2, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (PI / 2, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (PI / 2, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (-PI / 2, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (PI / 2, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (PI / 2, 0.0, 0.0)),
)

Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
"""Lower joint position limits the robot enforces, rad."""
Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
"""Upper joint position limits the robot enforces, rad."""
DQ_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
"""Joint velocity limits, rad/s."""
DDQ_MAX = np.full(7, 10.0)
"""Joint acceleration limits, rad/s^2."""
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
"""Joint torque limits, Nm."""
DTAU_MAX = np.full(7, 1000.0)
"""Joint torque-rate limits, Nm/s (the robot's reflex threshold)."""

# Position-dependent velocity limit (fr3.md): dq_up(q) = min(dq_max, max(0, -c + sqrt(k (a - q)))).
DQ_LIMIT_C = np.array([0.30, 0.20, 0.20, 0.30, 0.35, 0.35, 0.35])
DQ_LIMIT_K = np.array([12.0, 5.17, 7.00, 8.00, 34.0, 11.0, 34.0])
DQ_LIMIT_A_UPPER = np.array([2.7501, 1.7918, 2.9065, -0.1458, 2.8101, 4.5205, 3.0196])
DQ_LIMIT_A_LOWER = -np.array([2.7501, 1.7918, 2.9065, 3.0481, 2.8101, -0.54092, 3.0196])

ARM_JOINTS: tuple[ArmJoint, ...] = tuple(
    ArmJoint(
        xyz=xyz,
        rpy=rpy,
        q_min=float(Q_MIN[i]),
        q_max=float(Q_MAX[i]),
        dq_max=float(DQ_MAX[i]),
        tau_max=float(TAU_MAX[i]),
        armature=_ARMATURE[i],
        damping=0.21,
        frictionloss=_FRICTIONLOSS[i],
    )
    for i, (xyz, rpy) in enumerate(_JOINT_ORIGINS)
)

FLANGE_Z = 0.107
"""link7 -> flange (link8) offset along z, m."""
HAND_YAW = -PI / 4
"""Franka Hand mounting yaw about the flange z axis, rad."""
TCP_Z = 0.1034
"""Hand -> TCP offset along z, m."""
FINGER_Z = 0.0584
"""Hand -> finger joint origin along z, m."""
FINGER_RANGE = (0.0, 0.04)
"""Travel of each finger, m (total width 0 .. 0.08 m)."""
GRIPPER_MAX_WIDTH = 0.08
"""m"""
GRIPPER_MAX_SPEED = 0.1
"""m/s, of the total width."""
GRIPPER_FORCE = 70.0
"""Continuous grasp force of the Franka Hand, N."""

HAND = Link(
    "hand",
    Inertial(
        0.6544, (-0.0000376, 0.0119128, 0.0207260), (0.00186, 0.0003, 0.00174, 0, 0, -0.00002)
    ),
)
FINGER_INERTIAL = Inertial(
    0.0291, (0.0, 0.01528, 0.02197), (8.49e-6, 8.53e-6, 1.77e-6, 0, 0, -1.06e-6)
)

HAND_BOX_HALF = (0.025, 0.095, 0.03)
"""Half sizes of the hand's collision box, m, centred at z = HAND_BOX_Z."""
HAND_BOX_Z = 0.03
FINGER_PAD_HALF = (0.009, 0.004, 0.011)
"""Half sizes of a finger pad box, m; its inner face is at the finger joint's origin plane."""
FINGER_PAD_Z = 0.045
"""Pad centre along the finger z axis, m (puts the pad centre at the TCP height)."""

Q_HOME = np.array([0.0, -PI / 4, 0.0, -3 * PI / 4, 0.0, PI / 2, PI / 4])
"""The check pose of fr3.md and the default home configuration, rad."""
TCP_AT_HOME = np.array([0.3069, 0.0, 0.4869])
"""TCP position at Q_HOME in the base frame (fr3.md), m."""

JOINT_NAMES = tuple(f"{PREFIX}joint{i + 1}" for i in range(7))
FINGER_JOINT_NAMES = (f"{PREFIX}finger_joint1", f"{PREFIX}finger_joint2")
TCP_FRAME = f"{PREFIX}hand_tcp"
