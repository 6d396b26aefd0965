"""MJX randomized response study: direction error, unknown rate, camera
rotation, pooled offsets, mount calibration and throughput.

Paper: eq:method_projection, eq:response_parameterization (appendix "Body
Estimation"), eq:motion_query; functional-geometry pooling (appendix "Body
Estimation", *Permanent functional geometry*); mount calibration is beyond
the paper (``estimators.calibration``).

Simulation (MJX kinematics only; no physics)
--------------------------------------------
Each episode gets its own batched MJX model: the ``wrist`` camera's mount
rotation (uniform axis, angle uniform up to ``max_mount_deg``) and offset
(uniform in a ball of ``max_mount_offset_m``) and its ``cam_fovy`` (focal
scale uniform in ``focal_range``) are written into ``cam_quat`` /
``cam_pos`` / ``cam_fovy`` of a model whose other fields are shared, and the
episode function is vmapped with ``in_axes`` 0 on exactly those fields (as
mujoco_playground randomizes). Per episode:

* home configuration: the ``ready`` keyframe plus N(0, home_joint_sigma) rad;
* landmarks: ``n_landmarks`` static points on or above the table (height
  uniform in ``landmark_height``), placed on the rays of uniform image
  points of the home view (``image_margin`` from the border);
* off-task trajectory of ``n_transitions`` small flange translations:
  direction ``E g / |E g|`` (g ~ N(0, I), ee frame) with E the excitation:
  full 3D (I), planar (I - n n^T, random n) or single axis (e e^T, random
  e); length uniform in ``step_range``; the sign is flipped when the step
  would move away from home (a bounded trajectory); each step also asks for
  a small rotation (rotation leakage, uniform axis, angle uniform up to
  ``max_leak_deg``). Joint configurations by damped least squares IK on the
  declared chain (``sim.control.dls_ik``, JAX, batched), one solve per step
  seeded by the previous one;
* ``n_calib_views`` extra views for the mount calibration: the home flange
  pose rotated about a random axis by 0.3-1 x ``calib_rot_deg`` and moved
  up to ``calib_trans_m`` (IK from home);
* fingertip truth for pooling: the midpoint of ``left_tip`` / ``right_tip``
  at a random finger opening, in the flange frame.

All poses (flange site, wrist camera) come from ``mjx.kinematics`` +
``mjx.camlight`` on the episode's batched model (camera-frame point
``(P - c) @ R``, Z = -z). Measured motion: ``d_ee = R_t^T (p_{t+1} - p_t)``,
``rotvec_ee = log(R_t^T R_{t+1})`` of the MJX flange poses. Landmarks are
projected (normalized u = px / W, v = py / H) before and after each
transition; the after-depth is Z' (with ``depth_noise_rel`` relative noise).
Truth: ``[a; b; c] = K_n R_cam_ee`` with ``R_cam_ee`` from the MJX camera
and flange rotations and ``K_n`` from the episode's fovy.

Conditions and reports
----------------------
Pixel noise (N(0, sigma) px on xi and xi') and outliers (xi' replaced by a
uniform image point) are applied per condition on the same simulated
episodes: a noise x outlier grid with full excitation, plus planar and
single-axis excitation at the headline condition (1 px, 20 %). The fit
(``fit_response``) runs vmapped over every episode of a condition.

* direction error: per episode ``n_queries`` direction queries (a visible
  landmark of the home view, a uniform image direction s); the returned base
  direction is executed *in the simulation* - the episode's camera is moved
  by 1 cm along it - and the landmark's true image motion is compared with s
  (angle in pixels). Median / p95 over supported queries, per condition.
* holdout residual (px) and holdout direction error (deg) of the fit.
* unknown rate for out-of-support requests: planar - translation responses
  for directions >= 30 deg out of the excited plane; single axis - the same
  for directions >= 30 deg off the axis, and direction queries for image
  directions >= 30 deg off the axis's true image direction. All must be
  unknown. The in-support counterparts (in-plane / on-axis) are reported as
  the supported rate, so that a broken fit cannot pass by being unknown.
* camera rotation error: ``calibration.rotation_from_response`` (normalized
  rows of [a; b; c], principal point known) vs the true R_cam_ee.
* pooled offsets: 3-5 independent noisy fingertip measurements per episode
  (sigma 0.5-3 mm per source, stated half-width 2 sigma, 5 % of sources
  grossly wrong by 1-3 cm with an unchanged stated error), ``pool_offsets``;
  coverage = the envelope covers the truth in all three components.
* mount calibration (``calibrate_mount``) on the rotating views (1 px
  noise, ``calib_outliers`` mistracks): rotation, focal-scale and lever-arm
  errors, reprojection RMS, and the angle between its rotation and the
  response fit's at the headline condition (tolerance ``agree_tol_deg``).
* throughput: ``jit(vmap(fit_response))`` fits/s on
  ``--throughput-episodes`` episodes (headline condition; beyond the
  simulated episodes the set is repeated with fresh noise) vs the NumPy
  per-episode ``lstsq`` port ``bench_response.numpy_fit`` on the first
  ``--baseline-episodes`` of the same data, in the same run.

Rotation leakage is the dominant error source at low pixel noise: its
rotational flow (about f * angle, ~1 px per 0.1 deg) is a per-transition
error that does not average over landmarks, so with ``max_leak_deg`` 0.2
the fit's camera rotation error is ~0.5-0.7 deg, against ~0.2 deg with
``--leak-deg 0`` (measured with ``--quick``).

Compile time. XLA's CPU backend (LLVM) dominates a cold run, so: every
program (three simulation stages - IK, MJX poses, observation - the
corruption, the fit, the queries, the pooling and the calibration) is
compiled once, ahead of time, for the one padded batch shape it serves
(``_common.Precompiler``): the main thread traces while two worker threads
compile side by side, and the simulation starts running as soon as its
stages are ready while the calibration still compiles. The simulation as
three programs compiles ~1.3x faster at -O2 (~4x at -O0) than as one fused
program. With ``--quick`` on the CPU the short-running stages (simulation,
queries, pooling, calibration inputs) compile at XLA -O0 (IK and MJX
compile ~5x faster, run ~2x slower: a net win at quick sizes), the
corruption and the calibration at -O1; the fit, whose fits/s is reported, stays at the
default level. Measured on this 2-core CPU (issue 4): cold ``--quick``
went from ~130 to ~80 CPU-seconds. The JAX persistent compilation cache
(``--cache-dir``, on by default) skips the compiles of a second run (not
the tracing). ``--fast-compile`` compiles everything at -O0 (fits/s not
representative): for smoke tests, not for timings.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import time

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax import geometry as geo
from knowbody_jax import sharding as SH
from knowbody_jax.estimators import calibration as CAL
from knowbody_jax.estimators import offsets as OFF
from knowbody_jax.estimators import response as R
from knowbody_jax.estimators.synthetic import random_rotation
from knowbody_jax.sim.mjx_util import mjx_traced
from knowbody_jax.studies import _common as C

NAME = "response_study"
DEFAULT_CACHE = C.DEFAULT_CACHE
EXCITATIONS = ("full", "planar", "single")
_HI = jax.lax.Precision.HIGHEST
_FLIP = (1.0, -1.0, -1.0)  # OpenCV camera axes from MuJoCo's (x right, y up, z back)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static sizes and randomization ranges of the simulated episodes."""

    n_transitions: int = 30
    n_landmarks: int = 64
    n_calib_views: int = 12
    n_queries: int = 8
    image_size: tuple = (1280, 720)
    step_range: tuple = (0.01, 0.03)  # m per transition
    max_mount_deg: float = 10.0
    max_mount_offset_m: float = 0.01
    focal_range: tuple = (0.9, 1.1)
    max_leak_deg: float = 0.2
    home_joint_sigma: float = 0.05  # rad
    landmark_height: tuple = (0.0, 0.15)  # m above the table top (z = 0)
    image_margin: float = 0.08
    ik_iters: int = 20  # DLS iterations per solve (trajectory step or calibration view)
    calib_rot_deg: float = 12.0
    calib_trans_m: float = 0.04
    depth_noise_rel: float = 0.005
    min_depth_m: float = 0.1


@dataclasses.dataclass(frozen=True)
class Scene:
    """Indices and nominal values read from the C MuJoCo model (hashable)."""

    cam: int
    flange: int
    left_tip: int
    right_tip: int
    q_ready: tuple
    finger_adr: tuple
    finger_max: float
    nq: int


def scene_info(model) -> Scene:
    import mujoco

    def sid(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
        if i < 0:
            raise KeyError(f"site {name!r} missing")
        return int(i)

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
    fingers = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ("finger_left", "finger_right")]
    return Scene(
        cam=int(cam), flange=sid("flange"), left_tip=sid("left_tip"), right_tip=sid("right_tip"),
        q_ready=tuple(float(x) for x in model.key_qpos[0]),
        finger_adr=tuple(int(model.jnt_qposadr[j]) for j in fingers),
        finger_max=float(model.jnt_range[fingers[0]][1]), nq=int(model.nq),
    )


def nominal_mount(model, dtype):
    """Nominal (R_flange_cam OpenCV, p_flange_cam) of the unperturbed model at ready."""
    import mujoco

    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    sc = scene_info(model)
    a = [jnp.asarray(x, dtype) for x in (d.site_xmat[sc.flange].reshape(3, 3), d.site_xpos[sc.flange],
                                         d.cam_xmat[sc.cam].reshape(3, 3), d.cam_xpos[sc.cam])]
    return CAL.mount_from_poses(*a)


# --------------------------------------------------------------------------
# simulation


def _unit(x):
    return x / geo.safe_norm(x, axis=-1, keepdims=True)


def _randomize_camera(key, mx, scene: Scene, cfg: SimConfig, dtype):
    """Per-episode cam_pos (ncam, 3), cam_quat (ncam, 4), cam_fovy (ncam,) and truth."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    Rp = random_rotation(k1, math.radians(cfg.max_mount_deg), dtype)
    q0 = jnp.asarray(mx.cam_quat[scene.cam], dtype)
    quat = geo.quat_mul(q0, geo.mat_to_quat(Rp))
    off = _unit(jax.random.normal(k2, (3,), dtype)) * (
        cfg.max_mount_offset_m * jax.random.uniform(k3, (), dtype) ** (1.0 / 3.0))
    pos = jnp.asarray(mx.cam_pos[scene.cam], dtype) + off
    s = jax.random.uniform(k4, (), dtype, cfg.focal_range[0], cfg.focal_range[1])
    fovy0 = jnp.deg2rad(jnp.asarray(mx.cam_fovy[scene.cam], dtype))
    fovy = jnp.rad2deg(2 * jnp.arctan(jnp.tan(0.5 * fovy0) / s))
    # row ``scene.cam`` replaced by a select, not a scatter: XLA CPU (jax
    # 0.10.2) miscompiled the vmapped ``.at[cam].set`` + MJX camlight at a
    # batch of one (wrong camera rotation, ~0.1 deg; a shard of one episode)
    cast = lambda x, ref: jnp.asarray(x, ref.dtype)  # noqa: E731

    def put(field, value):
        field = jnp.asarray(field)
        row = (jnp.arange(field.shape[0]) == scene.cam).reshape((-1,) + (1,) * (field.ndim - 1))
        return jnp.where(row, cast(value, field)[None], field)

    cam_pos, cam_quat, cam_fovy = put(mx.cam_pos, pos), put(mx.cam_quat, quat), put(mx.cam_fovy, fovy)
    truth = {"mount_rot_deg": jnp.rad2deg(geo.rotation_angle(Rp, jnp.eye(3, dtype=dtype))), "focal_scale": s,
             "cam_pos": pos, "cam_quat": quat, "cam_fovy": fovy}
    return cam_pos, cam_quat, cam_fovy, truth


@mjx_traced
def _mjx_poses(mx, scene: Scene, qpos):
    """MJX kinematics + camlight of one full qpos (nq,): flange R, p; camera R_mj, c."""
    from mujoco import mjx

    dx = mjx.make_data(mx)
    dx = dx.replace(qpos=jnp.asarray(qpos, dx.qpos.dtype))
    dx = mjx.kinematics(mx, dx)
    dx = mjx.camlight(mx, dx)
    return (dx.site_xmat[scene.flange], dx.site_xpos[scene.flange], dx.cam_xmat[scene.cam], dx.cam_xpos[scene.cam],
            dx.site_xpos[scene.left_tip], dx.site_xpos[scene.right_tip])


def _project(X, R_mj, c, f, image_size):
    """Normalized (u, v) (N, 2) and optical depth Z (N,) of world points."""
    W, H = image_size
    dt = X.dtype
    pc = jnp.matmul(X - c[None, :], R_mj, precision=_HI) * jnp.asarray([[1.0, -1.0, -1.0]], dt)  # MuJoCo -> OpenCV
    px, Z = geo.project_pinhole(pc, jnp.stack([f, f]).astype(dt), jnp.asarray([0.5 * W, 0.5 * H], dt))
    return px / jnp.asarray([[W, H]], dt), Z


def _in_view(xi, Z, cfg):
    return (Z > cfg.min_depth_m) & jnp.all((xi >= 0) & (xi <= 1), -1)


def _excitation(key, code, dtype):
    """E (3, 3) and its defining unit vector (plane normal / axis; e_x for full)."""
    n = _unit(jax.random.normal(key, (3,), dtype))
    eye = jnp.eye(3, dtype=dtype)
    planar = eye - n[:, None] * n[None, :]
    single = n[:, None] * n[None, :]
    E = jnp.where(code == 0, eye, jnp.where(code == 1, planar, single))
    return E, n


def episode_joints(chain, key, code, scene: Scene, cfg: SimConfig, dtype):
    """Joint side of one episode (module docstring): home configuration,
    off-task trajectory (sequential IK) and calibration views (IK from home),
    finger opening. ``code`` 0 full, 1 planar, 2 single axis.

    Returns q_traj (T + 1, 7), q_cal (V, 7) (first = home), finger (),
    axis (3,) (plane normal / excitation axis), code (), ik_err_m ().
    """
    from knowbody_jax.sim.control import dls_ik
    from knowbody_jax import kinematics as kin

    T, V = cfg.n_transitions, cfg.n_calib_views
    ks = jax.random.split(key, 12)
    q_full0 = jnp.asarray(scene.q_ready, dtype)
    q_home = q_full0[:7] + cfg.home_joint_sigma * jax.random.normal(ks[0], (7,), dtype)
    q_home = jnp.clip(q_home, chain.q_min + 0.05, chain.q_max - 0.05)

    # one vmapped pair of dls_ik per scan step: trajectory step + calibration view
    Rf0, pf0 = kin.fk_site(chain, q_home, "flange")
    E, axis = _excitation(ks[3], code, dtype)
    zero3 = jnp.zeros((3,), dtype)
    damping = jnp.asarray(0.01, dtype)
    leak = math.radians(cfg.max_leak_deg)
    L = max(T, V - 1)

    def calib_target(k):
        ka, kb, kc = jax.random.split(k, 3)
        ax = _unit(jax.random.normal(ka, (3,), dtype))
        ang = math.radians(cfg.calib_rot_deg) * jax.random.uniform(kb, (), dtype, 0.3, 1.0)
        dp = cfg.calib_trans_m * jax.random.uniform(kc, (3,), dtype, -1.0, 1.0)
        return jnp.matmul(Rf0, geo.so3_exp(ax * ang), precision=_HI), pf0 + dp

    R_cal_t, p_cal_t = jax.vmap(calib_target)(jax.random.split(ks[5], L))

    def step(q, inp):
        k, R_c, p_c = inp
        ka, kb, kc, kd = jax.random.split(k, 4)
        Rt, pt = kin.fk_site(chain, q, "flange")
        g = jax.random.normal(ka, (3,), dtype)
        dirn = _unit(jnp.matmul(E, g, precision=_HI))
        mag = jax.random.uniform(kb, (), dtype, cfg.step_range[0], cfg.step_range[1])
        d = dirn * mag
        # away from home by more than 0.1 mm along d: at home (step 0) the
        # dot is roundoff only, and its sign must not pick the trajectory
        # (it differs between batch sizes, hence between device counts)
        away = jnp.dot(jnp.matmul(Rt, d, precision=_HI), pt - pf0) > 1e-4 * mag
        d = jnp.where(away, -d, d)
        w = _unit(jax.random.normal(kc, (3,), dtype)) * (leak * jax.random.uniform(kd, (), dtype))
        R_tgt = jnp.stack([jnp.matmul(Rt, geo.so3_exp(w), precision=_HI), R_c])
        p_tgt = jnp.stack([pt + jnp.matmul(Rt, d, precision=_HI), p_c])
        q_seed = jnp.stack([q, q_home])
        q12, e12, _ = jax.vmap(lambda q0, R_, p_: dls_ik(chain, q0, R_, p_, zero3, damping, site="flange",
                                                          iters=cfg.ik_iters))(q_seed, R_tgt, p_tgt)
        return q12[0], (q12, e12)

    _, (q_out, ik_err) = jax.lax.scan(step, q_home, (jax.random.split(ks[4], L), R_cal_t, p_cal_t))
    q_traj = jnp.concatenate([q_home[None], q_out[:T, 0]], 0)  # (T + 1, 7)
    q_cal = jnp.concatenate([q_home[None], q_out[:V - 1, 1]], 0)  # (V, 7), first = home
    finger = jax.random.uniform(ks[6], (), dtype, 0.0, scene.finger_max)
    used = jnp.arange(L)[:, None] < jnp.asarray([T, V - 1])[None, :]
    return {"q_traj": q_traj, "q_cal": q_cal, "finger": finger, "axis": axis, "code": code,
            "ik_err_m": jnp.max(jnp.where(used, ik_err, jnp.zeros_like(ik_err)))}


def episode_poses(mx, joints, scene: Scene, dtype):
    """MJX poses of every configuration of one episode (one batched
    kinematics + camlight on the episode's model ``mx``): q_traj, q_cal, then
    home with the fingers at ``finger``. Returns Rf, pf (flange), Rc, cc
    (MuJoCo camera frame, centre), lt, rt (finger tips), each (T + 1 + V + 1, ...)."""
    q_full0 = jnp.asarray(scene.q_ready, dtype)

    def full(q7, finger=None):
        qf = q_full0.at[:7].set(q7)
        if finger is not None:
            qf = qf.at[scene.finger_adr[0]].set(finger).at[scene.finger_adr[1]].set(finger)
        return qf

    q_home = joints["q_traj"][0]
    qs = jnp.concatenate([jax.vmap(full)(joints["q_traj"]), jax.vmap(full)(joints["q_cal"]),
                          full(q_home, joints["finger"])[None]], 0)
    out = jax.vmap(lambda qq: _mjx_poses(mx, scene, qq))(qs)
    return dict(zip(("Rf", "pf", "Rc", "cc", "lt", "rt"), (jnp.asarray(o, dtype) for o in out)))


def episode_observe(key, fovy_deg, joints, poses, cfg: SimConfig, dtype):
    """Landmarks, projections, measured motion and truth of one episode from
    its MJX poses (module docstring); ``key`` is the episode key given to
    ``episode_joints``, ``fovy_deg`` its wrist camera's fovy."""
    T, N, V = cfg.n_transitions, cfg.n_landmarks, cfg.n_calib_views
    W, H = cfg.image_size
    ks = jax.random.split(key, 12)
    f = 0.5 * H / jnp.tan(0.5 * jnp.deg2rad(jnp.asarray(fovy_deg, dtype)))
    Rf, pf, Rc, cc, lt, rt = (poses[k] for k in ("Rf", "pf", "Rc", "cc", "lt", "rt"))
    Rf_t, pf_t, Rc_t, c_t = Rf[:T + 1], pf[:T + 1], Rc[:T + 1], cc[:T + 1]
    Rc0, c0 = Rc[0], cc[0]
    Rf0 = Rf[0]

    # landmarks on the rays of uniform image points of the home view
    m = cfg.image_margin
    uv = jax.random.uniform(ks[1], (N, 2), dtype, m, 1 - m)
    flip = jnp.asarray(_FLIP, dtype)
    ray_cv = jnp.stack([(uv[:, 0] * W - 0.5 * W) / f, (uv[:, 1] * H - 0.5 * H) / f, jnp.ones((N,), dtype)], -1)
    ray_w = jnp.matmul(ray_cv * flip[None, :], Rc0.T, precision=_HI)  # R_mj @ (flip * ray)
    h = jax.random.uniform(ks[2], (N,), dtype, cfg.landmark_height[0], cfg.landmark_height[1])
    down = ray_w[:, 2] < -1e-3
    t = jnp.where(down, (h - c0[2]) / jnp.where(down, ray_w[:, 2], -jnp.ones_like(h)), jnp.full_like(h, 0.6))
    t = jnp.where(t > 0, t, jnp.full_like(t, 0.6))
    X = c0[None, :] + t[:, None] * ray_w

    xi_all, Z_all = jax.vmap(_project, in_axes=(None, 0, 0, None, None))(X, Rc_t, c_t, f, cfg.image_size)
    d_ee = jnp.einsum("tji,tj->ti", Rf_t[:-1], pf_t[1:] - pf_t[:-1], precision=_HI)
    rotvec = jax.vmap(lambda a, b: geo.so3_log(jnp.matmul(a.T, b, precision=_HI)))(Rf_t[:-1], Rf_t[1:])
    sl = slice(T + 1, T + 1 + V)
    xi_cal, Z_cal = jax.vmap(_project, in_axes=(None, 0, 0, None, None))(X, Rc[sl], cc[sl], f, cfg.image_size)
    px_cal = xi_cal * jnp.asarray([W, H], dtype)[None, None, :]

    # truth
    R_cam_ee = jnp.matmul((Rc0 * flip[None, :]).T, Rf0, precision=_HI)  # OpenCV camera from flange
    K_n = R.normalized_intrinsics(f, f, 0.5 * W, 0.5 * H, W, H, dtype=dtype)
    tip = 0.5 * (lt[-1] + rt[-1])
    tip_ee = jnp.matmul(Rf[-1].T, tip - pf[-1], precision=_HI)
    return {
        "X": X, "xi_all": xi_all, "Z_all": Z_all, "in_view": _in_view(xi_all, Z_all, cfg),
        "d_ee": d_ee, "rotvec_ee": rotvec, "Rf": Rf_t, "pf": pf_t, "Rc": Rc_t, "c": c_t, "f": f,
        "q_traj": joints["q_traj"], "q_cal": joints["q_cal"], "px_cal": px_cal,
        "cal_in_view": _in_view(xi_cal, Z_cal, cfg), "R_cam_ee": R_cam_ee, "K_n": K_n, "axis": joints["axis"],
        "code": joints["code"], "tip_ee": tip_ee, "ik_err_m": joints["ik_err_m"],
    }


def simulate_episode(mx, chain, key, code, scene: Scene, cfg: SimConfig, dtype):
    """One episode (module docstring). ``mx`` holds this episode's camera
    fields; ``code`` 0 full, 1 planar, 2 single axis. Returns a dict of arrays.
    (``simulate`` runs the same three parts as separately compiled, batched
    stages.)"""
    joints = episode_joints(chain, key, code, scene, cfg, dtype)
    poses = episode_poses(mx, joints, scene, dtype)
    return episode_observe(key, mx.cam_fovy[scene.cam], joints, poses, cfg, dtype)


# The batched simulation runs as three compiled programs (IK, MJX poses,
# observation): XLA compiles the three far faster than their fusion into one
# program (measured ~4x on a 2-core CPU), and the first two can compile in
# parallel (``_common.precompile``).


def _episode_keys(keys):
    """(camera keys, episode keys) of E episode keys, each (E,)."""
    kk = jax.vmap(lambda k: jax.random.split(k, 2))(keys)
    return kk[:, 0], kk[:, 1]


def _sim_joints(chain, keys, codes, scene, cfg, dtype_name):
    dtype = jnp.dtype(dtype_name)
    _, k_ep = _episode_keys(keys)
    return jax.vmap(lambda k, c: episode_joints(chain, k, c, scene, cfg, dtype))(k_ep, codes)


def _sim_poses(mx, keys, joints, scene, cfg, dtype_name):
    dtype = jnp.dtype(dtype_name)
    k_cam, _ = _episode_keys(keys)
    cam_pos, cam_quat, cam_fovy, truth = jax.vmap(lambda k: _randomize_camera(k, mx, scene, cfg, dtype))(k_cam)
    fields = {"cam_pos": cam_pos, "cam_quat": cam_quat, "cam_fovy": cam_fovy}
    mx_b = mx.tree_replace(fields)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx).tree_replace({k: 0 for k in fields})
    poses = jax.vmap(lambda m, j: episode_poses(m, j, scene, dtype), in_axes=(in_axes, 0))(mx_b, joints)
    return poses, truth


def _sim_observe(keys, joints, poses, truth, cfg, dtype_name):
    dtype = jnp.dtype(dtype_name)
    _, k_ep = _episode_keys(keys)
    ep = jax.vmap(lambda k, fv, j, p: episode_observe(k, fv, j, p, cfg, dtype))(k_ep, truth["cam_fovy"], joints,
                                                                                poses)
    ep.update(truth)
    return ep


def simulation_programs(model, chain, E: int, cfg: SimConfig, dtype, compiler_options=None, mesh=None):
    """The three jitted stages of ``simulate`` for E episodes, statics bound.

    Returns (mx, {"sim_joints": (fn, specs), "sim_poses": ..., "sim_observe":
    ...}): ``fn(*args)`` takes args shaped like ``specs``
    (``jax.ShapeDtypeStruct`` trees): sim_joints (chain, keys, codes),
    sim_poses (mx, keys, joints), sim_observe (keys, joints, poses, truth),
    with keys the (E,) episode keys.

    ``mesh`` (a ``sharding.batch_mesh``; E a multiple of its size): each
    stage runs per shard (``sharding.batch_map``: every device simulates its
    own E / n episodes, chain and model replicated) and the specs carry the
    episode axis split over the mesh, so compiled stages chain data-parallel.
    """
    from knowbody_jax.sim.mjx_util import put_model

    if mesh is not None and E % mesh.size:
        raise ValueError(f"E={E} must be a multiple of the mesh size {mesh.size}")
    scene = scene_info(model)
    mx = put_model(model)
    dn = jnp.dtype(dtype).name
    jit = functools.partial(jax.jit, compiler_options=compiler_options)
    per_shard = (lambda f, b: f) if mesh is None else (lambda f, b: SH.batch_map(f, mesh, b))
    f_j = jit(per_shard(functools.partial(_sim_joints, scene=scene, cfg=cfg, dtype_name=dn), (False, True, True)))
    f_p = jit(per_shard(functools.partial(_sim_poses, scene=scene, cfg=cfg, dtype_name=dn), (False, True, True)))
    f_o = jit(per_shard(functools.partial(_sim_observe, cfg=cfg, dtype_name=dn), (True, True, True, True)))
    k = jax.eval_shape(lambda: jax.random.split(jax.random.key(0), E))
    codes = jax.ShapeDtypeStruct((E,), jnp.int32)
    j = jax.eval_shape(f_j, chain, k, codes)
    p, tr = jax.eval_shape(f_p, mx, k, j)
    s_chain, s_mx = _spec(chain), _spec(mx)
    if mesh is not None:
        bs, rs = SH.batch_sharding(mesh), SH.replicated(mesh)
        s_chain, s_mx = SH.sharded_spec(s_chain, rs), SH.sharded_spec(s_mx, rs)
        k, codes, j, p, tr = SH.sharded_spec((k, codes, j, p, tr), bs)
    return mx, {"sim_joints": (f_j, (s_chain, k, codes)), "sim_poses": (f_p, (s_mx, k, j)),
                "sim_observe": (f_o, (k, j, p, tr))}


def _spec(tree):
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree)


def simulate(model, chain, keys, codes, cfg: SimConfig, dtype, compiler_options=None, programs=None):
    """E episodes: keys (E,) PRNG keys, codes (E,) int32 excitation (0 full,
    1 planar, 2 single axis); batched MJX model via vmap in_axes.

    ``compiler_options`` (e.g. ``{"xla_backend_optimization_level": 0}``)
    compiles the stages with those XLA options. ``programs`` = (mx, {name:
    callable}) replaces the stages (e.g. by ahead-of-time compiled ones of
    ``simulation_programs``, called with the same arguments).
    """
    if programs is None:
        mx, progs = simulation_programs(model, chain, keys.shape[0], cfg, dtype, compiler_options)
        call = {name: fn for name, (fn, _) in progs.items()}
    else:
        mx, call = programs
    joints = call["sim_joints"](chain, keys, codes)
    poses, truth = call["sim_poses"](mx, keys, joints)
    return call["sim_observe"](keys, joints, poses, truth)


# --------------------------------------------------------------------------
# observations per condition


@functools.partial(jax.jit, static_argnames=("cfg",))
def corrupt(ep, key, noise_px, outlier_fraction, cfg: SimConfig) -> R.Transitions:
    """Transitions of E episodes with pixel noise and outliers (vmapped);
    episode i draws from ``jax.random.split(key, E)[i]``."""
    return corrupt_keyed(ep, jax.random.split(key, ep["xi_all"].shape[0]), noise_px, outlier_fraction, cfg)


def corrupt_keyed(ep, keys, noise_px, outlier_fraction, cfg: SimConfig) -> R.Transitions:
    """``corrupt`` with the per-episode keys (E,) given (unjitted): an
    episode's draws depend on its key only, not on the batch or its sharding."""
    W, H = cfg.image_size

    def one(xi_all, Z_all, in_view, d_ee, rotvec, k):
        dtype = xi_all.dtype
        sc = jnp.asarray([W, H], dtype)[None, None, :]
        k1, k2, k3, k4, k5 = jax.random.split(k, 5)
        xi = xi_all[:-1] + noise_px * jax.random.normal(k1, xi_all[:-1].shape, dtype) / sc
        xi1 = xi_all[1:] + noise_px * jax.random.normal(k2, xi_all[1:].shape, dtype) / sc
        out = jax.random.uniform(k3, xi.shape[:2], dtype) < outlier_fraction
        xi1 = jnp.where(out[..., None], jax.random.uniform(k4, xi1.shape, dtype), xi1)
        Z1 = Z_all[1:] * (1 + cfg.depth_noise_rel * jax.random.normal(k5, Z_all[1:].shape, dtype))
        T = d_ee.shape[0]
        return R.Transitions(xi=xi, xi_next=xi1, depth_next=Z1, corr_valid=in_view[:-1] & in_view[1:],
                             d_ee=d_ee, rotvec_ee=rotvec, group=jnp.zeros((T,), jnp.int32),
                             valid=jnp.ones((T,), bool))

    return jax.vmap(one)(ep["xi_all"], ep["Z_all"], ep["in_view"], ep["d_ee"], ep["rotvec_ee"], keys)


def _angle2(a, b):
    return jnp.arctan2(jnp.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]), jnp.sum(a * b, -1))


def _perp_unit(key, n, dtype):
    """A random unit vector orthogonal to unit n (3,)."""
    g = jax.random.normal(key, (3,), dtype)
    g = g - jnp.dot(g, n) * n
    return _unit(g)


@functools.partial(jax.jit, static_argnames=("cfg", "rcfg"))
def evaluate(models: R.ResponseModel, ep, key, cfg: SimConfig, rcfg: R.ResponseConfig):
    """Per-episode query outcomes (module docstring), vmapped over episodes;
    episode i draws from ``jax.random.split(key, E)[i]``."""
    return evaluate_keyed(models, ep, jax.random.split(key, models.a.shape[0]), cfg, rcfg)


def evaluate_keyed(models: R.ResponseModel, ep, keys, cfg: SimConfig, rcfg: R.ResponseConfig):
    """``evaluate`` with the per-episode keys (E,) given (unjitted)."""
    W, H = cfg.image_size
    Q = cfg.n_queries

    def one(model, e, k):
        dtype = model.a.dtype
        sc = jnp.asarray([W, H], dtype)
        kq = jax.random.split(k, 6)
        xi0 = e["xi_all"][0]
        vis = e["in_view"][0]
        # landmarks to query: random visible ones
        logits = jnp.where(vis, jnp.zeros(vis.shape, dtype), jnp.full(vis.shape, -jnp.inf, dtype))
        j = jax.random.categorical(kq[0], logits, shape=(Q,))
        xi_q = xi0[j]
        th = jax.random.uniform(kq[1], (Q,), dtype, 0.0, 2 * np.pi)
        s_px = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
        R0 = e["Rf"][0]

        def executed_flow(d_base, jj):
            """True pixel motion of landmark jj when the camera moves 1 cm along d_base."""
            Xj = e["X"][jj][None, :]
            c0 = e["c"][0]
            a, _ = _project(Xj, e["Rc"][0], c0, e["f"], cfg.image_size)
            b, _ = _project(Xj, e["Rc"][0], c0 + 0.01 * d_base, e["f"], cfg.image_size)
            return (b[0] - a[0]) * sc

        def dquery(x, s):
            return R.direction_query(model, x, s, R0, rcfg)

        res = jax.vmap(dquery)(xi_q, s_px / sc[None, :])
        d_base = jnp.where(jnp.isfinite(res.d_base), res.d_base, jnp.zeros_like(res.d_base))
        flow = jax.vmap(executed_flow)(d_base, j)
        err = jnp.rad2deg(_angle2(flow, s_px))
        dir_ok = res.status == 0

        # out-of-support requests
        n = e["axis"]
        ku = jax.random.split(kq[2], Q)
        ang = jnp.deg2rad(jax.random.uniform(kq[3], (Q,), dtype, 30.0, 90.0))
        perp = jax.vmap(lambda kk: _perp_unit(kk, n, dtype))(ku)
        sign = jnp.where(jax.random.uniform(kq[4], (Q,), dtype) < 0.5, -jnp.ones((Q,), dtype), jnp.ones((Q,), dtype))
        # planar: n is the plane normal -> tilt an in-plane direction out by ang
        d_out_planar = jnp.cos(ang)[:, None] * perp + (sign * jnp.sin(ang))[:, None] * n[None, :]
        d_in_planar = perp
        # single: n is the axis -> directions >= 30 deg off the axis
        d_out_single = (sign * jnp.cos(ang))[:, None] * n[None, :] + jnp.sin(ang)[:, None] * perp
        d_in_single = sign[:, None] * n[None, :]

        def tquery(x, d):
            return R.translation_response(model, x, d, rcfg).status

        code = e["code"]
        d_out = jnp.where(code == 1, d_out_planar, d_out_single)
        d_in = jnp.where(code == 1, d_in_planar, d_in_single)
        t_out = jax.vmap(tquery)(xi_q, d_out)
        t_in = jax.vmap(tquery)(xi_q, d_in)
        # single axis: image directions >= 30 deg off the axis's true image direction
        a_t, b_t, c_t = R.response_from_camera(e["R_cam_ee"], e["K_n"])
        J_ax = jax.vmap(lambda x: jnp.matmul(R.jacobian_at(a_t, b_t, c_t, x), n, precision=_HI) * sc)(xi_q)
        phi = sign * ang
        cph, sph = jnp.cos(phi), jnp.sin(phi)
        s_off = jnp.stack([cph * J_ax[:, 0] - sph * J_ax[:, 1], sph * J_ax[:, 0] + cph * J_ax[:, 1]], -1)
        d_off = jax.vmap(dquery)(xi_q, s_off / sc[None, :]).status
        d_on = jax.vmap(dquery)(xi_q, (sign[:, None] * J_ax) / sc[None, :]).status
        return {"dir_err_deg": err, "dir_supported": dir_ok, "dir_unc_deg": res.uncertainty_deg,
                "t_out_status": t_out, "t_in_status": t_in, "d_off_status": d_off, "d_on_status": d_on}

    sub = {k: ep[k] for k in ("xi_all", "in_view", "X", "c", "Rc", "f", "Rf", "axis", "code", "R_cam_ee", "K_n")}
    out = jax.vmap(one)(models, sub, keys)
    R_est, focal_n = jax.vmap(lambda m: CAL.rotation_from_response(m.a, m.b, m.c))(models)
    out["rot_err_deg"] = jax.vmap(CAL.rotation_angle_deg)(R_est, ep["R_cam_ee"])
    out["R_resp"] = R_est
    out["focal_n_est"] = focal_n
    return out


@jax.jit
def pool_envelopes(tip_ee, key):
    """Simulated independent fingertip measurements, pooled (module docstring);
    episode i draws from ``jax.random.split(key, E)[i]``."""
    return pool_keyed(tip_ee, jax.random.split(key, tip_ee.shape[0]))


def pool_keyed(tip_ee, keys):
    """``pool_envelopes`` with the per-episode keys (E,) given (unjitted)."""

    def one(t, k):
        dtype = t.dtype
        ks = jax.random.split(k, 6)
        S = 5
        n_src = jax.random.randint(ks[0], (), 3, S + 1)
        valid = jnp.arange(S) < n_src
        sig = jax.random.uniform(ks[1], (S, 1), dtype, 0.0005, 0.003)
        pts = t[None, :] + sig * jax.random.normal(ks[2], (S, 3), dtype)
        gross = jax.random.uniform(ks[3], (S,), dtype) < 0.05
        off = _unit(jax.random.normal(ks[4], (S, 3), dtype)) * jax.random.uniform(ks[5], (S, 1), dtype, 0.01, 0.03)
        pts = jnp.where(gross[:, None], pts + off, pts)
        errs = jnp.broadcast_to(2 * sig, (S, 3))
        res = OFF.pool_offsets(pts, errs, valid)
        covered = jnp.all(jnp.abs(res.point - t) <= res.envelope)
        return covered, res.status, jnp.max(res.envelope), jnp.max(jnp.abs(res.point - t))

    return jax.vmap(one)(tip_ee, keys)


@functools.partial(jax.jit, static_argnames=("cfg",))
def calib_inputs(ep, key, noise_px, outlier_fraction, cfg: SimConfig):
    """Noisy tracked pixels of the calibration views (E, V, N, 2) and mask;
    ``ep`` needs ``px_cal`` and ``cal_in_view``; episode i draws from
    ``jax.random.split(key, E)[i]``."""
    return calib_inputs_keyed(ep, jax.random.split(key, ep["px_cal"].shape[0]), noise_px, outlier_fraction, cfg)


def calib_inputs_keyed(ep, keys, noise_px, outlier_fraction, cfg: SimConfig):
    """``calib_inputs`` with the per-episode keys (E,) given (unjitted)."""
    W, H = cfg.image_size

    def one(px, k):
        dtype = px.dtype
        k1, k2, k3 = jax.random.split(k, 3)
        px = px + noise_px * jax.random.normal(k1, px.shape, dtype)
        out = jax.random.uniform(k2, px.shape[:-1], dtype) < outlier_fraction
        rnd = jax.random.uniform(k3, px.shape, dtype) * jnp.asarray([W, H], dtype)[None, None, :]
        out = out.at[0].set(False)  # the reference view's detections are the landmarks
        return jnp.where(out[..., None], rnd, px)

    return jax.vmap(one)(ep["px_cal"], keys), ep["cal_in_view"]


# --------------------------------------------------------------------------
# driver


def _chunked(fn, tree, batch, place=None):
    """Apply fn to leading-axis chunks of ``batch`` (last one padded), concatenated.

    ``place`` (e.g. ``jax.device_put(., batch_sharding)``) re-places each
    chunk and the concatenation, so that sharded programs get sharded inputs.
    """
    place = (lambda t: t) if place is None else place
    E = jax.tree_util.tree_leaves(tree)[0].shape[0]
    if E == batch:
        return fn(place(tree))
    outs = []
    for s0 in range(0, E, batch):
        part = jax.tree_util.tree_map(lambda x: x[s0:s0 + batch], tree)
        n = jax.tree_util.tree_leaves(part)[0].shape[0]
        if n < batch:
            part = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], batch - n, 0)]), part)
        outs.append(jax.tree_util.tree_map(lambda x: x[:n], fn(place(part))))
    return place(jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *outs))


_stats = C.stats
_fmt = C.fmt


def _parser():
    p = argparse.ArgumentParser(
        prog=NAME,
        description=("MJX randomized response study: N randomized FR3 episodes (wrist-camera mount, "
                     "intrinsics, landmarks, excitation, noise, outliers, rotation leakage) simulated at "
                     "once, the response fit vmapped over all of them; direction error, unknown rate, "
                     "camera rotation, pooled-offset coverage, differentiable mount calibration, and "
                     "fits/s against a NumPy per-episode lstsq loop."),
    )
    C.add_quick(p, "small sizes (< 1 min on 2 CPU cores, cold compilation cache)")
    p.add_argument("--episodes", "-E", type=int,
                   help="episodes per excitation type (default 256 on CPU, 4096 elsewhere; quick 32)")
    p.add_argument("--transitions", "-T", type=int, default=30, help="transitions per episode (default 30)")
    p.add_argument("--landmarks", "-N", type=int, default=64, help="landmarks per episode (default 64)")
    p.add_argument("--noise", type=float, nargs="+", help="pixel noise grid, px (default 0.5 1 2 4; quick 0.5 1 2)")
    p.add_argument("--outliers", type=float, nargs="+", help="outlier grid (default 0 0.2 0.4; quick 0 0.2)")
    p.add_argument("--leak-deg", type=float, default=SimConfig.max_leak_deg,
                   help="max rotation leakage per transition, deg (default %(default)s)")
    p.add_argument("--mount-deg", type=float, default=SimConfig.max_mount_deg,
                   help="max wrist-camera mount rotation, deg (default %(default)s)")
    p.add_argument("--calib-outliers", type=float, default=0.1,
                   help="mistrack fraction in the calibration views (default 0.1)")
    p.add_argument("--agree-tol-deg", type=float, default=1.0,
                   help="tolerance of response-vs-mount rotation agreement (default 1 deg)")
    p.add_argument("--throughput-episodes", type=int, help="episodes timed (default 4096; quick 256)")
    p.add_argument("--baseline-episodes", type=int, help="episodes in the NumPy loop (default 64; quick 8)")
    p.add_argument("--batch", type=int, help="episodes per compiled call (default: --episodes)")
    p.add_argument("--repeats", type=int, help="timed repeats of the JAX pass, best kept (default 3; quick 1)")
    p.add_argument("--no-calibration", action="store_true", help="skip the mount calibration")
    p.add_argument("--fast-compile", action="store_true",
                   help="compile at XLA -O0 (about 2x faster compiles, slower runs; for tiny smoke runs)")
    p.add_argument("--float64", action="store_true", help="x64 on and everything in float64 (default float32)")
    C.add_seed(p)
    C.add_cache_dir(p)
    C.add_output(p, NAME)
    return p


HEADLINE = (1.0, 0.2)  # px, outlier fraction


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    C.setup_cache(args.cache_dir)
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    from rich.table import Table

    from knowbody_jax.kinematics import Chain
    from knowbody_jax.sim.assets import load_model
    from knowbody_jax.studies.bench_response import blas_single_thread, numpy_fit

    con = C.console(wide=True)
    t_start = time.perf_counter()
    backend = jax.default_backend()
    E = args.episodes or (32 if args.quick else (256 if backend == "cpu" else 4096))
    noise = tuple(args.noise or ((0.5, 1.0, 2.0) if args.quick else (0.5, 1.0, 2.0, 4.0)))
    outl = tuple(args.outliers or ((0.0, 0.2) if args.quick else (0.0, 0.2, 0.4)))
    if HEADLINE[0] not in noise:
        noise = tuple(sorted(noise + (HEADLINE[0],)))
    if HEADLINE[1] not in outl:
        outl = tuple(sorted(outl + (HEADLINE[1],)))
    n_thr = args.throughput_episodes or (256 if args.quick else 4096)
    nb = args.baseline_episodes or (8 if args.quick else 64)
    repeats = args.repeats or (1 if args.quick else 3)
    # the episode axis on a 1-D mesh over every device: chunks of ``batch``
    # (a multiple of the device count), every per-episode array padded to Ep
    # rows (repeats of the last episode, dropped before any statistic)
    mesh = SH.batch_mesh()
    n_dev = mesh.size
    batch = SH.round_up(min(args.batch or E, E), n_dev)
    Ep = SH.round_up(E, batch)
    bs, rs = SH.batch_sharding(mesh), SH.replicated(mesh)
    place = lambda t: jax.device_put(t, bs)  # noqa: E731
    dtype = jnp.float64 if args.float64 else jnp.float32
    cfg = SimConfig(n_transitions=args.transitions, n_landmarks=args.landmarks, max_leak_deg=args.leak_deg,
                    max_mount_deg=args.mount_deg)
    W, H = cfg.image_size
    rcfg = R.ResponseConfig(image_size=cfg.image_size)
    device = C.device_line()
    con.print(f"[bold]{NAME}[/] on {device}; {E} episodes x {len(EXCITATIONS)} excitations, T={cfg.n_transitions}, "
              f"N={cfg.n_landmarks}, {jnp.dtype(dtype).name}; mesh of {n_dev} device(s), chunks of {batch}")

    model = load_model()
    chain = Chain.from_mjmodel(model, dtype=dtype)
    key = jax.random.key(args.seed)
    k_sim, k_cond, k_eval, k_pool, k_cal, k_thr = jax.random.split(key, 6)
    timings = {}

    # 0. compile every program ahead of time, side by side (module docstring)
    o0 = {"xla_backend_optimization_level": 0}
    quick_cpu = args.quick and backend == "cpu"
    opts = o0 if args.fast_compile else None  # the timed fit
    light = o0 if (args.fast_compile or quick_cpu) else None  # short-running stages
    mid = o0 if args.fast_compile else ({"xla_backend_optimization_level": 1} if quick_cpu else None)
    cal_opts = mid  # the calibration and the corruption: long-ish runs, -O1 under --quick
    R0, p0 = nominal_mount(model, dtype)
    sc = scene_info(model)
    f0 = 0.5 * H / np.tan(0.5 * np.deg2rad(model.cam_fovy[sc.cam]))
    f0 = jnp.asarray([f0, f0], dtype)
    pp = jnp.asarray([0.5 * W, 0.5 * H], dtype)
    ccfg = CAL.MountConfig()
    mx, sim_progs = simulation_programs(model, chain, batch, cfg, dtype, light, mesh=mesh)
    # every program runs per shard: episode axis in and out split over the mesh
    sj = lambda f, b, o: jax.jit(SH.batch_map(f, mesh, b), compiler_options=o)  # noqa: E731
    progs = {
        "corrupt": sj(functools.partial(corrupt_keyed, cfg=cfg), (True, True, False, False), mid),
        "evaluate": sj(functools.partial(evaluate_keyed, cfg=cfg, rcfg=rcfg), (True, True, True), light),
        "pool": sj(pool_keyed, (True, True), light),
        "calib_inputs": sj(functools.partial(calib_inputs_keyed, cfg=cfg), (True, True, False, False), light),
        "fit": sj(jax.vmap(functools.partial(R.fit_response, config=rcfg)), (True,), opts),
        "calibrate": sj(jax.vmap(lambda q, x, v: CAL.calibrate_mount(chain, q, x, v, R0, p0, f0, pp, ccfg)),
                        (True, True, True), cal_opts),
    }
    sd = jax.ShapeDtypeStruct
    ep_spec = jax.eval_shape(sim_progs["sim_observe"][0], *sim_progs["sim_observe"][1])
    rows_of = lambda t, n: jax.tree_util.tree_map(lambda x: sd((n,) + x.shape[1:], x.dtype, sharding=bs), t)  # noqa: E731
    ep_spec = rows_of(ep_spec, Ep)
    ks_spec = sd((Ep,), jax.eval_shape(lambda: jax.random.key(0)).dtype, sharding=bs)  # per-episode keys
    s_spec = sd((), dtype, sharding=rs)
    tr_spec = jax.eval_shape(progs["corrupt"], ep_spec, ks_spec, s_spec, s_spec)
    m_spec = jax.eval_shape(progs["fit"], tr_spec)
    cal_sub = ("px_cal", "cal_in_view")
    batched = lambda t: rows_of(t, batch)  # noqa: E731
    P = SH.round_up(len(EXCITATIONS) * E, n_dev)  # pooled tips (all excitations)

    def ep_keys(k, n=E, n_pad=Ep):
        """Keys of episodes 0..n-1 (split of k by episode index, independent of
        the mesh), padded to n_pad rows and placed on the mesh."""
        return place(SH.pad_to(jax.random.split(k, n), n_pad))
    pc = C.Precompiler(workers=2)
    t0 = time.perf_counter()
    with C.progress(con) as prog:
        task = prog.add_task("tracing (compiles run alongside)", total=None)
        # the IK stage, then the calibration (the longest compile) traced while the IK compiles
        pc.add("sim_joints", *((sim_progs["sim_joints"][0],) + tuple(sim_progs["sim_joints"][1])))
        if not args.no_calibration:
            q_spec = sd((batch,) + ep_spec["q_cal"].shape[1:], dtype)
            px_spec = sd((batch,) + ep_spec["px_cal"].shape[1:], dtype)
            v_spec = sd((batch,) + ep_spec["cal_in_view"].shape[1:], jnp.bool_)
            pc.add("calibrate", progs["calibrate"], *SH.sharded_spec((q_spec, px_spec, v_spec), bs))
            pc.add("calib_inputs", progs["calib_inputs"], {k: ep_spec[k] for k in cal_sub}, ks_spec, s_spec, s_spec)
        for name in ("sim_poses", "sim_observe"):
            pc.add(name, *((sim_progs[name][0],) + tuple(sim_progs[name][1])))
        pc.add("fit", progs["fit"], batched(tr_spec))
        pc.add("corrupt", progs["corrupt"], ep_spec, ks_spec, s_spec, s_spec)
        ev_keys = ("xi_all", "in_view", "X", "c", "Rc", "f", "Rf", "axis", "code", "R_cam_ee", "K_n")
        pc.add("evaluate", progs["evaluate"], m_spec, {k: ep_spec[k] for k in ev_keys}, ks_spec)
        pc.add("pool", progs["pool"], sd((P, 3), dtype, sharding=bs), sd((P,), ks_spec.dtype, sharding=bs))
        prog.update(task, completed=1, total=1)
    timings["trace_s"] = time.perf_counter() - t0
    fs = lambda x: jax.device_put(jnp.asarray(x, dtype), rs)  # noqa: E731  (scalar args of the compiled programs)
    run = lambda name: SH.placed(pc[name])  # noqa: E731  (compiled program, arguments put on its shardings)
    host = lambda t: SH.unpad(t, E)  # noqa: E731  (padded device rows -> the E episodes, NumPy)

    def corrupt_(ep, k, nz, of, cfg_=None):
        return run("corrupt")(ep, ep_keys(k), fs(nz), fs(of))

    def evaluate_(models, ep, k, cfg_=None, rcfg_=None):
        return run("evaluate")(models, {kk: ep[kk] for kk in ev_keys}, ep_keys(k))

    # 1. simulate ------------------------------------------------------------
    eps = {}
    with C.progress(con) as prog:
        task = prog.add_task("MJX episodes", total=len(EXCITATIONS))
        t0 = time.perf_counter()
        sim_call = (jax.device_put(mx, rs), {name: run(name) for name in sim_progs})
        chain_r = jax.device_put(chain, rs)
        for i, name in enumerate(EXCITATIONS):
            codes = place(jnp.full((Ep,), i, jnp.int32))
            keys = ep_keys(jax.random.fold_in(k_sim, i))
            eps[name] = jax.block_until_ready(
                _chunked(lambda t: simulate(model, chain_r, t[0], t[1], cfg, dtype, programs=sim_call),
                         (keys, codes), batch, place))
            prog.advance(task)
        timings["simulate_s"] = time.perf_counter() - t0
    ik_err = max(float(np.max(host(eps[n]["ik_err_m"]))) for n in EXCITATIONS)
    con.print(f"simulated {E * len(EXCITATIONS)} episodes in {timings['simulate_s']:.1f} s "
              f"(incl. compile); landmarks in view {float(np.mean(host(eps['full']['in_view']))):.3f}, "
              f"calibration views {float(np.mean(host(eps['full']['cal_in_view']))):.3f}")

    def fit_all(tr):
        return _chunked(run("fit"), tr, batch, place)

    # 2. conditions ----------------------------------------------------------
    conds = [("full", nz, of) for of in outl for nz in noise]
    conds += [(name, HEADLINE[0], HEADLINE[1]) for name in ("planar", "single")]
    rows = []
    head_models = None
    t0 = time.perf_counter()
    with C.progress(con) as prog:
        task = prog.add_task("conditions (fit + queries)", total=len(conds))
        for ci, (name, nz, of) in enumerate(conds):
            ep = eps[name]
            tr = corrupt_(ep, jax.random.fold_in(k_cond, ci), jnp.asarray(nz, dtype), jnp.asarray(of, dtype), cfg)
            models_p = fit_all(tr)
            ev = host(jax.block_until_ready(evaluate_(models_p, ep, jax.random.fold_in(k_eval, ci), cfg, rcfg)))
            models = host(models_p)
            st = np.asarray(models.status)
            sup = st == 0
            dsup = ev["dir_supported"] & sup[:, None]
            row = {
                "excitation": name, "noise_px": nz, "outlier_fraction": of,
                "fit_supported": float(np.mean(sup)),
                "direction_error_deg": _stats(ev["dir_err_deg"][dsup]),
                "query_supported": float(np.mean(dsup)),
                "holdout_residual_px": _stats(np.asarray(models.stats.holdout_residual_px)[sup]),
                "holdout_direction_error_deg": _stats(np.asarray(models.stats.holdout_direction_error_deg)[sup]),
                "rank": {int(r): int(np.sum(np.asarray(models.rank) == r)) for r in range(4)},
                "_dir_err": ev["dir_err_deg"][dsup],
            }
            if name == "full":
                row["camera_rotation_error_deg"] = _stats(ev["rot_err_deg"][sup])
            else:
                out = [ev["t_out_status"]]
                inn = [ev["t_in_status"]]
                if name == "single":
                    out.append(ev["d_off_status"])
                    inn.append(ev["d_on_status"])
                out = np.concatenate([o.reshape(-1) for o in out])
                inn = np.concatenate([o.reshape(-1) for o in inn])
                row["unknown_rate_out_of_support"] = float(np.mean(out == 1))
                row["n_out_of_support"] = int(out.size)
                row["supported_rate_in_support"] = float(np.mean(inn == 0))
            if (name, nz, of) == ("full",) + HEADLINE:
                head_models, head_ev = models, ev
            rows.append(row)
            prog.advance(task)
    timings["conditions_s"] = time.perf_counter() - t0

    table = Table(title="response fit vs noise / outliers / excitation")
    for col in ("excitation", "noise px", "outliers", "fit ok", "query ok", "dir err med", "dir err p95",
                "holdout px", "cam rot err med", "unknown (out)", "supported (in)"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r["excitation"], f"{r['noise_px']:.1f}", f"{r['outlier_fraction']:.2f}",
                      f"{r['fit_supported']:.3f}", f"{r['query_supported']:.3f}",
                      _fmt(r["direction_error_deg"]["median"]), _fmt(r["direction_error_deg"]["p95"]),
                      _fmt(r["holdout_residual_px"]["median"], ".2f"),
                      _fmt(r.get("camera_rotation_error_deg", {}).get("median")),
                      _fmt(r.get("unknown_rate_out_of_support"), ".4f"), _fmt(r.get("supported_rate_in_support")))
    con.print(table)

    head = next(r for r in rows if (r["excitation"], r["noise_px"], r["outlier_fraction"]) == ("full",) + HEADLINE)
    oos = [r for r in rows if "unknown_rate_out_of_support" in r]
    n_oos = sum(r["n_out_of_support"] for r in oos)
    unknown_rate = sum(r["unknown_rate_out_of_support"] * r["n_out_of_support"] for r in oos) / max(n_oos, 1)

    # 3. pooled offsets ---------------------------------------------------------
    tips = SH.pad_to(np.concatenate([host(eps[n]["tip_ee"]) for n in EXCITATIONS]), P)
    pooled = run("pool")(place(tips), ep_keys(k_pool, len(EXCITATIONS) * E, P))
    cov, pst, env, perr = SH.unpad(pooled, len(EXCITATIONS) * E)
    envelope_coverage = float(np.mean(cov[pst == 0])) if np.any(pst == 0) else None
    con.print(f"pooled offsets: {int(np.sum(pst == 0))} episodes supported, envelope coverage "
              f"{_fmt(envelope_coverage, '.4f')}, median max half-width {np.median(env) * 1e3:.2f} mm, "
              f"median max |error| {np.median(perr) * 1e3:.2f} mm")

    # 4. mount calibration -------------------------------------------------------
    calib = None
    if not args.no_calibration:
        epf = eps["full"]
        px, vis = run("calib_inputs")({k: epf[k] for k in cal_sub}, ep_keys(k_cal), fs(HEADLINE[0]),
                                      fs(args.calib_outliers))
        cal_fn = run("calibrate")
        with C.progress(con) as prog:
            task = prog.add_task("mount calibration (optax L-BFGS)", total=None)
            t0 = time.perf_counter()
            cal = _chunked(lambda t: cal_fn(*t), (epf["q_cal"], px, vis), batch, place)
            cal = host(jax.block_until_ready(cal))
            timings["calibration_s"] = time.perf_counter() - t0
            prog.update(task, completed=1, total=1)
        epf = host(epf)
        R_true = np.swapaxes(np.asarray(epf["R_cam_ee"]), 1, 2)  # flange from camera
        p_true = np.einsum("eji,ej->ei", np.asarray(epf["Rf"][:, 0]), np.asarray(epf["c"][:, 0] - epf["pf"][:, 0]))
        rot_err = np.asarray(jax.jit(jax.vmap(CAL.rotation_angle_deg))(jnp.asarray(cal.R_flange_cam), jnp.asarray(R_true)))
        foc_err = np.abs(cal.focal_scale / np.asarray(epf["focal_scale"]) - 1)
        lever_err = np.linalg.norm(cal.p_flange_cam - p_true, axis=-1)
        hm = head_models
        agree = np.asarray(jax.jit(jax.vmap(CAL.response_agreement_deg))(hm.a, hm.b, hm.c, jnp.asarray(cal.R_flange_cam)))
        ok = (cal.status == 0) & (np.asarray(hm.status) == 0) & (np.asarray(hm.rank) == 3)
        csup = cal.status == 0
        calib = {
            "supported": float(np.mean(csup)),
            "reasons": {CAL.Reason(int(r)).name: int(np.sum(cal.reason == r)) for r in np.unique(cal.reason)},
            "mount_rotation_error_deg": _stats(rot_err[csup]),
            "nominal_rotation_error_deg": _stats(np.asarray(epf["mount_rot_deg"])),
            "focal_scale_rel_error": _stats(foc_err[csup]),
            "lever_arm_error_mm": _stats(1e3 * lever_err[csup]),
            "reprojection_rms_px": _stats(cal.inlier_rms_px[csup]),
            "reprojection_rms_all_px": _stats(cal.rms_px[csup]),
            "initial_rms_px": _stats(cal.initial_inlier_rms_px),
            "inlier_fraction": _stats(cal.inlier_fraction[csup]),
            "response_vs_mount_rotation_deg": _stats(agree[ok]),
            "agree_tol_deg": args.agree_tol_deg,
            "agree_within_tol": float(np.mean(agree[ok] <= args.agree_tol_deg)) if np.any(ok) else None,
            "noise_px": HEADLINE[0], "outlier_fraction": args.calib_outliers, "views": cfg.n_calib_views,
            "config": dataclasses.asdict(ccfg),
        }
        t = Table(title=f"mount calibration (optax {ccfg.optimizer}), {int(np.sum(csup))}/{E} supported")
        for col in ("quantity", "median", "p95"):
            t.add_column(col, justify="right")
        for label, k in (("rotation error deg", "mount_rotation_error_deg"),
                         ("nominal (start) error deg", "nominal_rotation_error_deg"),
                         ("focal scale rel. error", "focal_scale_rel_error"),
                         ("lever arm error mm", "lever_arm_error_mm"),
                         ("reprojection RMS px (inliers)", "reprojection_rms_px"),
                         ("start RMS px (inliers)", "initial_rms_px"),
                         ("response vs mount rotation deg", "response_vs_mount_rotation_deg")):
            t.add_row(label, _fmt(calib[k]["median"], ".4f"), _fmt(calib[k]["p95"], ".4f"))
        con.print(t)
        con.print(f"response vs mount agree within {args.agree_tol_deg} deg: {_fmt(calib['agree_within_tol'], '.3f')}")

    # 5. throughput ------------------------------------------------------------
    epf = eps["full"]
    reps = -(-n_thr // E)
    trs = [corrupt_(epf, jax.random.fold_in(k_thr, r), jnp.asarray(HEADLINE[0], dtype),
                   jnp.asarray(HEADLINE[1], dtype), cfg) for r in range(reps)]
    # the timed set: n_thr episodes in device-resident chunks of ``batch``
    # (last one padded, padding not counted), prepared outside the timing
    host_thr = jax.tree_util.tree_map(lambda *x: np.concatenate(x)[:n_thr], *[host(t) for t in trs])
    n_chunks = -(-n_thr // batch)
    pad = SH.pad_to(host_thr, n_chunks * batch)
    chunks = [place(jax.tree_util.tree_map(lambda x: x[i * batch:(i + 1) * batch], pad)) for i in range(n_chunks)]
    fit_c = pc["fit"]  # chunks already on its input sharding
    jax.block_until_ready(fit_c(chunks[0]))  # warm
    best = np.inf
    with C.progress(con) as prog:
        task = prog.add_task("timed JAX fits", total=repeats)
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready([fit_c(c) for c in chunks])
            best = min(best, time.perf_counter() - t0)
            prog.advance(task)
    fits_per_s = n_thr / best
    blas = blas_single_thread()
    nb = min(nb, n_thr)
    host = jax.tree_util.tree_map(lambda x: x[:nb], host_thr)
    eps_np = [{k: getattr(host, k)[i] for k in ("xi", "xi_next", "depth_next", "corr_valid", "d_ee", "rotvec_ee",
                                                 "valid")} for i in range(nb)]
    with C.progress(con) as prog:
        task = prog.add_task("NumPy lstsq loop", total=nb)
        t0 = time.perf_counter()
        for e in eps_np:
            numpy_fit(e, rcfg)
            prog.advance(task)
        base_s = time.perf_counter() - t0
    base_fps = nb / base_s
    ratio = fits_per_s / base_fps
    con.print(f"throughput ({cfg.n_transitions} x {cfg.n_landmarks}): JAX {fits_per_s:.1f} fits/s "
              f"({n_thr} fits in {best:.2f} s, chunks of {batch}) | NumPy {base_fps:.1f} fits/s "
              f"({nb} fits; {blas}) | ratio {ratio:.2f}x  [{device}]")
    if args.fast_compile:
        con.print("[yellow]--fast-compile: JAX compiled at -O0, fits/s and ratio are not representative[/]")

    fig = {
        "device": device, "backend": backend, "dtype": jnp.dtype(dtype).name, "fast_compile": args.fast_compile,
        "n_devices": n_dev, "mesh": {"axis": SH.BATCH_AXIS, "size": n_dev}, "batch": batch, "padded_episodes": Ep,
        "episodes_per_excitation": E, "transitions": cfg.n_transitions, "landmarks": cfg.n_landmarks,
        "headline_condition": {"noise_px": HEADLINE[0], "outlier_fraction": HEADLINE[1], "excitation": "full"},
        "median_direction_error_deg": head["direction_error_deg"]["median"],
        "p95_direction_error_deg": head["direction_error_deg"]["p95"],
        "median_holdout_residual_px": head["holdout_residual_px"]["median"],
        "median_camera_rotation_error_deg": head["camera_rotation_error_deg"]["median"],
        "unknown_rate_out_of_support": unknown_rate, "n_out_of_support": n_oos,
        "envelope_coverage": envelope_coverage,
        "envelope_median_halfwidth_mm": float(np.median(env) * 1e3),
        "fits_per_s": fits_per_s, "baseline_fits_per_s": base_fps, "baseline_ratio": ratio,
        "throughput_episodes": n_thr, "unique_geometry_episodes": min(E, n_thr), "baseline_episodes": nb,
        "baseline": "bench_response.numpy_fit: per-episode NumPy port, np.linalg.lstsq solves", "baseline_blas": blas,
        "max_ik_error_m": ik_err,
        "mount_rotation_error_deg": calib["mount_rotation_error_deg"]["median"] if calib else None,
        "response_vs_mount_rotation_deg": calib["response_vs_mount_rotation_deg"]["median"] if calib else None,
        "mount_calibration": calib,
        "conditions": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
        "targets": {
            "median_direction_error_deg < 1": bool((head["direction_error_deg"]["median"] or np.inf) < 1.0),
            "unknown_rate_out_of_support >= 0.99": bool(unknown_rate >= 0.99),
            "envelope_coverage >= 0.95": bool((envelope_coverage or 0.0) >= 0.95),
        },
        "timings_s": timings, "sim_config": dataclasses.asdict(cfg),
    }
    fig["timings_s"]["total_s"] = time.perf_counter() - t_start
    fig["compile_s"] = dict(pc.seconds)
    pc.close()
    for k, v in fig["targets"].items():
        con.print(f"target {k}: {'[green]met[/]' if v else '[red]missed[/]'}")

    if not args.no_plot:
        _plots(args.out, rows, noise, outl, calib and {"rot": rot_err[csup], "agree": agree[ok]}, device)
        con.print(f"plots -> {args.out}/")
    if args.json:
        C.write_json(args.json, fig)
        con.print(f"figures -> {args.json}")
    con.print(f"total {fig['timings_s']['total_s']:.1f} s")
    return 0


def _plots(out, rows, noise, outl, calib, device):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    f, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    full = [r for r in rows if r["excitation"] == "full"]
    for of in outl:
        rr = [r for r in full if r["outlier_fraction"] == of]
        data = [r["_dir_err"] for r in rr]
        pos = [r["noise_px"] * (1 + 0.06 * (outl.index(of) - 1)) for r in rr]
        bp = ax[0].boxplot(data, positions=pos, widths=[0.08 * p for p in pos], showfliers=False,
                           patch_artist=True, manage_ticks=False)
        for b in bp["boxes"]:
            b.set_facecolor(plt.cm.viridis(outl.index(of) / max(len(outl) - 1, 1)))
        ax[0].plot([], [], "s", color=plt.cm.viridis(outl.index(of) / max(len(outl) - 1, 1)),
                   label=f"{of:.0%} outliers")
    ax[0].set_xscale("log")
    ax[0].set_xticks(list(noise), [f"{n:g}" for n in noise])
    ax[0].minorticks_off()
    ax[0].set_xlabel("pixel noise (px)")
    ax[0].set_ylabel("executed direction error (deg)")
    ax[0].axhline(1.0, color="r", lw=0.8, ls="--")
    ax[0].legend(fontsize=7)
    ax[0].set_title("full excitation", fontsize=9)
    for r in rows:
        if r["noise_px"] == HEADLINE[0] and r["outlier_fraction"] == HEADLINE[1]:
            x = np.sort(r["_dir_err"])
            if x.size:
                ax[1].plot(x, np.arange(1, x.size + 1) / x.size, label=r["excitation"])
    ax[1].set_xscale("log")
    ax[1].set_xlabel("executed direction error (deg)")
    ax[1].set_ylabel("CDF")
    ax[1].set_title(f"{HEADLINE[0]} px, {HEADLINE[1]:.0%} outliers", fontsize=9)
    ax[1].legend(fontsize=7)
    f.suptitle(device, fontsize=7)
    f.tight_layout()
    f.savefig(os.path.join(out, "direction_error.png"), dpi=120)
    plt.close(f)
    if calib:
        f, ax = plt.subplots(figsize=(5, 3.2))
        ax.hist(calib["rot"], bins=30, alpha=0.7, label="mount rotation error")
        ax.hist(calib["agree"], bins=30, alpha=0.7, label="response vs mount")
        ax.set_xlabel("deg")
        ax.legend(fontsize=7)
        f.tight_layout()
        f.savefig(os.path.join(out, "mount_calibration.png"), dpi=120)
        plt.close(f)


if __name__ == "__main__":
    raise SystemExit(main())
