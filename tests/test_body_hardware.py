"""B0 on a robot that deviates from its datasheet (issue #15, WAVE3 interface 2).

One B0 on the nominal robot and one on a sampled ``large`` robot (fixed
seed: a 270 deg camera roll, ~15 deg mount rotation, 11-16 mm pad
extensions, -9.5 deg hand yaw, encoder offsets): C stays the datasheet, no
simulator truth enters E's telemetry, and B0 recovers the fingertip, the
closing axis and the wrist mount rotation within their stated errors;
``oracle_body`` carries the truth; the snapshot and its readers use G's
estimates."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from knowbody_jax.body import codec, declared
from knowbody_jax.body import init as body_init
from knowbody_jax.body.cameras import camera_view
from knowbody_jax.harness.memory import embodiment_facts
from knowbody_jax.sim import control
from knowbody_jax.sim.hardware import apply_hardware, nominal_hardware, sample_hardware, true_body_facts
from knowbody_jax.sim.survey import R_CV_FROM_MJ, SimRecorder, driver_telemetry
from knowbody_jax.sim.tasks import TASKS
from knowbody_jax.store import Knowledge, Store

LEVEL, SEED = "large", 6
CFG = body_init.InitConfig(store_images=False)


def _ang_deg(Ra, Rb) -> float:
    return float(np.degrees(Rotation.from_matrix(np.asarray(Ra, float).T @ np.asarray(Rb, float)).magnitude()))


def _init(root, hw):
    model = TASKS["bread_basket"].load_model()
    apply_hardware(model, hw)
    with Store.open(root, create=True) as store:
        res = body_init.initialize_body(store, CFG, model=model, joint_offsets=hw.joint_offsets_rad)
        tau = [r for r in store.evidence.find(kind="observation", episode="tau0")]
    return {"res": res, "body": res.body, "facts": true_body_facts(model, hw), "hw": hw, "root": root,
            "tau_obs": tau}


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    return _init(tmp_path_factory.mktemp("b0_nominal"), nominal_hardware())


@pytest.fixture(scope="module")
def sampled(tmp_path_factory):
    hw = sample_hardware(LEVEL, SEED)
    assert hw.wrist_cam_roll_deg in (90.0, 180.0, 270.0)  # the sample tests a rolled camera
    return _init(tmp_path_factory.mktemp("b0_sampled"), hw)


def _truth_tip(facts, g):
    o = np.asarray(facts["fingertip"]["openings_m"], float)
    r = np.asarray(facts["fingertip"]["r_flange_tip_m"], float)
    return np.array([np.interp(g, o, r[:, k]) for k in range(3)])


def _table(body):
    part = body.G.data["parts"][declared.FINGERTIP_PART]
    return tuple(np.asarray(codec.decode_value(part[k]), float) for k in ("openings", "r_ee", "envelope"))


def _G_axis(body):
    return np.asarray(codec.decode_value(body.G.data["closing_axis"]["closing_axis_flange"]), float)


def _G_wrist(body):
    w = body.G.data["cameras"]["wrist"]
    return (np.asarray(codec.decode_value(w["R_ee_cam"]), float), np.asarray(codec.decode_value(w["p_ee_cam"]), float),
            w)


def test_driver_telemetry_reports_encoder_joints_and_declared_mounts():
    """The recorder's telemetry: q + offsets, the declared chain's FK of it,
    datasheet tcp and camera mount; never the simulator's (sampled) poses."""
    hw = sample_hardware(LEVEL, SEED)
    model = TASKS["bread_basket"].load_model()
    apply_hardware(model, hw)
    rec = SimRecorder(model, joint_offsets=hw.joint_offsets_rad)
    import mujoco

    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 0)
    o = control.observe(model, data, None)
    t = rec.telemetry(o)
    C = rec.declared_configuration(CFG)
    np.testing.assert_allclose(t["q"], o["q"] + np.asarray(hw.joint_offsets_rad))
    Rf, pf = (np.asarray(a[0], float) for a in control.kin.fk_site_batch(rec.declared_chain, t["q"][None], "flange"))
    np.testing.assert_allclose(t["R_t"], Rf, atol=1e-12)
    np.testing.assert_allclose(t["p_t"], pf, atol=1e-12)
    assert np.linalg.norm(t["p_t"] - o["p_t"]) > 1e-4  # the encoder offsets moved the reported flange
    R_ec = np.asarray(codec.decode_value(C["cameras"]["wrist"]["R_ee_cam"]), float)
    np.testing.assert_allclose(t["R_cam"], Rf @ R_ec @ R_CV_FROM_MJ, atol=1e-12)
    assert _ang_deg(t["R_cam"], o["R_cam"]) > 20.0  # the simulator's camera is rolled; the driver does not know
    t0 = driver_telemetry(o, rec.declared_chain, C, None)  # no offsets: the simulator's flange, to rounding
    np.testing.assert_allclose(t0["p_t"], o["p_t"], atol=1e-9)


def test_declared_configuration_is_the_datasheet(nominal, sampled):
    """C of the sampled robot's B0 is the nominal C (same config id, same
    tcp, mounts and chain), and no tau_0 observation carries the true camera."""
    Cs = sampled["body"].C
    assert sampled["body"].config_id == nominal["body"].config_id  # the content hash of C
    assert Cs.provenance.kind == "declared_hardware"
    R_ec = np.asarray(codec.decode_value(Cs.data["cameras"]["wrist"]["R_ee_cam"]), float)
    R_true = np.asarray(sampled["facts"]["wrist_camera"]["R_flange_cam"], float)
    assert _ang_deg(R_ec, R_true) > 20.0
    for r in sampled["tau_obs"][:5]:
        c = r.content
        R_bf = np.asarray(c["R_base_flange"], float)
        np.testing.assert_allclose(np.asarray(c["R_base_cam"], float), R_bf @ R_ec @ R_CV_FROM_MJ, atol=1e-9)


def test_nominal_b0_estimates_agree_with_the_datasheet(nominal):
    body, facts = nominal["body"], nominal["facts"]
    o, r, e = _table(body)
    for g, rr, ee in zip(o, r, e):
        t = _truth_tip(facts, g)
        assert np.linalg.norm(rr - t) < 0.003 and np.all(np.abs(rr - t) <= ee)
    a0 = body_init.declared_closing_axis(body.C.data)[0]
    ca = body.G.data["closing_axis"]
    err = math.degrees(math.acos(min(1.0, float(_G_axis(body) @ a0))))
    assert err < 3.0 and err <= ca["envelope_deg"]
    R, p, w = _G_wrist(body)
    R_c = np.asarray(codec.decode_value(body.C.data["cameras"]["wrist"]["R_ee_cam"]), float)
    p_c = np.asarray(codec.decode_value(body.C.data["cameras"]["wrist"]["p_ee_cam"]), float)
    assert _ang_deg(R, R_c) < 1.0 and _ang_deg(R, R_c) <= w["rotation_error_deg"]
    e_axes = np.asarray(codec.decode_value(w["offset_error_axes_m"]), float)
    assert np.all(np.abs(p - p_c) <= e_axes) and np.linalg.norm(p - p_c) < 0.008
    snap = codec.decode_body(body)
    R_tcp = np.asarray(codec.decode_value(body.C.data["tcp"]["R_ee_tcp"]), float)
    assert _ang_deg(snap.R_ee_tcp, R_tcp) < 3.0


def test_sampled_b0_fingertip_follows_the_extended_pads(sampled):
    body, facts, hw = sampled["body"], sampled["facts"], sampled["hw"]
    o, r, e = _table(body)
    ext = float(np.mean(hw.fingertip_extension_m))
    assert ext > 0.01
    for g, rr, ee in zip(o, r, e):
        t = _truth_tip(facts, g)
        decl = body_init.declared_fingertip(body.C.data, g)
        assert np.linalg.norm(decl - t) > ext - 0.002  # the datasheet is off by the extension
        assert np.linalg.norm(rr - t) < 0.004, (g, rr, t)
        assert np.all(np.abs(rr - t) <= ee)
        assert (rr - decl)[2] == pytest.approx(ext, abs=0.004)  # B0 moved ~ the extension along the approach


def test_sampled_b0_closing_axis_and_hand_yaw(sampled):
    body, facts, hw = sampled["body"], sampled["facts"], sampled["hw"]
    ca = body.G.data["closing_axis"]
    truth = np.asarray(facts["closing_axis_flange"], float)
    err = math.degrees(math.acos(min(1.0, float(_G_axis(body) @ truth))))
    assert err < 3.0 and err <= ca["envelope_deg"]
    assert ca["yaw_from_declared_deg"] == pytest.approx(math.degrees(hw.hand_yaw_offset_rad), abs=3.0)
    with Store.open(sampled["root"]) as store:  # provenance: the survey's reconstruction records
        srcs = [store.evidence.get(i) for i in ca["source_ids"]]
        assert srcs[0].content["what"] == "closing_axis_pooling"
        assert all(s.content["what"] == "fingertip_reconstruction" for s in srcs[1:]) and len(srcs) >= 3
    snap = codec.decode_body(body)  # the snapshot's tool frame is yawed to G's axis
    np.testing.assert_allclose(snap.R_ee_tcp @ np.array(declared.FINGER_CLOSING_AXIS_TCP), _G_axis(body), atol=1e-9)
    assert _ang_deg(snap.R_ee_tcp, facts["R_flange_tcp"]) < 3.0
    R_c = np.asarray(codec.decode_value(body.C.data["tcp"]["R_ee_tcp"]), float)
    assert _ang_deg(R_c, facts["R_flange_tcp"]) > 5.0  # the datasheet's hand mount is off


def test_sampled_b0_wrist_mount_rotation_with_a_roll(sampled):
    body, facts = sampled["body"], sampled["facts"]
    R, p, w = _G_wrist(body)
    R_true = np.asarray(facts["wrist_camera"]["R_flange_cam"], float)
    p_true = np.asarray(facts["wrist_camera"]["p_flange_cam_m"], float)
    assert _ang_deg(R, R_true) < 2.0 and _ang_deg(R, R_true) <= w["rotation_error_deg"]
    R_c = np.asarray(codec.decode_value(body.C.data["cameras"]["wrist"]["R_ee_cam"]), float)
    assert _ang_deg(R_c, R_true) > 60.0  # the 270 deg roll: the datasheet mount is far off
    # offset: tau_0 turns the wrist about one axis (~ the approach axis): the lever arm's in-plane components
    # are estimated from the orient move's tracked depth, the one along the axis keeps the datasheet's (wide error)
    assert w["offset_estimated"] is False and w["offset_status"] == "in_plane"
    e_axes = np.asarray(codec.decode_value(w["offset_error_axes_m"]), float)
    assert np.all(np.abs(p - p_true) <= e_axes) and np.max(e_axes) == pytest.approx(w["offset_error_m"])
    p_c = np.asarray(codec.decode_value(body.C.data["cameras"]["wrist"]["p_ee_cam"]), float)
    with Store.open(sampled["root"]) as store:
        m = store.evidence.get(w["source_ids"][0]).content
        assert m["what"] == "wrist_mount_estimate" and m["status"] == "supported" and "offset_reason" in m
        ax = np.asarray(m["lever_arm"]["axis"], float)
        assert store.evidence.get(w["source_ids"][1]).content["what"] == "response_fit"
    inplane = lambda v: v - (v @ ax) * ax  # noqa: E731
    assert np.linalg.norm(inplane(p - p_true)) < 0.005 < np.linalg.norm(inplane(p_c - p_true))
    snap = codec.decode_body(body)  # the snapshot and its readers use G's mount
    np.testing.assert_allclose(snap.R_ee_cam, R)
    np.testing.assert_allclose(snap.p_ee_cam, p)
    assert snap.cameras["wrist"]["mount_source"] == "G"
    R_t, p_t = np.eye(3), np.array([0.4, 0.0, 0.4])
    cv, why = camera_view(snap, "wrist", R_t, p_t, 320, 180)
    assert why is None and np.allclose(cv.R, R) and np.allclose(cv.c, p_t + p)
    facts_ctx = embodiment_facts(snap, {"R_base_flange": R_t.tolist(), "p_base_flange": p_t.tolist(),
                                        "opening": 0.085})
    np.testing.assert_allclose(facts_ctx["cameras"]["wrist"]["R_flange_cam"], np.round(R, 3))
    np.testing.assert_allclose(facts_ctx["fingers"]["closing_axis_flange"], np.round(_G_axis(body), 4), atol=1e-4)


def test_oracle_body_carries_the_truth(sampled, tmp_path):
    b0, facts = sampled["body"], sampled["facts"]
    ob = body_init.oracle_body(b0, facts)
    assert ob.G.provenance.kind == "oracle_ground_truth" and ob.G.provenance.details["facts_digest"]
    assert ob.changed_components(b0) == ("G",) and ob.config_id == b0.config_id
    snap = codec.decode_body(ob)
    o, r, _ = _table(ob)
    np.testing.assert_allclose(o, facts["fingertip"]["openings_m"])
    np.testing.assert_allclose(r, facts["fingertip"]["r_flange_tip_m"])
    np.testing.assert_allclose(snap.R_ee_cam, facts["wrist_camera"]["R_flange_cam"])
    np.testing.assert_allclose(snap.p_ee_cam, facts["wrist_camera"]["p_flange_cam_m"])
    np.testing.assert_allclose(_G_axis(ob), facts["closing_axis_flange"], atol=1e-12)
    assert _ang_deg(snap.R_ee_tcp, facts["R_flange_tcp"]) < 0.5
    with Store.open(tmp_path / "oracle", create=True) as store:  # publishable
        store.registry.publish(ob, Knowledge())
        assert store.registry.published_body().body_id == ob.body_id
    bad = dict(facts, wrist_camera={"R_flange_cam": np.eye(3).tolist() * 1, "p_flange_cam_m": [0, 0, float("nan")]})
    with pytest.raises(ValueError, match="non-finite"):
        body_init.oracle_body(b0, bad)
    with pytest.raises(ValueError, match="lack"):
        body_init.oracle_body(b0, {"fingertip": facts["fingertip"]})
