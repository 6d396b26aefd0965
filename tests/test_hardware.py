"""Robots that differ from their datasheet (issue #15): ``sim.hardware``
samples, their effect on the simulated robot, and the robot's driver view
(``harness.robot.MujocoRobot(hardware=)``) while the declared body stays the
datasheet."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.sim import control
from knowbody_jax.sim import hardware as H
from knowbody_jax.sim import tasks as T
from knowbody_jax.sim.render import camera_pose

ZERO = dict(wrist_cam_rotvec_rad=(0.0, 0.0, 0.0), wrist_cam_roll_deg=0.0, wrist_cam_offset_m=(0.0, 0.0, 0.0),
            fingertip_extension_m=(0.0, 0.0), hand_yaw_offset_rad=0.0, marker_grasp_depth_m=0.0,
            joint_offsets_rad=(0.0,) * 7)


def only(**kw) -> H.HardwareSample:
    """A sample with just the given deviations (the rest zero)."""
    return H.HardwareSample("large", 0, **(ZERO | kw))


def model_arrays(m) -> dict:
    return {a: getattr(m, a) for a in dir(m) if not a.startswith("_") and isinstance(getattr(m, a), np.ndarray)}


def rot_z(a):
    return Rotation.from_rotvec([0.0, 0.0, a]).as_matrix()


# ----------------------------------------------------------------- sampling
def test_sampling_is_deterministic_and_within_documented_ranges():
    for level in ("typical", "large"):
        r = H.RANGES[level]
        samples = [H.sample_hardware(level, s) for s in range(300)]
        assert all(H.sample_hardware(level, s) == x for s, x in zip(range(0, 300, 37), samples[::37]))
        assert len({x.digest() for x in samples}) == 300  # distinct seeds, distinct robots
        rot = np.array([x.wrist_cam_rotvec_rad for x in samples])
        off = np.array([x.wrist_cam_offset_m for x in samples])
        ext = np.array([x.fingertip_extension_m for x in samples])
        yaw = np.array([x.hand_yaw_offset_rad for x in samples])
        dep = np.array([x.marker_grasp_depth_m for x in samples])
        jo = np.array([x.joint_offsets_rad for x in samples])
        rolls = np.array([x.wrist_cam_roll_deg for x in samples])
        for vals, bound in ((np.abs(rot), math.radians(r["wrist_cam_rot_deg_max"])),
                            (np.abs(off), r["wrist_cam_offset_m_max"]),
                            (np.abs(yaw), math.radians(r["hand_yaw_offset_deg_max"])),
                            (np.abs(dep), r["marker_grasp_depth_m_max"]),
                            (np.abs(jo), r["joint_offset_rad_max"])):
            assert vals.max() <= bound and vals.max() > 0.9 * bound  # respected, and used
        assert ext.min() >= 0.0 and ext.max() <= min(0.03, r["fingertip_base_m"][1] + r["fingertip_asymmetry_m_max"])
        assert np.abs(ext[:, 0] - ext[:, 1]).max() <= 2 * r["fingertip_asymmetry_m_max"] + 1e-12
        assert np.abs(ext[:, 0] - ext[:, 1]).max() > 0.0  # asymmetric
        assert set(rolls) <= set(H.ROLLS_DEG)
        for roll, p in r["wrist_cam_roll_probs"].items():  # frequencies near the documented probabilities
            assert abs(np.mean(rolls == roll) - p) < 0.08, (level, roll)
    # large deviates more than typical
    big = np.mean([abs(H.sample_hardware("large", s).hand_yaw_offset_rad) for s in range(100)])
    small = np.mean([abs(H.sample_hardware("typical", s).hand_yaw_offset_rad) for s in range(100)])
    assert big > 2 * small
    for s in (0, 1, 99):
        x = H.sample_hardware("none", s)
        assert x.is_nominal and x.seed == s
    assert H.nominal_hardware().is_nominal and H.nominal_hardware().level == "none"
    assert not H.sample_hardware("typical", 0).is_nominal


def test_json_round_trip_digest_and_invalid_input():
    x = H.sample_hardware("large", 7)
    d = x.to_json()
    assert H.HardwareSample.from_json(d) == x
    assert H.HardwareSample.from_json(d).digest() == x.digest() == H.sample_hardware("large", 7).digest()
    assert x.digest() != H.sample_hardware("large", 8).digest()
    assert len(x.digest()) == 64
    with pytest.raises(ValueError, match="unknown deviation level"):
        H.sample_hardware("huge", 0)
    with pytest.raises(ValueError, match="seed"):
        H.sample_hardware("typical", -1)
    with pytest.raises(ValueError, match="missing keys"):
        H.HardwareSample.from_json({k: v for k, v in d.items() if k != "seed"})
    with pytest.raises(ValueError, match="roll"):
        H.HardwareSample.from_json(d | {"wrist_cam_roll_deg": 45.0})
    with pytest.raises(ValueError, match="fingertip_extension_m"):
        H.HardwareSample.from_json(d | {"fingertip_extension_m": [0.04, 0.0]})
    with pytest.raises(ValueError, match="joint_offsets_rad"):
        H.HardwareSample.from_json(d | {"joint_offsets_rad": [0.0] * 6})
    with pytest.raises(ValueError, match="finite"):
        H.HardwareSample.from_json(d | {"wrist_cam_offset_m": [0.0, float("nan"), 0.0]})


# ------------------------------------------------------------ nominal = today
def test_nominal_sample_leaves_every_model_bit_identical():
    for name in T.TASKS:
        task = T.get_task(name)
        m0, m = task.load_model(), task.load_model()
        H.apply_hardware(m, H.sample_hardware("none", 3))
        a0, a = model_arrays(m0), model_arrays(m)
        assert a0.keys() == a.keys() and len(a) > 100
        for k in a0:
            assert np.array_equal(a0[k], a[k], equal_nan=True), (name, k)


def test_robot_with_nominal_hardware_matches_the_datasheet_robot():
    r0 = MujocoRobot("marker_write", 3, width=64, height=36)
    r1 = MujocoRobot("marker_write", 3, width=64, height=36, hardware=H.nominal_hardware())
    try:
        assert r0.hardware is None and r1.hardware == H.nominal_hardware()
        for k in ("qpos", "qvel"):
            assert np.array_equal(getattr(r0.data, k), getattr(r1.data, k))
        t0, t1 = r0.telemetry(), r1.telemetry()
        assert all(np.array_equal(t0[k], t1[k]) for k in t0)
        o0, o1 = r0.observe(), r1.observe()
        for k in ("q", "R_t", "p_t", "R_ee", "p_ee", "R_cam", "p_cam", "rgb", "depth"):
            assert np.array_equal(o0[k], o1[k]), k
        q = t0["q"]
        path = np.stack([q, q + np.array([0.05, -0.03, 0.0, 0.04, 0.0, 0.02, 0.0])])
        m0, m1 = r0.follow_joint_path(path, [0.0, 0.6]), r1.follow_joint_path(path, [0.0, 0.6])
        assert m0.to_json() == m1.to_json()
        assert np.array_equal(r0.data.qpos, r1.data.qpos)
    finally:
        r0.close()
        r1.close()


# ----------------------------------------------------------------- the truth
def test_fingertip_extension_moves_the_true_fingertip_along_the_approach_axis():
    task = T.get_task("duck_box")
    m0, m = task.load_model(), task.load_model()
    hw = only(fingertip_extension_m=(0.02, 0.01))
    H.apply_hardware(m, hw)
    f0, f = H.true_body_facts(m0, H.nominal_hardware()), H.true_body_facts(m, hw)
    assert f["fingertip"]["openings_m"] == [0.0, 0.0425, 0.085]
    tip0, tip = np.array(f0["fingertip"]["r_flange_tip_m"]), np.array(f["fingertip"]["r_flange_tip_m"])
    # the approach axis is the flange z (the gripper is mounted on it); mean extension 15 mm
    np.testing.assert_allclose(tip - tip0, np.tile([0.0, 0.0, 0.015], (3, 1)), atol=1e-9)
    # the datasheet fingertip (closed 150 mm from the flange) stays in the nominal model
    assert abs(tip0[0, 2] - 0.150) < 1e-9
    # the pads themselves are longer at the tip end; each side by its own extension
    d0, d = mujoco.MjData(m0), mujoco.MjData(m)
    for mm, dd in ((m0, d0), (m, d)):
        mujoco.mj_resetDataKeyframe(mm, dd, 0)
        mujoco.mj_kinematics(mm, dd)
    for side, e in (("left", 0.02), ("right", 0.01)):
        _, pl0 = control.site_pose(m0, d0, f"{side}_tip")
        Rf, _ = control.site_pose(m0, d0, "flange")
        _, pl = control.site_pose(m, d, f"{side}_tip")
        np.testing.assert_allclose(Rf.T @ (pl - pl0), [0.0, 0.0, e], atol=1e-9)
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"pad_{side}")
        gb = d.geom_xpos[g] + d.geom_xmat[g].reshape(3, 3) @ [0, 0, m.geom_size[g, 2]]  # pad's tip face
        assert (Rf.T @ (gb - pl))[2] == pytest.approx(0.0, abs=1e-9)  # the tip site sits on the pad's end face
    assert f["closing_axis_flange"] == pytest.approx(f0["closing_axis_flange"], abs=1e-9)


def test_hand_yaw_offset_rotates_the_true_closing_axis_and_tcp_frame():
    task = T.get_task("duck_box")
    m0, m = task.load_model(), task.load_model()
    yaw = 0.2
    hw = only(hand_yaw_offset_rad=yaw)
    H.apply_hardware(m, hw)
    f0, f = H.true_body_facts(m0, H.nominal_hardware()), H.true_body_facts(m, hw)
    a0, a = np.array(f0["closing_axis_flange"]), np.array(f["closing_axis_flange"])
    np.testing.assert_allclose(a0, [math.sqrt(0.5), math.sqrt(0.5), 0.0], atol=1e-9)  # datasheet: -45 deg mount
    assert math.atan2(np.cross(a0, a)[2], a0 @ a) == pytest.approx(yaw, abs=1e-9)
    np.testing.assert_allclose(np.array(f["R_flange_tcp"]), rot_z(yaw) @ np.array(f0["R_flange_tcp"]), atol=1e-9)
    # the fingertip stays on the flange axis (the yaw is about it)
    np.testing.assert_allclose(f["fingertip"]["r_flange_tip_m"], f0["fingertip"]["r_flange_tip_m"], atol=1e-9)


def test_wrist_camera_mount_truth_follows_the_sample():
    task = T.get_task("duck_box")
    m0, m = task.load_model(), task.load_model()
    rv, off = (0.1, -0.05, 0.2), (0.01, -0.012, 0.005)
    hw = only(wrist_cam_rotvec_rad=rv, wrist_cam_roll_deg=90.0, wrist_cam_offset_m=off)
    H.apply_hardware(m, hw)
    c0, c = H.true_body_facts(m0, H.nominal_hardware())["wrist_camera"], H.true_body_facts(m, hw)["wrist_camera"]
    R0 = np.array(c0["R_flange_cam"])
    expect = R0 @ rot_z(math.pi / 2) @ Rotation.from_rotvec(rv).as_matrix()  # camera-frame composition
    np.testing.assert_allclose(np.array(c["R_flange_cam"]), expect, atol=1e-9)
    R_flange_gripper = rot_z(-math.pi / 4)  # the datasheet hand mount
    np.testing.assert_allclose(np.array(c["p_flange_cam_m"]),
                               np.array(c0["p_flange_cam_m"]) + R_flange_gripper @ np.array(off), atol=1e-9)


# --------------------------------------------------------- the robot, sensed
def _declared_wrist_mount():
    from knowbody_jax.body.codec import decode_value
    from knowbody_jax.body.init import declared_body

    cam = declared_body().C.data["cameras"]["wrist"]
    return np.asarray(decode_value(cam["R_ee_cam"]), float), np.asarray(decode_value(cam["p_ee_cam"]), float)


def test_rolled_wrist_mount_rotates_the_view_while_the_declared_body_stays():
    from knowbody_jax.body import declared

    R_decl, p_decl = _declared_wrist_mount()
    consts = {k: getattr(declared, k) for k in dir(declared) if k.isupper()}
    r0 = MujocoRobot("duck_box", 1, width=160, height=90)
    r1 = MujocoRobot("duck_box", 1, width=160, height=90, hardware=only(wrist_cam_roll_deg=180.0))
    try:
        o0, o1 = r0.observe(("wrist",)), r1.observe(("wrist",))
        a0, a1 = o0["rgb"].astype(float), o1["rgb"].astype(float)
        err_rot = np.mean(np.abs(a1 - a0[::-1, ::-1]))
        err_same = np.mean(np.abs(a1 - a0))
        assert err_rot < 0.2 * err_same, (err_rot, err_same)
        d_rot = np.mean(np.abs(o1["depth"] - o0["depth"][::-1, ::-1]))
        assert d_rot < 0.2 * np.mean(np.abs(o1["depth"] - o0["depth"]))
        # the driver still believes the datasheet mount (what C declares), the truth is rolled by 180 deg
        for o in (o0, o1):
            Rf, pf = o["R_t"], o["p_t"]
            R_cv = Rf.T @ o["R_cam"] @ H.R_CV_FROM_MJ
            np.testing.assert_allclose(R_cv, R_decl, atol=1e-9)
            np.testing.assert_allclose(Rf.T @ (o["p_cam"] - pf), p_decl, atol=1e-9)
        Rc, _ = camera_pose(r1.model, r1.data, "wrist")
        ang = np.degrees(Rotation.from_matrix(Rc.T @ o1["R_cam"]).magnitude())
        assert ang == pytest.approx(180.0, abs=1e-6)
    finally:
        r0.close()
        r1.close()
    R2, p2 = _declared_wrist_mount()
    assert np.array_equal(R2, R_decl) and np.array_equal(p2, p_decl)
    assert {k: getattr(declared, k) for k in dir(declared) if k.isupper()} == consts


def test_joint_offsets_are_in_telemetry_and_commands_not_in_the_truth():
    jo = np.array([0.004, -0.003, 0.002, -0.004, 0.003, -0.002, 0.001])
    ext = (0.012, 0.012)
    r = MujocoRobot("duck_box", 2, width=64, height=36, hardware=only(joint_offsets_rad=tuple(jo),
                                                                       fingertip_extension_m=ext))
    r0 = MujocoRobot("duck_box", 2, width=64, height=36)
    try:
        tel = r.telemetry()
        q_true = r.data.qpos[r.io.qpos_adr]
        np.testing.assert_allclose(tel["q"] - q_true, jo, atol=1e-15)
        # the flange pose is the declared FK of the measured joints (not the true flange)
        nm = T.get_task("duck_box").load_model()
        nd = mujoco.MjData(nm)
        nd.qpos[r.io.qpos_adr] = tel["q"]
        mujoco.mj_kinematics(nm, nd)
        Rn, pn = control.site_pose(nm, nd, "flange")
        np.testing.assert_allclose(tel["R_t"], Rn, atol=1e-12)
        np.testing.assert_allclose(tel["p_t"], pn, atol=1e-12)
        _, p_true = control.site_pose(r.model, r.data, "flange")
        assert np.linalg.norm(p_true - tel["p_t"]) > 5e-4
        # a path in measured coordinates: the arm ends at true q = commanded - offset
        goal = tel["q"] + np.array([0.08, 0.05, 0.0, -0.05, 0.0, 0.05, 0.1])
        res = r.follow_joint_path(np.stack([tel["q"], goal]), [0.0, 1.0])
        assert res.ok, res.reason
        np.testing.assert_allclose(res.q, goal, atol=0.01)
        np.testing.assert_allclose(r.data.qpos[r.io.qpos_adr], goal - jo, atol=0.01)
        np.testing.assert_allclose(res.q - r.data.qpos[r.io.qpos_adr], jo, atol=1e-12)
        # the same command on the datasheet robot ends elsewhere in truth (by the offsets)
        res0 = r0.follow_joint_path(np.stack([r0.telemetry()["q"], goal]), [0.0, 1.0])
        assert res0.ok
        dq = r0.data.qpos[r0.io.qpos_adr] - r.data.qpos[r.io.qpos_adr]
        np.testing.assert_allclose(dq, jo, atol=2e-3)
        assert r.telemetry()["q"] == pytest.approx(r0.telemetry()["q"], abs=2e-3)
        # the attachment measurement is a sensor: it measures the TRUE (extended) fingertip
        meas = r.measure_part_offset("fingertip_center", 0.0, np.random.default_rng(0))
        np.testing.assert_allclose(meas, r.part_offset_ee("fingertip_center"), atol=1e-12)
        meas0 = r0.measure_part_offset("fingertip_center", 0.0, np.random.default_rng(0))
        assert meas[2] - meas0[2] == pytest.approx(0.012, abs=1e-6)
        # waiting holds the true joints; the result reports measured ones
        w = r.wait(0.05)
        np.testing.assert_allclose(w.q_hold - r.data.qpos[r.io.qpos_adr], jo, atol=1e-3)
        # the judge side stays on simulator truth
        assert r.privileged()["privileged"] is True
    finally:
        r.close()
        r0.close()


def test_marker_grasp_depth_changes_the_marker_tip_offset_from_the_fingertips():
    """The marker stands higher by the sampled depth, and a grasp the same
    distance below its top holds its tip that much further from the pads."""
    from knowbody_jax.sim.oracle import true_part_offset_ee

    depth = 0.012
    outs = {}
    for label, hw in (("nominal", None), ("deep", only(marker_grasp_depth_m=depth))):
        r = MujocoRobot("marker_write", 4, width=64, height=36, hardware=hw)
        try:
            mk = r.privileged()["objects"]["marker"]
            top, tip = np.array(mk["top"]), np.array(mk["tip"])
            outs[label] = {"top": top, "tip": tip}
            m, d = r.model, r.data
            chain = control.chain_for(m)
            R = np.diag([1.0, -1.0, -1.0])  # flange z down, like the marker skill's grasp
            r_open = true_part_offset_ee(m, d, "fingertip_center")
            grasp = np.array([top[0], top[1], top[2] - 0.055])
            for z in (0.06, 0.0):
                res = control.move_tip_to(m, d, chain, grasp + [0, 0, z] - R @ r_open, R, tip_site="flange",
                                          on_step=r._on_step, tol=0.01)
                assert res.ok, (label, res.reason)
            control.set_gripper(m, d, 0.0, on_step=r._on_step)
            assert r.held_object() == "marker", label
            outs[label]["offset"] = (true_part_offset_ee(m, d, "marker_tip")
                                     - true_part_offset_ee(m, d, "fingertip_center"))
        finally:
            r.close()
    assert outs["deep"]["top"][2] - outs["nominal"]["top"][2] == pytest.approx(depth, abs=2e-4)
    assert outs["deep"]["tip"][2] == pytest.approx(outs["nominal"]["tip"][2], abs=2e-4)  # both stand on the table
    diff = outs["deep"]["offset"] - outs["nominal"]["offset"]
    assert diff[2] == pytest.approx(depth, abs=2e-3)  # along the approach axis (flange z)
    assert np.linalg.norm(diff[:2]) < 2e-3


def test_the_simulators_nominal_constants_are_the_assets():
    """``sim.hardware``'s copies of two asset numbers (the nominal marker
    tip height, the opening tendon's coefficient) equal the compiled assets,
    so a changed asset cannot give the nominal robot a marker lift or a
    wrong survey opening without this failing."""
    m = T.get_task("marker_write").load_model()
    tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "marker_tip")
    assert float(m.site_pos[tip, 2]) == pytest.approx(H.MARKER_TIP_Z, abs=1e-12)
    assert H.marker_lift_m(m) == 0.0
    t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, "opening")
    coef = m.wrap_prm[m.tendon_adr[t]:m.tendon_adr[t] + m.tendon_num[t]]
    np.testing.assert_allclose(coef, H.FINGER_SLIDE_COS, rtol=1e-9)
