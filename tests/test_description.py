"""The shipped FR3 model files: generated from one table, and the two loaders agree."""

import mujoco
import numpy as np
import pinocchio as pin

import mori
from helpers import random_arm_q
from mori.control.model import load_full_model
from mori.description import fr3, writers


def test_shipped_files_are_what_the_table_writes():
    assert mori.fr3_mjcf().read_text() == writers.mjcf_text()
    assert mori.fr3_urdf().read_text() == writers.urdf_text()


def test_check_pose_of_fr3_md():
    model = load_full_model()
    data = model.createData()
    q = np.zeros(model.nq)
    q[:7] = fr3.Q_HOME
    pin.framesForwardKinematics(model, data, q)
    oMf = data.oMf[model.getFrameId(fr3.TCP_FRAME)]
    np.testing.assert_allclose(oMf.translation, fr3.TCP_AT_HOME, atol=1e-4)
    # Pointing down: quaternion xyzw = (1, 0, 0, 0), i.e. R = diag(1, -1, -1).
    np.testing.assert_allclose(oMf.rotation, np.diag([1.0, -1.0, -1.0]), atol=1e-9)


def _mujoco():
    m = mujoco.MjModel.from_xml_path(str(mori.fr3_mjcf()))
    return m, mujoco.MjData(m)


def test_mujoco_and_pinocchio_agree_at_200_configurations(rng):
    m, d = _mujoco()
    model = load_full_model()
    data = model.createData()
    fid = model.getFrameId(fr3.TCP_FRAME)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, fr3.TCP_FRAME)
    # Joint order: both list the 7 arm joints then the two fingers.
    assert [model.names[i] for i in range(1, model.njoints)] == [
        m.joint(i).name for i in range(m.njnt)
    ]
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    M_mj = np.zeros((m.nv, m.nv))
    for _ in range(200):
        q = np.r_[random_arm_q(rng, 0.0), rng.uniform(0.0, 0.04, 2)]
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        pin.computeAllTerms(model, data, q, np.zeros(model.nv))
        pin.updateFramePlacements(model, data)
        oMf = data.oMf[fid]
        np.testing.assert_allclose(d.site_xpos[site], oMf.translation, atol=1e-9)
        np.testing.assert_allclose(d.site_xmat[site].reshape(3, 3), oMf.rotation, atol=1e-9)
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(jacp, J[:3], atol=1e-9)
        np.testing.assert_allclose(jacr, J[3:], atol=1e-9)
        mujoco.mj_fullM(m, d, M_mj)
        np.testing.assert_allclose(M_mj, data.M, atol=1e-9)
        # Gravity: MuJoCo's bias force at rest is g(q).
        np.testing.assert_allclose(d.qfrc_bias, data.g, atol=1e-9)


def test_limits_inertias_and_passive_parameters_match_the_table():
    m, _ = _mujoco()
    for i, joint in enumerate(fr3.ARM_JOINTS):
        j = m.joint(fr3.JOINT_NAMES[i])
        np.testing.assert_allclose(j.range, [joint.q_min, joint.q_max])
        assert m.dof_armature[j.dofadr[0]] == joint.armature
        assert m.dof_damping[j.dofadr[0]] == joint.damping
        assert m.dof_frictionloss[j.dofadr[0]] == joint.frictionloss
        np.testing.assert_allclose(
            m.actuator(fr3.JOINT_NAMES[i]).ctrlrange, [-joint.tau_max, joint.tau_max]
        )
    total = sum(link.inertial.mass for link in fr3.LINKS) + fr3.HAND.inertial.mass
    total += 2 * fr3.FINGER_INERTIAL.mass
    assert abs(m.body_mass.sum() - total) < 1e-9
