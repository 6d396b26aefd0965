"""Initialization B0 = C(tau_0, H): one off-task trajectory plus declared hardware.

Paper: section "Body Representation and Initialization" ("Initialize from
one off-task trajectory": d_m^eef = R_m^T (p_{m+1} - p_m) paired with the
actual before/after observations; "Each component records whether it derives
from the seed trajectory, declared hardware, an independent measurement, or
a later interaction"), eq:method_projection, appendix "Body Estimation".

What ``initialize_body`` does, in order
---------------------------------------
1. Records tau_0 in the simulator (``sim.control.record_offtask_trajectory``:
   grasp the bread, place it in the basket) with wrist RGB-D.
2. Stores every observation (RGB as a PNG blob, depth as an ``.npy`` blob,
   telemetry as content), request and achieved motion in E, episode
   ``config.episode_id``; observation ids ``<episode>:o<k>``.
3. Tracks corners between each move's before/after wrist images
   (``sim.correspondences.track``), stores each set as a ``measurement``
   record citing both observations and the achieved motion, and fits the
   local response R (``estimators.response.fit_response``) from the move
   transitions (gripper actions and the orientation move carry no
   translation pair). A ``measurement`` record of the fit cites every
   correspondence record.
4. Surveys the permanent fingertip geometry G: at ``survey_openings`` and
   ``survey_poses`` the two third-person RGB-D cameras (``left``, ``right``)
   reconstruct the fingertip centre (below); with the declared 2F-85
   geometry that gives >= 3 independently sourced estimates per opening,
   pooled by ``estimators.offsets.pool_offsets`` (componentwise median and
   envelope). Each source is its own evidence record.
5. Builds C from the MJCF chain and camera models (declared hardware H), D
   (support: image box, motion range, excitation rank, measured openings)
   and V (sources and the seed fit's whole-transition holdouts), and
   publishes B0 into the registry with per-component provenance.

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
percentile): the pads' bottom faces carry the fingertip points. The stated
input half-width per axis is ``2 * (pixel footprint + depth noise) +
2 * (calibration position error + calibration angle error * distance)``
(two standard deviations of each term). Partial visibility biases a single
view (the finger capsules hide most of a closed pad; one camera sees one
side): those biases are real disagreement between sources and enter the
pooled envelope. Everything is reported in the end-effector
(flange) frame, the frame of R_t and d_ee.

The declared-hardware source is the 2F-85 datasheet relation (FACTS.md):
fingertip centre at the tcp when closed and 14 mm closer to the gripper
base fully open (130 vs 144 mm), linear in the opening, half-width
``declared_error_m``.

Frames: base = world; the end-effector frame is the flange (``R_t``, ``p_t``
of ``sim.control.observe``). Camera frames in C are OpenCV's (x right, y
down, z forward); MuJoCo's camera axes are converted.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import knowbody_jax  # noqa: F401  (XLA flags, GL backend before jax / mujoco)
from knowbody_jax._host import back_project

__all__ = [
    "InitConfig",
    "InitResult",
    "initialize_body",
    "declared_configuration",
    "declared_fingertip",
    "true_fingertip_ee",
    "response_config_for",
    "chain_from_component",
    "encode_chain",
    "build_transitions",
    "declared_body",
    "observation_content",
    "record_observation",
    "main",
    "EE_FRAME",
    "FINGERTIP_PART",
]

EE_FRAME = "flange"
FINGERTIP_PART = "fingertip_center"
SCENE = "task_bread_basket.xml"
INSTALLATION_ID = "sim-fr3-2f85like-wristcam-v1"
R_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (x right, y up, z back) -> OpenCV


@dataclasses.dataclass(frozen=True)
class InitConfig:
    """Settings of ``initialize_body`` (all hashable)."""

    seed: int = 0
    episode_id: str = "tau0"
    width: int = 320  # wrist camera mode (px)
    height: int = 180
    survey_width: int = 1280  # third-person survey renders (px)
    survey_height: int = 720
    survey_openings: tuple[float, ...] = (0.0, 0.0425, 0.085)
    survey_poses: tuple[tuple[float, float, float, float], ...] = ((0.50, 0.02, 0.30, 1.5708),
                                                                 (0.56, -0.04, 0.26, 1.25))
    survey_cameras: tuple[str, ...] = ("left", "right")
    depth_noise_m: float = 0.0005
    extrinsic_noise_m: float = 0.001
    extrinsic_noise_rad: float = 0.001
    declared_error_m: float = 0.002
    min_pad_pixels: int = 20
    max_transitions: int = 64  # padding T of the response fit
    store_images: bool = True
    allow_existing: bool = False  # publish even if the registry already has a body


@dataclasses.dataclass(frozen=True)
class InitResult:
    """What ``initialize_body`` produced."""

    body_id: str
    knowledge_id: str
    body: Any  # store.Body
    provenance: dict
    response_stats: dict
    fingertip: dict  # opening -> pooled r_ee, envelope, n_sources
    record_counts: dict
    observation_ids: tuple[str, ...]
    transition_record_ids: tuple[str, ...]  # correspondence records, one per transition

    def summary(self) -> dict:
        return {"body_id": self.body_id, "knowledge_id": self.knowledge_id,
                "config_id": self.body.config_id, "component_versions": self.body.component_versions,
                "provenance": {k: v.to_json() | {"source_ids": f"{len(v.source_ids)} ids"}
                               for k, v in self.provenance.items()},
                "response": self.response_stats, "fingertip": self.fingertip, "records": self.record_counts}


# ----------------------------------------------------------------- helpers
def _arr(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _jsonable(d: dict) -> dict:
    """Telemetry dict -> JSON-able content (arrays as lists, images dropped)."""
    out = {}
    for k, v in d.items():
        if k in ("rgb", "depth", "views"):
            continue
        if isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif isinstance(v, (np.floating, np.integer, np.bool_)):
            out[k] = v.item()
        else:
            out[k] = v
    return out


def observation_content(obs: dict, *, label: str = "", image_size: tuple[int, int] | None = None) -> dict:
    """The content of an ``observation`` record from ``sim.control.observe``
    output (the telemetry the queries read: q, opening, R_t, p_t, ...)."""
    c = _jsonable(obs) | {"label": label, "ee_frame": EE_FRAME, "depth_unit": "m", "camera_axes_R_cam": "mujoco"}
    if image_size is not None:
        c["image_size"] = [int(image_size[0]), int(image_size[1])]
    elif obs.get("rgb") is not None:
        c["image_size"] = [int(obs["rgb"].shape[1]), int(obs["rgb"].shape[0])]
    return c


def record_observation(evidence, episode_id: str, obs: dict, observation_id: str, *, label: str = "",
                       store_images: bool = True, source_ids=()):
    """Append one observation (telemetry + wrist RGB PNG + depth .npy) to E."""
    kw = {}
    if store_images and obs.get("rgb") is not None:
        kw = {"images": {"wrist_rgb": obs["rgb"]}, "arrays": {"wrist_depth": np.asarray(obs["depth"], np.float32)}}
    return evidence.append("observation", observation_content(obs, label=label), episode_id=episode_id,
                           observation_id=observation_id, source_ids=list(source_ids), **kw)


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, float)).as_rotvec()


def response_config_for(width: int, height: int):
    """The ResponseConfig of a wrist camera mode (normalization W x H)."""
    from knowbody_jax.estimators.response import ResponseConfig

    return ResponseConfig(image_size=(int(width), int(height)))


# ------------------------------------------------------------ declared C
def encode_chain(chain) -> dict:
    """A Chain as JSON data (leaves as arrays, static fields as lists)."""
    leaves, static = {}, {}
    for f in dataclasses.fields(chain):
        v = getattr(chain, f.name)
        if f.metadata.get("static", False):
            static[f.name] = [list(x) if isinstance(x, tuple) else x for x in v]
        else:
            leaves[f.name] = np.asarray(v, float)
    return {"leaves": leaves, "static": static}


def chain_from_component(C, dtype=None):
    """The kinematics.Chain stored in a C component (``BodyComponent`` or data)."""
    import jax.numpy as jnp

    from knowbody_jax.kinematics import Chain
    from knowbody_jax.store.canonical import decode_array

    data = C.data if hasattr(C, "data") else C
    ch = data["chain"]
    dt = (jnp.float64 if __import__("jax").config.jax_enable_x64 else jnp.float32) if dtype is None else dtype
    leaves = {k: jnp.asarray(decode_array(v), dt) for k, v in ch["leaves"].items()}
    static = {k: tuple(tuple(x) if isinstance(x, list) else x for x in v) for k, v in ch["static"].items()}
    return Chain(**leaves, **static)


def _camera_models(model, data, chain, width: int, height: int, survey: tuple[int, int]) -> dict:
    """Declared camera models: intrinsics per mode and mounting (OpenCV axes)."""
    from knowbody_jax.sim import control
    from knowbody_jax.sim.render import Intrinsics, camera_pose

    Rf, pf = control.site_pose(model, data, "flange")
    cams = {}
    for name in ("wrist", "left", "right"):
        Rc, pc = camera_pose(model, data, name)
        R_cv = Rc @ R_CV_FROM_MJ
        W, H = (width, height) if name == "wrist" else survey
        K = Intrinsics.from_model(model, name, W, H)
        intr = {"width": W, "height": H, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                "model": "pinhole", "pixel_centre": "index + 0.5"}
        if name == "wrist":
            cams[name] = {"mount": EE_FRAME, "R_ee_cam": Rf.T @ R_cv, "p_ee_cam": Rf.T @ (pc - pf),
                          "mode": f"rgbd_{W}x{H}", "intrinsics": intr, "axes": "opencv"}
        else:
            cams[name] = {"mount": "base", "R_base_cam": R_cv, "p_base_cam": pc,
                          "mode": f"rgbd_{W}x{H}", "intrinsics": intr, "axes": "opencv"}
    return cams


def declared_configuration(model, chain, width: int = 320, height: int = 180,
                           survey: tuple[int, int] = (1280, 720)) -> dict:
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
        "installation_id": INSTALLATION_ID,
        "robot": "franka_fr3 (DH from Franka's specifications)",
        "mjcf": {"file": "fr3.xml", "sha256": hashlib.sha256(fr3.read_bytes()).hexdigest()},
        "ee_frame": EE_FRAME,
        "chain": encode_chain(chain),
        "tcp": {"R_ee_tcp": Rf.T @ Rt, "p_ee_tcp": Rf.T @ (pt - pf)},
        "gripper": {"model": "robotiq_2f85_like", "stroke_m": [0.0, 0.085]},
        "cameras": _camera_models(model, d, chain, width, height, survey),
        "units": {"length": "m", "angle": "rad"},
    }


def declared_fingertip(C_data: dict, opening: float) -> np.ndarray:
    """Datasheet fingertip centre (flange frame) at ``opening`` (m):
    the tcp when closed, 14 mm toward the gripper base fully open (linear)."""
    R_et = _arr(_decode(C_data["tcp"]["R_ee_tcp"]))
    p_et = _arr(_decode(C_data["tcp"]["p_ee_tcp"]))
    back = 0.014 * float(np.clip(opening, 0.0, 0.085)) / 0.085  # FACTS: 144 mm closed, 130 mm open
    return p_et + R_et @ np.array([0.0, 0.0, -back])


def _decode(v):
    from knowbody_jax.store.canonical import decode_array, is_encoded_array

    return decode_array(v) if is_encoded_array(v) else v


def true_fingertip_ee(model, data) -> np.ndarray:
    """Simulator truth (for tests only): midpoint of the ``left_tip`` /
    ``right_tip`` sites in the flange frame."""
    from knowbody_jax.sim import control

    Rf, pf = control.site_pose(model, data, "flange")
    _, pl = control.site_pose(model, data, "left_tip")
    _, pr = control.site_pose(model, data, "right_tip")
    return Rf.T @ (0.5 * (pl + pr) - pf)


# ------------------------------------------------------- transitions
def build_transitions(corrs: Sequence, d_ee: Sequence, rotvec_ee: Sequence, groups: Sequence[int],
                      t_max: int, dtype=None):
    """Padded ``estimators.response.Transitions`` (T = t_max) from per-move
    correspondences (``sim.correspondences.Correspondences``)."""
    import jax.numpy as jnp

    from knowbody_jax.estimators.response import Transitions

    n = len(corrs)
    if n > t_max:
        raise ValueError(f"{n} transitions exceed the padding t_max={t_max}")
    N = corrs[0].xi.shape[0] if n else 1
    xi = np.full((t_max, N, 2), 0.5)
    xin = np.full((t_max, N, 2), 0.5)
    Z = np.ones((t_max, N))
    cv = np.zeros((t_max, N), bool)
    d = np.zeros((t_max, 3))
    rv = np.zeros((t_max, 3))
    g = np.zeros(t_max, np.int32)
    valid = np.zeros(t_max, bool)
    for t, c in enumerate(corrs):
        xi[t], xin[t], cv[t] = c.xi, c.xi_next, c.valid
        Z[t] = np.where(c.valid, c.depth_next, 1.0)
        d[t], rv[t], g[t], valid[t] = d_ee[t], rotvec_ee[t], groups[t], True
    dt = (jnp.float64 if __import__("jax").config.jax_enable_x64 else jnp.float32) if dtype is None else dtype
    f = lambda a: jnp.asarray(a, dt)  # noqa: E731
    return Transitions(xi=f(xi), xi_next=f(xin), depth_next=f(Z), corr_valid=jnp.asarray(cv), d_ee=f(d),
                       rotvec_ee=f(rv), group=jnp.asarray(g), valid=jnp.asarray(valid))


# ----------------------------------------------------- fingertip survey
def _calibrated_extrinsics(R, p, rng, cfg: InitConfig):
    """The camera pose as calibrated: truth with a small fixed error."""
    from scipy.spatial.transform import Rotation

    dR = Rotation.from_rotvec(rng.normal(0.0, cfg.extrinsic_noise_rad, 3)).as_matrix()
    return dR @ R, p + rng.normal(0.0, cfg.extrinsic_noise_m, 3)


def _reconstruct_fingertip(model, data, cam: str, rgb, depth, seg, R_cv_cal, p_cal, C_data, rng,
                           cfg: InitConfig) -> dict:
    """Fingertip centre (flange frame) from one RGB-D view (module docstring)."""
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
    Rf, pf = control.site_pose(model, data, "flange")  # measured flange pose (telemetry)
    R_et = _arr(_decode(C_data["tcp"]["R_ee_tcp"]))
    p_et = _arr(_decode(C_data["tcp"]["p_ee_tcp"]))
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
    est_t = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), hi[2]])
    r_ee = p_et + R_et @ est_t
    Zm = float(np.median(np.concatenate(zs)))
    foot = Zm / K.fx  # m per pixel at the pads
    dist = float(np.linalg.norm(p_cal - (pf + Rf @ r_ee)))
    half = 2.0 * (foot + cfg.depth_noise_m) + 2.0 * (cfg.extrinsic_noise_m + cfg.extrinsic_noise_rad * dist)
    out.update(r_ee=r_ee, err=np.full(3, half), median_depth_m=Zm, pixel_footprint_m=foot,
               points_tcp=P, bbox=_bbox(masks))
    return out


def _bbox(masks, margin: int = 16):
    r, c = np.nonzero(masks[0] | masks[1])
    return [int(max(r.min() - margin, 0)), int(r.max() + margin + 1), int(max(c.min() - margin, 0)),
            int(c.max() + margin + 1)]


# --------------------------------------------------------------- the run
def initialize_body(store, config: InitConfig = InitConfig(), *, progress=None, model=None) -> InitResult:
    """Record tau_0, fill E, fit R, survey G, build and publish B0 (module
    docstring). ``store``: an open ``knowbody_jax.store.Store``.
    ``progress(stage: str, k: int, n: int)`` is called along the way."""
    import jax
    import jax.numpy as jnp
    import mujoco

    from knowbody_jax.estimators import offsets, response
    from knowbody_jax.sim import control
    from knowbody_jax.sim.correspondences import TrackConfig, track
    from knowbody_jax.sim.render import Renderer, camera_pose
    from knowbody_jax.sim.tasks import TASKS, rot_z
    from knowbody_jax.store import Body, BodyComponent, Knowledge, Provenance, config_id_of

    say = progress or (lambda stage, k, n: None)
    reg = store.registry
    if reg.head() is not None and not config.allow_existing:
        raise RuntimeError(f"the registry in {store.root} already has a published body {reg.head()[0]}; "
                           "B0 initializes an empty registry (pass allow_existing to publish anyway)")
    if reg.open_episode() is not None:
        raise RuntimeError(f"episode {reg.open_episode().episode_id} is open: B0 is published between episodes")
    ev = store.evidence
    ep = config.episode_id
    rng = np.random.default_rng(config.seed)
    model = TASKS["bread_basket"].load_model() if model is None else model
    data = mujoco.MjData(model)
    chain = control.chain_for(model)
    survey_hw = (config.survey_width, config.survey_height)
    C_data = declared_configuration(model, chain, config.width, config.height, survey_hw)
    counts: dict[str, int] = {}

    def put(kind, content, **kw):
        counts[kind] = counts.get(kind, 0) + 1
        return ev.append(kind, content, episode_id=ep, **kw)

    declared_rec = put("measurement", {
        "what": "declared_hardware", "installation_id": INSTALLATION_ID, "mjcf": C_data["mjcf"],
        "document": "Robotiq 2F-85 specification (FACTS.md): stroke 0-85 mm; gripper base to fingertip "
                    "centre about 130 mm fully open, 144 mm closed; coupling plate 6 mm; Franka FR3 DH "
                    "table and joint limits from Franka's specifications",
        "tcp": C_data["tcp"], "cameras": C_data["cameras"]})

    # 1-2. tau_0 with wrist RGB-D, every observation / request / achieved motion in E
    say("trajectory", 0, 1)
    with Renderer(model, config.width, config.height) as rend:
        traj = control.record_offtask_trajectory(model, data, rend, rng, chain=chain)
    say("trajectory", 1, 1)
    obs_recs: list = []
    obs_ids: list[str] = []

    def put_obs(o: dict, label: str):
        oid = f"{ep}:o{len(obs_ids):03d}"
        counts["observation"] = counts.get("observation", 0) + 1
        rec = record_observation(ev, ep, o, oid, label=label, store_images=config.store_images)
        obs_recs.append(rec)
        obs_ids.append(oid)
        return rec

    prev = put_obs(traj[0].obs_before, "tau0 start")
    tcfg = TrackConfig()
    corr_recs, corrs, d_ee, rv, groups = [], [], [], [], []
    for m, tr in enumerate(traj):
        req = put("request", _jsonable(tr.req) | {"source": "scripted off-task trajectory"},
                  observation_id=obs_ids[-1], source_ids=[prev.record_id])
        after = put_obs(tr.obs_after, f"after {tr.req['kind']} {tr.req['phase']} {m}")
        ach = put("achieved_motion", _jsonable(tr.ach) | {"rotvec_ee": _rotvec(tr.ach["R_rel"]).tolist()},
                  observation_id=obs_ids[-1], source_ids=[req.record_id, after.record_id])
        if tr.req["kind"] == "move":
            c = track(tr.obs_before["rgb"], tr.obs_after["rgb"], tr.obs_after["depth"], tr.obs_before["depth"], tcfg)
            cr = put("measurement", {"what": "correspondences", "method": "shi-tomasi + pyramidal LK, "
                                     "forward-backward check", "config": dataclasses.asdict(tcfg),
                                     "n_detected": c.n_detected, "n_tracked": c.n_tracked,
                                     "n_valid": int(c.valid.sum()), "image_size": list(c.image_size),
                                     "d_ee": tr.ach["d_ee"].tolist(), "phase": tr.req["phase"]},
                     observation_id=obs_ids[-1], source_ids=[prev.record_id, after.record_id, ach.record_id],
                     arrays={"xi": c.xi, "xi_next": c.xi_next, "depth_next": c.depth_next,
                             "valid": c.valid})
            corr_recs.append(cr)
            corrs.append(c)
            d_ee.append(tr.ach["d_ee"])
            rv.append(_rotvec(tr.ach["R_rel"]))
            groups.append(0)  # one physical episode: one group
        prev = after
        say("evidence", m + 1, len(traj))

    # 3. response fit
    rcfg = response_config_for(config.width, config.height)
    trs = build_transitions(corrs, d_ee, rv, groups, max(config.max_transitions, len(corrs)))
    model_R, masks = response.fit_response_with_masks(trs, rcfg)
    model_R = jax.tree_util.tree_map(np.asarray, model_R)
    stats = {f.name: _num(getattr(model_R.stats, f.name)) for f in dataclasses.fields(model_R.stats)}
    used = np.asarray(masks.used)[: len(corrs)]
    fit_rec = put("measurement", {
        "what": "response_fit", "equation": "eq:method_projection / eq:response_parameterization",
        "status": _status_word(model_R.status), "reason": int(model_R.reason), "stats": stats,
        "config": dataclasses.asdict(rcfg), "n_transitions": len(corrs),
        "used_record_ids": [r.record_id for r, u in zip(corr_recs, used) if u]},
        source_ids=[r.record_id for r in corr_recs])
    say("fit", 1, 1)

    # 4. fingertip survey (G)
    seg_r = mujoco.Renderer(model, config.survey_height, config.survey_width)
    dep_r = mujoco.Renderer(model, config.survey_height, config.survey_width)
    rgb_r = mujoco.Renderer(model, config.survey_height, config.survey_width)
    seg_r.enable_segmentation_rendering()
    dep_r.enable_depth_rendering()
    cal = {}
    for cam in config.survey_cameras:
        Rc, pc = camera_pose(model, data, cam)
        cal[cam] = _calibrated_extrinsics(Rc @ R_CV_FROM_MJ, pc, rng, config)
    sources: dict[float, list[dict]] = {}
    survey_ids: list[str] = []
    n_steps = len(config.survey_poses) * len(config.survey_openings)
    k = 0
    try:
        for pi, (x, y, z, yaw) in enumerate(config.survey_poses):
            R_s = rot_z(yaw) @ np.diag([1.0, -1.0, -1.0])
            res = control.move_tip_to(model, data, chain, [x, y, z], R_s, "tcp")
            for g_cmd in config.survey_openings:
                control.set_gripper(model, data, g_cmd)
                control.step_sim(model, data, 30)
                o = control.observe(model, data, None)
                g = round(float(o["opening"]), 4)
                orec = put("observation", observation_content(o, label=f"fingertip survey pose {pi} opening "
                                                                  f"{g_cmd}") | {"move_ok": bool(res.ok)},
                           observation_id=f"{ep}:survey{pi}:g{g_cmd:.4f}")
                survey_ids.append(orec.observation_id)
                for cam in config.survey_cameras:
                    rgb_r.update_scene(data, camera=cam)
                    dep_r.update_scene(data, camera=cam)
                    seg_r.update_scene(data, camera=cam)
                    rgb, depth, seg = rgb_r.render().copy(), dep_r.render().astype(np.float32), seg_r.render().copy()
                    rr = _reconstruct_fingertip(model, data, cam, rgb, depth, seg, *cal[cam], C_data, rng, config)
                    content = {"what": "fingertip_reconstruction", "part": FINGERTIP_PART, "camera": cam,
                               "frame": EE_FRAME, "unit": "m", "opening_m": g, "survey_pose": pi,
                               "method": "segmented pad pixels, depth back-projection, calibrated extrinsics",
                               "visible": rr["visible"], "pad_pixels": rr["pad_pixels"]}
                    kw: dict = {}
                    if rr["visible"]:
                        content.update(r_ee=rr["r_ee"].tolist(), err=rr["err"].tolist(),
                                       median_depth_m=rr["median_depth_m"],
                                       pixel_footprint_m=rr["pixel_footprint_m"])
                        a0, a1, b0, b1 = rr["bbox"]
                        kw["arrays"] = {"pad_points_tcp": rr["points_tcp"].astype(np.float32),
                                        "depth_crop": depth[a0:a1, b0:b1]}
                        if config.store_images:
                            kw["images"] = {"rgb_crop": rgb[a0:a1, b0:b1]}
                    else:
                        content["reason"] = rr["reason"]
                    mrec = put("measurement", content, observation_id=orec.observation_id,
                               source_ids=[orec.record_id], **kw)
                    if rr["visible"]:
                        sources.setdefault(g_cmd, []).append(
                            {"kind": "independent_measurement", "source": f"rgbd:{cam}:pose{pi}",
                             "record_id": mrec.record_id, "opening_m": g, "r_ee": rr["r_ee"], "err": rr["err"]})
                k += 1
                say("survey", k, n_steps)
    finally:
        for r_ in (seg_r, dep_r, rgb_r):
            r_.close()

    # pool per opening (declared hardware + measurements)
    openings, r_tab, env_tab, n_src, valid_tab, per_opening = [], [], [], [], [], []
    for g_cmd in config.survey_openings:
        srcs = sources.get(g_cmd, [])
        g_meas = float(np.median([s["opening_m"] for s in srcs])) if srcs else float(g_cmd)
        decl = {"kind": "declared_hardware", "source": "datasheet:robotiq_2f85", "record_id": declared_rec.record_id,
                "opening_m": g_meas, "r_ee": declared_fingertip(C_data, g_meas),
                "err": np.full(3, config.declared_error_m)}
        allsrc = [decl] + srcs
        P = jnp.asarray(np.stack([s["r_ee"] for s in allsrc]))
        E = jnp.asarray(np.stack([s["err"] for s in allsrc]))
        pooled = offsets.pool_offsets(P, E, jnp.ones(len(allsrc), bool))
        ok = int(pooled.status) == 0
        openings.append(g_meas)
        r_tab.append(np.asarray(pooled.point) if ok else np.zeros(3))
        env_tab.append(np.asarray(pooled.envelope) if ok else np.zeros(3))
        n_src.append(int(pooled.n_sources))
        valid_tab.append(ok)
        per_opening.append({"opening_m": g_meas, "status": _status_word(pooled.status),
                            "r_ee": r_tab[-1].tolist(), "envelope": env_tab[-1].tolist(),
                            "sources": [{"kind": s["kind"], "source": s["source"], "record_id": s["record_id"],
                                         "r_ee": np.asarray(s["r_ee"]).tolist(),
                                         "err": np.asarray(s["err"]).tolist()} for s in allsrc]})
    pool_rec = put("measurement", {"what": "fingertip_pooling", "part": FINGERTIP_PART, "frame": EE_FRAME,
                                   "unit": "m", "estimator": "componentwise median, envelope max(|p - m| + e)",
                                   "per_opening": per_opening},
                   source_ids=sorted({s["record_id"] for p in per_opening for s in p["sources"]}))
    say("pool", 1, 1)

    # 5. components
    meas_ids = sorted({s["record_id"] for p in per_opening for s in p["sources"]})
    C = BodyComponent("C", C_data, Provenance("declared_hardware", (declared_rec.record_id,),
                                              "declared chain, tcp, gripper and camera models (MJCF, datasheets)",
                                              {"mjcf": C_data["mjcf"]}))
    cfg = config_id_of(C)
    G = BodyComponent("G", {
        "ee_frame": EE_FRAME, "unit": "m",
        "parts": {FINGERTIP_PART: {"openings": np.asarray(openings), "r_ee": np.stack(r_tab),
                                   "envelope": np.stack(env_tab), "valid": np.asarray(valid_tab),
                                   "n_sources": np.asarray(n_src, np.int64),
                                   "description": "midpoint of the two finger pads' fingertip points"}},
        "pooling_record_id": pool_rec.record_id,
    }, Provenance("independent_measurement", (pool_rec.record_id, *meas_ids),
                  "pooled from declared hardware and third-person RGB-D reconstructions",
                  {"per_opening": [{"opening_m": p["opening_m"], "n_sources": n, "sources":
                                    [s["source"] for s in p["sources"]]} for p, n in zip(per_opening, n_src)]}))
    R_data = _encode_response(model_R, rcfg)
    R = BodyComponent("R", R_data, Provenance("seed_trajectory", (fit_rec.record_id,),
                                              "robust motion-balanced fit on tau_0 wrist correspondences",
                                              {"n_transitions": len(corrs), "n_used": int(used.sum())}),
                      bound_config=cfg)
    D = BodyComponent("D", {
        "camera": "wrist", "camera_mode": C_data["cameras"]["wrist"]["mode"],
        "image_box_normalized": np.asarray(model_R.support_box, float),
        "motion_range_m": np.asarray(model_R.motion_range, float),
        "excitation_rank": int(model_R.rank),
        "excited_basis_ee": np.asarray(model_R.U, float),
        "max_rotation_deg": rcfg.max_rotation_deg,
        "fingertip_openings_m": [float(min(openings)), float(max(openings))],
    }, Provenance("seed_trajectory", (fit_rec.record_id, pool_rec.record_id),
                  "support of the seed fit (inlier image box, motion range, excitation) and surveyed openings"),
        bound_config=cfg)
    V = BodyComponent("V", {
        "initialization": "B0 = C(tau_0, H)",
        "response_holdout": {"folds": rcfg.holdout_folds, "residual_px": stats["holdout_residual_px"],
                             "direction_error_deg": stats["holdout_direction_error_deg"],
                             "n_transitions": stats["n_holdout_transitions"]},
        "geometry_sources_per_opening": n_src,
        "independent_validation": "none yet: B0 is the seed; later candidates validate against it",
        "component_sources": {"C": "declared_hardware", "G": "independent_measurement",
                              "R": "seed_trajectory", "D": "seed_trajectory"},
    }, Provenance("seed_trajectory", (fit_rec.record_id, pool_rec.record_id, declared_rec.record_id),
                  "sources and seed-fit diagnostics of B0"), bound_config=cfg)
    body = Body(C, G, R, D, V)
    bid = reg.publish(body, Knowledge(), note="B0 = C(tau_0, H): off-task trajectory + declared hardware")
    put("publication", {"what": "B0", "body_id": bid, "config_id": body.config_id,
                        "component_versions": body.component_versions},
        source_ids=[fit_rec.record_id, pool_rec.record_id, declared_rec.record_id])
    fingertip = {f"{p['opening_m']:.4f}": {"r_ee": p["r_ee"], "envelope": p["envelope"], "n_sources": n,
                                          "status": p["status"]} for p, n in zip(per_opening, n_src)}
    return InitResult(bid, reg.head()[1], body, body.provenance, stats, fingertip, dict(counts),
                      tuple(obs_ids), tuple(r.record_id for r in corr_recs))


def _num(x):
    a = np.asarray(x)
    if a.ndim == 0:
        v = a.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v
    return [None if (isinstance(v, float) and not math.isfinite(v)) else v for v in a.tolist()]


def _status_word(code) -> str:
    from knowbody_jax.status import Status

    return Status(int(np.asarray(code))).word


_R_LEAVES = ("a", "b", "c", "U", "rank", "cov_abc", "support_box", "motion_range", "status", "reason")


def _encode_response(model, config) -> dict:
    """R's data: the ResponseModel leaves (stats with None for NaN) + config."""
    out = {k: np.asarray(getattr(model, k)) for k in _R_LEAVES}
    out["stats"] = {f.name: _num(getattr(model.stats, f.name)) for f in dataclasses.fields(model.stats)}
    out["config"] = dataclasses.asdict(config)
    out["ee_frame"] = EE_FRAME
    out["camera"] = "wrist"
    out["parameterization"] = "J_B(u, v) = [[-a + u c], [-b + v c]], (u, v) = (px / W, py / H)"
    return out


# ------------------------------------------------------ declared-only body
def declared_body(model=None, width: int = 320, height: int = 180, *, envelope_m: float = 0.002,
                  support_box=(0.1, 0.1, 0.9, 0.9)):
    """A body from declared hardware H alone (no trajectory): R is the exact
    pinhole response of the declared wrist camera (``[a; b; c] = K_n
    R_cam_ee``, rank 3, negligible covariance, support ``support_box`` in
    normalized coordinates), G the datasheet fingertip at the closed and
    open ends of the stroke with ``envelope_m``. Every component's provenance
    is ``declared_hardware``. For tests, benchmarks and as a reference; B0
    from ``initialize_body`` is what the harness pins."""
    import jax.numpy as jnp

    from knowbody_jax.estimators import response as rsp
    from knowbody_jax.sim import control
    from knowbody_jax.sim.tasks import TASKS
    from knowbody_jax.store import Body, BodyComponent, Provenance, config_id_of

    model = TASKS["bread_basket"].load_model() if model is None else model
    chain = control.chain_for(model)
    C = BodyComponent("C", declared_configuration(model, chain, width, height),
                      Provenance("declared_hardware", (), "declared chain, tcp, gripper and camera models"))
    cfg = config_id_of(C)
    cam = C.data["cameras"]["wrist"]
    intr = cam["intrinsics"]
    import jax

    dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    Kn = rsp.normalized_intrinsics(intr["fx"], intr["fy"], intr["cx"], intr["cy"], width, height, dt)
    a, b, c = rsp.response_from_camera(jnp.asarray(_arr(_decode(cam["R_ee_cam"])).T, dt), Kn)
    i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    f = lambda v: jnp.asarray(v, dt)  # noqa: E731
    stats = rsp.ResponseStats(
        singular_values=f([1.0, 1.0, 1.0]), excitation_condition=f(1.0), design_condition=f(1.0), sigma_px=f(0.0),
        inlier_fraction=f(1.0), n_transitions_input=i32(0), n_transitions_used=i32(0), n_groups_used=i32(0),
        n_rotation_excluded=i32(0), n_static_excluded=i32(0), n_nonfinite_motion=i32(0), n_inconsistent=i32(0),
        n_corr_valid=i32(0), n_corr_inliers=i32(0), n_masked_nonfinite=i32(0), n_nonpositive_depth=i32(0),
        holdout_residual_px=f(np.nan), holdout_direction_error_deg=f(np.nan), n_holdout_transitions=i32(0))
    model_R = rsp.ResponseModel(a=a, b=b, c=c, U=jnp.eye(3, dtype=dt), rank=i32(3),
                                cov_abc=1e-12 * jnp.eye(9, dtype=dt),
                                support_box=f(support_box), motion_range=f([0.0, 0.1]), stats=stats, status=i32(0),
                                reason=i32(0))
    rcfg = response_config_for(width, height)
    R = BodyComponent("R", _encode_response(model_R, rcfg), Provenance(
        "declared_hardware", (), "pinhole response of the declared wrist camera model"), bound_config=cfg)
    o = np.array([0.0, 0.085])
    r = np.stack([declared_fingertip(C.data, g) for g in o])
    G = BodyComponent("G", {"ee_frame": EE_FRAME, "unit": "m", "parts": {FINGERTIP_PART: {
        "openings": o, "r_ee": r, "envelope": np.full((2, 3), envelope_m), "valid": np.ones(2, bool),
        "n_sources": np.array([1, 1])}}}, Provenance("declared_hardware", (), "datasheet fingertip"))
    D = BodyComponent("D", {"camera": "wrist", "camera_mode": cam["mode"],
                            "image_box_normalized": np.asarray(support_box, float), "excitation_rank": 3,
                            "fingertip_openings_m": [0.0, 0.085]},
                      Provenance("declared_hardware", (), "declared support"), bound_config=cfg)
    V = BodyComponent("V", {"initialization": "declared hardware only", "independent_validation": "none"},
                      Provenance("declared_hardware", (), "no measurement"), bound_config=cfg)
    return Body(C, G, R, D, V)


# ------------------------------------------------------------------ CLI
def _print_result(res: InitResult, console) -> None:
    from rich.table import Table

    console.print(f"[bold]B0 published[/bold]: body id [cyan]{res.body_id}[/cyan]  "
                  f"(configuration {res.body.config_id}, knowledge {res.knowledge_id})")
    t = Table(title="components and provenance")
    for col in ("component", "version", "provenance", "sources", "note"):
        t.add_column(col)
    for name, comp in zip("CGRDV", (res.body.C, res.body.G, res.body.R, res.body.D, res.body.V)):
        p = comp.provenance
        t.add_row(name, comp.version, p.kind, str(len(p.source_ids)), p.note)
    console.print(t)
    s = res.response_stats
    rank = int(np.asarray(_decode(res.body.R.data["rank"])))
    console.print(f"R: {s['n_transitions_used']} transitions used, excitation rank {rank}, "
                  f"holdout residual {s['holdout_residual_px']} px, holdout direction error "
                  f"{s['holdout_direction_error_deg']} deg, inlier fraction {s['inlier_fraction']}")
    for g, v in res.fingertip.items():
        console.print(f"G {FINGERTIP_PART} @ opening {g} m: r_ee {np.round(v['r_ee'], 4).tolist()} "
                      f"+- {np.round(v['envelope'], 4).tolist()} ({v['n_sources']} sources, {v['status']})")
    console.print(f"evidence records: {res.record_counts}")


def main(argv: list[str] | None = None) -> int:
    """``knowbody body init --store DIR``: record tau_0 in the simulator and
    publish B0 into the store at DIR (created if absent). Exit 0 on success,
    1 when the store already holds a body (without --allow-existing) or an
    episode is open, 2 on a store that cannot be opened."""
    import json

    from rich.console import Console

    p = argparse.ArgumentParser(prog="knowbody body init", description=(
        "Record the off-task trajectory (bread into basket) in the simulator, store it as evidence, fit the "
        "local response, pool the fingertip geometry from independent measurements and publish B0 with "
        "per-component provenance."))
    p.add_argument("--store", required=True, help="store directory (created if absent)")
    p.add_argument("--seed", type=int, default=0, help="scene / trajectory seed (default 0)")
    p.add_argument("--width", type=int, default=320, help="wrist camera width in px (default 320)")
    p.add_argument("--height", type=int, default=180, help="wrist camera height in px (default 180)")
    p.add_argument("--episode-id", default="tau0", help="evidence episode id of the seed trajectory")
    p.add_argument("--allow-existing", action="store_true",
                   help="publish even if the registry already has a published body")
    p.add_argument("--no-images", action="store_true", help="do not store wrist images as blobs")
    p.add_argument("--json", metavar="PATH", help="also write the summary as JSON")
    a = p.parse_args(argv)
    console = Console(width=None if sys.stdout.isatty() else 120)
    from knowbody_jax.store import Store

    try:
        store = Store.open(a.store, create=True)
    except Exception as e:  # damaged or foreign directory
        console.print(f"[red]cannot open store {a.store}: {e}[/red]")
        return 2
    cfg = InitConfig(seed=a.seed, width=a.width, height=a.height, episode_id=a.episode_id,
                     allow_existing=a.allow_existing, store_images=not a.no_images)
    try:
        from rich.progress import Progress

        with Progress(console=console, transient=True) as prog:
            tasks: dict[str, Any] = {}

            def cb(stage, k, n):
                if stage not in tasks:
                    tasks[stage] = prog.add_task(stage, total=n)
                prog.update(tasks[stage], completed=k, total=n)

            res = initialize_body(store, cfg, progress=cb)
    except RuntimeError as e:
        console.print(f"[red]{e}[/red]")
        store.close()
        return 1
    _print_result(res, console)
    if a.json:
        Path(a.json).write_text(json.dumps(res.summary(), indent=1, default=str) + "\n")
    store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
