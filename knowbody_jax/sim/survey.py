"""Simulator-side recording of B0's evidence: tau_0, the fingertip survey, truths.

Paper: section "Body Representation and Initialization" ("Initialize from
one off-task trajectory"; "Each component records whether it derives from
the seed trajectory, declared hardware, an independent measurement, or a
later interaction"), appendix "Body Estimation". The workflow that turns
this evidence into B0 is ``knowbody_jax.body.init`` (record -> fit ->
publish); this module is the simulated robot and cameras behind its record
step (``SimRecorder``), plus the simulator truths the tests compare with.

Declared configuration C from the MJCF
--------------------------------------
``declared_configuration`` reads the declared chain, tcp and camera
mountings from the loaded model (the MJCF is written from
``body.declared``; the intrinsics are ``declared.pinhole_intrinsics``).
Camera frames in C are OpenCV's (x right, y down, z forward); MuJoCo's
camera axes are converted. ``SimRecorder`` always reads C from the NOMINAL
scene model (the datasheet), also when it records on a sampled robot
(``sim.hardware``: a model that deviates from its datasheet), so no
sampled truth enters C.

Telemetry on a robot that deviates from its datasheet
-----------------------------------------------------
What ``SimRecorder`` writes to E is what a real robot's driver reports
(``driver_telemetry``): the joint reading ``q`` is the encoder (true q +
``joint_offsets``), the flange pose is the declared chain's FK of that
reading, the tcp pose is the flange pose x the declared tcp, and the wrist
camera pose is the flange pose x the DATASHEET mount. The simulator's true
flange, tcp and camera poses never enter E; what B0 learns about the true
mount, fingertip and hand it learns from images (tracked wrist
correspondences, third-person RGB-D pad reconstructions). The scripted
motions themselves (tau_0, the survey poses) are driven by the simulator's
controller, as a teach-in program would be.

Fingertip reconstruction from one RGB-D view (simulated measurement)
--------------------------------------------------------------------
Part identity and visibility come from the renderer's segmentation (the pad
geoms ``pad_left`` / ``pad_right``; a pad with fewer than
``min_pad_pixels`` pixels is not visible and the source is invalid). Each pad
pixel is back-projected with the measured depth (plus Gaussian noise
``depth_noise_m``), the camera intrinsics and the camera's *calibrated*
extrinsics, which carry a per-camera calibration error drawn once per
survey (``extrinsic_noise_m`` / ``extrinsic_noise_rad``, as a real
extrinsic calibration would), then expressed in the declared gripper (tcp)
frame through the measured flange pose. The fingertip centre is the
midpoint of the pads' extent along the gripper x and y axes (2nd / 98th
percentiles) and the extremal pad point along the approach axis z (98th
percentile of each pad's points, averaged over the two pads, so that
asymmetric pads give the midpoint of their tips): the pads' bottom faces
carry the fingertip points. Each pad's centre (mean of its points, flange
frame) is reported too: their difference is the closing-axis evidence
(``body.init``). The stated
input half-width per axis is ``2 * (pixel footprint + depth noise) +
2 * (calibration position error + calibration angle error * distance)``
(two standard deviations of each term). Partial visibility biases a single
view (the finger capsules hide most of a closed pad; one camera sees one
side): those biases are real disagreement between sources and enter the
pooled envelope. Everything is reported in the end-effector (flange)
frame, the frame of R_t and d_ee.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable

import numpy as np

import knowbody_jax  # noqa: F401  (XLA flags, GL backend before jax / mujoco)
from knowbody_jax._host import back_project
from knowbody_jax.body import declared
from knowbody_jax.body.codec import decode_value, encode_chain, jsonable

__all__ = ["R_CV_FROM_MJ", "SCENE_TASK", "declared_configuration", "true_fingertip_ee", "calibrated_extrinsics",
           "reconstruct_fingertip", "driver_telemetry", "SimRecorder"]

R_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (x right, y up, z back) -> OpenCV
SCENE_TASK = "bread_basket"


def _rotvec(R) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, float)).as_rotvec()


def _camera_models(model, data, width: int, height: int, survey: tuple[int, int]) -> dict:
    """Declared camera models: intrinsics per mode and mounting (OpenCV axes)."""
    from knowbody_jax.sim import control
    from knowbody_jax.sim.render import camera_pose

    Rf, pf = control.site_pose(model, data, "flange")
    cams = {}
    for name in ("wrist", "left", "right"):
        Rc, pc = camera_pose(model, data, name)
        R_cv = Rc @ R_CV_FROM_MJ
        W, H = (width, height) if name == "wrist" else survey
        intr = declared.pinhole_intrinsics(name, W, H)
        if name == "wrist":
            cams[name] = {"mount": declared.EE_FRAME, "R_ee_cam": Rf.T @ R_cv, "p_ee_cam": Rf.T @ (pc - pf),
                          "mode": f"rgbd_{W}x{H}", "intrinsics": intr, "axes": "opencv"}
        else:
            cams[name] = {"mount": "base", "R_base_cam": R_cv, "p_base_cam": pc,
                          "mode": f"rgbd_{W}x{H}", "intrinsics": intr, "axes": "opencv"}
    return cams


def declared_configuration(model, chain, width: int = declared.WRIST_MODE[0], height: int = declared.WRIST_MODE[1],
                           survey: tuple[int, int] = declared.SURVEY_MODE) -> dict:
    """C's data: installation, declared chain, tcp/gripper mounting, cameras."""
    import mujoco

    from knowbody_jax.sim import assets, control

    d = mujoco.MjData(model)
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "ready")
    if key >= 0:
        mujoco.mj_resetDataKeyframe(model, d, key)
    mujoco.mj_forward(model, d)
    Rf, pf = control.site_pose(model, d, "flange")
    Rt, pt = control.site_pose(model, d, "tcp")
    fr3 = assets.asset_path("fr3.xml")
    return {
        "installation_id": declared.INSTALLATION_ID,
        "robot": declared.ROBOT,
        "mjcf": {"file": "fr3.xml", "sha256": hashlib.sha256(fr3.read_bytes()).hexdigest()},
        "ee_frame": declared.EE_FRAME,
        "chain": encode_chain(chain),
        "tcp": {"R_ee_tcp": Rf.T @ Rt, "p_ee_tcp": Rf.T @ (pt - pf)},
        "gripper": {"model": declared.GRIPPER_MODEL, "stroke_m": [declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M]},
        "cameras": _camera_models(model, d, width, height, survey),
        "units": {"length": "m", "angle": "rad"},
    }


def true_fingertip_ee(model, data) -> np.ndarray:
    """Simulator truth (for tests only): midpoint of the ``left_tip`` /
    ``right_tip`` sites in the flange frame."""
    from knowbody_jax.sim import control

    Rf, pf = control.site_pose(model, data, "flange")
    _, pl = control.site_pose(model, data, "left_tip")
    _, pr = control.site_pose(model, data, "right_tip")
    return Rf.T @ (0.5 * (pl + pr) - pf)


def calibrated_extrinsics(R, p, rng, cfg):
    """The camera pose as calibrated: truth with a small fixed error."""
    from scipy.spatial.transform import Rotation

    dR = Rotation.from_rotvec(rng.normal(0.0, cfg.extrinsic_noise_rad, 3)).as_matrix()
    return dR @ R, p + rng.normal(0.0, cfg.extrinsic_noise_m, 3)


def reconstruct_fingertip(model, data, cam: str, rgb, depth, seg, R_cv_cal, p_cal, C_data, rng, cfg, *,
                          flange_pose=None) -> dict:
    """Fingertip centre and pad centres (flange frame) from one RGB-D view
    (module docstring). ``flange_pose``: the measured (telemetry) flange
    pose (R, p); None reads the simulator's flange site (nominal robot)."""
    import mujoco

    from knowbody_jax.sim import control
    from knowbody_jax.sim.render import Intrinsics

    H, W = depth.shape
    K = Intrinsics.from_model(model, cam, W, H)
    geom = mujoco.mjtObj.mjOBJ_GEOM
    ids = [mujoco.mj_name2id(model, geom, n) for n in ("pad_left", "pad_right")]
    masks = [(seg[..., 0] == i) & (seg[..., 1] == int(geom)) for i in ids]
    counts = [int(m.sum()) for m in masks]
    out = {"camera": cam, "pad_pixels": counts, "visible": min(counts) >= cfg.min_pad_pixels}
    if not out["visible"]:
        out["reason"] = f"a pad is not visible from {cam} ({counts} pixels < {cfg.min_pad_pixels})"
        return out
    Rf, pf = control.site_pose(model, data, "flange") if flange_pose is None else flange_pose  # telemetry
    R_et = np.asarray(decode_value(C_data["tcp"]["R_ee_tcp"]), float)
    p_et = np.asarray(decode_value(C_data["tcp"]["p_ee_tcp"]), float)
    R_bt, p_bt = Rf @ R_et, pf + Rf @ p_et  # declared tcp (gripper) frame in the base
    pts_t = []
    zs = []
    for m in masks:
        r, c = np.nonzero(m)
        Z = depth[r, c].astype(float) + rng.normal(0.0, cfg.depth_noise_m, r.size)
        P_cam = back_project(np.stack([c + 0.5, r + 0.5], 1), Z, (K.fx, K.fy), (K.cx, K.cy))
        P_base = p_cal[None, :] + P_cam @ R_cv_cal.T
        pts_t.append((P_base - p_bt[None, :]) @ R_bt)  # tcp-frame points
        zs.append(Z)
    P = np.concatenate(pts_t, 0)
    lo, hi = np.percentile(P, 2, axis=0), np.percentile(P, 98, axis=0)
    z_tip = float(np.mean([np.percentile(q[:, 2], 98) for q in pts_t]))  # each pad's tip, averaged
    est_t = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), z_tip])
    r_ee = p_et + R_et @ est_t
    pad_c = [p_et + R_et @ q.mean(axis=0) for q in pts_t]  # pad centres (flange frame)
    Zm = float(np.median(np.concatenate(zs)))
    foot = Zm / K.fx  # m per pixel at the pads
    dist = float(np.linalg.norm(p_cal - (pf + Rf @ r_ee)))
    half = 2.0 * (foot + cfg.depth_noise_m) + 2.0 * (cfg.extrinsic_noise_m + cfg.extrinsic_noise_rad * dist)
    out.update(r_ee=r_ee, err=np.full(3, half), median_depth_m=Zm, pixel_footprint_m=foot,
               points_tcp=P, bbox=_bbox(masks), pad_left_center_ee=pad_c[0], pad_right_center_ee=pad_c[1])
    return out


def _bbox(masks, margin: int = 16):
    r, c = np.nonzero(masks[0] | masks[1])
    return [int(max(r.min() - margin, 0)), int(r.max() + margin + 1), int(max(c.min() - margin, 0)),
            int(c.max() + margin + 1)]


def driver_telemetry(obs: dict, decl_chain, C_data: dict, joint_offsets=None) -> dict:
    """What the robot's driver reports for one ``sim.control.observe``
    result (module docstring): ``q`` = encoder reading (true q +
    ``joint_offsets``), flange pose = declared chain FK of that reading, tcp
    pose = flange x declared tcp, wrist camera pose = flange x datasheet
    mount (MuJoCo camera axes, as ``observe``). Images, time and opening are
    kept. The input is not modified."""
    from knowbody_jax.kinematics import fk_site_batch

    out = dict(obs)
    q = np.asarray(obs["q"], float)
    if joint_offsets is not None:
        q = q + np.asarray(joint_offsets, float).reshape(q.shape)
    R_b, p_b = fk_site_batch(decl_chain, np.asarray(q, float)[None, :].astype(decl_chain.dtype), "flange")
    Rf, pf = np.asarray(R_b[0], float), np.asarray(p_b[0], float)
    tcp, cam = C_data["tcp"], C_data["cameras"]["wrist"]
    R_et, p_et = (np.asarray(decode_value(tcp[k]), float) for k in ("R_ee_tcp", "p_ee_tcp"))
    R_ec, p_ec = (np.asarray(decode_value(cam[k]), float) for k in ("R_ee_cam", "p_ee_cam"))
    out.update(q=q, R_t=Rf, p_t=pf, R_ee=Rf @ R_et, p_ee=pf + Rf @ p_et, R_cam=Rf @ R_ec @ R_CV_FROM_MJ,
               p_cam=pf + Rf @ p_ec)
    return out


def _achieved_from(before: dict, after: dict, ach: dict) -> dict:
    """``ach`` with its flange-pose quantities recomputed from telemetry
    (paper: d_m^ee = R_m^T (p_{m+1} - p_m))."""
    R_t, p_t, R_t1, p_t1 = before["R_t"], before["p_t"], after["R_t"], after["p_t"]
    M = R_t.T @ R_t1
    ang = float(np.arctan2(0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]),
                           0.5 * (np.trace(M) - 1.0)))
    return dict(ach) | {"R_t": R_t, "p_t": p_t, "R_t1": R_t1, "p_t1": p_t1, "d_base": p_t1 - p_t,
                        "d_ee": R_t.T @ (p_t1 - p_t), "R_rel": M, "rot_angle": ang,
                        "opening_before": before["opening"], "opening_after": after["opening"]}


Put = Callable[..., object]  # put(kind, content, **append_kwargs) -> evidence Record
Say = Callable[[str, int, int], None]


class SimRecorder:
    """The simulated robot and cameras behind ``body.init.record``.

    ``model``: the scene the robot is recorded in (default: the nominal
    ``bread_basket`` scene; a sampled robot's model, ``sim.hardware``,
    deviates from the datasheet); ``joint_offsets``: the encoder calibration
    error (7,) of that robot (measured q = true q + offsets), None for none.
    ``declared_configuration(config)``: C's data from the NOMINAL MJCF (the
    datasheet), whatever ``model`` is; ``trajectory(put, put_obs, config,
    rng, say)``: tau_0 (grasp the bread, place it in the basket) with wrist
    RGB-D, every observation / request / achieved motion (driver telemetry,
    module docstring) and each move's tracked correspondences into E;
    returns the correspondence records. ``survey(put, config, C_data, rng,
    say)``: the fingertip survey (module docstring); returns the
    reconstruction records. ``put`` appends one record to E
    (``EvidenceStore.append`` keywords) and counts it.
    """

    def __init__(self, model=None, *, joint_offsets=None):
        import mujoco

        from knowbody_jax.sim import control
        from knowbody_jax.sim.tasks import TASKS

        self.nominal_model = TASKS[SCENE_TASK].load_model()  # the datasheet: C comes from here
        self.model = self.nominal_model if model is None else model
        self.data = mujoco.MjData(self.model)
        self.chain = control.chain_for(self.model)  # the simulator's controller (scripted motions)
        self.declared_chain = control.chain_for(self.nominal_model)  # the driver's FK
        self.joint_offsets = None if joint_offsets is None else np.asarray(joint_offsets, float).reshape(-1)
        self._decl = declared_configuration(self.nominal_model, self.declared_chain)

    def declared_configuration(self, config) -> dict:
        return declared_configuration(self.nominal_model, self.declared_chain, config.width, config.height,
                                      (config.survey_width, config.survey_height))

    def telemetry(self, obs: dict) -> dict:
        """The driver's report of one simulator observation (``driver_telemetry``)."""
        return driver_telemetry(obs, self.declared_chain, self._decl, self.joint_offsets)

    def trajectory(self, put: Put, put_obs, config, rng, say: Say) -> list:
        from knowbody_jax.sim import control
        from knowbody_jax.sim.correspondences import TrackConfig, track
        from knowbody_jax.sim.render import Renderer

        model, data = self.model, self.data
        say("trajectory", 0, 1)
        with Renderer(model, config.width, config.height) as rend:
            raw = control.record_offtask_trajectory(model, data, rend, rng, chain=self.chain)
        say("trajectory", 1, 1)
        tel: dict[int, dict] = {}  # one telemetry dict per simulator observation (shared by neighbours)

        def t_of(o):
            if id(o) not in tel:  # (setdefault would evaluate the telemetry every time)
                tel[id(o)] = self.telemetry(o)
            return tel[id(o)]

        traj = []
        for tr in raw:
            b, a = t_of(tr.obs_before), t_of(tr.obs_after)
            req = dict(tr.req)
            if "d_base" in req:
                req["d_ee"] = b["R_t"].T @ (np.asarray(req["target_p"], float) - b["p_ee"])
            traj.append(control.Transition(b, req, _achieved_from(b, a, tr.ach), a))
        prev, oid = put_obs(traj[0].obs_before, "tau0 start")
        tcfg = TrackConfig()
        corr_recs = []
        for m, tr in enumerate(traj):
            req = put("request", jsonable(tr.req) | {"source": "scripted off-task trajectory"},
                      observation_id=oid, source_ids=[prev.record_id])
            after, oid = put_obs(tr.obs_after, f"after {tr.req['kind']} {tr.req['phase']} {m}")
            ach = put("achieved_motion", jsonable(tr.ach) | {"rotvec_ee": _rotvec(tr.ach["R_rel"]).tolist()},
                      observation_id=oid, source_ids=[req.record_id, after.record_id])
            if tr.req["kind"] == "move":
                c = track(tr.obs_before["rgb"], tr.obs_after["rgb"], tr.obs_after["depth"], tr.obs_before["depth"],
                          tcfg)
                corr_recs.append(put(
                    "measurement", {"what": "correspondences", "method": "shi-tomasi + pyramidal LK, "
                                    "forward-backward check", "config": dataclasses.asdict(tcfg),
                                    "n_detected": c.n_detected, "n_tracked": c.n_tracked,
                                    "n_valid": int(c.valid.sum()), "image_size": list(c.image_size),
                                    "d_ee": tr.ach["d_ee"].tolist(),
                                    "rotvec_ee": _rotvec(tr.ach["R_rel"]).tolist(), "group": 0,
                                    "phase": tr.req["phase"]},
                    observation_id=oid, source_ids=[prev.record_id, after.record_id, ach.record_id],
                    arrays={"xi": c.xi, "xi_next": c.xi_next, "depth_next": c.depth_next, "valid": c.valid,
                            "depth_before": c.depth}))
            prev = after
            say("evidence", m + 1, len(traj))
        return corr_recs

    def survey(self, put: Put, config, C_data: dict, rng, say: Say) -> list:
        import mujoco

        from knowbody_jax.body.codec import observation_content
        from knowbody_jax.sim import control
        from knowbody_jax.sim.render import camera_pose
        from knowbody_jax.sim.tasks import rot_z

        model, data, ep = self.model, self.data, config.episode_id
        seg_r = mujoco.Renderer(model, config.survey_height, config.survey_width)
        dep_r = mujoco.Renderer(model, config.survey_height, config.survey_width)
        rgb_r = mujoco.Renderer(model, config.survey_height, config.survey_width)
        seg_r.enable_segmentation_rendering()
        dep_r.enable_depth_rendering()
        cal = {}
        for cam in config.survey_cameras:
            Rc, pc = camera_pose(model, data, cam)
            cal[cam] = calibrated_extrinsics(Rc @ R_CV_FROM_MJ, pc, rng, config)
        recs = []
        n_steps = len(config.survey_poses) * len(config.survey_openings)
        k = 0
        try:
            for pi, (x, y, z, yaw) in enumerate(config.survey_poses):
                R_s = rot_z(yaw) @ np.diag([1.0, -1.0, -1.0])
                res = control.move_tip_to(model, data, self.chain, [x, y, z], R_s, "tcp")
                for g_cmd in config.survey_openings:
                    control.set_gripper(model, data, g_cmd)
                    control.step_sim(model, data, 30)
                    o = self.telemetry(control.observe(model, data, None))
                    g = round(float(o["opening"]), 4)
                    orec = put("observation", observation_content(o, label=f"fingertip survey pose {pi} opening "
                                                                      f"{g_cmd}") | {"move_ok": bool(res.ok)},
                               observation_id=f"{ep}:survey{pi}:g{g_cmd:.4f}")
                    for cam in config.survey_cameras:
                        rgb_r.update_scene(data, camera=cam)
                        dep_r.update_scene(data, camera=cam)
                        seg_r.update_scene(data, camera=cam)
                        rgb, depth = rgb_r.render().copy(), dep_r.render().astype(np.float32)
                        seg = seg_r.render().copy()
                        rr = reconstruct_fingertip(model, data, cam, rgb, depth, seg, *cal[cam], C_data, rng, config,
                                                   flange_pose=(o["R_t"], o["p_t"]))
                        content = {"what": "fingertip_reconstruction", "part": declared.FINGERTIP_PART,
                                   "camera": cam, "frame": declared.EE_FRAME, "unit": "m", "opening_m": g,
                                   "commanded_opening_m": float(g_cmd), "survey_pose": pi,
                                   "source": f"rgbd:{cam}:pose{pi}",
                                   "method": "segmented pad pixels, depth back-projection, calibrated extrinsics",
                                   "visible": rr["visible"], "pad_pixels": rr["pad_pixels"]}
                        kw: dict = {}
                        if rr["visible"]:
                            content.update(r_ee=rr["r_ee"].tolist(), err=rr["err"].tolist(),
                                           pad_left_center_ee=rr["pad_left_center_ee"].tolist(),
                                           pad_right_center_ee=rr["pad_right_center_ee"].tolist(),
                                           median_depth_m=rr["median_depth_m"],
                                           pixel_footprint_m=rr["pixel_footprint_m"])
                            a0, a1, b0, b1 = rr["bbox"]
                            kw["arrays"] = {"pad_points_tcp": rr["points_tcp"].astype(np.float32),
                                            "depth_crop": depth[a0:a1, b0:b1]}
                            if config.store_images:
                                kw["images"] = {"rgb_crop": rgb[a0:a1, b0:b1]}
                        else:
                            content["reason"] = rr["reason"]
                        recs.append(put("measurement", content, observation_id=orec.observation_id,
                                        source_ids=[orec.record_id], **kw))
                    k += 1
                    say("survey", k, n_steps)
        finally:
            for r_ in (seg_r, dep_r, rgb_r):
                r_.close()
        return recs
