"""Response fit on simulated robots: real rendered pixels (C MuJoCo + OpenCV
tracking, eq:method_projection / eq:motion_query executed in simulation),
differentiable mount calibration (``estimators.calibration``), and a tiny
MJX randomized study run (``studies.response_study``)."""

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from knowbody_jax import geometry as geo
from knowbody_jax.estimators import calibration as CAL
from knowbody_jax.estimators import response as R
from knowbody_jax.estimators.synthetic import synthetic_transitions
from knowbody_jax.kinematics import FR3_READY, Chain, fk_site
from knowbody_jax.sim.assets import load_model
from knowbody_jax.status import Status

_O0 = {"xla_backend_optimization_level": 0}  # see tests/test_response.py
fit = jax.jit(R.fit_response, static_argnames="config", compiler_options=_O0)
query = jax.jit(R.direction_query, static_argnames="config", compiler_options=_O0)
calibrate = jax.jit(CAL.calibrate_mount, static_argnames=("config", "site"), compiler_options=_O0)
synth = jax.jit(synthetic_transitions, static_argnames=("n_transitions", "n_landmarks", "image_size"),
                compiler_options=_O0)


def _img_angle_deg(a, b):
    return float(np.degrees(np.arctan2(abs(a[0] * b[1] - a[1] * b[0]), a @ b)))


# --------------------------------------------------------------------------
# (a) real pixels


def _transitions(items):
    st = lambda f: jnp.asarray(np.stack([f(t) for t in items]))  # noqa: E731
    return R.Transitions(
        xi=st(lambda t: t[0].xi), xi_next=st(lambda t: t[0].xi_next), depth_next=st(lambda t: t[0].depth_next),
        corr_valid=st(lambda t: t[0].valid), d_ee=st(lambda t: t[1]), rotvec_ee=st(lambda t: t[2]),
        group=jnp.zeros((len(items),), jnp.int32), valid=jnp.ones((len(items),), bool))


def test_real_pixels_direction_query_moves_landmark_in_requested_direction():
    """Rendered wrist RGB-D at the ready pose, 12 small tcp translations by
    position actuators, LK tracks, fit; then the direction query for
    landmark07 and two requested image directions is executed in the
    simulator and the landmark's image motion is measured (LK on pixels and
    the analytic projection of the geom)."""
    from knowbody_jax.sim.control import chain_for, move_tip_to, site_pose
    from knowbody_jax.sim.correspondences import TrackConfig, track
    from knowbody_jax.sim.render import Renderer, camera_pose, project

    W, H = 640, 360
    m = load_model()
    # mount the wrist camera 4 degrees off its declared rotation: the fit must find it
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
    axis = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    Rp = geo.axis_angle_to_mat(jnp.asarray(axis), jnp.asarray(np.deg2rad(4.0)))
    m.cam_quat[cid] = np.asarray(geo.quat_mul(jnp.asarray(m.cam_quat[cid]), geo.mat_to_quat(Rp)))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    for _ in range(100):
        mujoco.mj_step(m, d)
    chain = chain_for(m)
    cfg = R.ResponseConfig(image_size=(W, H), holdout_folds=4)
    tcfg = TrackConfig(n_max=96)
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "landmark07")

    with Renderer(m, W, H) as rend:
        K = rend.intrinsics("wrist")

        def obs():
            Rf, pf = site_pose(m, d, "flange")
            _, pt = site_pose(m, d, "tcp")
            return dict(rgb=rend.rgb(d, "wrist"), depth=rend.depth(d, "wrist"), Rf=Rf, pf=pf, pt=pt,
                        cam=camera_pose(m, d, "wrist"))

        moves = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [1, 1, 0],
                          [-1, -1, 0], [1, 0, 1], [-1, 0, -1], [0, 1, -1], [0, -1, 1]], float)
        moves = 0.025 * moves / np.linalg.norm(moves, axis=1, keepdims=True)
        o, items = obs(), []
        for dm in moves:
            assert move_tip_to(m, d, chain, o["pt"] + dm).ok
            o1 = obs()
            c = track(o["rgb"], o1["rgb"], o1["depth"], o["depth"], tcfg)
            # paper: d_m^eef = R_m^T (p_{m+1} - p_m), measured flange poses
            rv = np.asarray(geo.so3_log(jnp.asarray(o["Rf"].T @ o1["Rf"])))
            items.append((c, o["Rf"].T @ (o1["pf"] - o["pf"]), rv))
            o = o1
        assert min(int(t[0].valid.sum()) for t in items) >= 30
        model = fit(_transitions(items), cfg)
        assert int(model.status) == Status.SUPPORTED and int(model.rank) == 3
        assert float(model.stats.holdout_direction_error_deg) < 2.0

        # the fit's rotation (normalized rows) vs the perturbed mount
        R_fc, _ = CAL.mount_from_poses(*(jnp.asarray(x) for x in (o["Rf"], o["pf"], *o["cam"])))
        R_resp, _ = CAL.rotation_from_response(model.a, model.b, model.c)
        rot_err = float(CAL.rotation_angle_deg(R_resp, R_fc.T))
        assert rot_err < 2.5, rot_err

        errs = []
        for ang in (30.0, 200.0):
            o = obs()
            P = d.geom_xpos[gid].copy()
            px0, _ = project(P[None], *o["cam"], K)
            s_px = np.array([np.cos(np.deg2rad(ang)), np.sin(np.deg2rad(ang))])
            q = query(model, jnp.asarray(px0[0] / [W, H]), jnp.asarray(s_px / [W, H]), jnp.asarray(o["Rf"]), cfg)
            assert int(q.status) == Status.SUPPORTED
            assert move_tip_to(m, d, chain, o["pt"] + 0.03 * np.asarray(q.d_base)).ok
            o1 = obs()
            px1, _ = project(P[None], *o1["cam"], K)
            lk = track(o["rgb"], o1["rgb"], o1["depth"], o["depth"], tcfg, points_px=px0)
            assert bool(lk.valid[0])
            flow_lk = lk.px_next[0] - lk.px[0]
            assert np.linalg.norm(flow_lk) > 5.0  # it really moved (px)
            errs.append((_img_angle_deg(flow_lk, s_px), _img_angle_deg((px1 - px0)[0], s_px)))
    print(f"\nreal pixels: executed direction error (LK, analytic) deg = {errs}; "
          f"response rotation error {rot_err:.2f} deg")
    assert max(e for pair in errs for e in pair) < 5.0


# --------------------------------------------------------------------------
# (b) mount calibration


@pytest.fixture(scope="module")
def rig():
    """Noise-free projections of table landmarks from 12 rotating-wrist views
    with a perturbed mount (8 deg, 1 cm) and focal scale 1.04."""
    from knowbody_jax.sim.render import Intrinsics, camera_pose

    m = load_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    chain = Chain.from_mjmodel(m, dtype=jnp.float64)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    Rc, pc = camera_pose(m, d, "wrist")
    R0, p0 = CAL.mount_from_poses(*(jnp.asarray(x) for x in (d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid],
                                                             Rc, pc)))
    K = Intrinsics.from_model(m, "wrist", 1280, 720)
    f0, pp = jnp.asarray([K.fx, K.fy]), jnp.asarray([K.cx, K.cy])
    k = jax.random.split(jax.random.key(3), 5)
    V, N = 12, 48
    q = jnp.asarray(FR3_READY)[None] + 0.12 * jax.random.normal(k[0], (V, 7))
    q = q.at[0].set(jnp.asarray(FR3_READY))
    axis = jnp.asarray([0.6, -0.48, 0.64])  # unit
    R_true = jnp.matmul(R0, geo.so3_exp(axis * np.deg2rad(8.0)))
    p_true = p0 + 0.01 * jax.random.normal(k[2], (3,))
    s_true = 1.04
    lo, hi = jnp.asarray([0.15, -0.3, 0.0]), jnp.asarray([0.6, 0.3, 0.1])
    X = lo[None] + jax.random.uniform(k[3], (N, 3)) * (hi - lo)[None]
    Rwf, pwf = jax.vmap(lambda qq: fk_site(chain, qq, "flange"))(q)
    Rwc, cc = jax.vmap(CAL.camera_pose, in_axes=(0, 0, None, None))(Rwf, pwf, R_true, p_true)
    px, z = jax.vmap(CAL.project_px, in_axes=(None, 0, 0, None, None))(X, Rwc, cc, s_true * f0, pp)
    inside = jnp.all((px > 0) & (px < jnp.asarray([1280.0, 720.0])[None, None]), -1)
    return dict(chain=chain, q=q, px=px, valid=(z > 0.05) & inside, R0=R0, p0=p0, f0=f0, pp=pp, X=X,
                R_true=R_true, p_true=p_true, s_true=s_true)


CCFG = CAL.MountConfig()


def test_mount_calibration_recovers_rotation_focal_and_agrees_with_response(rig):
    r = rig
    assert float(jnp.mean(r["valid"])) > 0.6
    out = calibrate(r["chain"], r["q"], r["px"], r["valid"], r["R0"], r["p0"], r["f0"], r["pp"], CCFG)
    assert int(out.status) == Status.SUPPORTED, CAL.Reason(int(out.reason)).name
    start = float(CAL.rotation_angle_deg(r["R0"], r["R_true"]))
    rot = float(CAL.rotation_angle_deg(out.R_flange_cam, r["R_true"]))
    foc = abs(float(out.focal_scale) / r["s_true"] - 1)
    lever = float(jnp.linalg.norm(out.p_flange_cam - r["p_true"]))
    print(f"\nmount calibration: rotation {start:.2f} -> {rot:.2e} deg, focal error {foc:.2e}, "
          f"lever arm {lever * 1e3:.3f} mm, RMS {float(out.initial_rms_px):.2f} -> {float(out.rms_px):.2e} px")
    assert start > 7.9  # the start really is off
    assert rot < 0.5 and foc < 0.01 and lever < 1e-3
    assert float(out.rms_px) < 0.05 < float(out.initial_rms_px)
    assert float(out.inlier_fraction) == 1.0 and int(out.n_masked_nonfinite) == 0

    # the response fit on pure translations seen by the same camera agrees
    W, H = 1280, 720
    K_n = R.normalized_intrinsics(r["s_true"] * r["f0"][0], r["s_true"] * r["f0"][1], r["pp"][0], r["pp"][1],
                                  W, H, dtype=jnp.float64)
    tr = synth(jax.random.key(5), r["R_true"].T, K_n, jnp.eye(3), 0.0, 0.0, 0.0, n_transitions=20,
               n_landmarks=48, image_size=(W, H))
    model = fit(tr, R.ResponseConfig(image_size=(W, H), holdout_folds=4))
    assert int(model.status) == Status.SUPPORTED and int(model.rank) == 3
    agree = float(CAL.response_agreement_deg(model.a, model.b, model.c, out.R_flange_cam))
    R_resp, focal_n = CAL.rotation_from_response(model.a, model.b, model.c)
    assert float(CAL.rotation_angle_deg(R_resp, r["R_true"].T)) < 1e-6  # noise-free fit is exact
    assert agree < 0.5, agree  # stated tolerance (noise-free): 0.5 deg
    np.testing.assert_allclose(np.asarray(focal_n) * [W, H], r["s_true"] * np.asarray(r["f0"]), rtol=1e-6)


def test_mount_calibration_says_unknown_or_invalid_on_bad_evidence(rig):
    r = rig
    args = (r["R0"], r["p0"], r["f0"], r["pp"], CCFG)
    # translation-only views (no wrist rotation, IK to shifted flange
    # positions): rotation and lever arm are not separable
    from knowbody_jax.sim.control import dls_ik

    def ik_one(chain, q0, R_t, p_t):
        return dls_ik(chain, q0, R_t, p_t, jnp.zeros(3), jnp.asarray(0.01), site="flange", iters=30)

    ik = jax.jit(jax.vmap(ik_one, in_axes=(None, None, None, 0)), compiler_options=_O0)
    Rf0, pf0 = fk_site(r["chain"], r["q"][0], "flange")
    shifts = 0.04 * jax.random.uniform(jax.random.key(9), (r["q"].shape[0], 3), minval=-1.0, maxval=1.0)
    q_t, pos_err, rot_err = ik(r["chain"], r["q"][0], Rf0, pf0[None] + shifts)
    assert float(jnp.max(pos_err)) < 1e-4 and float(jnp.max(rot_err)) < 1e-4
    Rwf, pwf = jax.vmap(lambda qq: fk_site(r["chain"], qq, "flange"))(q_t)
    Rwc, cc = jax.vmap(CAL.camera_pose, in_axes=(0, 0, None, None))(Rwf, pwf, r["R_true"], r["p_true"])
    px_t, z_t = jax.vmap(CAL.project_px, in_axes=(None, 0, 0, None, None))(r["X"], Rwc, cc, r["s_true"] * r["f0"],
                                                                           r["pp"])
    out = calibrate(r["chain"], q_t, px_t, z_t > 0.05, *args)
    assert int(out.n_observations) > 300
    assert int(out.status) == Status.UNKNOWN and int(out.reason) == CAL.Reason.NO_ROTATION_EXCITATION
    # NaN observations are masked and counted; the result is still supported
    bad = r["px"].at[3, 5].set(jnp.nan).at[7, 2, 0].set(jnp.inf)
    valid = r["valid"].at[3, 5].set(True).at[7, 2].set(True)
    out = calibrate(r["chain"], r["q"], bad, valid, *args)
    assert int(out.n_masked_nonfinite) == 2 and int(out.status) == Status.SUPPORTED
    assert np.all(np.isfinite(np.asarray(out.R_flange_cam)))
    # nothing finite at all: invalid
    out = calibrate(r["chain"], r["q"], jnp.full_like(r["px"], jnp.nan), r["valid"], *args)
    assert int(out.status) == Status.INVALID and int(out.reason) == CAL.Reason.NO_VALID_OBSERVATIONS


# --------------------------------------------------------------------------
# (c) tiny MJX study


def test_tiny_mjx_study_writes_sane_figures(tmp_path):
    from knowbody_jax.studies import response_study

    path = tmp_path / "study.json"
    rc = response_study.main(["--episodes", "4", "--noise", "0.5", "1", "--outliers", "0", "0.2",
                              "--throughput-episodes", "8", "--baseline-episodes", "2", "--repeats", "1",
                              "--fast-compile", "--cache-dir", "", "--no-plot", "--json", str(path)])
    assert rc == 0
    fig = json.loads(path.read_text())
    for k in ("device", "median_direction_error_deg", "unknown_rate_out_of_support", "envelope_coverage",
              "fits_per_s", "baseline_ratio", "mount_rotation_error_deg", "response_vs_mount_rotation_deg"):
        assert k in fig and fig[k] is not None, k
    assert 0 < fig["median_direction_error_deg"] < 1.0
    low = next(c for c in fig["conditions"] if c["excitation"] == "full" and c["noise_px"] == 0.5
               and c["outlier_fraction"] == 0.0)
    assert low["fit_supported"] == 1.0 and low["direction_error_deg"]["median"] < 1.0
    assert fig["unknown_rate_out_of_support"] >= 0.99 and fig["n_out_of_support"] > 0
    for c in fig["conditions"]:
        if c["excitation"] != "full":
            assert c["supported_rate_in_support"] >= 0.9  # in-support requests are answered
    assert fig["envelope_coverage"] >= 0.95
    assert fig["fits_per_s"] > 0 and fig["baseline_ratio"] > 0
    cal = fig["mount_calibration"]
    assert cal["supported"] == 1.0
    assert fig["mount_rotation_error_deg"] < 0.5 < cal["nominal_rotation_error_deg"]["median"]
    assert fig["response_vs_mount_rotation_deg"] < 2.0
