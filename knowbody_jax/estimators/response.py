"""Local visual response J_B: robust fit, direction query, translation response.

Paper: eq:method_projection, eq:response_parameterization (appendix "Body
Estimation"), eq:motion_query.

Model
-----
For a rigid wrist camera, static scene points and near-pure end-effector
translation ``d_ee`` (end-effector frame), image-normalized correspondences
``xi = (u, v)``, ``xi' = (u', v')`` and the after-motion optical depth ``Z'``
satisfy (eq:method_projection)::

    Z' (xi' - xi) = J_B(xi) d_ee,     J_B(u, v) = [[-a + u c], [-b + v c]]

with ``a, b, c`` row 3-vectors (eq:response_parameterization). Image
coordinates are normalized by the image width and height: ``u = px / W``,
``v = py / H`` (pixel centre convention is the caller's; it cancels in
displacements).

Exact relation to a pinhole camera (used to build synthetic truth)
-----------------------------------------------------------------
Camera frame: x right, y down, z forward (OpenCV). Intrinsics fx, fy, cx, cy
in pixels, image W x H. Metric normalized coordinates ``x = X/Z, y = Y/Z``;
``u = (fx x + cx)/W``, ``v = (fy y + cy)/H``. Write the normalized intrinsics

    K_n = [[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]].

An end-effector translation ``d_ee`` moves the camera by ``t = R_cam_ee d_ee``
(camera frame), so a static point becomes ``P' = P - t``. From ``Z x = X =
X' + t_x = Z' x' + t_x`` and ``Z = Z' + t_z``::

    Z'(x' - x) = -t_x + x t_z,     Z'(y' - y) = -t_y + y t_z      (exact)

and substituting ``x = (u - cx/W) W/fx``::

    Z'(u' - u) = -(fx/W t_x + cx/W t_z) + u t_z,   likewise for v,

i.e. ``J_B(xi) = [[-1, 0, u], [0, -1, v]] K_n R_cam_ee`` and

    [a; b; c] = K_n R_cam_ee          (rows a, b, c).

So ``K_n^{-1} [a; b; c]`` is the camera-from-end-effector rotation; with
principal-point-centred coordinates (cx = cy = 0) the rows are orthogonal
with norms fx/W, fy/H, 1 (a row-scaled rotation). J is evaluated at the
*before* point xi; the relation is exact under pure translation given Z'.

Estimation (fit_response)
-------------------------
1. Masking. Correspondences with NaN/inf in xi, xi' or Z', or out of the
   range where the pixel arithmetic cannot overflow (|u|, |v| >
   ``coord_limit`` before or after, or positive Z' outside [``min_depth_m``,
   ``max_depth_m``]), are masked and counted (``n_masked_nonfinite``); finite
   Z' <= 0 is invalid for that correspondence (counted). If no valid
   correspondence remains, status INVALID (NONFINITE_INPUT, or OVERFLOW when
   every masked one was finite but out of range). Transitions with
   non-finite motion or |d_ee| > ``max_translation_m`` (counted in
   ``n_nonfinite_motion``), |rotation| > ``max_rotation_deg`` (rotation
   leakage: counted, excluded) or |d_ee| < ``min_translation_m`` are
   excluded.
2. Correspondence consistency, model-free 3-parameter test. Under any pure
   translation the whole flow field of a transition is fixed by three
   numbers ``q = (A, B, C) = [a; b; c] d_ee``: ``Z' du = -A + u C``,
   ``Z' dv = -B + v C``. Per transition we fit q robustly in pixel residuals
   ``r = (W, H) * (xi' - xi - (-A + u C, -B + v C) / Z')``: MSAC over
   ``n_hypotheses`` deterministic pairs of valid correspondences (2 points =
   4 equations for 3 unknowns; score = sum of min(|r|^2, (tukey_c floor_px)^2),
   no sort, which matters on the CPU), then ``consistency_iters`` Tukey IRLS
   steps.
   Scale ``sigma = 1.4826 * median(|r_component|)`` (MAD about zero, both
   components pooled), floored at ``floor_px``; inlier iff
   ``|r| <= tukey_c * sigma`` (|r| the 2-vector norm in px). The test needs
   no model, so it runs once and also serves every holdout fold. A transition
   is inconsistent (excluded, counted) when fewer than
   ``min_correspondences`` inliers or an inlier fraction below
   ``min_transition_inlier_fraction`` remain. Rotational flow is depth
   independent and is not of this form, so rotation leakage not caught by
   the measured rotation shows up here.
3. Excited subspace. ``U`` from the eigen-decomposition of ``D^T D`` (D the
   stacked d_ee of used transitions; equivalent to the SVD of D); rank =
   number of singular values > ``rank_rtol * sigma_max`` (rank_rtol 0.01,
   i.e. excitation condition <= 100). Only ``a U, b U, c U`` are identifiable:
   the fit uses the coordinates ``U^T d_ee`` restricted to the rank, and the
   returned a, b, c lie in span(U) (their components outside U are 0).
4. Motion-balanced weighted least squares in pixel residuals (eq.
   method_projection divided by Z', i.e. weights 1/Z'^2 on the Z'-scaled form,
   so residuals are image pixels). Correspondence weight
   ``w_i = rho_i / sum_{j in t} rho_j`` (rho = robust weight in [0, 1]): each
   physical transition has total weight 1. ``robust_iters`` reweighting steps
   (Tukey biweight or hard inliers) with the global MAD scale, then a final
   solve. Normal equations are Jacobi-scaled and solved by Cholesky.
   ``earliest_per_group`` keeps only the earliest eligible transition of each
   group id (transitions are in time order along axis 0).
5. Covariance: ``Cov = s^2 N^-1 (X^T W^2 X) N^-1`` (sandwich for weighted LS
   with i.i.d. pixel noise), ``s^2 = sum rho |r|^2 / (2 sum rho - 3 rank)``.
   Reported as ``cov_abc`` (9, 9) in the *full* parametrisation, ordered
   (a_x, a_y, a_z, b_x, ..., c_z) in end-effector coordinates; it is
   ``B Cov_sub B^T`` with ``B = blockdiag(U, U, U)``, so it is singular
   (zero) outside the excited subspace.
6. Whole-transition holdouts: transitions in use are assigned to
   ``holdout_folds`` folds by their rank among used transitions (fold = rank
   mod K; K >= n_used gives leave-one-transition-out). Each fold is refitted
   (vmapped) by one weighted solve on its training transitions, with the
   full-data U and the full-data robust weights rho (re-balanced to total 1
   per training transition; the held-out transition's own correspondences
   never enter its fold's fit, and the test uses the model-free consistency
   inliers, so the only shared element is the inlier weighting of the
   training transitions). On each held-out
   transition we take the RMS pixel residual and the median angle between
   predicted and observed pixel flow over its consistency inliers; the stats
   are the medians over held-out transitions (NaN when unavailable).
7. Validated bound (the paper's "supported only inside D with a validated
   error bound"): with holdouts on (``holdout_folds`` > 0) a fit is
   supported only if its median holdout direction error is at most
   ``max_holdout_direction_error_deg`` (else unknown,
   HOLDOUT_ERROR_EXCEEDS_BOUND; HOLDOUT_UNAVAILABLE when no held-out
   transition could be scored, e.g. every fold is singular). With holdouts
   off the fit is not validated by this rule (the caller's choice).

Empty inputs (T = 0 or N = 0, static shapes) are answered INVALID /
EMPTY_INPUT at trace time without running the core on zero-size arrays.

Derivatives. U (a structural choice of the identifiable subspace) and the
robust weights are held fixed (stop_gradient): gradients are those of the
final weighted least-squares solve, i.e. the local sensitivity of the
estimate to the data.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp

from knowbody_jax._pytree import pytree_dataclass
from knowbody_jax.geometry import is_rotation, pow2_scale
from knowbody_jax.status import Status, first_reason

_HI = jax.lax.Precision.HIGHEST


class Reason(enum.IntEnum):
    """Reason codes of fit_response, direction_query, translation_response."""

    OK = 0
    NO_VALID_CORRESPONDENCES = 1  # invalid: nothing usable at all
    NONPOSITIVE_DEPTH = 2  # invalid: every finite correspondence had Z' <= 0
    NONFINITE_INPUT = 3  # invalid: every correspondence was NaN/inf
    TOO_FEW_TRANSITIONS = 4  # unknown: fewer than min_transitions usable
    NO_EXCITATION = 5  # unknown: excitation rank 0
    ILL_CONDITIONED = 6  # unknown: design condition above max_condition
    LOW_INLIER_FRACTION = 7  # unknown: inlier fraction below the minimum
    FIT_NONFINITE = 8  # invalid: the solve produced NaN/inf
    MODEL_NOT_SUPPORTED = 9  # query: the response model is not supported
    INVALID_REQUEST = 10  # query: non-finite or zero xi / s / d / R_t
    OUTSIDE_SUPPORT = 11  # query: xi outside the fitted image region
    NOT_REACHABLE = 12  # query: s not in the image of J(xi) U (within tol)
    OUT_OF_SUBSPACE = 13  # query: d has a component outside U
    QUERY_ILL_CONDITIONED = 14  # query: J(xi) U numerically zero
    HOLDOUT_ERROR_EXCEEDS_BOUND = 15  # unknown: holdout direction error > max_holdout_direction_error_deg
    HOLDOUT_UNAVAILABLE = 16  # unknown: holdouts on, but no held-out transition could be scored
    NOT_A_ROTATION = 17  # query: invalid, R_t not orthonormal with det +1 (rotation_tol)
    OVERFLOW = 18  # invalid: finite inputs out of range (fit) or a non-finite answer (queries)
    EMPTY_INPUT = 19  # fit: invalid, zero transitions (T = 0) or zero correspondences (N = 0)


@dataclasses.dataclass(frozen=True)
class ResponseConfig:
    """Static configuration of the response fit and queries (hashable)."""

    image_size: tuple[int, int] = (1280, 720)  # (W, H) px: normalization
    floor_px: float = 1.0  # robust-scale floor, px (FACTS: about 1 px)
    tukey_c: float = 4.6851  # Tukey biweight constant, in sigmas (FACTS)
    mad_scale: float = 1.4826  # sigma = 1.4826 MAD (FACTS)
    n_hypotheses: int = 32  # MSAC hypotheses per transition
    consistency_iters: int = 3  # Tukey IRLS steps of the 3-parameter test
    min_correspondences: int = 6  # inliers a transition needs
    min_transition_inlier_fraction: float = 0.5
    max_rotation_deg: float = 1.0  # rotation leakage threshold per transition
    min_translation_m: float = 1e-4  # shorter motions carry no pair
    max_translation_m: float = 10.0  # longer recorded motions are corrupt (excluded, counted)
    coord_limit: float = 10.0  # |u|, |v| beyond this (10 image widths) are masked as out of range
    min_depth_m: float = 1e-4  # positive Z' outside [min, max] is masked as out of range
    max_depth_m: float = 1e4
    rank_rtol: float = 0.01  # excitation rank threshold (condition <= 100)
    robust_iters: int = 5  # global reweighting steps before the final solve
    weighting: str = "tukey"  # "tukey" or "hard"
    earliest_per_group: bool = False  # cross-episode fits: earliest per group
    min_transitions: int = 3
    min_inlier_fraction: float = 0.5
    max_condition: float = 1e4  # Jacobi-scaled design condition number
    holdout_folds: int = 5  # 0 disables holdouts; >= T is leave-one-out
    support_margin: float = 0.0  # normalized units added around the box
    query_rtol: float = 0.01  # numerical rank of J(xi) U in the query
    reach_tol_deg: float = 2.0  # s vs. the achievable image direction, px
    subspace_tol: float = 0.05  # |d - P_U d| / |d| allowed in queries
    # validated error bound of a supported fit: median holdout direction
    # error (deg). Pure-noise data scores ~90 deg; real fits score 1.15 deg
    # (B0) and a 13 deg p95 at 4 px noise (MJX study), so 30 deg accepts them.
    max_holdout_direction_error_deg: float = 30.0
    rotation_tol: float = 1e-3  # max |R^T R - I| of a rotation input (R_t)

    def __post_init__(self):
        if self.weighting not in ("tukey", "hard"):
            raise ValueError("weighting must be 'tukey' or 'hard'")
        if len(self.image_size) != 2:
            raise ValueError("image_size must be (W, H)")


@pytree_dataclass
class Transitions:
    """Padded observation-motion pairs of one episode (or a pooled set).

    T transitions x N correspondences, time order along axis 0. Add leading
    batch axes and vmap ``fit_response`` for many episodes.
    """

    xi: jax.Array  # (T, N, 2) before, image-normalized (u, v)
    xi_next: jax.Array  # (T, N, 2) after, image-normalized
    depth_next: jax.Array  # (T, N) after-motion optical depth Z' (m)
    corr_valid: jax.Array  # (T, N) bool
    d_ee: jax.Array  # (T, 3) achieved translation, initial ee frame (m)
    rotvec_ee: jax.Array  # (T, 3) achieved small rotation, axis-angle (rad)
    group: jax.Array  # (T,) int32 physical group id (episode / object)
    valid: jax.Array  # (T,) bool


@pytree_dataclass
class ResponseStats:
    """Fit diagnostics (all scalars unless noted)."""

    singular_values: jax.Array  # (3,) of stacked d_ee, descending (m)
    excitation_condition: jax.Array  # sigma_0 / sigma_{rank-1}
    design_condition: jax.Array  # of the Jacobi-scaled weighted design
    sigma_px: jax.Array  # robust residual scale of the final fit (px)
    inlier_fraction: jax.Array  # inliers / valid corr. in used transitions
    n_transitions_input: jax.Array  # int32, valid flag set
    n_transitions_used: jax.Array  # int32
    n_groups_used: jax.Array  # int32 distinct group ids in use
    n_rotation_excluded: jax.Array  # int32 rotation leakage
    n_static_excluded: jax.Array  # int32 |d_ee| < min_translation_m
    n_nonfinite_motion: jax.Array  # int32 transitions with NaN/inf or > max_translation_m motion
    n_inconsistent: jax.Array  # int32 failed the consistency test
    n_corr_valid: jax.Array  # int32 finite, Z' > 0, flagged valid
    n_corr_inliers: jax.Array  # int32 inliers in used transitions
    n_masked_nonfinite: jax.Array  # int32 correspondences with NaN/inf or out of range (step 1)
    n_nonpositive_depth: jax.Array  # int32 finite Z' <= 0
    holdout_residual_px: jax.Array  # median over held-out transitions
    holdout_direction_error_deg: jax.Array  # median over held-out transitions
    n_holdout_transitions: jax.Array  # int32 transitions with a holdout value


@pytree_dataclass
class ResponseModel:
    """Fitted local response R (eq:response_parameterization) with support D."""

    a: jax.Array  # (3,) ee coordinates, in span(U)
    b: jax.Array  # (3,)
    c: jax.Array  # (3,)
    U: jax.Array  # (3, 3) excited basis in columns; columns >= rank are 0
    rank: jax.Array  # int32 excitation rank
    cov_abc: jax.Array  # (9, 9) covariance of (a, b, c), full parametrisation
    support_box: jax.Array  # (4,) u_min, v_min, u_max, v_max of inlier xi
    motion_range: jax.Array  # (2,) min, max |d_ee| of used transitions (m)
    stats: ResponseStats
    status: jax.Array  # int32 Status
    reason: jax.Array  # int32 Reason


@pytree_dataclass
class FitMasks:
    """Per-transition / per-correspondence masks of a fit (diagnostics)."""

    used: jax.Array  # (T,) bool transitions in the fit
    consistent: jax.Array  # (T,) bool passed the consistency test
    inlier: jax.Array  # (T, N) bool consistency inliers
    weight: jax.Array  # (T, N) final correspondence weights (sum 1 per t)
    q_px: jax.Array  # (T, 3) model-free (A, B, C) per transition


@pytree_dataclass
class DirectionResult:
    """Result of ``direction_query`` (eq:motion_query)."""

    d_base: jax.Array  # (3,) unit direction in the base frame (NaN if not supported)
    d_ee: jax.Array  # (3,) unit direction in the ee frame (NaN if not supported)
    uncertainty_deg: jax.Array  # 1-sigma angular uncertainty (RMS angle)
    image_rank: jax.Array  # int32 numerical rank of J(xi) U
    reach_error_deg: jax.Array  # angle between s and the achievable direction (px)
    status: jax.Array
    reason: jax.Array


@pytree_dataclass
class TranslationResponse:
    """Result of ``translation_response``: depth-scaled image displacement."""

    z_dxi: jax.Array  # (2,) Z' (xi' - xi) = J_B(xi) d, normalized units x m
    cov: jax.Array  # (2, 2) covariance of z_dxi from cov_abc
    out_of_subspace: jax.Array  # |d - P_U d| / |d|
    status: jax.Array
    reason: jax.Array


# --------------------------------------------------------------------------
# pinhole truth helpers


def normalized_intrinsics(fx, fy, cx, cy, width, height, dtype=None):
    """K_n (3, 3) mapping metric normalized coordinates to (px/W, py/H)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    z = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    fx, fy, cx, cy, w, h = (jnp.asarray(x, dtype) for x in (fx, fy, cx, cy, width, height))
    return jnp.stack(
        [jnp.stack([fx / w, z, cx / w]), jnp.stack([z, fy / h, cy / h]), jnp.stack([z, z, one])]
    )


def response_from_camera(R_cam_ee, K_n):
    """True (a, b, c), each (3,): rows of ``K_n @ R_cam_ee`` (module docstring)."""
    M = jnp.matmul(K_n, R_cam_ee, precision=_HI)
    return M[0], M[1], M[2]


def camera_rotation_from_response(a, b, c, K_n):
    """Nearest rotation (3, 3) to ``K_n^{-1} [a; b; c]`` (SVD polar factor).

    Meaningful for a rank-3 fit; returns R_cam_ee estimated from J_B.
    """
    M = jnp.linalg.solve(K_n, jnp.stack([a, b, c]))
    Uu, _, Vt = jnp.linalg.svd(M)
    det = jnp.linalg.det(jnp.matmul(Uu, Vt, precision=_HI))
    fix = jnp.stack([jnp.ones_like(det), jnp.ones_like(det), jnp.sign(det)])
    return jnp.matmul(Uu * fix[None, :], Vt, precision=_HI)


def jacobian_at(a, b, c, xi):
    """J_B(xi) (2, 3) from eq:response_parameterization; xi (2,)."""
    return jnp.stack([-a + xi[0] * c, -b + xi[1] * c])


# --------------------------------------------------------------------------
# small masked helpers


def _masked_median(x, mask, axis=-1):
    """Median over ``axis`` of entries where mask; NaN where none."""
    dtype = x.dtype
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    xs = jnp.sort(jnp.where(mask, x, big), axis=axis)
    n = jnp.sum(mask, axis=axis, dtype=jnp.int32)
    lo = jnp.maximum((n - 1) // 2, 0)
    hi = jnp.maximum(n // 2, 0)
    xl = jnp.take_along_axis(xs, jnp.expand_dims(lo, axis), axis=axis).squeeze(axis)
    xh = jnp.take_along_axis(xs, jnp.expand_dims(hi, axis), axis=axis).squeeze(axis)
    return jnp.where(n > 0, 0.5 * (xl + xh), jnp.asarray(jnp.nan, dtype))


def _median_nonneg(x, mask, iters: int = 24):
    """Median over the last axis of non-negative x where mask (NaN if none).

    Sort-free (XLA's CPU sort is ~10x slower than NumPy's): bisection for
    the lower middle order statistic on [0, max x] (``iters`` halvings),
    snapped to the largest data value inside the final bracket; the upper
    middle one (even n) is the next data value. The result is within
    max(x) 2^-iters of the exact median, and exact when no two data values
    are that close.
    """
    dtype = x.dtype
    xm = jnp.where(mask, x, jnp.zeros_like(x))
    n = jnp.sum(mask, -1, dtype=jnp.int32)
    top = jnp.max(xm, -1)

    def order_stat(k):  # k-th smallest, 1-based, shape of n
        def body(_, c):
            lo, hi = c
            mid = 0.5 * (lo + hi)
            cnt = jnp.sum(mask & (x <= mid[..., None]), -1, dtype=jnp.int32)
            big = cnt >= k
            return jnp.where(big, lo, mid), jnp.where(big, mid, hi)

        lo0 = jnp.zeros_like(top) - 1
        _, hi = jax.lax.fori_loop(0, iters, body, (lo0, top))
        below = mask & (x <= hi[..., None])
        return jnp.max(jnp.where(below, x, jnp.zeros_like(x) - 1), -1)

    k1 = jnp.maximum((n + 1) // 2, 1)
    v1 = order_stat(k1)
    # upper middle value (even n): v1 itself if tied, else the next data value
    cnt1 = jnp.sum(mask & (x <= v1[..., None]), -1, dtype=jnp.int32)
    above = mask & (x > v1[..., None])
    nxt = jnp.min(jnp.where(above, x, jnp.full_like(x, jnp.inf)), -1)
    v2 = jnp.where((n % 2 == 1) | (cnt1 > k1), v1, nxt)
    return jnp.where(n > 0, 0.5 * (v1 + v2), jnp.asarray(jnp.nan, dtype))


def _safe_norm(x, axis=-1):
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, jnp.ones_like(sq))), jnp.zeros_like(sq))


def _angle2(p, q):
    """Angle (rad) between 2-vectors along the last axis, atan2 form."""
    cross = p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
    dot = jnp.sum(p * q, axis=-1)
    return jnp.arctan2(jnp.abs(cross), dot)


def _tukey(t):
    """Tukey biweight weight of t = |r| / (c sigma)."""
    return jnp.where(t < 1, (1 - t * t) ** 2, jnp.zeros_like(t))


def _scale_vec(config, dtype):
    W, H = config.image_size
    return jnp.asarray([W, H], dtype)


# --------------------------------------------------------------------------
# step 2: model-free 3-parameter consistency test (one transition)


def _q_design(xi, Z, scale):
    """Pixel design rows (N, 2, 3) of the 3-parameter flow model."""
    inv = 1 / Z
    zero = jnp.zeros_like(inv)
    Xu = jnp.stack([-inv, zero, xi[:, 0] * inv], -1) * scale[0]
    Xv = jnp.stack([zero, -inv, xi[:, 1] * inv], -1) * scale[1]
    return jnp.stack([Xu, Xv], 1)


def _solve3(Nm, rhs):
    """Closed-form (adjugate) solve of a 3x3 SPD system with a tiny ridge.

    Batched LAPACK calls on the CPU cost far more than this arithmetic.
    """
    tr = jnp.trace(Nm)
    eye = jnp.eye(3, dtype=Nm.dtype)
    eps = jnp.asarray(jnp.finfo(Nm.dtype).eps, Nm.dtype) * 16
    reg = jnp.where(tr > 0, tr * eps, jnp.ones_like(tr))
    A = Nm + reg * eye
    c0 = jnp.cross(A[1], A[2])
    c1 = jnp.cross(A[2], A[0])
    c2 = jnp.cross(A[0], A[1])
    det = jnp.dot(A[0], c0, precision=_HI)
    x = c0 * rhs[0] + c1 * rhs[1] + c2 * rhs[2]
    return x / det


def _consistency_one(xi, Z, dpx, ok, config):
    """Robust (A, B, C) fit of one transition. Returns (inlier (N,), q (3,))."""
    dtype = xi.dtype
    scale = _scale_vec(config, dtype)
    X = _q_design(xi, Z, scale)  # (N, 2, 3)
    n = jnp.sum(ok, dtype=jnp.int32)
    order = jnp.argsort(jnp.logical_not(ok))  # stable: valid first
    K = config.n_hypotheses
    k = jnp.arange(K, dtype=jnp.int32)
    nn = jnp.maximum(n, 2)
    i = k % nn
    j = (i + 1 + (7 * k + 3) % (nn - 1)) % nn
    ii, jj = order[i], order[j]
    X4 = jnp.concatenate([X[ii], X[jj]], axis=1)  # (K, 4, 3)
    y4 = jnp.concatenate([dpx[ii], dpx[jj]], axis=1)  # (K, 4)
    Nh = jnp.einsum("kri,krj->kij", X4, X4, precision=_HI)
    bh = jnp.einsum("kri,kr->ki", X4, y4, precision=_HI)
    qh = jax.vmap(_solve3)(Nh, bh)  # (K, 3)
    pred = jnp.einsum("nri,ki->knr", X, qh, precision=_HI)  # (K, N, 2)
    r2 = jnp.sum((dpx[None] - pred) ** 2, -1)  # (K, N)
    c = config.tukey_c
    floor = jnp.asarray(config.floor_px, dtype)
    tau2 = (c * floor) ** 2
    score = jnp.sum(jnp.where(ok[None], jnp.minimum(r2, tau2), jnp.zeros_like(r2)), -1)
    score = jnp.where(jnp.isfinite(score), score, jnp.asarray(jnp.inf, dtype))
    q = qh[jnp.argmin(score)]
    ok2 = jnp.stack([ok, ok], -1)

    def scale_of(q):
        r = dpx - jnp.einsum("nri,i->nr", X, q, precision=_HI)
        sig = config.mad_scale * _median_nonneg(jnp.abs(r).reshape(-1), ok2.reshape(-1))
        sig = jnp.maximum(jnp.where(jnp.isfinite(sig), sig, floor), floor)
        return _safe_norm(r), sig

    def body(_, q):
        rn, sig = scale_of(q)
        w = _tukey(rn / (c * sig)) * ok.astype(dtype)
        Nm = jnp.einsum("n,nri,nrj->ij", w, X, X, precision=_HI)
        bm = jnp.einsum("n,nri,nr->i", w, X, dpx, precision=_HI)
        return _solve3(Nm, bm)

    q = jax.lax.fori_loop(0, config.consistency_iters, body, q)
    rn, sig = scale_of(q)
    inlier = ok & (rn <= c * sig)
    return inlier, q


# --------------------------------------------------------------------------
# step 4: motion-balanced weighted least squares in the excited subspace


def _normal_equations(w, xi, Z, dpx, dt, scale):
    """N (9, 9), rhs (9,) of the pixel-residual WLS; Kronecker-structured.

    Parameter order phi = (alpha_a, alpha_b, alpha_c), a = U alpha_a etc.;
    dt (T, 3) are the motions in U coordinates (masked beyond the rank).
    """
    W, H = scale[0], scale[1]
    W2, H2 = W * W, H * H
    u, v = xi[..., 0], xi[..., 1]
    e = w / (Z * Z)
    se, seu, sev = jnp.sum(e, -1), jnp.sum(e * u, -1), jnp.sum(e * v, -1)
    s22 = jnp.sum(e * (W2 * u * u + H2 * v * v), -1)
    zero = jnp.zeros_like(se)
    Kt = jnp.stack(
        [
            jnp.stack([W2 * se, zero, -W2 * seu], -1),
            jnp.stack([zero, H2 * se, -H2 * sev], -1),
            jnp.stack([-W2 * seu, -H2 * sev, s22], -1),
        ],
        -2,
    )  # (T, 3, 3)
    N = jnp.einsum("tpq,ti,tj->piqj", Kt, dt, dt, precision=_HI).reshape(9, 9)
    g = w / Z
    kt = jnp.stack(
        [
            -W * jnp.sum(g * dpx[..., 0], -1),
            -H * jnp.sum(g * dpx[..., 1], -1),
            jnp.sum(g * (W * u * dpx[..., 0] + H * v * dpx[..., 1]), -1),
        ],
        -1,
    )  # (T, 3)
    rhs = jnp.einsum("tp,ti->pi", kt, dt, precision=_HI).reshape(9)
    return N, rhs


def _regularize(N, mask9):
    pad = jnp.logical_not(mask9).astype(N.dtype)
    Nr = N + jnp.diag(pad)
    d = jnp.diag(Nr)
    s = jnp.where(d > 0, 1 / jnp.sqrt(jnp.where(d > 0, d, jnp.ones_like(d))), jnp.ones_like(d))
    return Nr, s


def _wls_solve(N, rhs, mask9):
    """Jacobi-scaled Cholesky solve; padded parameters pinned to 0."""
    Nr, s = _regularize(N, mask9)
    Ns = Nr * s[:, None] * s[None, :]
    cf = jax.scipy.linalg.cho_factor(Ns, lower=True)
    phi = s * jax.scipy.linalg.cho_solve(cf, s * rhs)
    return jnp.where(mask9, phi, jnp.zeros_like(phi))


def _design_condition(N, mask9):
    Nr, s = _regularize(N, mask9)
    ev = jnp.linalg.eigvalsh(Nr * s[:, None] * s[None, :])
    lo, hi = ev[0], ev[-1]
    dtype = N.dtype
    return jnp.where(lo > 0, jnp.sqrt(hi / jnp.where(lo > 0, lo, jnp.ones_like(lo))),
                     jnp.asarray(jnp.inf, dtype))


def _predict_px(phi, xi, Z, dt, scale):
    """Predicted pixel flow (T, N, 2) from phi and U-coordinate motions dt."""
    Th = phi.reshape(3, 3)
    q = jnp.einsum("pi,ti->tp", Th, dt, precision=_HI)  # (T, 3) = (A, B, C)
    inv = 1 / Z
    pu = (-q[:, None, 0] + xi[..., 0] * q[:, None, 2]) * inv * scale[0]
    pv = (-q[:, None, 1] + xi[..., 1] * q[:, None, 2]) * inv * scale[1]
    return jnp.stack([pu, pv], -1)


def _balanced(rho):
    tot = jnp.sum(rho, -1, keepdims=True)
    return jnp.where(tot > 0, rho / jnp.where(tot > 0, tot, jnp.ones_like(tot)), jnp.zeros_like(rho))


def _robust_weights(mask, xi, Z, dpx, dt, mask9, config):
    """Robust loop: returns final weights (T, N), rho (T, N), sigma (px)."""
    dtype = xi.dtype
    scale = _scale_vec(config, dtype)
    c = config.tukey_c
    floor = jnp.asarray(config.floor_px, dtype)
    m = mask.astype(dtype)
    m2 = jnp.stack([mask, mask], -1).reshape(-1)

    def rho_of(w):
        N, rhs = _normal_equations(w, xi, Z, dpx, dt, scale)
        phi = _wls_solve(N, rhs, mask9)
        r = dpx - _predict_px(phi, xi, Z, dt, scale)
        sig = config.mad_scale * _median_nonneg(jnp.abs(r).reshape(-1), m2)
        sig = jnp.maximum(jnp.where(jnp.isfinite(sig), sig, floor), floor)
        t = _safe_norm(r) / (c * sig)
        if config.weighting == "tukey":
            rho = _tukey(t) * m
        else:
            rho = (t <= 1).astype(dtype) * m
        return rho, sig

    def body(_, carry):
        rho, _sig = carry
        return rho_of(_balanced(rho))

    rho, sig = jax.lax.fori_loop(
        0, config.robust_iters, body, (m, jnp.asarray(config.floor_px, dtype))
    )
    return _balanced(rho), rho, sig


# --------------------------------------------------------------------------
# the fit


def _excitation(d_used, rank_rtol):
    """U (3, 3) descending, singular values (3,), rank of stacked motions."""
    G = jnp.matmul(d_used.T, d_used, precision=_HI)
    lam, V = jnp.linalg.eigh(G)
    lam, V = lam[::-1], V[:, ::-1]
    sv = jnp.sqrt(jnp.maximum(lam, jnp.zeros_like(lam)))
    # deterministic signs: largest-magnitude entry of each column positive
    idx = jnp.argmax(jnp.abs(V), axis=0)
    sgn = jnp.sign(V[idx, jnp.arange(3)])
    sgn = jnp.where(sgn == 0, jnp.ones_like(sgn), sgn)
    V = V * sgn[None, :]
    rank = jnp.sum((sv > rank_rtol * sv[0]) & (sv[0] > 0), dtype=jnp.int32)
    return V, sv, rank


def _fit(tr: Transitions, config: ResponseConfig):
    """Shape checks (trace time), the empty-input answer, then the core."""
    xi = tr.xi
    if xi.ndim != 3 or xi.shape[-1] != 2:
        raise ValueError(f"xi must be (T, N, 2), got {xi.shape}")
    T, Nc, _ = xi.shape
    expect = {"xi_next": (T, Nc, 2), "depth_next": (T, Nc), "corr_valid": (T, Nc),
              "d_ee": (T, 3), "rotvec_ee": (T, 3), "group": (T,), "valid": (T,)}
    for name, shp in expect.items():
        if getattr(tr, name).shape != shp:
            raise ValueError(f"{name} must be {shp}, got {getattr(tr, name).shape}")
    if not jnp.issubdtype(xi.dtype, jnp.floating):
        raise ValueError("xi must be floating point")
    if T > 0 and Nc > 0:
        return _fit_core(tr, config)
    # zero transitions or zero correspondences: run the core on one masked
    # slot (fixed output structure), answer EMPTY_INPUT, slice the masks back
    T1, N1 = max(T, 1), max(Nc, 1)
    dtype = xi.dtype
    pad = Transitions(
        xi=jnp.full((T1, N1, 2), 0.5, dtype), xi_next=jnp.full((T1, N1, 2), 0.5, dtype),
        depth_next=jnp.ones((T1, N1), dtype), corr_valid=jnp.zeros((T1, N1), bool),
        d_ee=jnp.zeros((T1, 3), dtype), rotvec_ee=jnp.zeros((T1, 3), dtype),
        group=jnp.zeros((T1,), jnp.int32), valid=jnp.zeros((T1,), bool))
    model, masks = _fit_core(pad, config)
    model = model.replace(status=jnp.int32(Status.INVALID), reason=jnp.int32(Reason.EMPTY_INPUT))
    masks = FitMasks(used=masks.used[:T], consistent=masks.consistent[:T], inlier=masks.inlier[:T, :Nc],
                     weight=masks.weight[:T, :Nc], q_px=masks.q_px[:T])
    return model, masks


def _fit_core(tr: Transitions, config: ResponseConfig):
    xi, xi1, Z, cv = tr.xi, tr.xi_next, tr.depth_next, tr.corr_valid
    T = xi.shape[0]
    dtype = xi.dtype
    scale = _scale_vec(config, dtype)
    i32 = jnp.int32

    # 1. masking -----------------------------------------------------------
    tvalid = tr.valid.astype(bool)
    cv = cv.astype(bool) & tvalid[:, None]
    finite = jnp.all(jnp.isfinite(xi), -1) & jnp.all(jnp.isfinite(xi1), -1) & jnp.isfinite(Z)
    lim = config.coord_limit
    in_range = (finite & jnp.all(jnp.abs(xi) <= lim, -1) & jnp.all(jnp.abs(xi1) <= lim, -1)
                & ((Z <= 0) | ((Z >= config.min_depth_m) & (Z <= config.max_depth_m))))
    pos = in_range & (Z > 0)
    ok = cv & pos
    n_nonfinite = jnp.sum(cv & ~in_range, dtype=i32)
    n_out_of_range = jnp.sum(cv & finite & ~in_range, dtype=i32)
    n_nonpos = jnp.sum(cv & in_range & ~(Z > 0), dtype=i32)
    n_corr_valid = jnp.sum(ok, dtype=i32)
    half = jnp.asarray(0.5, dtype)
    xi = jnp.where(ok[..., None], xi, half)
    xi1 = jnp.where(ok[..., None], xi1, half)
    Z = jnp.where(ok, Z, jnp.ones_like(Z))
    dpx = (xi1 - xi) * scale[None, None, :]

    d = tr.d_ee.astype(dtype)
    rv = tr.rotvec_ee.astype(dtype)
    mfin = (jnp.all(jnp.isfinite(d), -1) & jnp.all(jnp.isfinite(rv), -1)
            & jnp.all(jnp.abs(d) <= config.max_translation_m, -1))
    d = jnp.where(mfin[:, None], d, jnp.zeros_like(d))
    rv = jnp.where(mfin[:, None], rv, jnp.zeros_like(rv))
    n_nonfinite_motion = jnp.sum(tvalid & ~mfin, dtype=i32)
    rot_ok = _safe_norm(rv) <= jnp.deg2rad(jnp.asarray(config.max_rotation_deg, dtype))
    dn = _safe_norm(d)
    moving = dn >= config.min_translation_m
    base = tvalid & mfin
    n_rot_excl = jnp.sum(base & ~rot_ok, dtype=i32)
    n_static = jnp.sum(base & rot_ok & ~moving, dtype=i32)
    motion_ok = base & rot_ok & moving

    # 2. consistency ---------------------------------------------------------
    inlier, q = jax.vmap(lambda a, b, c_, e: _consistency_one(a, b, c_, e, config))(
        xi, Z, dpx, ok
    )
    inlier = jax.lax.stop_gradient(inlier)
    n_ok_t = jnp.sum(ok, -1, dtype=i32)
    n_in_t = jnp.sum(inlier, -1, dtype=i32)
    consistent = (n_in_t >= config.min_correspondences) & (
        n_in_t.astype(dtype) >= config.min_transition_inlier_fraction * n_ok_t.astype(dtype)
    )
    n_inconsistent = jnp.sum(motion_ok & ~consistent, dtype=i32)
    eligible = motion_ok & consistent
    tidx = jnp.arange(T, dtype=i32)
    grp = tr.group.astype(i32)
    same = grp[:, None] == grp[None, :]
    earlier = tidx[None, :] < tidx[:, None]  # [t, s]: s before t
    if config.earliest_per_group:
        used = eligible & ~jnp.any(same & earlier & eligible[None, :], axis=1)
    else:
        used = eligible
    n_used = jnp.sum(used, dtype=i32)
    n_groups = jnp.sum(used & ~jnp.any(same & earlier & used[None, :], axis=1), dtype=i32)
    mask = inlier & used[:, None]

    # 3. excited subspace ----------------------------------------------------
    d_used = jnp.where(used[:, None], d, jnp.zeros_like(d))
    V, sv, rank = jax.lax.stop_gradient(_excitation(d_used, config.rank_rtol))
    rmask = jnp.arange(3, dtype=i32) < rank
    Ur = V * rmask.astype(dtype)[None, :]
    dt = jnp.matmul(d, Ur, precision=_HI)  # (T, 3) U-coordinates, masked
    mask9 = jnp.tile(rmask, 3)
    exc_cond = jnp.where(rank > 0, sv[0] / jnp.where(rank > 0, sv[jnp.maximum(rank - 1, 0)], 1),
                         jnp.asarray(jnp.inf, dtype))

    # 4. robust weighted least squares -------------------------------------
    w, rho, sig = jax.lax.stop_gradient(_robust_weights(mask, xi, Z, dpx, dt, mask9, config))
    N, rhs = _normal_equations(w, xi, Z, dpx, dt, scale)
    phi = _wls_solve(N, rhs, mask9)
    r = dpx - _predict_px(phi, xi, Z, dt, scale)
    Th = phi.reshape(3, 3)
    abc = jnp.matmul(Th, Ur.T, precision=_HI)  # rows a, b, c in ee coordinates
    design_cond = jax.lax.stop_gradient(_design_condition(N, mask9))

    # 5. covariance ----------------------------------------------------------
    M, _ = _normal_equations(w * w, xi, Z, dpx, dt, scale)
    Nr, s = _regularize(N, mask9)
    Ns = Nr * s[:, None] * s[None, :]
    cf = jax.scipy.linalg.cho_factor(Ns, lower=True)
    Ninv = s[:, None] * jax.scipy.linalg.cho_solve(cf, jnp.diag(s))
    Ninv = jnp.where(mask9[:, None] & mask9[None, :], Ninv, jnp.zeros_like(Ninv))
    dof = 2 * jnp.sum(rho) - 3 * rank.astype(dtype)
    s2 = jnp.sum(rho * jnp.sum(r * r, -1)) / jnp.maximum(dof, jnp.ones_like(dof))
    cov_sub = s2 * jnp.matmul(jnp.matmul(Ninv, M, precision=_HI), Ninv, precision=_HI)
    B = jnp.kron(jnp.eye(3, dtype=dtype), Ur)
    cov_abc = jnp.matmul(jnp.matmul(B, cov_sub, precision=_HI), B.T, precision=_HI)
    cov_abc = 0.5 * (cov_abc + cov_abc.T)

    # 6. holdouts ------------------------------------------------------------
    K = config.holdout_folds
    nan = jnp.asarray(jnp.nan, dtype)
    if K > 0:
        fold = (jnp.cumsum(used.astype(i32), dtype=i32) - 1) % K
        fold = jnp.where(used, fold, -1)

        def one_fold(k):
            train = used & (fold != k)
            wk = _balanced(rho * train[:, None].astype(dtype))
            Nk, rk = _normal_equations(wk, xi, Z, dpx, dt, scale)
            phik = _wls_solve(Nk, rk, mask9)
            good = jnp.all(jnp.isfinite(phik))  # singular folds fail Cholesky
            pred = _predict_px(phik, xi, Z, dt, scale)
            res = dpx - pred
            cnt = jnp.sum(mask, -1)
            msq = jnp.sum(jnp.where(mask, jnp.sum(res * res, -1), 0), -1)
            rms = jnp.sqrt(msq / jnp.maximum(cnt, 1).astype(dtype))
            ang = jnp.rad2deg(_median_nonneg(_angle2(pred, dpx), mask))
            sel = (fold == k) & good & (cnt > 0)
            return jnp.where(sel, rms, nan), jnp.where(sel, ang, nan)

        rms_k, ang_k = jax.vmap(one_fold)(jnp.arange(K, dtype=i32))  # (K, T)
        rms_t = jnp.max(jnp.where(jnp.isfinite(rms_k), rms_k, -jnp.inf), axis=0)
        ang_t = jnp.max(jnp.where(jnp.isfinite(ang_k), ang_k, -jnp.inf), axis=0)
        have = jnp.isfinite(rms_t) & jnp.isfinite(ang_t)
        hold_res = _masked_median(jnp.where(have, rms_t, 0), have)
        hold_ang = _masked_median(jnp.where(have, ang_t, 0), have)
        n_hold = jnp.sum(have, dtype=i32)
    else:
        hold_res, hold_ang, n_hold = nan, nan, jnp.zeros((), i32)
    hold_res, hold_ang = jax.lax.stop_gradient((hold_res, hold_ang))

    # support ----------------------------------------------------------------
    big = jnp.asarray(jnp.inf, dtype)
    u, v = xi[..., 0], xi[..., 1]
    box = jnp.stack([
        jnp.min(jnp.where(mask, u, big)), jnp.min(jnp.where(mask, v, big)),
        jnp.max(jnp.where(mask, u, -big)), jnp.max(jnp.where(mask, v, -big)),
    ])
    mrange = jnp.stack([jnp.min(jnp.where(used, dn, big)), jnp.max(jnp.where(used, dn, -big))])
    box, mrange = jax.lax.stop_gradient((box, mrange))

    # status -----------------------------------------------------------------
    n_in = jnp.sum(mask, dtype=i32)
    n_ok_used = jnp.sum(ok & used[:, None], dtype=i32)
    inl_frac = jnp.where(n_ok_used > 0, n_in.astype(dtype) / jnp.maximum(n_ok_used, 1).astype(dtype), nan)
    fin = jnp.all(jnp.isfinite(abc)) & jnp.all(jnp.isfinite(cov_abc))
    none_valid = n_corr_valid == 0
    conds = [
        (none_valid & (n_nonpos > 0), Reason.NONPOSITIVE_DEPTH),
        (none_valid & (n_out_of_range > 0) & (n_out_of_range == n_nonfinite), Reason.OVERFLOW),
        (none_valid & (n_nonfinite > 0), Reason.NONFINITE_INPUT),
        (none_valid, Reason.NO_VALID_CORRESPONDENCES),
        (n_used < config.min_transitions, Reason.TOO_FEW_TRANSITIONS),
        (rank == 0, Reason.NO_EXCITATION),
        (~fin, Reason.FIT_NONFINITE),
        (~(design_cond <= config.max_condition), Reason.ILL_CONDITIONED),
        (~(inl_frac >= config.min_inlier_fraction), Reason.LOW_INLIER_FRACTION),
    ]
    if K > 0:  # step 7: the validated error bound
        conds += [
            (n_hold == 0, Reason.HOLDOUT_UNAVAILABLE),
            (~(hold_ang <= config.max_holdout_direction_error_deg), Reason.HOLDOUT_ERROR_EXCEEDS_BOUND),
        ]
    reason = first_reason(conds)
    invalid_codes = (Reason.NONPOSITIVE_DEPTH, Reason.NONFINITE_INPUT, Reason.OVERFLOW,
                     Reason.NO_VALID_CORRESPONDENCES, Reason.FIT_NONFINITE)
    is_invalid = jnp.zeros((), bool)
    for code in invalid_codes:
        is_invalid = is_invalid | (reason == code)
    status = jnp.where(reason == 0, i32(Status.SUPPORTED),
                       jnp.where(is_invalid, i32(Status.INVALID), i32(Status.UNKNOWN)))

    stats = ResponseStats(
        singular_values=sv, excitation_condition=exc_cond, design_condition=design_cond,
        sigma_px=sig, inlier_fraction=inl_frac,
        n_transitions_input=jnp.sum(tvalid, dtype=i32), n_transitions_used=n_used,
        n_groups_used=n_groups, n_rotation_excluded=n_rot_excl, n_static_excluded=n_static,
        n_nonfinite_motion=n_nonfinite_motion, n_inconsistent=n_inconsistent,
        n_corr_valid=n_corr_valid, n_corr_inliers=n_in, n_masked_nonfinite=n_nonfinite,
        n_nonpositive_depth=n_nonpos, holdout_residual_px=hold_res,
        holdout_direction_error_deg=hold_ang, n_holdout_transitions=n_hold,
    )
    model = ResponseModel(
        a=abc[0], b=abc[1], c=abc[2], U=Ur, rank=rank, cov_abc=cov_abc,
        support_box=box, motion_range=mrange, stats=stats,
        status=status.astype(i32), reason=reason.astype(i32),
    )
    masks = FitMasks(used=used, consistent=consistent & motion_ok, inlier=inlier,
                     weight=w, q_px=q)
    return model, masks


@functools.partial(jax.jit, static_argnames=("config",))
def fit_response(transitions: Transitions, config: ResponseConfig = ResponseConfig()) -> ResponseModel:
    """Robust, motion-balanced fit of J_B in the excited subspace.

    eq:method_projection, eq:response_parameterization. ``transitions`` holds
    (T, N) padded data; vmap over leading episode axes. See the module
    docstring for every step. Never raises on bad data: status / reason.
    """
    return _fit(transitions, config)[0]


@functools.partial(jax.jit, static_argnames=("config",))
def fit_response_with_masks(transitions: Transitions, config: ResponseConfig = ResponseConfig()):
    """``fit_response`` plus the per-transition masks (FitMasks)."""
    return _fit(transitions, config)


# --------------------------------------------------------------------------
# queries


_QUERY_INVALID = (Reason.INVALID_REQUEST, Reason.NOT_A_ROTATION, Reason.OVERFLOW)


def _query_status(reason):
    """Status of a query reason: invalid for bad requests, else unknown."""
    invalid = jnp.zeros((), bool)
    for code in _QUERY_INVALID:
        invalid = invalid | (reason == code)
    return jnp.where(reason == 0, jnp.int32(Status.SUPPORTED),
                     jnp.where(invalid, jnp.int32(Status.INVALID), jnp.int32(Status.UNKNOWN)))


def _in_support(model, xi, config):
    m = config.support_margin
    bx = model.support_box
    return (xi[0] >= bx[0] - m) & (xi[1] >= bx[1] - m) & (xi[0] <= bx[2] + m) & (xi[1] <= bx[3] + m)


def _theta(model):
    return jnp.concatenate([model.a, model.b, model.c])


@functools.partial(jax.jit, static_argnames=("config",))
def direction_query(model: ResponseModel, xi, s, R_t, config: ResponseConfig = ResponseConfig()) -> DirectionResult:
    """Translation direction that moves the point at xi along image direction s.

    eq:motion_query: ``d0 = U [J_B(xi) U]^+ s``, ``d_base = R_t d0 / |d0|``.

    Args:
      model: fitted ResponseModel.
      xi: (2,) image-normalized point (u, v).
      s: (2,) desired image direction in image-normalized units (a pixel
        direction s_px maps to s_px / (W, H)); only its direction matters.
      R_t: (3, 3) rotation base_from_ee at query time.

    Rule (reachability): let M = J_B(xi) U (numerical rank m by ``query_rtol``
    relative to its largest singular value). The query is well-posed only
    for s in range(M): supported iff the angle (in pixels) between s and
    M M^+ s is <= ``reach_tol_deg``. Rank 3 excitation: range(M) is the whole
    image. Rank 2 (planar): whole image unless the ray of xi lies in the
    excited plane (M rank 1). Rank 1: only s along +-J_B(xi) u. The returned
    direction always lies in span(U): out-of-plane motion is never proposed.

    Uncertainty: jacfwd of the unit direction w.r.t. (a, b, c), propagated
    through ``cov_abc``; reported as sqrt(trace) of the direction covariance
    (RMS angle, rad -> deg). R_t is taken as exact.

    Status: unknown if the model is not supported, xi is outside the support
    box (plus ``support_margin``), M is numerically zero, or s is not
    reachable; invalid if xi, s or R_t are non-finite or s is zero
    (INVALID_REQUEST), if R_t is not a rotation (max |R_t^T R_t - I| >
    ``rotation_tol`` or det <= 0: NOT_A_ROTATION), or if a supported answer
    would not be finite (OVERFLOW). s is rescaled by a power of two near its
    largest entry first, so a huge but finite s does not overflow.
    """
    dtype = model.a.dtype
    xi = jnp.asarray(xi, dtype)
    s = jnp.asarray(s, dtype)
    R_t = jnp.asarray(R_t, dtype)
    if xi.shape != (2,) or s.shape != (2,) or R_t.shape != (3, 3):
        raise ValueError("direction_query expects xi (2,), s (2,), R_t (3, 3)")
    scale = _scale_vec(config, dtype)
    bad_req = ~(jnp.all(jnp.isfinite(xi)) & jnp.all(jnp.isfinite(s)) & jnp.all(jnp.isfinite(R_t)))
    s_max = jnp.max(jnp.abs(s))
    bad_req = bad_req | ~(s_max > 0)
    xi_s = jnp.where(jnp.isfinite(xi), xi, jnp.zeros_like(xi))
    s_s = jnp.where(bad_req, jnp.asarray([1.0, 0.0], dtype), s * pow2_scale(jnp.where(bad_req, 1, s_max))[1])
    not_rot = ~is_rotation(R_t, config.rotation_tol)
    R_s = jnp.where(jnp.isfinite(R_t) & ~not_rot, R_t, jnp.eye(3, dtype=dtype))
    Ur = model.U
    rtol = config.query_rtol

    def raw(theta):
        J = jacobian_at(theta[0:3], theta[3:6], theta[6:9], xi_s)
        M = jnp.matmul(J, Ur, precision=_HI)
        Mp = jnp.linalg.pinv(M, rtol=rtol)
        return jnp.matmul(Ur, jnp.matmul(Mp, s_s, precision=_HI), precision=_HI), M, Mp

    theta = _theta(model)
    d0, M, Mp = raw(theta)
    sv = jax.lax.stop_gradient(jnp.linalg.svd(M, compute_uv=False))
    m = jnp.sum((sv > rtol * sv[0]) & (sv[0] > 0), dtype=jnp.int32)
    achieved = jnp.matmul(M, jnp.matmul(Mp, s_s, precision=_HI), precision=_HI)
    reach = jnp.rad2deg(_angle2(s_s * scale, achieved * scale))
    reach = jax.lax.stop_gradient(jnp.where(m > 0, reach, jnp.asarray(180.0, dtype)))
    nd0 = _safe_norm(d0)
    okd = nd0 > 0
    unit = d0 / jnp.where(okd, nd0, jnp.ones_like(nd0))

    def unit_fn(theta):
        dd = raw(theta)[0]
        n = _safe_norm(dd)
        return dd / jnp.where(n > 0, n, jnp.ones_like(n))

    G = jax.jacfwd(unit_fn)(theta)  # (3, 9)
    cov_d = jnp.matmul(jnp.matmul(G, model.cov_abc, precision=_HI), G.T, precision=_HI)
    tr = jnp.trace(cov_d)
    unc = jnp.rad2deg(jnp.where(tr > 0, jnp.sqrt(jnp.where(tr > 0, tr, jnp.ones_like(tr))),
                                jnp.zeros_like(tr)))
    d_base = jnp.matmul(R_s, unit, precision=_HI)
    out_fin = jnp.all(jnp.isfinite(d_base)) & jnp.all(jnp.isfinite(unit)) & jnp.isfinite(unc)
    reason = first_reason([
        (bad_req, Reason.INVALID_REQUEST),
        (not_rot, Reason.NOT_A_ROTATION),
        (model.status != Status.SUPPORTED, Reason.MODEL_NOT_SUPPORTED),
        (~_in_support(model, xi_s, config), Reason.OUTSIDE_SUPPORT),
        ((m == 0) | ~okd | ~jnp.all(jnp.isfinite(d0)), Reason.QUERY_ILL_CONDITIONED),
        (~(reach <= config.reach_tol_deg), Reason.NOT_REACHABLE),
        (~out_fin, Reason.OVERFLOW),
    ])
    status = _query_status(reason)
    good = status == Status.SUPPORTED
    nanv = jnp.full((3,), jnp.nan, dtype)
    return DirectionResult(
        d_base=jnp.where(good, d_base, nanv), d_ee=jnp.where(good, unit, nanv),
        uncertainty_deg=jnp.where(good, unc, jnp.asarray(jnp.nan, dtype)),
        image_rank=m, reach_error_deg=reach, status=status, reason=reason.astype(jnp.int32),
    )


@functools.partial(jax.jit, static_argnames=("config",))
def translation_response(model: ResponseModel, xi, d, config: ResponseConfig = ResponseConfig()) -> TranslationResponse:
    """Predicted depth-scaled image displacement Z'(xi' - xi) = J_B(xi) d.

    eq:method_projection forward. xi (2,) image-normalized; d (3,) ee-frame
    translation (m). Unknown when d has a relative component outside the
    excited subspace above ``subspace_tol`` (the response there was never
    observed), when xi is outside support, or when the model is not
    supported; invalid for non-finite xi / d or d = 0 (INVALID_REQUEST) and
    when finite inputs give a non-finite answer (OVERFLOW; the subspace test
    is scale-free, so a huge d is only refused if J d itself overflows).
    ``cov`` (2, 2) is the exact linear propagation of ``cov_abc`` (z_dxi is
    linear in a, b, c).
    """
    dtype = model.a.dtype
    xi = jnp.asarray(xi, dtype)
    d = jnp.asarray(d, dtype)
    if xi.shape != (2,) or d.shape != (3,):
        raise ValueError("translation_response expects xi (2,), d (3,)")
    d_max = jnp.max(jnp.abs(d))
    bad = ~(jnp.all(jnp.isfinite(xi)) & jnp.all(jnp.isfinite(d))) | ~(d_max > 0)
    xi_s = jnp.where(jnp.isfinite(xi), xi, jnp.zeros_like(xi))
    d_s = jnp.where(bad, jnp.asarray([1.0, 0.0, 0.0], dtype), d)
    Ur = model.U
    d_u = d_s * pow2_scale(jnp.where(bad, 1, d_max))[1]  # exact rescale: scale-free subspace test
    Pd = jnp.matmul(Ur, jnp.matmul(Ur.T, d_u, precision=_HI), precision=_HI)
    out = _safe_norm(d_u - Pd) / _safe_norm(d_u)
    J = jacobian_at(model.a, model.b, model.c, xi_s)
    z_dxi = jnp.matmul(J, d_s, precision=_HI)
    zero = jnp.zeros((3,), dtype)
    X = jnp.stack([
        jnp.concatenate([-d_s, zero, xi_s[0] * d_s]),
        jnp.concatenate([zero, -d_s, xi_s[1] * d_s]),
    ])  # (2, 9): z_dxi = X theta
    cov = jnp.matmul(jnp.matmul(X, model.cov_abc, precision=_HI), X.T, precision=_HI)
    out_fin = jnp.all(jnp.isfinite(z_dxi)) & jnp.all(jnp.isfinite(cov))
    reason = first_reason([
        (bad, Reason.INVALID_REQUEST),
        (model.status != Status.SUPPORTED, Reason.MODEL_NOT_SUPPORTED),
        (~_in_support(model, xi_s, config), Reason.OUTSIDE_SUPPORT),
        (~(out <= config.subspace_tol), Reason.OUT_OF_SUBSPACE),
        (~out_fin, Reason.OVERFLOW),
    ])
    status = _query_status(reason)
    good = status == Status.SUPPORTED
    return TranslationResponse(
        z_dxi=jnp.where(good, z_dxi, jnp.full((2,), jnp.nan, dtype)), cov=cov,
        out_of_subspace=out, status=status, reason=reason.astype(jnp.int32),
    )
