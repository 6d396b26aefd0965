"""body.declared agrees with the MJCF the simulator loads (every declared fact)."""

import math

import mujoco
import numpy as np
import pytest

from knowbody_jax.body import declared
from knowbody_jax.sim.render import Intrinsics
from knowbody_jax.sim.tasks import TASKS


@pytest.fixture(scope="module")
def model():
    return TASKS["bread_basket"].load_model()


def _id(model, kind, name):
    i = mujoco.mj_name2id(model, kind, name)
    assert i >= 0, name
    return i


def _numeric(model, name):
    i = _id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    a = model.numeric_adr[i]
    return np.array(model.numeric_data[a:a + model.numeric_size[i]])


def test_dh_table_is_the_mjcf_body_chain(model):
    for i, (a, d, alpha) in enumerate(declared.DH_CRAIG, start=1):
        b = _id(model, mujoco.mjtObj.mjOBJ_BODY, f"link{i}")
        # Craig: pos = (a, 0, 0) + RotX(alpha) (0, 0, d), quat = RotX(alpha)
        pos = np.array([a, -math.sin(alpha) * d, math.cos(alpha) * d])
        np.testing.assert_allclose(model.body_pos[b], pos, atol=1e-9)
        np.testing.assert_allclose(model.body_quat[b], [math.cos(alpha / 2), math.sin(alpha / 2), 0, 0], atol=1e-9)
    f = _id(model, mujoco.mjtObj.mjOBJ_SITE, "flange")
    assert model.site_bodyid[f] == _id(model, mujoco.mjtObj.mjOBJ_BODY, "link7")
    np.testing.assert_allclose(model.site_pos[f], [0, 0, declared.FLANGE_D_M], atol=1e-12)


def test_joint_limits_ready_pose_and_velocity_limits(model):
    for name, lo, hi in zip(declared.JOINT_NAMES, declared.JOINT_POSITION_MIN, declared.JOINT_POSITION_MAX):
        j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        np.testing.assert_allclose(model.jnt_range[j], [lo, hi], atol=1e-12)
        a = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"act{name[-1]}")
        np.testing.assert_allclose(model.actuator_ctrlrange[a], [lo, hi], atol=1e-12)
    np.testing.assert_allclose(_numeric(model, "fr3_velocity_limits"), declared.JOINT_VELOCITY_MAX, atol=1e-12)
    np.testing.assert_allclose(_numeric(model, "fr3_ready_pose"), declared.READY_POSE, atol=1e-8)
    k = _id(model, mujoco.mjtObj.mjOBJ_KEY, "ready")
    np.testing.assert_allclose(model.key_qpos[k][:7], declared.READY_POSE, atol=1e-8)
    assert all(lo < q < hi for q, lo, hi in zip(declared.READY_POSE, declared.JOINT_POSITION_MIN,
                                                   declared.JOINT_POSITION_MAX))


def test_gripper_stroke_tcp_and_datasheet_fingertip(model):
    g = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "gripper")
    np.testing.assert_allclose(model.actuator_ctrlrange[g], [declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M])
    t = _id(model, mujoco.mjtObj.mjOBJ_TENDON, "opening")
    coef = model.wrap_prm[model.tendon_adr[t]:model.tendon_adr[t] + model.tendon_num[t]]
    np.testing.assert_allclose(coef, declared.FINGER_SLIDE_COS, rtol=2e-5)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, _id(model, mujoco.mjtObj.mjOBJ_KEY, "ready"))
    mujoco.mj_forward(model, data)

    def site(name):
        i = _id(model, mujoco.mjtObj.mjOBJ_SITE, name)
        return data.site_xmat[i].reshape(3, 3), data.site_xpos[i].copy()

    Rf, pf = site("flange")
    Rt, pt = site("tcp")
    p_ee_tcp, R_ee_tcp = Rf.T @ (pt - pf), Rf.T @ Rt
    np.testing.assert_allclose(p_ee_tcp, [0, 0, declared.TCP_FROM_FLANGE_M], atol=1e-9)
    np.testing.assert_allclose(R_ee_tcp[:, 2], [0, 0, 1], atol=1e-9)  # tcp z = flange z (approach axis)
    # the datasheet fingertip vs the simulated finger slides, closed and fully open
    jl = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "finger_left")
    jr = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "finger_right")
    for opening in (declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M):
        s = opening / 2 / declared.FINGER_SLIDE_COS
        data.qpos[model.jnt_qposadr[jl]] = data.qpos[model.jnt_qposadr[jr]] = s
        mujoco.mj_forward(model, data)
        Rf, pf = site("flange")
        tip = Rf.T @ (0.5 * (site("left_tip")[1] + site("right_tip")[1]) - pf)
        np.testing.assert_allclose(declared.fingertip_from_tcp(R_ee_tcp, p_ee_tcp, opening), tip, atol=2e-5)
    assert declared.FINGERTIP_RETRACTION_M == pytest.approx(0.014)


@pytest.mark.parametrize("camera", sorted(declared.CAMERA_FOVY_DEG))
def test_camera_intrinsics(model, camera):
    c = _id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    assert model.cam_fovy[c] == pytest.approx(declared.CAMERA_FOVY_DEG[camera])
    W, H = declared.WRIST_MODE if camera == "wrist" else declared.SURVEY_MODE
    k = declared.pinhole_intrinsics(camera, W, H)
    ref = Intrinsics.from_model(model, camera, W, H)
    assert (k["fx"], k["fy"], k["cx"], k["cy"]) == pytest.approx((ref.fx, ref.fy, ref.cx, ref.cy))
    with pytest.raises(ValueError, match="no declared camera"):
        declared.pinhole_intrinsics("nose", W, H)
