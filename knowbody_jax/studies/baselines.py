"""Reference baselines that studies and benchmarks time or compare against.

``numpy_fit``: a per-episode NumPy port of ``estimators.response.fit_response``
(eq:response_parameterization; appendix "Body Estimation") - the same MSAC
hypotheses and Tukey iterations of the consistency test (vectorized over the
transitions of an episode with ``np.linalg.solve``), the same excited
subspace (``np.linalg.svd``), the same robust reweighting count, each
weighted solve by ``np.linalg.lstsq`` on the stacked sqrt-weighted design,
and the same K-fold holdouts; it skips the covariance and status
bookkeeping. Used by ``bench_response`` and ``response_study`` (and
tests/test_response.py as an independent port).

``blas_single_thread``: pin NumPy's OpenBLAS to one thread before timing it.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from knowbody_jax.estimators import response as R


def _np_median_masked(x, mask):
    """Median along the last axis where mask; NaN where none."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(np.where(mask, x, np.nan), axis=-1)


def blas_single_thread() -> str:
    """Pin NumPy's bundled OpenBLAS to one thread (best effort), for the baseline.

    Multi-threaded OpenBLAS makes these small lstsq calls 20-50x slower on a
    shared 2-core machine (measured: 3840 x 9 lstsq 19-50 ms vs 1 ms), which
    would flatter the JAX ratio. Returns what was done.
    """
    import ctypes
    import glob

    libdir = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")
    for path in glob.glob(os.path.join(libdir, "libscipy_openblas*.so")):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                    "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(1))
                return f"OpenBLAS pinned to 1 thread ({sym})"
    env = os.environ.get("OPENBLAS_NUM_THREADS")
    return f"BLAS threads not changed (OPENBLAS_NUM_THREADS={env})"


def _np_tukey(t):
    return np.where(t < 1, (1 - t * t) ** 2, 0.0)


def _np_solve3(A, b):
    tr = np.trace(A, axis1=-2, axis2=-1)
    eps = np.finfo(A.dtype).eps * 16
    reg = np.where(tr > 0, tr * eps, 1.0)
    return np.linalg.solve(A + reg[..., None, None] * np.eye(3), b[..., None])[..., 0]


def _np_balanced(rho):
    tot = rho.sum(-1, keepdims=True)
    return np.where(tot > 0, rho / np.where(tot > 0, tot, 1.0), 0.0)


def numpy_fit(ep: dict, cfg: R.ResponseConfig) -> dict:
    """NumPy port of ``fit_response`` for one episode (see module docstring).

    ``ep``: NumPy arrays xi, xi_next, depth_next, corr_valid, d_ee,
    rotvec_ee, valid of one episode. Returns abc (3, 3), rank and the
    holdout stats. Does not support ``earliest_per_group``.
    """
    if cfg.earliest_per_group:
        raise ValueError("the NumPy baseline does not implement earliest_per_group")
    W, H = cfg.image_size
    scale = np.array([W, H], float)
    xi, xi1, Z = ep["xi"], ep["xi_next"], ep["depth_next"]
    tvalid = ep["valid"].astype(bool)
    cv = ep["corr_valid"].astype(bool) & tvalid[:, None]
    finite = np.isfinite(xi).all(-1) & np.isfinite(xi1).all(-1) & np.isfinite(Z)
    with np.errstate(invalid="ignore"):
        ok = cv & finite & (Z > 0)
    xi = np.where(ok[..., None], xi, 0.5)
    xi1 = np.where(ok[..., None], xi1, 0.5)
    Z = np.where(ok, Z, 1.0)
    dpx = (xi1 - xi) * scale
    d, rv = ep["d_ee"], ep["rotvec_ee"]
    mfin = np.isfinite(d).all(-1) & np.isfinite(rv).all(-1)
    d = np.where(mfin[:, None], d, 0.0)
    rv = np.where(mfin[:, None], rv, 0.0)
    motion_ok = (tvalid & mfin & (np.linalg.norm(rv, axis=-1) <= np.deg2rad(cfg.max_rotation_deg))
                 & (np.linalg.norm(d, axis=-1) >= cfg.min_translation_m))
    T, N = ok.shape

    # consistency test, vectorized over transitions
    inv = 1 / Z
    zero = np.zeros_like(inv)
    Xu = np.stack([-inv, zero, xi[..., 0] * inv], -1) * W
    Xv = np.stack([zero, -inv, xi[..., 1] * inv], -1) * H
    X = np.stack([Xu, Xv], 2)  # (T, N, 2, 3)
    n = ok.sum(1)
    order = np.argsort(~ok, axis=1, kind="stable")
    K = cfg.n_hypotheses
    k = np.arange(K)
    nn = np.maximum(n, 2)[:, None]
    i = k[None] % nn
    j = (i + 1 + (7 * k[None] + 3) % (nn - 1)) % nn
    ii = np.take_along_axis(order, i, 1)
    jj = np.take_along_axis(order, j, 1)
    tix = np.arange(T)[:, None]
    X4 = np.concatenate([X[tix, ii], X[tix, jj]], axis=2)  # (T, K, 4, 3)
    y4 = np.concatenate([dpx[tix, ii], dpx[tix, jj]], axis=2)
    qh = _np_solve3(np.einsum("tkri,tkrj->tkij", X4, X4), np.einsum("tkri,tkr->tki", X4, y4))
    pred = np.einsum("tnri,tki->tknr", X, qh)
    r2 = ((dpx[:, None] - pred) ** 2).sum(-1)
    c, floor = cfg.tukey_c, cfg.floor_px
    score = np.where(ok[:, None], np.minimum(r2, (c * floor) ** 2), 0.0).sum(-1)
    q = qh[np.arange(T), np.argmin(score, 1)]
    ok2 = np.repeat(ok, 2, axis=1)

    def scale_of(q):
        r = dpx - np.einsum("tnri,ti->tnr", X, q)
        sig = cfg.mad_scale * _np_median_masked(np.abs(r).reshape(T, -1), ok2)
        sig = np.maximum(np.where(np.isfinite(sig), sig, floor), floor)
        return np.linalg.norm(r, axis=-1), sig

    for _ in range(cfg.consistency_iters):
        rn, sig = scale_of(q)
        w = _np_tukey(rn / (c * sig[:, None])) * ok
        q = _np_solve3(np.einsum("tn,tnri,tnrj->tij", w, X, X), np.einsum("tn,tnri,tnr->ti", w, X, dpx))
    rn, sig = scale_of(q)
    inlier = ok & (rn <= c * sig[:, None])
    n_in = inlier.sum(1)
    consistent = (n_in >= cfg.min_correspondences) & (n_in >= cfg.min_transition_inlier_fraction * n)
    used = motion_ok & consistent
    mask = inlier & used[:, None]

    # excited subspace
    D = np.where(used[:, None], d, 0.0)
    _, sv, Vt = np.linalg.svd(np.vstack([D, np.zeros((3, 3))]), full_matrices=False)
    V = Vt.T
    idx = np.argmax(np.abs(V), axis=0)
    sgn = np.sign(V[idx, np.arange(V.shape[1])])
    V = V * np.where(sgn == 0, 1.0, sgn)[None]
    rank = int(((sv > cfg.rank_rtol * sv[0]) & (sv[0] > 0)).sum())
    Ur = V[:, :rank]
    dt = d @ Ur  # (T, r)

    # stacked design (T, N, 2, 3 r)
    u, v = xi[..., 0], xi[..., 1]
    g = dt[:, None, :] * inv[..., None]
    zr = np.zeros_like(g)
    Xg = np.stack([
        np.concatenate([-g, zr, u[..., None] * g], -1) * W,
        np.concatenate([zr, -g, v[..., None] * g], -1) * H,
    ], 2)
    Xf = Xg.reshape(T * N * 2, 3 * rank)
    yf = dpx.reshape(-1)

    def solve(w):
        sw = np.sqrt(np.repeat(w.reshape(-1), 2))
        return np.linalg.lstsq(Xf * sw[:, None], yf * sw, rcond=None)[0]

    def predict(phi):
        return (Xf @ phi).reshape(T, N, 2)

    m2 = np.repeat(mask.reshape(-1), 2)
    rho = mask.astype(float)
    for _ in range(cfg.robust_iters):
        phi = solve(_np_balanced(rho))
        r = dpx - predict(phi)
        sg = cfg.mad_scale * _np_median_masked(np.abs(r).reshape(-1), m2)
        sg = max(sg if np.isfinite(sg) else floor, floor)
        t = np.linalg.norm(r, axis=-1) / (c * sg)
        rho = (_np_tukey(t) if cfg.weighting == "tukey" else (t <= 1).astype(float)) * mask
    phi = solve(_np_balanced(rho))
    abc = phi.reshape(3, rank) @ Ur.T

    hold_res = hold_ang = np.nan
    Kf = cfg.holdout_folds
    if Kf > 0 and rank > 0:
        fold = np.where(used, (np.cumsum(used) - 1) % Kf, -1)
        res_t = np.full(T, np.nan)
        ang_t = np.full(T, np.nan)
        for kf in range(Kf):
            train = used & (fold != kf)
            phik = solve(_np_balanced(rho * train[:, None]))
            pr = predict(phik)
            res = dpx - pr
            cnt = mask.sum(-1)
            rms = np.sqrt(np.where(mask, (res * res).sum(-1), 0).sum(-1) / np.maximum(cnt, 1))
            cross = pr[..., 0] * dpx[..., 1] - pr[..., 1] * dpx[..., 0]
            ang = np.rad2deg(_np_median_masked(np.arctan2(np.abs(cross), (pr * dpx).sum(-1)), mask))
            sel = (fold == kf) & (cnt > 0)
            res_t[sel], ang_t[sel] = rms[sel], ang[sel]
        have = np.isfinite(res_t) & np.isfinite(ang_t)
        if have.any():
            hold_res, hold_ang = float(np.median(res_t[have])), float(np.median(ang_t[have]))
    return {"abc": abc, "rank": rank, "holdout_residual_px": hold_res, "holdout_direction_error_deg": hold_ang}
