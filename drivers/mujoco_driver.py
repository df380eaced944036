"""The simulated FR3: MuJoCo physics at 1 kHz behind the :class:`Driver` interface.

Like the real robot, the simulator compensates gravity itself (``gravcomp`` on every moving
body), so the controller that runs here runs unchanged on the arm. Gripper commands set a target
that the finger servos approach at the commanded speed, a little every physics step: they never
block the loop.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from mori.description import fr3
from mori.drivers import sim_kernels
from mori.drivers.base import Driver, RobotState
from mori.drivers.mujoco_scene import SceneAddition, build_scene
from mori.errors import DriverError

_CONTACT_TYPES = (
    mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS,
    mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL,
    mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC,
)
# The contact constraint types are the last three of the enum: one comparison selects them.
_FIRST_CONTACT_TYPE = min(int(t) for t in _CONTACT_TYPES)
if sorted(int(t) for t in _CONTACT_TYPES) != list(
    range(_FIRST_CONTACT_TYPE, _FIRST_CONTACT_TYPE + 3)
):
    raise ImportError("unexpected mjtConstraint numbering in this MuJoCo version")


class MujocoDriver(Driver):
    """FR3 + Franka Hand in a MuJoCo scene, stepped one control period per :meth:`write`."""

    def __init__(
        self,
        model: mujoco.MjModel | None = None,
        *,
        additions: Sequence[SceneAddition] = (),
        q0: np.ndarray | None = None,
        gripper_width0: float = fr3.GRIPPER_MAX_WIDTH,
        substeps: int = 1,
    ) -> None:
        self.model = model if model is not None else build_scene(additions)
        self.data = mujoco.MjData(self.model)
        self.substeps = int(substeps)
        self.dt = self.model.opt.timestep * self.substeps
        m = self.model

        def joint(name: str) -> int:
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise DriverError(f"scene has no joint {name!r}")
            return jid

        def actuator(name: str) -> int:
            aid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            if aid < 0:
                raise DriverError(f"scene has no actuator {name!r}")
            return aid

        arm = [joint(n) for n in fr3.JOINT_NAMES]
        self._arm_joint_ids = frozenset(arm)
        fingers = [joint(n) for n in fr3.FINGER_JOINT_NAMES]
        self._qadr = np.array([m.jnt_qposadr[j] for j in arm])
        self._vadr = np.array([m.jnt_dofadr[j] for j in arm])
        self._finger_qadr = np.array([m.jnt_qposadr[j] for j in fingers])
        self._finger_vadr = np.array([m.jnt_dofadr[j] for j in fingers])
        self._arm_act = np.array([actuator(n) for n in fr3.JOINT_NAMES])
        self._finger_act = np.array([actuator(n) for n in fr3.FINGER_JOINT_NAMES])
        if not np.array_equal(self._arm_act, np.arange(self._arm_act[0], self._arm_act[0] + 7)):
            raise DriverError("arm actuators must be contiguous")
        self._arm_ctrl = slice(int(self._arm_act[0]), int(self._arm_act[0]) + 7)
        self.tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, fr3.TCP_FRAME)
        self._state = RobotState()
        self._finger_target = 0.5 * gripper_width0
        self._finger_speed = 0.5 * fr3.GRIPPER_MAX_SPEED
        self._qfrc_contact = np.zeros(m.nv)
        self._tau_ext_stale = True
        self._bind_views()
        sim_kernels.warm_up()
        self.refused_torques = 0
        self._closed = False
        self.reset(q0 if q0 is not None else fr3.Q_HOME, gripper_width0)

    def reset(self, q: np.ndarray, gripper_width: float = fr3.GRIPPER_MAX_WIDTH) -> None:
        """Put the arm at rest at q with the fingers at ``gripper_width``; the scene's objects go
        back to their initial poses."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._qadr] = q
        half = float(np.clip(0.5 * gripper_width, *fr3.FINGER_RANGE))
        d.qpos[self._finger_qadr] = half
        d.ctrl[self._finger_act] = half
        self._finger_target = half
        mujoco.mj_forward(m, d)
        self._update_state()

    def read(self) -> RobotState:
        if self._tau_ext_stale:
            self._update_tau_ext()
        return self._state

    def read_motion(self) -> RobotState:
        """The same record as :meth:`read` without refreshing ``tau_ext`` (a contact Jacobian
        product): for a 1 kHz loop that reads only time, q, dq and tau_J. ``tau_ext`` there
        is the last one :meth:`read` computed."""
        return self._state

    def write(self, tau: np.ndarray) -> None:
        if self._closed:
            raise DriverError("driver is closed")
        if not isinstance(tau, np.ndarray) or tau.dtype != np.float64:
            tau = np.asarray(tau, dtype=np.float64)
        # The last line of defence: a bad torque is never applied, the arm floats instead.
        if tau.shape != (7,):
            self.refused_torques += 1
            self._arm_ctrl_view[:] = 0.0
        elif not sim_kernels.write_torque(tau, self._arm_ctrl_view):
            self.refused_torques += 1
        m, d = self.model, self.data
        for _ in range(self.substeps):
            sim_kernels.slew_fingers(
                self._ctrl,
                self._finger_act,
                self._finger_speed * self._timestep,
                self._finger_target,
            )
            mujoco.mj_step(m, d)
        self._update_state()

    def move_gripper(self, width: float, speed: float = fr3.GRIPPER_MAX_SPEED) -> None:
        if not (np.isfinite(width) and np.isfinite(speed) and speed > 0):
            raise DriverError(f"bad gripper command width={width!r} speed={speed!r}")
        self._finger_target = float(np.clip(0.5 * width, *fr3.FINGER_RANGE))
        self._finger_speed = 0.5 * float(min(speed, fr3.GRIPPER_MAX_SPEED))

    def close(self) -> None:
        self._closed = True

    # -- simulator extras (not part of the Driver interface) --

    @property
    def time(self) -> float:
        return float(self.data.time)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Simulated TCP (position, rotation matrix), base = world frame."""
        d = self.data
        return d.site_xpos[self.tcp_site].copy(), d.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def joint_limit_active(self) -> bool:
        """True if MuJoCo's own joint-limit constraint acts on an arm joint now."""
        d = self.data
        for i in range(d.nefc):
            if d.efc_type[i] == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT and d.efc_force[i] != 0:
                if int(d.efc_id[i]) in self._arm_joint_ids:
                    return True
        return False

    def _bind_views(self) -> None:
        """Views into MjData's arrays, made once: its buffers live as long as ``data`` (a
        reset rewrites them in place), and each attribute access would build a new array."""
        d = self.data
        self._ctrl = d.ctrl
        self._arm_ctrl_view = d.ctrl[self._arm_ctrl]
        self._qpos = d.qpos
        self._qvel = d.qvel
        self._gravcomp = d.qfrc_gravcomp
        self._timestep = float(self.model.opt.timestep)

    def _update_state(self) -> None:
        d, s = self.data, self._state
        s.time = float(d.time)
        s.gripper_width = sim_kernels.read_arm(
            self._qpos,
            self._qvel,
            self._arm_ctrl_view,
            self._gravcomp,
            self._qadr,
            self._vadr,
            self._finger_qadr,
            s.q,
            s.dq,
            s.tau_J,
        )
        self._tau_ext_stale = True  # computed when read() asks for it

    def _update_tau_ext(self) -> None:
        d, s = self.data, self._state
        self._tau_ext_stale = False
        if d.ncon:
            n = d.nefc
            forces = np.where(d.efc_type[:n] >= _FIRST_CONTACT_TYPE, d.efc_force[:n], 0.0)
            mujoco.mj_mulJacTVec(self.model, d, self._qfrc_contact, forces)
            s.tau_ext[:] = self._qfrc_contact[self._vadr]
        else:
            s.tau_ext[:] = 0.0
