"""The FR3 rigid-body model for the controller: Pinocchio model + preallocated data.

The controller sees the 7-DOF arm; the fingers are locked (their mass is lumped into the hand),
which is what the real robot's model does too. The full 9-DOF model, fingers included, is
available for checks against the simulator.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from mori.control import kernels
from mori.description import fr3, fr3_urdf

ARM_DOF = 7


def load_full_model(urdf: Path | None = None) -> pin.Model:
    """The 9-DOF FR3 + hand model (arm joints, then the two finger joints), armature included."""
    model = pin.buildModelFromUrdf(str(urdf or fr3_urdf()))
    armature = np.zeros(model.nv)
    for i, name in enumerate(fr3.JOINT_NAMES):
        armature[model.joints[model.getJointId(name)].idx_v] = fr3.ARM_JOINTS[i].armature
    model.armature = armature
    return model


def load_arm_model(urdf: Path | None = None, finger_width: float = 0.0) -> pin.Model:
    """The 7-DOF arm model with the fingers locked at ``finger_width`` (total, m)."""
    full = load_full_model(urdf)
    q_lock = pin.neutral(full)
    lock_ids = []
    for name in fr3.FINGER_JOINT_NAMES:
        jid = full.getJointId(name)
        q_lock[full.joints[jid].idx_q] = 0.5 * finger_width
        lock_ids.append(jid)
    arm = pin.buildReducedModel(full, lock_ids, q_lock)
    arm.armature = np.array([j.armature for j in fr3.ARM_JOINTS])
    return arm


class Fr3Model:
    """Kinematics and dynamics of the arm at one state, recomputed in place by :meth:`update`.

    After ``update(q, dq)`` the attributes hold (all in the base frame):

    - ``p_tcp`` (3,) TCP position, m; ``R_tcp`` (3, 3) TCP orientation.
    - ``J`` (6, 7) TCP Jacobian, LOCAL_WORLD_ALIGNED: rows are [linear; angular] velocity.
    - ``M`` (7, 7) joint-space mass matrix with armature, kg m^2; ``Minv`` its inverse.
    - ``coriolis`` (7,) C(q, dq) dq, Nm (gravity is left out: the robot compensates it).
    - ``gravity`` (7,) g(q), Nm.
    """

    def __init__(self, urdf: Path | None = None, *, finger_width: float = 0.0) -> None:
        self.model = load_arm_model(urdf, finger_width)
        self.data = self.model.createData()
        if not self.model.existFrame(fr3.TCP_FRAME):
            raise ValueError(f"model has no frame {fr3.TCP_FRAME!r}")
        self.tcp_frame_id = self.model.getFrameId(fr3.TCP_FRAME)
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()
        data = self.data
        # Views into Pinocchio's data: they follow every update without a copy.
        pin.computeAllTerms(self.model, data, pin.neutral(self.model), np.zeros(ARM_DOF))
        pin.updateFramePlacement(self.model, data, self.tcp_frame_id)
        oMf = data.oMf[self.tcp_frame_id]
        self.p_tcp = oMf.translation
        self.R_tcp = oMf.rotation
        self.M = data.M
        self.gravity = data.g
        self._nle = data.nle
        self._joint_jacobians = data.J
        """(6, 7) world-frame Jacobian of the chain, filled by computeAllTerms."""
        self.J = np.zeros((6, ARM_DOF))
        self.Minv = np.eye(ARM_DOF)
        self.coriolis = np.zeros(ARM_DOF)
        kernels.warm_up()

    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Recompute every attribute at (q, dq).

        Three Pinocchio calls and one kernel: the TCP Jacobian shifted from the chain's
        world-frame Jacobian (as ``getFrameJacobian`` does, without allocating), M^-1 and
        C(q, dq) dq = nle - g.
        """
        model, data = self.model, self.data
        pin.computeAllTerms(model, data, q, dq)
        pin.updateFramePlacement(model, data, self.tcp_frame_id)
        kernels.arm_terms(
            self._joint_jacobians,
            self.p_tcp,
            pin.computeMinverse(model, data, q),
            self._nle,
            self.gravity,
            self.J,
            self.Minv,
            self.coriolis,
        )

    def arm_points(self, q: np.ndarray | None = None) -> np.ndarray:
        """(9, 3): the base, the seven joint origins and the TCP, base frame; at the last
        :meth:`update` (no computation), or at ``q`` on a separate data (the cache untouched).
        The arm drawn as a line through them."""
        data = self.data
        if q is not None:
            data = self.model.createData()
            pin.forwardKinematics(self.model, data, np.asarray(q, float))
            pin.updateFramePlacement(self.model, data, self.tcp_frame_id)
        joints = [data.oMi[i].translation for i in range(1, self.model.njoints)]
        return np.array([np.zeros(3), *joints, data.oMf[self.tcp_frame_id].translation])

    def tcp_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP (position, rotation) at q, computed on a separate data (the cache is untouched)."""
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, q)
        oMf = data.oMf[self.tcp_frame_id]
        return oMf.translation.copy(), oMf.rotation.copy()
