"""Randomized FR3 + wrist-camera episodes in MJX (kinematics only; no physics).

Used by the response study (``knowbody_jax.studies.response_study``).
Paper: eq:response_parameterization, eq:method_projection (appendix "Body
Estimation") - the simulated observations are what the response fit sees.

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

Sensor models on the simulated episodes: ``corrupt`` (pixel noise, outliers
and depth noise on the transitions) and ``calib_inputs`` (pixel noise and
mistracks on the calibration views).

The batched simulation runs as three compiled programs (IK, MJX poses,
observation; ``simulation_programs``): XLA compiles the three far faster
than their fusion into one program (measured ~4x at -O0, ~1.3x at -O2 on a
2-core CPU), and they can compile side by side
(``studies.common.Precompiler``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

from knowbody_jax import geometry as geo
from knowbody_jax import sharding as SH
from knowbody_jax.estimators import calibration as CAL
from knowbody_jax.estimators import response as R
from knowbody_jax.estimators.synthetic import random_rotation
from knowbody_jax.sim.mjx_util import mjx_traced

EXCITATIONS = ("full", "planar", "single")
_HI = jax.lax.Precision.HIGHEST
_FLIP = (1.0, -1.0, -1.0)  # OpenCV camera axes from MuJoCo's (x right, y up, z back)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static sizes and randomization ranges of the simulated episodes (n_queries:
    direction queries per episode of the response study's evaluation)."""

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


def unit(x):
    return x / geo.safe_norm(x, axis=-1, keepdims=True)


def _randomize_camera(key, mx, scene: Scene, cfg: SimConfig, dtype):
    """Per-episode cam_pos (ncam, 3), cam_quat (ncam, 4), cam_fovy (ncam,) and truth."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    Rp = random_rotation(k1, math.radians(cfg.max_mount_deg), dtype)
    q0 = jnp.asarray(mx.cam_quat[scene.cam], dtype)
    quat = geo.quat_mul(q0, geo.mat_to_quat(Rp))
    off = unit(jax.random.normal(k2, (3,), dtype)) * (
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


def project_points(X, R_mj, c, f, image_size):
    """Normalized (u, v) (N, 2) and optical depth Z (N,) of world points."""
    W, H = image_size
    dt = X.dtype
    pc = jnp.matmul(X - c[None, :], R_mj, precision=_HI) * jnp.asarray([[1.0, -1.0, -1.0]], dt)  # MuJoCo -> OpenCV
    px, Z = geo.project_pinhole(pc, jnp.stack([f, f]).astype(dt), jnp.asarray([0.5 * W, 0.5 * H], dt))
    return px / jnp.asarray([[W, H]], dt), Z


def in_view(xi, Z, cfg):
    return (Z > cfg.min_depth_m) & jnp.all((xi >= 0) & (xi <= 1), -1)


def _excitation(key, code, dtype):
    """E (3, 3) and its defining unit vector (plane normal / axis; e_x for full)."""
    n = unit(jax.random.normal(key, (3,), dtype))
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
        ax = unit(jax.random.normal(ka, (3,), dtype))
        ang = math.radians(cfg.calib_rot_deg) * jax.random.uniform(kb, (), dtype, 0.3, 1.0)
        dp = cfg.calib_trans_m * jax.random.uniform(kc, (3,), dtype, -1.0, 1.0)
        return jnp.matmul(Rf0, geo.so3_exp(ax * ang), precision=_HI), pf0 + dp

    R_cal_t, p_cal_t = jax.vmap(calib_target)(jax.random.split(ks[5], L))

    def step(q, inp):
        k, R_c, p_c = inp
        ka, kb, kc, kd = jax.random.split(k, 4)
        Rt, pt = kin.fk_site(chain, q, "flange")
        g = jax.random.normal(ka, (3,), dtype)
        dirn = unit(jnp.matmul(E, g, precision=_HI))
        mag = jax.random.uniform(kb, (), dtype, cfg.step_range[0], cfg.step_range[1])
        d = dirn * mag
        # away from home by more than 0.1 mm along d: at home (step 0) the
        # dot is roundoff only, and its sign must not pick the trajectory
        # (it differs between batch sizes, hence between device counts)
        away = jnp.dot(jnp.matmul(Rt, d, precision=_HI), pt - pf0) > 1e-4 * mag
        d = jnp.where(away, -d, d)
        w = unit(jax.random.normal(kc, (3,), dtype)) * (leak * jax.random.uniform(kd, (), dtype))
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

    xi_all, Z_all = jax.vmap(project_points, in_axes=(None, 0, 0, None, None))(X, Rc_t, c_t, f, cfg.image_size)
    d_ee = jnp.einsum("tji,tj->ti", Rf_t[:-1], pf_t[1:] - pf_t[:-1], precision=_HI)
    rotvec = jax.vmap(lambda a, b: geo.so3_log(jnp.matmul(a.T, b, precision=_HI)))(Rf_t[:-1], Rf_t[1:])
    sl = slice(T + 1, T + 1 + V)
    xi_cal, Z_cal = jax.vmap(project_points, in_axes=(None, 0, 0, None, None))(X, Rc[sl], cc[sl], f, cfg.image_size)
    px_cal = xi_cal * jnp.asarray([W, H], dtype)[None, None, :]

    # truth
    R_cam_ee = jnp.matmul((Rc0 * flip[None, :]).T, Rf0, precision=_HI)  # OpenCV camera from flange
    K_n = R.normalized_intrinsics(f, f, 0.5 * W, 0.5 * H, W, H, dtype=dtype)
    tip = 0.5 * (lt[-1] + rt[-1])
    tip_ee = jnp.matmul(Rf[-1].T, tip - pf[-1], precision=_HI)
    return {
        "X": X, "xi_all": xi_all, "Z_all": Z_all, "in_view": in_view(xi_all, Z_all, cfg),
        "d_ee": d_ee, "rotvec_ee": rotvec, "Rf": Rf_t, "pf": pf_t, "Rc": Rc_t, "c": c_t, "f": f,
        "q_traj": joints["q_traj"], "q_cal": joints["q_cal"], "px_cal": px_cal,
        "cal_in_view": in_view(xi_cal, Z_cal, cfg), "R_cam_ee": R_cam_ee, "K_n": K_n, "axis": joints["axis"],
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

