"""Throughput of the response fit: vmapped + jitted JAX vs a NumPy loop.

Synthetic episodes (``estimators.synthetic``): E episodes x T = 30
transitions x N = 64 landmarks, full 3D excitation, 1 px noise, 20 %
outliers, a wrist-camera mount rotated up to 10 degrees from nominal.

JAX: ``jit(vmap(fit_response))`` over chunks of ``--batch`` episodes (all
of it: masking, model-free consistency test, excited subspace, robust
motion-balanced WLS, covariance, K-fold whole-transition holdouts, status).

Baseline: ``studies.baselines.numpy_fit``, a per-episode Python loop that
ports the same algorithm to NumPy (its docstring says what it shares). Its
a, b, c are compared with the JAX fit's on the same episodes
(``max_abs_diff_abc``).

Reports fits/s for both, their ratio, the compile time, the machine, and
the median direction error of one random query per episode (image angle
between the requested direction and the one the true camera would see).

Library use: ``summarize(run(Config(quick=True)))``; ``main(argv)`` is
``knowbody bench response``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import time

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax.estimators import response as R
from knowbody_jax.estimators import synthetic as S
from knowbody_jax.studies import common as C
from knowbody_jax.studies.baselines import blas_single_thread, numpy_fit  # noqa: F401  (numpy_fit: old import path)

NAME = "bench_response"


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


# --------------------------------------------------------------------------
# library: config, run, summarize, report, plot


@dataclasses.dataclass(frozen=True)
class Config:
    """The benchmark's settings (the command-line flags); None = the default
    for ``quick`` and the backend."""

    quick: bool = False
    episodes: int | None = None  # 4096; quick 256
    transitions: int = 30
    landmarks: int = 64
    batch: int | None = None  # min(E, 512) on CPU, E elsewhere
    baseline_episodes: int | None = None  # 256; quick 32
    repeats: int | None = None  # 3; quick 2
    noise_px: float = 1.0
    outliers: float = 0.2
    holdout_folds: int = 5
    float64: bool = False
    seed: int = 0


def run(config: Config = Config(), progress=None) -> C.StudyResult:
    """Time ``jit(vmap(fit_response))`` and the NumPy loop on the same
    synthetic episodes; compare their a, b, c and the query error."""
    args = config
    prog = progress if progress is not None else C.NullProgress()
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
    device = C.device_line()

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
    return C.StudyResult(fig, {"direction_error_deg": ang[sup]})


def summarize(result: C.StudyResult) -> dict:
    """The figures, JSON-ready (non-finite floats as None)."""
    return C.finite_json(result.figures)


def print_report(summary: dict, con=None) -> None:
    s = summary
    con = con or C.console()
    fmt = C.fmt
    n_fit = s["batch"] * -(-s["episodes"] // s["batch"])
    con.print(f"[bold]{NAME}[/] on {s['device']}; E={s['episodes']} x T={s['transitions']} x N={s['landmarks']}, "
              f"{s['dtype']}, batch {s['batch']}")
    con.print(f"JAX   : {s['fits_per_s']:10.1f} fits/s  ({n_fit} fits in {s['jax_s']:.3f} s; "
              f"compile {s['compile_s']:.1f} s)")
    con.print(f"NumPy : {s['baseline_fits_per_s']:10.1f} fits/s  ({s['baseline_episodes']} fits in "
              f"{s['baseline_s']:.3f} s; {s['baseline_blas']})")
    con.print(f"ratio : {s['baseline_ratio']:.2f}x   [{s['device']}]")
    con.print(f"agreement JAX vs NumPy max |d abc| = {fmt(s['max_abs_diff_abc_vs_baseline'], '.2e')}; "
              f"median max|abc - truth| = {fmt(s['median_max_abs_err_abc'], '.2e')}; "
              f"direction error median {fmt(s['median_direction_error_deg'])} deg "
              f"(p95 {fmt(s['p95_direction_error_deg'])}); supported {s['supported_fraction']:.3f}")


def plot(result: C.StudyResult, out: str) -> str:
    """throughput.png in ``out``: JAX vs NumPy fits/s; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result.figures
    os.makedirs(out, exist_ok=True)
    f, ax = plt.subplots(figsize=(5, 3.2))
    ax.bar(["JAX jit+vmap", "NumPy loop"], [s["fits_per_s"], s["baseline_fits_per_s"]], color=["tab:blue", "tab:gray"])
    ax.set_ylabel("fits / s")
    ax.set_yscale("log")
    ax.set_title(f"response fit, {s['transitions']}x{s['landmarks']}, {s['dtype']}\n{s['device']}", fontsize=8)
    f.tight_layout()
    path = os.path.join(out, "throughput.png")
    f.savefig(path, dpi=120)
    plt.close(f)
    return path


# --------------------------------------------------------------------------
# command line


def build_parser():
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


def config_from_args(args: argparse.Namespace) -> Config:
    """The ``Config`` of parsed command-line flags."""
    return Config(quick=args.quick, episodes=args.episodes, transitions=args.transitions, landmarks=args.landmarks,
                  batch=args.batch, baseline_episodes=args.baseline_episodes, repeats=args.repeats,
                  noise_px=args.noise_px, outliers=args.outliers, holdout_folds=args.holdout_folds,
                  float64=args.float64, seed=args.seed)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    con = C.console()
    with C.progress(con) as prog:
        result = run(config_from_args(args), progress=prog)
    summary = summarize(result)
    print_report(summary, con)
    if not args.no_plot:
        con.print(f"plot -> {plot(result, args.out)}")
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"figures -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
