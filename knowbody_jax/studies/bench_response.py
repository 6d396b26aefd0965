"""Throughput of the response fit: vmapped + jitted JAX vs a NumPy loop.

Synthetic episodes (``estimators.synthetic``): E episodes x T = 30
transitions x N = 64 landmarks, full 3D excitation, 1 px noise, 20 %
outliers, a wrist-camera mount rotated up to 10 degrees from nominal.

JAX: ``jit(vmap(fit_response))`` over chunks of ``--batch`` episodes (all
of it: masking, model-free consistency test, excited subspace, robust
motion-balanced WLS, covariance, K-fold whole-transition holdouts, status).

Baseline: ``numpy_fit``, a per-episode Python loop that ports the same
algorithm to NumPy - the same MSAC hypotheses and Tukey iterations of the
consistency test (vectorized over the transitions of an episode with
``np.linalg.solve``), the same excited subspace (``np.linalg.svd``), the same
robust reweighting count, each weighted solve by ``np.linalg.lstsq`` on the
stacked sqrt-weighted design, and the same K-fold holdouts; it skips the
covariance and status bookkeeping. Its a, b, c are compared with the JAX
fit's on the same episodes (``max_abs_diff_abc``).

Reports fits/s for both, their ratio, the compile time, the machine, and
the median direction error of one random query per episode (image angle
between the requested direction and the one the true camera would see).
"""

from __future__ import annotations

import argparse
import functools
import os
import time
import warnings

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax.estimators import response as R
from knowbody_jax.estimators import synthetic as S
from knowbody_jax.studies import _common as C

NAME = "bench_response"


# --------------------------------------------------------------------------
# NumPy baseline (same algorithm, per episode)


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


# --------------------------------------------------------------------------
# data and the JAX side


def default_camera(dtype=jnp.float64):
    """ZED-Mini-like wrist camera: 1280 x 720, ~90 x 60 deg FOV (FACTS)."""
    W, H = 1280, 720
    fx = (W / 2) / np.tan(np.deg2rad(45.0))
    fy = (H / 2) / np.tan(np.deg2rad(30.0))
    return R.normalized_intrinsics(fx, fy, W / 2, H / 2, W, H, dtype=dtype), (W, H)


@functools.partial(jax.jit, static_argnames=("T", "N", "image_size"))
def make_episodes(keys, K_n, noise_px, outlier_fraction, *, T, N, image_size):
    """vmapped synthetic episodes; mount rotation up to 10 deg from nominal."""
    dtype = K_n.dtype
    # nominal: camera looks along ee +z, x right (camera frame = ee frame)
    def one(key):
        k1, k2 = jax.random.split(key)
        R_cam_ee = S.random_rotation(k1, np.deg2rad(10.0), dtype)
        tr = S.synthetic_transitions(k2, R_cam_ee, K_n, jnp.eye(3, dtype=dtype), noise_px,
                                     outlier_fraction, 0.0, n_transitions=T, n_landmarks=N,
                                     image_size=image_size)
        return tr, R_cam_ee

    return jax.vmap(one)(keys)


def _query_error(models, R_cam, K_n, key, cfg):
    """Image-angle error (deg) of one random direction query per episode."""
    E = R_cam.shape[0]
    dtype = K_n.dtype
    k1, k2 = jax.random.split(key)
    xi = jax.random.uniform(k1, (E, 2), dtype, 0.25, 0.75)
    th = jax.random.uniform(k2, (E,), dtype, 0, 2 * np.pi)
    W, H = cfg.image_size
    sc = jnp.asarray([W, H], dtype)
    s_px = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)

    def one(m, Rc, x, sp):
        q = R.direction_query(m, x, sp / sc, jnp.eye(3, dtype=dtype), cfg)
        a, b, c = R.response_from_camera(Rc, K_n)
        ach = jnp.matmul(R.jacobian_at(a, b, c, x), q.d_ee) * sc
        ang = jnp.arctan2(jnp.abs(ach[0] * sp[1] - ach[1] * sp[0]), jnp.dot(ach, sp))
        return jnp.rad2deg(ang), q.status

    return jax.jit(jax.vmap(one))(models, R_cam, xi, s_px)


_device_line = C.device_line


def _parser():
    p = argparse.ArgumentParser(
        prog=NAME,
        description="Response-fit throughput: jit(vmap(fit_response)) vs a NumPy per-episode lstsq loop.",
    )
    C.add_quick(p, "E=256 episodes, 32 baseline episodes (< 1 min on 2 CPU cores)")
    p.add_argument("--episodes", "-E", type=int, help="episodes (default 4096; quick 256)")
    p.add_argument("--transitions", "-T", type=int, default=30, help="transitions per episode (default 30)")
    p.add_argument("--landmarks", "-N", type=int, default=64, help="landmarks per transition (default 64)")
    p.add_argument("--batch", type=int, help="episodes per jitted call (default min(E, 512) on CPU, E elsewhere)")
    p.add_argument("--baseline-episodes", type=int, help="episodes in the NumPy loop (default 256; quick 32)")
    p.add_argument("--repeats", type=int, help="timed repeats of the JAX pass, best kept (default 3; quick 2)")
    p.add_argument("--noise-px", type=float, default=1.0)
    p.add_argument("--outliers", type=float, default=0.2)
    p.add_argument("--holdout-folds", type=int, default=5)
    p.add_argument("--float64", action="store_true", help="enable jax x64 and run the JAX fit in float64 (default float32)")
    C.add_seed(p)
    C.add_output(p, NAME)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    con = C.console()
    E = args.episodes or (256 if args.quick else 4096)
    nb = min(E, args.baseline_episodes or (32 if args.quick else 256))
    repeats = args.repeats or (2 if args.quick else 3)
    T, N = args.transitions, args.landmarks
    backend = jax.default_backend()
    batch = args.batch or (min(E, 512) if backend == "cpu" else E)
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.float64 else jnp.float32
    K_n, image_size = default_camera(dtype)
    cfg = R.ResponseConfig(image_size=image_size, holdout_folds=args.holdout_folds)
    device = _device_line()
    con.print(f"[bold]{NAME}[/] on {device}; E={E} x T={T} x N={N}, {jnp.dtype(dtype).name}, batch {batch}")

    keys = jax.random.split(jax.random.key(args.seed), E)
    chunks = []
    for s0 in range(0, E, batch):
        kk = keys[s0:s0 + batch]
        if kk.shape[0] < batch:  # pad the last chunk (one compile for all)
            kk = jnp.concatenate([kk, jnp.repeat(kk[-1:], batch - kk.shape[0], 0)])
        chunks.append(make_episodes(kk, K_n, args.noise_px, args.outliers, T=T, N=N, image_size=image_size))
    jax.block_until_ready(chunks)
    fit = jax.jit(jax.vmap(functools.partial(R.fit_response, config=cfg)))

    t0 = time.perf_counter()
    m0 = fit(chunks[0][0])
    jax.block_until_ready(m0)
    compile_s = time.perf_counter() - t0

    best = np.inf
    models = None
    with C.progress(con) as prog:
        task = prog.add_task("jax fits", total=repeats * len(chunks))
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = []
            for tr, _ in chunks:
                out.append(fit(tr))
                prog.advance(task)
            jax.block_until_ready(out)
            best = min(best, time.perf_counter() - t0)
            models = out
    n_fit = batch * len(chunks)
    fits_per_s = n_fit / best

    # NumPy baseline on the first nb episodes (same data)
    eps = []
    for s0 in range(0, nb, batch):
        c = jax.tree.map(lambda x: np.asarray(x), chunks[s0 // batch][0])
        eps.extend({k: getattr(c, k)[i] for k in ("xi", "xi_next", "depth_next", "corr_valid", "d_ee",
                                                  "rotvec_ee", "valid")} for i in range(min(batch, nb - s0)))
    blas = blas_single_thread()
    res = []
    with C.progress(con) as prog:
        task = prog.add_task("numpy fits", total=nb)
        t0 = time.perf_counter()
        for ep in eps:
            res.append(numpy_fit(ep, cfg))
            prog.advance(task)
        base_s = time.perf_counter() - t0
    baseline_fits_per_s = nb / base_s

    cat = jax.tree.map(lambda *x: np.concatenate(x)[:E], *models)
    R_cam = np.concatenate([np.asarray(c[1]) for c in chunks])[:E]
    abc_j = np.stack([cat.a, cat.b, cat.c], 1)
    abc_n = np.stack([r["abc"] for r in res])
    diff = float(np.nanmax(np.abs(abc_j[:nb] - abc_n)))
    truth = np.einsum("ij,ejk->eik", np.asarray(K_n), R_cam)
    err_truth = float(np.median(np.max(np.abs(abc_j - truth), axis=(1, 2))))
    ang, qst = _query_error(jax.tree.map(jnp.asarray, cat), jnp.asarray(R_cam), K_n, jax.random.key(args.seed + 1), cfg)
    ang, qst = np.asarray(ang), np.asarray(qst)
    sup = (qst == 0) & (np.asarray(cat.status) == 0)
    fig = {
        "device": device, "backend": backend, "dtype": jnp.dtype(dtype).name,
        "episodes": E, "transitions": T, "landmarks": N, "batch": batch,
        "noise_px": args.noise_px, "outlier_fraction": args.outliers, "holdout_folds": args.holdout_folds,
        "compile_s": compile_s, "jax_s": best, "fits_per_s": fits_per_s,
        "baseline": "numpy_fit: per-episode NumPy loop, same algorithm, np.linalg.lstsq solves",
        "baseline_blas": blas, "baseline_episodes": nb, "baseline_s": base_s, "baseline_fits_per_s": baseline_fits_per_s,
        "baseline_ratio": fits_per_s / baseline_fits_per_s,
        "max_abs_diff_abc_vs_baseline": diff,
        "median_max_abs_err_abc": err_truth,
        "supported_fraction": float(np.mean(np.asarray(cat.status) == 0)),
        "median_direction_error_deg": float(np.median(ang[sup])) if sup.any() else None,
        "p95_direction_error_deg": float(np.percentile(ang[sup], 95)) if sup.any() else None,
        "median_holdout_residual_px": float(np.nanmedian(cat.stats.holdout_residual_px)),
    }
    con.print(f"JAX   : {fits_per_s:10.1f} fits/s  ({n_fit} fits in {best:.3f} s; compile {compile_s:.1f} s)")
    con.print(f"NumPy : {baseline_fits_per_s:10.1f} fits/s  ({nb} fits in {base_s:.3f} s; {blas})")
    con.print(f"ratio : {fig['baseline_ratio']:.2f}x   [{device}]")
    con.print(f"agreement JAX vs NumPy max |d abc| = {diff:.2e}; median max|abc - truth| = {err_truth:.2e}; "
              f"direction error median {fig['median_direction_error_deg']:.3f} deg "
              f"(p95 {fig['p95_direction_error_deg']:.3f}); supported {fig['supported_fraction']:.3f}")
    if not args.no_plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        os.makedirs(args.out, exist_ok=True)
        f, ax = plt.subplots(figsize=(5, 3.2))
        ax.bar(["JAX jit+vmap", "NumPy loop"], [fits_per_s, baseline_fits_per_s], color=["tab:blue", "tab:gray"])
        ax.set_ylabel("fits / s")
        ax.set_yscale("log")
        ax.set_title(f"response fit, {T}x{N}, {jnp.dtype(dtype).name}\n{device}", fontsize=8)
        f.tight_layout()
        f.savefig(os.path.join(args.out, "throughput.png"), dpi=120)
        plt.close(f)
        con.print(f"plot -> {args.out}/throughput.png")
    if args.json:
        C.write_json(args.json, fig)
        con.print(f"figures -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
