"""Differentiable wrist-camera mount calibration with optax (beyond the paper).

The paper fits the local response J_B from near-pure translations only
(eq:method_projection, eq:response_parameterization); its rows [a; b; c]
then carry the camera-from-end-effector *rotation* (``response.py``, module
docstring) but not the lever arm or the focal length. Where the off-task
trajectory also rotates the wrist, the full camera-from-flange transform and
a focal-length scale are identifiable from the reprojection of tracked
static landmarks through the chain's FK. This module fits them by robust
bundle adjustment with an optax optimizer in a jitted loop, and checks the
rotation against the response fit.

Frames and conventions
----------------------
* Flange pose of view v from the declared chain:
  ``(R_wf, p_wf) = kinematics.fk_site(chain, q_v, site)`` (world = base).
* Camera frame: OpenCV (x right, y down, z forward), the convention of
  ``estimators.response``. A MuJoCo camera frame (x right, y up, z back,
  ``cam_xmat``) is converted by ``R_cv = R_mj diag(1, -1, -1)``.
* Mount: ``R_fc`` (3, 3) maps camera-frame vectors to the flange frame,
  ``p_fc`` (3,) is the camera centre in the flange frame (the lever arm).
  The response's camera-from-end-effector rotation is ``R_cam_ee = R_fc^T``
  when the end-effector frame is the flange.
* Camera pose: ``R_wc = R_wf R_fc``, ``c = p_wf + R_wf p_fc``; a base-frame
  point X is at ``P = R_wc^T (X - c)`` in the camera, imaged at
  ``px = (s f_x P_x / P_z + c_x, s f_y P_y / P_z + c_y)`` (pixels, centres
  at index + 0.5, as ``sim.render.project`` / ``sim.correspondences``).
  ``f_x, f_y`` (nominal focal lengths, px) and the principal point are given;
  ``s`` is the fitted focal-length scale.

Parametrization (``calibrate_mount``)
-------------------------------------
Optimized (7 numbers, ``params``):

* rotation: a rotation vector ``w`` (3,) relative to the nominal mount,
  ``R_fc = R_fc0 exp([w]_x)`` (starts at 0; the absolute rotation vector
  ``log(R_fc)`` is reported as ``rotvec_flange_cam``);
* lever arm ``p_fc`` (3,) in metres (starts at the nominal);
* focal scale as ``log s`` (starts at 0, keeps s > 0).

Landmarks are unknown and *triangulated*, not optimized (variable
projection): for the current mount, each landmark's base-frame position
``X_j`` is the weighted midpoint of its rays (``triangulate``) with weights
``g / z^2`` (``g`` the stage's inlier gate, below; over the squared depth,
which turns ray distance into approximate image error), then
``triangulation_iters`` IRLS reweightings by the stage loss's weight
``rho'(r)`` of the current pixel residual; the weights are held fixed under
differentiation. The objective is thus a function of the 7 mount numbers
only, differentiated through the triangulation; at the true mount and
noise-free data every ray meets its landmark, so the truth is a
zero-residual minimum. (A joint bundle adjustment over 3N + 7 numbers was
tried first: L-BFGS converged poorly on that badly scaled problem.)

Inlier gate. A random mistrack ray drags a least-squares midpoint by
centimetres, so every stage starts with a per-landmark MSAC over view
pairs at the stage's starting mount: each pair of observing views gives a
two-ray midpoint, scored by ``sum_v min(r_v^2, gate^2)`` over all views;
the best candidate's views with ``r_v <= gate`` (``gate_px`` of the stage)
form the gate ``g`` (V, N) of that stage, and a landmark needs two gated
views. The gate is fixed within a stage (its objective is smooth).

Gauge. None remains: the base frame is fixed by the robot (flange poses are
absolute and metric, from FK), which fixes the world frame and the scale of
both the lever arm and the landmarks. Identifiability needs wrist rotations
about at least two non-parallel axes (the hand-eye condition: a rotation
about one axis leaves the lever-arm component along it unobservable) and
views from separated centres for depth (hence for s): ``rotation_excitation``
reports the singular values of the stacked relative-rotation vectors, and
fewer than two above ``min_rotation_deg`` is unknown.

Objective. Mean robust loss over gated observations of the pixel residual
norm ``r``: ``l2`` r^2; ``huber`` (pseudo-Huber, smooth) 2 d^2 (sqrt(1 +
r^2/d^2) - 1); ``cauchy`` d^2 log(1 + r^2/d^2) (redescending).
``config.stages`` runs a sequence of (loss, scale d px, iterations, gate
px) with a fresh gate and optimizer state per stage: the default is a
pseudo-Huber stage from the nominal start with a wide gate (the nominal
mount may be 10 degrees off), then a Cauchy stage with a tight gate.
Optimizer: ``optax.lbfgs`` (zoom line search) or ``optax.adam``, inside
``lax.fori_loop`` under jit; vmap over episodes.

Status. INVALID: a nominal input (mount, focal length, principal point)
NaN/inf (NON_FINITE_INPUT) or a focal length <= 0 (NONPOSITIVE_FOCAL), a
nominal mount rotation
that is not a rotation (NOT_A_ROTATION, ``rotation_tol``), no finite
observation, zero views or zero landmarks (EMPTY_INPUT, answered at trace
time without running the optimizer), or a non-finite result. UNKNOWN: too
few views or landmarks (seen in >= 2 views; a single view is padded with an
empty one so the pair search has a pair), rotation excitation below the
threshold, inlier fraction or inlier RMS outside the configured bounds.
Reported: final RMS over all valid observations of used landmarks and
over inliers (``|r| <= inlier_px``), the same at the start (nominal
mount), the gradient norm of the last stage's objective.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp

from knowbody_jax import geometry as geo
from knowbody_jax import kinematics as kin
from knowbody_jax._pytree import pytree_dataclass
from knowbody_jax.status import Status, first_reason

_HI = jax.lax.Precision.HIGHEST
LOSSES = ("l2", "huber", "cauchy")


class Reason(enum.IntEnum):
    """Reason codes of ``calibrate_mount``."""

    OK = 0
    NO_VALID_OBSERVATIONS = 1  # invalid: nothing finite and flagged valid
    TOO_FEW_VIEWS = 2  # unknown: fewer than min_views views with observations
    TOO_FEW_LANDMARKS = 3  # unknown: fewer than min_landmarks seen in >= 2 views
    NO_ROTATION_EXCITATION = 4  # unknown: wrist rotations span < 2 axes
    FIT_NONFINITE = 5  # invalid: the optimizer produced NaN/inf
    LOW_INLIER_FRACTION = 6  # unknown: inliers below min_inlier_fraction
    HIGH_RESIDUAL = 7  # unknown: inlier RMS above max_rms_px
    NON_FINITE_INPUT = 8  # invalid: nominal mount / focal / principal point NaN/inf
    NOT_A_ROTATION = 9  # invalid: R_flange_cam0 not orthonormal with det +1 (rotation_tol)
    EMPTY_INPUT = 10  # invalid: zero views (V = 0) or zero landmarks (N = 0)
    NONPOSITIVE_FOCAL = 11  # invalid: a nominal focal length <= 0


@dataclasses.dataclass(frozen=True)
class MountConfig:
    """Static configuration of ``calibrate_mount`` (hashable).

    stages: ((loss, scale_px, iterations, gate_px), ...) run in order, each
      with a fresh inlier gate and optimizer state (module docstring).
    optimizer: "lbfgs" (optax.lbfgs, zoom line search) or "adam".
    learning_rate: adam's step (ignored by lbfgs, which line-searches).
    lbfgs_memory: L-BFGS history length.
    max_linesearch_steps: cap of the zoom line search per iteration (under
      vmap every episode pays for the slowest one's line search).
    inlier_px: residual norm (px) counted as an inlier.
    min_depth_m: observations with camera depth below this (at the current
      estimate) are dropped from the objective.
    triangulation_iters: IRLS reweightings of each landmark's triangulation.
    max_pairs: view pairs tried per landmark by the gate's MSAC (all pairs
      when V (V - 1) / 2 <= max_pairs, else an even subset).
    param_scale: size of one internal unit of (w rad, p_fc m, log s): the
      optimizer works in these units (L-BFGS's first step has unit norm).
    """

    stages: tuple = (("huber", 8.0, 10, 40.0), ("cauchy", 2.0, 12, 8.0))
    optimizer: str = "lbfgs"
    learning_rate: float = 0.1  # internal units (param_scale): 1 mrad, 1 mm, 0.1 % a step
    lbfgs_memory: int = 10
    max_linesearch_steps: int = 8
    inlier_px: float = 5.0
    triangulation_iters: int = 2
    max_pairs: int = 66
    param_scale: tuple = (0.01, 0.01, 0.01)  # internal units: rad, m, log focal
    min_views: int = 4
    min_landmarks: int = 6
    min_rotation_deg: float = 2.0
    min_inlier_fraction: float = 0.5
    max_rms_px: float = 3.0
    min_depth_m: float = 0.02
    rotation_tol: float = 1e-3  # max |R^T R - I| of the nominal mount rotation

    def __post_init__(self):
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError("optimizer must be 'lbfgs' or 'adam'")
        if not self.stages:
            raise ValueError("stages must not be empty")
        for st in self.stages:
            if len(st) != 4 or st[0] not in LOSSES or not st[1] > 0 or int(st[2]) < 0 or not st[3] > 0:
                raise ValueError(f"each stage is (loss in {LOSSES}, scale_px > 0, iterations >= 0, "
                                 f"gate_px > 0); got {st}")


@pytree_dataclass
class MountCalibration:
    """Result of ``calibrate_mount`` (NaN-free even when not supported)."""

    R_flange_cam: jax.Array  # (3, 3) camera (OpenCV) -> flange
    p_flange_cam: jax.Array  # (3,) camera centre in the flange frame (m)
    rotvec_flange_cam: jax.Array  # (3,) log(R_flange_cam) (rad)
    focal_scale: jax.Array  # s: fitted focal = s * nominal
    landmarks_base: jax.Array  # (N, 3) triangulated landmarks at the result (m); 0 where unused
    landmark_used: jax.Array  # (N,) bool seen in >= 2 views
    rms_px: jax.Array  # RMS residual norm over valid observations, final
    inlier_rms_px: jax.Array  # RMS over |r| <= inlier_px
    inlier_fraction: jax.Array
    initial_rms_px: jax.Array  # at the nominal mount (landmarks triangulated)
    initial_inlier_rms_px: jax.Array
    grad_norm: jax.Array  # of the last stage's objective at the result (internal units)
    rotation_excitation_deg: jax.Array  # (3,) singular values / sqrt(V) of relative rotations
    n_views: jax.Array  # int32 views with >= 1 valid observation
    n_observations: jax.Array  # int32 valid observations
    n_masked_nonfinite: jax.Array  # int32 flagged-valid observations with NaN/inf
    status: jax.Array
    reason: jax.Array


# --------------------------------------------------------------------------
# geometry helpers


_CV_FROM_MJ = (1.0, -1.0, -1.0)


def mount_from_poses(R_world_flange, p_world_flange, R_world_cam_mj, p_world_cam):
    """Mount (R_flange_cam (3, 3), p_flange_cam (3,)) from world poses.

    ``R_world_cam_mj`` is MuJoCo's ``cam_xmat`` (x right, y up, z back); the
    returned rotation maps OpenCV camera axes (x right, y down, z forward)
    to the flange frame.
    """
    flip = jnp.asarray(_CV_FROM_MJ, R_world_cam_mj.dtype)
    R_wc = R_world_cam_mj * flip[None, :]
    R_fc = jnp.matmul(R_world_flange.T, R_wc, precision=_HI)
    p_fc = jnp.matmul(R_world_flange.T, p_world_cam - p_world_flange, precision=_HI)
    return R_fc, p_fc


def camera_pose(R_wf, p_wf, R_fc, p_fc):
    """Camera pose in the world: (R_wc (3, 3) OpenCV axes, centre c (3,))."""
    return (jnp.matmul(R_wf, R_fc, precision=_HI), p_wf + jnp.matmul(R_wf, p_fc, precision=_HI))


def project_px(X, R_wc, c, focal_px, principal_px):
    """Pixels (N, 2) and depth z (N,) of base points X (N, 3).

    focal_px (2,) = (f_x, f_y) already scaled; principal_px (2,).
    Depth <= 0 gives a finite but meaningless pixel (mask by z).
    """
    P = jnp.matmul(X - c[None, :], R_wc, precision=_HI)  # rows: R_wc^T (X - c)
    return geo.project_pinhole(P, focal_px, principal_px)


def rotation_from_response(a, b, c, principal_n=(0.5, 0.5)):
    """Camera-from-ee rotation (3, 3) from a rank-3 response [a; b; c].

    With ``u = px / W`` and principal point ``principal_n = (c_x/W, c_y/H)``,
    [a; b; c] = K_n R_cam_ee (``response`` docstring), so
    ``a - c_x/W c``, ``b - c_y/H c`` and ``c`` are the rows of R_cam_ee
    scaled by f_x/W, f_y/H and 1: the rows are normalized and projected to
    the nearest rotation (SVD polar factor, det +1). Needs only the
    principal point, not the focal length. Also returns the implied
    normalized focal lengths (f_x/W, f_y/H) = row norms / |c|.
    """
    pn = jnp.asarray(principal_n, a.dtype)
    rows = jnp.stack([a - pn[0] * c, b - pn[1] * c, c])
    nrm = geo.safe_norm(rows, axis=-1)
    M = rows / jnp.where(nrm > 0, nrm, jnp.ones_like(nrm))[:, None]
    Uu, _, Vt = jnp.linalg.svd(M)
    det = jnp.linalg.det(jnp.matmul(Uu, Vt, precision=_HI))
    one = jnp.ones_like(det)
    fix = jnp.stack([one, one, jnp.where(det < 0, -one, one)])
    R = jnp.matmul(Uu * fix[None, :], Vt, precision=_HI)
    cz = jnp.where(nrm[2] > 0, nrm[2], jnp.ones_like(nrm[2]))
    return R, nrm[:2] / cz


def rotation_angle_deg(R_a, R_b):
    """Geodesic angle (deg) between two rotations."""
    return jnp.rad2deg(geo.rotation_angle(R_a, R_b))


def triangulate(R_wc, c, px, weight, focal_px, principal_px):
    """Weighted midpoint triangulation of N landmarks from V views.

    R_wc (V, 3, 3), c (V, 3), px (V, N, 2), weight (V, N) >= 0 (0 = not
    observed). Minimizes sum_v w_v |(I - d d^T)(X - c_v)|^2 over the unit
    rays d. Returns X (N, 3) and a used flag (N,): observed in >= 2 views
    with a well-conditioned 3 x 3 system (else X = 0).
    """
    dtype = px.dtype
    x = (px - principal_px[None, None, :]) / focal_px[None, None, :]
    ray_c = jnp.concatenate([x, jnp.ones(x.shape[:-1] + (1,), dtype)], -1)
    ray = jnp.einsum("vij,vnj->vni", R_wc, ray_c, precision=_HI)
    ray = ray / geo.safe_norm(ray, axis=-1, keepdims=True)
    m = weight.astype(dtype)
    eye = jnp.eye(3, dtype=dtype)
    Pm = eye[None, None] - ray[..., :, None] * ray[..., None, :]  # (V, N, 3, 3)
    A = jnp.einsum("vn,vnij->nij", m, Pm, precision=_HI)
    b = jnp.einsum("vn,vnij,vj->ni", m, Pm, c, precision=_HI)
    n_views = jnp.sum(m > 0, axis=0)
    # closed-form 3 x 3 solve (adjugate / determinant): batched LAPACK calls
    # for tiny matrices dominate the CPU time under vmap otherwise
    adj, det = _adj3(A)
    tr = jnp.trace(A, axis1=-2, axis2=-1)
    tiny = jnp.finfo(dtype).tiny
    # PSD: lambda_min >= det / tr^2, so det > 1e-6 tr^3 bounds the condition
    well = (n_views >= 2) & (det > 1e-6 * tr ** 3) & (tr > tiny)
    det_s = jnp.where(well, det, jnp.ones_like(det))
    X = jnp.einsum("nij,nj->ni", adj, b, precision=_HI) / det_s[:, None]
    return jnp.where(well[:, None], X, jnp.zeros_like(X)), well


def _adj3(A):
    """Adjugate (..., 3, 3) and determinant (...) of 3 x 3 matrices."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    co = jnp.stack([
        jnp.stack([e * i - f * h, c * h - b * i, b * f - c * e], -1),
        jnp.stack([f * g - d * i, a * i - c * g, c * d - a * f], -1),
        jnp.stack([d * h - e * g, b * g - a * h, a * e - b * d], -1),
    ], -2)
    det = a * co[..., 0, 0] + b * co[..., 1, 0] + c * co[..., 2, 0]
    return co, det


def _view_pairs(V: int, max_pairs: int):
    """(K, 2) int32 view pairs: all of them, or an even subset of max_pairs."""
    import numpy as np

    allp = np.array([(i, j) for i in range(V) for j in range(i + 1, V)], np.int32).reshape(-1, 2)
    if len(allp) > max_pairs:
        allp = allp[np.linspace(0, len(allp) - 1, max_pairs).round().astype(int)]
    return jnp.asarray(allp)


def _robust_weight(r2, kind, d):
    """IRLS weight rho'(r^2) / rho'(0) of loss ``kind`` (index into LOSSES,
    traced) at scale d (traced): 1 (l2), (1 + r^2/d^2)^-1/2 (pseudo-Huber),
    (1 + r^2/d^2)^-1 (Cauchy)."""
    t = r2 / (d * d)
    return jnp.where(kind == 0, jnp.ones_like(r2), jnp.where(kind == 1, 1 / jnp.sqrt(1 + t), 1 / (1 + t)))


def _robust(r2, kind, d):
    """Robust loss of squared residual norms r2 (module docstring)."""
    d2 = d * d
    t = r2 / d2
    return jnp.where(kind == 0, r2, jnp.where(kind == 1, 2 * d2 * (jnp.sqrt(1 + t) - 1), d2 * jnp.log1p(t)))


def rotation_excitation(R_wf):
    """Singular values (3,) / sqrt(V) of the flange rotation vectors
    ``log(R_0^T R_v)`` relative to the first view (rad), descending."""
    R0 = R_wf[0]
    W = jax.vmap(lambda R: geo.so3_log(jnp.matmul(R0.T, R, precision=_HI)))(R_wf)
    W = W - jnp.mean(W, axis=0, keepdims=True)
    sv = jnp.linalg.svd(W, compute_uv=False)
    return sv / jnp.sqrt(jnp.asarray(R_wf.shape[0], R_wf.dtype))


# --------------------------------------------------------------------------
# the fit


def _optimizer(config):
    import optax

    if config.optimizer == "adam":
        return optax.adam(config.learning_rate)
    ls = optax.scale_by_zoom_linesearch(max_linesearch_steps=config.max_linesearch_steps,
                                        initial_guess_strategy="one")
    return optax.lbfgs(memory_size=config.lbfgs_memory, linesearch=ls)


def _run_stage(obj, params, iters, config):
    """``iters`` (traced int) optimizer steps on ``obj`` from ``params``.

    optax's L-BFGS mixes int32/int64 counters, which the project's strict
    dtype promotion rejects: the loop is traced under standard promotion
    (as ``sim.mjx_util.mjx_traced`` does for MJX); the objective itself is
    strict-clean (it is also traced outside, for the summary).
    """
    with jax.numpy_dtype_promotion("standard"), jax.numpy_rank_promotion("allow"):
        return _run_stage_permissive(obj, params, iters, config)


def _run_stage_permissive(obj, params, iters, config):
    import optax

    opt = _optimizer(config)
    state = opt.init(params)
    if config.optimizer == "lbfgs":
        vg = optax.value_and_grad_from_state(obj)

        def step(_, carry):
            p, s = carry
            v, g = vg(p, state=s)
            upd, s = opt.update(g, s, p, value=v, grad=g, value_fn=obj)
            return optax.apply_updates(p, upd), s
    else:
        vg = jax.value_and_grad(obj)

        def step(_, carry):
            p, s = carry
            _, g = vg(p)
            upd, s = opt.update(g, s, p)
            return optax.apply_updates(p, upd), s

    params, _ = jax.lax.fori_loop(0, iters, step, (params, state))
    return params


@functools.partial(jax.jit, static_argnames=("config", "site"))
def calibrate_mount(chain: kin.Chain, q, px, valid, R_flange_cam0, p_flange_cam0, focal_px, principal_px,
                    config: MountConfig = MountConfig(), site: str = "flange") -> MountCalibration:
    """Fit camera-from-flange rotation, lever arm and focal scale (+ landmarks).

    Args:
      chain: the declared chain C (``kinematics.Chain``), dtype of the data.
      q: (V, nq) joint configurations of the V views (FK gives flange poses).
      px: (V, N, 2) tracked pixel positions of N static landmarks.
      valid: (V, N) bool observation mask (NaN/inf observations are masked
        and counted).
      R_flange_cam0, p_flange_cam0: (3, 3), (3,) nominal mount (start).
      focal_px: (2,) nominal (f_x, f_y); principal_px: (2,) (c_x, c_y).
    Returns:
      MountCalibration (module docstring: parametrization, gauge, status).
    vmap over leading episode axes (chain unbatched: in_axes None).
    """
    dtype = chain.dtype
    q = jnp.asarray(q, dtype)
    px = jnp.asarray(px, dtype)
    valid = jnp.asarray(valid, bool)
    V, N = px.shape[0], px.shape[1]
    if q.shape != (V, chain.nq) or px.shape != (V, N, 2) or valid.shape != (V, N):
        raise ValueError(f"expected q ({V}, {chain.nq}), px (V, N, 2), valid (V, N); got "
                         f"{q.shape}, {px.shape}, {valid.shape}")
    R0 = jnp.asarray(R_flange_cam0, dtype)
    p0 = jnp.asarray(p_flange_cam0, dtype)
    f0 = jnp.asarray(focal_px, dtype)
    pp = jnp.asarray(principal_px, dtype)
    if R0.shape != (3, 3) or p0.shape != (3,) or f0.shape != (2,) or pp.shape != (2,):
        raise ValueError(f"expected R_flange_cam0 (3, 3), p_flange_cam0 (3,), focal_px (2,), principal_px (2,); "
                         f"got {R0.shape}, {p0.shape}, {f0.shape}, {pp.shape}")
    i32 = jnp.int32
    if V == 0 or N == 0:
        return _empty_calibration(R0, p0, N, dtype)
    if V == 1:  # one view: pad an empty one, so the pair search has a pair (TOO_FEW_VIEWS)
        q = jnp.concatenate([q, q], 0)
        px = jnp.concatenate([px, px], 0)
        valid = jnp.concatenate([valid, jnp.zeros_like(valid)], 0)
        V = 2
    nominal_bad = ~(jnp.all(jnp.isfinite(R0)) & jnp.all(jnp.isfinite(p0)) & jnp.all(jnp.isfinite(f0))
                    & jnp.all(jnp.isfinite(pp)))
    not_rot = ~geo.is_rotation(R0, config.rotation_tol)

    finite = jnp.all(jnp.isfinite(px), -1) & jnp.all(jnp.isfinite(q), -1)[:, None]
    n_nonfinite = jnp.sum(valid & ~finite, dtype=i32)
    ok = valid & finite
    q_s = jnp.where(jnp.all(jnp.isfinite(q), -1)[:, None], q, jnp.zeros_like(q))
    px_s = jnp.where(ok[..., None], px, jnp.broadcast_to(pp, px.shape))

    R_wf, p_wf = jax.vmap(lambda qq: kin.fk_site(chain, qq, site))(q_s)
    exc = jax.lax.stop_gradient(rotation_excitation(R_wf))
    okf = ok.astype(dtype)
    n_obs = jnp.sum(ok, dtype=i32)

    # internal parameters are scaled so that a unit step is ~0.01 rad, 1 cm,
    # 1 % of focal length (L-BFGS's first step has unit norm)
    sw, sp, ss = config.param_scale

    def mount(params):
        R_fc = jnp.matmul(R0, geo.so3_exp(sw * params["w"]), precision=_HI)
        return R_fc, p0 + sp * params["p"], jnp.exp(ss * params["log_s"])

    def cameras(params):
        R_fc, p_fc, s = mount(params)
        Rc, cc = jax.vmap(camera_pose, in_axes=(0, 0, None, None))(R_wf, p_wf, R_fc, p_fc)
        return Rc, cc, s * f0

    def reproject(X, Rc, cc, f):
        pr, z = jax.vmap(project_px, in_axes=(None, 0, 0, None, None))(X, Rc, cc, f, pp)
        r = pr - px_s
        return jnp.sum(r * r, -1), z

    pairs = _view_pairs(V, config.max_pairs)

    def gate(params, gate_px):
        """MSAC inlier gate (V, N) at ``params`` (module docstring)."""
        Rc, cc, f = cameras(params)
        onehot = jnp.eye(V, dtype=dtype)

        def candidate(ij):
            w = okf * (onehot[ij[0]] + onehot[ij[1]])[:, None]
            X, used = triangulate(Rc, cc, px_s, w, f, pp)
            r2, z = reproject(X, Rc, cc, f)
            good = okf * (z > config.min_depth_m).astype(dtype)
            g2 = gate_px * gate_px
            score = jnp.sum(jnp.where(good > 0, jnp.minimum(r2, g2), jnp.broadcast_to(g2, r2.shape)), axis=0)
            score = jnp.where(used, score, jnp.full_like(score, jnp.inf))
            return score, (good > 0) & (r2 <= g2)

        score, keep = jax.vmap(candidate)(pairs)  # (K, N), (K, V, N)
        best = jnp.argmin(score, axis=0)
        keep = jnp.take_along_axis(keep, best[None, None, :], axis=0)[0]
        return jax.lax.stop_gradient(keep & jnp.isfinite(jnp.min(score, axis=0))[None, :])

    def landmarks(params, loss, d, g):
        """Triangulated X (N, 3), used (N,), squared residuals (V, N), mask (V, N)."""
        Rc, cc, f = cameras(params)
        gf = g.astype(dtype)

        def weights(X):
            r2, z = reproject(X, Rc, cc, f)
            zs = jnp.where(z > config.min_depth_m, z, jnp.ones_like(z))
            return gf * (z > config.min_depth_m).astype(dtype) * _robust_weight(r2, loss, d) / (zs * zs)

        X, used = triangulate(Rc, cc, px_s, gf, f, pp)
        for _ in range(config.triangulation_iters):
            X, used = triangulate(Rc, cc, px_s, jax.lax.stop_gradient(weights(X)), f, pp)
        r2, z = reproject(X, Rc, cc, f)
        valid_z = (z > config.min_depth_m).astype(dtype)
        m = gf * used[None, :].astype(dtype) * valid_z
        m_all = okf * used[None, :].astype(dtype) * valid_z
        return X, used, jnp.where(m_all > 0, r2, jnp.zeros_like(r2)), m, m_all

    def objective(loss, d, g, gate_px):
        """Mean robust loss over the gated observations; a gated observation
        that drops out (behind the camera, landmark unusable) costs the
        loss at the gate, so the optimizer cannot gain by losing data."""
        gf = g.astype(dtype)
        n = jnp.maximum(jnp.sum(gf), jnp.ones((), dtype))
        lost_cost = _robust(gate_px * gate_px, loss, d)

        def f(params):
            _, _, r2, m, _ = landmarks(params, loss, d, g)
            lost = jnp.sum(gf * (1 - m))
            return (jnp.sum(m * _robust(r2, loss, d)) + lost * lost_cost) / n
        return f

    def summary(params, loss, d, g):
        X, used, r2, _, m = landmarks(params, loss, d, g)
        inl = (m > 0) & (r2 <= config.inlier_px ** 2)
        n_m = jnp.maximum(jnp.sum(m), jnp.ones((), dtype))
        n_i = jnp.sum(inl.astype(dtype))
        rms = jnp.sqrt(jnp.sum(m * r2) / n_m)
        irms = jnp.sqrt(jnp.sum(jnp.where(inl, r2, jnp.zeros_like(r2))) / jnp.maximum(n_i, jnp.ones((), dtype)))
        return X, used, rms, irms, n_i / n_m

    params = {"w": jnp.zeros((3,), dtype), "p": jnp.zeros((3,), dtype), "log_s": jnp.zeros((), dtype)}
    # stages as traced arrays, one scan: the optimizer loop is traced once
    kinds = jnp.asarray([LOSSES.index(st[0]) for st in config.stages], i32)
    scales = jnp.asarray([st[1] for st in config.stages], dtype)
    iters = jnp.asarray([int(st[2]) for st in config.stages], i32)
    gates = jnp.asarray([st[3] for st in config.stages], dtype)
    g0 = gate(params, gates[0])
    _, _, rms0, irms0, _ = summary(params, kinds[0], scales[0], g0)

    def stage(carry, st):
        p, _ = carry
        kind, d, n_it, gate_px = st
        g = gate(p, gate_px)
        p = _run_stage(objective(kind, d, g, gate_px), p, n_it, config)
        return (p, g), None

    (params, g), _ = jax.lax.scan(stage, (params, g0), (kinds, scales, iters, gates))
    last = (kinds[-1], scales[-1], g, gates[-1])
    gr = jax.grad(objective(*last))(params)
    gnorm = jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree_util.tree_leaves(gr)))
    g = gate(params, gates[-1])
    X, lm_used, rms, irms, inl_frac = summary(params, kinds[-1], scales[-1], g)

    R_fc, p_fc, s = mount(params)
    X = jnp.where(lm_used[:, None], X, jnp.zeros_like(X))
    n_views = jnp.sum(jnp.any(ok, axis=1), dtype=i32)
    fin = (jnp.all(jnp.isfinite(R_fc)) & jnp.all(jnp.isfinite(p_fc)) & jnp.isfinite(s)
           & jnp.all(jnp.isfinite(X)) & jnp.isfinite(rms))
    min_rot = jnp.deg2rad(jnp.asarray(config.min_rotation_deg, dtype))
    reason = first_reason([
        (nominal_bad, Reason.NON_FINITE_INPUT),
        (not_rot, Reason.NOT_A_ROTATION),
        (~jnp.all(f0 > 0), Reason.NONPOSITIVE_FOCAL),
        (jnp.sum(ok) == 0, Reason.NO_VALID_OBSERVATIONS),
        (n_views < config.min_views, Reason.TOO_FEW_VIEWS),
        (~(exc[1] >= min_rot), Reason.NO_ROTATION_EXCITATION),
        (jnp.sum(lm_used) < config.min_landmarks, Reason.TOO_FEW_LANDMARKS),
        (~fin, Reason.FIT_NONFINITE),
        (~(inl_frac >= config.min_inlier_fraction), Reason.LOW_INLIER_FRACTION),
        (~(irms <= config.max_rms_px), Reason.HIGH_RESIDUAL),
    ])
    invalid = ((reason == Reason.NO_VALID_OBSERVATIONS) | (reason == Reason.FIT_NONFINITE)
               | (reason == Reason.NON_FINITE_INPUT) | (reason == Reason.NOT_A_ROTATION)
               | (reason == Reason.NONPOSITIVE_FOCAL))
    status = jnp.where(reason == 0, i32(Status.SUPPORTED), jnp.where(invalid, i32(Status.INVALID), i32(Status.UNKNOWN)))
    safe = lambda x, fill: jnp.where(fin, x, fill)  # noqa: E731
    R_out = safe(R_fc, R0)
    return MountCalibration(
        R_flange_cam=R_out, p_flange_cam=safe(p_fc, p0), rotvec_flange_cam=geo.so3_log(R_out),
        focal_scale=safe(s, jnp.ones((), dtype)), landmarks_base=safe(X, jnp.zeros_like(X)), landmark_used=lm_used,
        rms_px=rms, inlier_rms_px=irms, inlier_fraction=inl_frac, initial_rms_px=rms0,
        initial_inlier_rms_px=irms0, grad_norm=gnorm, rotation_excitation_deg=jnp.rad2deg(exc),
        n_views=n_views, n_observations=n_obs, n_masked_nonfinite=n_nonfinite,
        status=status.astype(i32), reason=reason.astype(i32),
    )


def _empty_calibration(R0, p0, N: int, dtype) -> MountCalibration:
    """INVALID / EMPTY_INPUT result for zero views or landmarks (nominal
    mount echoed where finite, zeros elsewhere: NaN-free, fixed structure)."""
    i32 = jnp.int32
    fin_R = jnp.all(jnp.isfinite(R0))
    R_out = jnp.where(fin_R, R0, jnp.eye(3, dtype=dtype))
    rv = geo.so3_log(R_out)
    fin_rv = jnp.all(jnp.isfinite(rv))
    z = jnp.zeros((), dtype)
    return MountCalibration(
        R_flange_cam=R_out, p_flange_cam=jnp.where(jnp.isfinite(p0), p0, jnp.zeros_like(p0)),
        rotvec_flange_cam=jnp.where(fin_rv, rv, jnp.zeros_like(rv)), focal_scale=jnp.ones((), dtype),
        landmarks_base=jnp.zeros((N, 3), dtype), landmark_used=jnp.zeros((N,), bool),
        rms_px=z, inlier_rms_px=z, inlier_fraction=z, initial_rms_px=z, initial_inlier_rms_px=z, grad_norm=z,
        rotation_excitation_deg=jnp.zeros((3,), dtype), n_views=i32(0), n_observations=i32(0),
        n_masked_nonfinite=i32(0), status=i32(Status.INVALID), reason=i32(Reason.EMPTY_INPUT),
    )


def response_agreement_deg(a, b, c, R_flange_cam, principal_n=(0.5, 0.5)):
    """Angle (deg) between the response fit's rotation (normalized rows of
    [a; b; c], ``rotation_from_response``) and a calibrated mount's
    camera-from-flange rotation ``R_flange_cam^T``."""
    R_resp, _ = rotation_from_response(a, b, c, principal_n)
    return rotation_angle_deg(R_resp, R_flange_cam.T)
