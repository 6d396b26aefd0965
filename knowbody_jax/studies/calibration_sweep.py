"""Calibration sweep for conditional-rule validation (issue 5).

Simulates many candidate rules end to end - discovery on one set of episode
groups, then validation of the frozen rule on a fresh registered block - all
vmapped in one jitted call and sharded over every JAX device present
(``knowbody_jax.sharding``). Reports:

* **null publication rate**: outcomes independent of the feature; the share
  of discovered candidates that pass validation, with Clopper-Pearson and
  Wilson intervals, against the registered alpha (default 0.05);
* **boundary null**: the group bootstrap alone on group aggregates whose true
  mean equals the margin (the least favourable null), plain and expanded
  percentile at 1 - alpha and the configured bound (expanded, default level
  0.97), versus the number of groups - where the plain percentile bootstrap
  over-rejects with few groups;
* **power** versus effect size (difference in outcome probability across the
  true threshold) and number of groups (PNG);
* **throughput**: candidates x resamples per second of the jitted group
  bootstrap versus ``scipy.stats.bootstrap`` on the same group aggregates in
  the same run (per-candidate calls, and one batched call per group count).

Library use: ``summarize(run(Config(quick=True)))``, ``print_report``,
``plot``; ``main(argv)`` is ``knowbody sweep``.

Simulation model (per candidate): groups g have a feature shift a_g ~ N(0,
0.5^2) and an outcome random effect u_g ~ N(0, group_sd^2) on the logit
scale; each event has x = a_g + N(0, 1), half-width error U(0, x_err_max),
outcome probability sigmoid(logit(q +- effect/2) + u_g) with + for x >= 0;
discovery outcomes are unobserved with probability p_unknown_outcome;
validation slots are rejected / interrupted / unobserved with probability
p_consumed (they consume their slot). Bootstrap draws in a sweep come from
one registered seed shared by all blocks (common random numbers: each bound
is a valid B-resample bound; their Monte Carlo errors are correlated across
candidates, the data are independent).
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

from knowbody_jax import sharding
from knowbody_jax.estimators import intervals as iv
from knowbody_jax.estimators import rules as R
from knowbody_jax.studies import common as C

NAME = "calibration_sweep"


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Simulated discovery data and validation block (static)."""

    n_disc_groups: int = 12
    events_per_group: int = 3
    n_val_groups: int = 12
    slots_per_group: int = 3
    base_rate: float = 0.4
    group_sd: float = 0.5
    feature_group_sd: float = 0.5
    x_err_max: float = 0.15
    p_unknown_outcome: float = 0.1
    p_consumed: float = 0.1
    margin: float = 0.0
    min_groups: int = 8
    min_per_branch: int = 2
    min_coverage: float = 0.5
    block_seed: int = 20250101
    rng_impl: str = "rbg"  # simulation keys; XLA RngBitGenerator compiles ~4x faster than threefry here


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def _outcome_prob(x, u, effect, q):
    lo = jnp.clip(q - 0.5 * effect, 0.01, 0.99)
    hi = jnp.clip(q + 0.5 * effect, 0.01, 0.99)
    p0 = jnp.where(x >= 0, hi, lo)
    return jax.nn.sigmoid(_logit(p0) + u)


def simulate_candidate(idx, effect, seed, table, sim: SimConfig, rule_cfg: R.RuleConfig, val_cfg: R.ValidationConfig):
    """One simulated candidate: discover, freeze, validate. Scalars + (G,)."""
    dt = jnp.float32
    key = jax.random.fold_in(jax.random.key(seed, impl=sim.rng_impl), idx)
    ks = jax.random.split(key, 12)
    effect = jnp.asarray(effect, dt)
    q = sim.base_rate
    # discovery events
    G, k = sim.n_disc_groups, sim.events_per_group
    n = G * k
    group = jnp.repeat(jnp.arange(G, dtype=jnp.int32), k)
    a = sim.feature_group_sd * jax.random.normal(ks[0], (G,), dt)
    u = sim.group_sd * jax.random.normal(ks[1], (G,), dt)
    x = a[group] + jax.random.normal(ks[2], (n,), dt)
    err = sim.x_err_max * jax.random.uniform(ks[3], (n,), dt)
    p = _outcome_prob(x, u[group], effect, q)
    y = jax.random.bernoulli(ks[4], p)
    known = jax.random.uniform(ks[5], (n,), dt) >= sim.p_unknown_outcome
    t = jax.random.uniform(ks[6], (n,), dt)
    ev = R.make_events(x, err, iv.from_bool(y, known), group, t=t)
    cand = R.discover(ev, 0, int(R.Feature.GAP), R.FEATURE_DEPENDENCIES[R.Feature.GAP], rule_cfg)
    # validation block (fresh groups)
    Gv, S = sim.n_val_groups, sim.slots_per_group
    av = sim.feature_group_sd * jax.random.normal(ks[7], (Gv, 1), dt)
    uv = sim.group_sd * jax.random.normal(ks[8], (Gv, 1), dt)
    xv = av + jax.random.normal(ks[9], (Gv, S), dt)
    errv = sim.x_err_max * jax.random.uniform(ks[10], (Gv, S), dt)
    k_y, k_s, k_c = jax.random.split(ks[11], 3)
    pv = _outcome_prob(xv, uv, effect, q)
    yv = jax.random.bernoulli(k_y, pv)
    consumed = jax.random.uniform(k_s, (Gv, S), dt) < sim.p_consumed
    kind = jax.random.randint(k_c, (Gv, S), int(R.SlotStatus.REJECTED), int(R.SlotStatus.UNOBSERVED) + 1)
    status = jnp.where(consumed, kind, int(R.SlotStatus.OBSERVED)).astype(jnp.int32)
    block = R.register_block(
        Gv,
        S,
        margin=sim.margin,
        min_groups=sim.min_groups,
        min_per_branch=sim.min_per_branch,
        min_coverage=sim.min_coverage,
        seed=sim.block_seed,
        dtype=dt,
    )
    frozen = R.freeze_predictions(cand, R.BlockFeatures(xv, errv))
    outcomes = R.BlockOutcomes(iv.from_bool(yv), status)
    rep = R.validate(frozen, outcomes, block, val_cfg, table)
    sc = R.score_groups(frozen, outcomes, block)
    # expected improvement under the true outcome probabilities (diagnostic)
    scored = sc["scored"]
    d_true = (frozen.p_base - pv) ** 2 - (frozen.p_rule - pv) ** 2
    ns = jnp.maximum(jnp.sum(scored, axis=1), 1).astype(dt)
    Dt = jnp.sum(jnp.where(scored, d_true, 0.0), axis=1) / ns
    gm = sc["group_mask"]
    true_gain = jnp.sum(jnp.where(gm, Dt, 0.0)) / jnp.maximum(jnp.sum(gm), 1).astype(dt)
    is_cand = cand.state == R.RuleState.CANDIDATE
    return dict(
        candidate=is_cand,
        disc_reason=cand.reason,
        threshold=cand.threshold,
        val_reason=rep.reason,
        passed=rep.passed,
        published=is_cand & rep.passed,
        bound=rep.bound,
        estimate=rep.estimate,
        true_gain=true_gain,
        n_groups_scored=rep.n_groups_scored,
        D=sc["D"],
        group_mask=gm,
    )


@functools.partial(jax.jit, static_argnames=("n_resamples", "n_groups"))
def sweep_table(block_seed, n_resamples: int, n_groups: int):
    """Shared bootstrap count table of the sweep's registered block seed."""
    u = R.bootstrap_uniforms(jax.random.key(block_seed), n_resamples, n_groups, jnp.float32)
    return R.bootstrap_count_table(u)


@functools.partial(jax.jit, static_argnames=("sim", "rule_cfg", "val_cfg"))
def simulate_batch(idx, effect, seed, table, sim: SimConfig, rule_cfg: R.RuleConfig, val_cfg: R.ValidationConfig):
    """vmapped :func:`simulate_candidate` over (N,) indices and effects, all
    blocks sharing the registered count ``table`` (:func:`sweep_table`)."""
    f = lambda i, e: simulate_candidate(i, e, seed, table, sim, rule_cfg, val_cfg)  # noqa: E731
    return jax.vmap(f)(idx, effect)


def run_batches(n, effect, seed, sim, rule_cfg, val_cfg, batch=4096, mesh=None, start=0, progress=None, task=None):
    """Simulate candidates ``start .. start + n - 1`` in fixed-size sharded
    batches (one compile). Returns a dict of numpy arrays of length n."""
    mesh = sharding.batch_mesh() if mesh is None else mesh
    batch = int(math.ceil(min(batch, n) / mesh.size) * mesh.size)
    eff_all = np.broadcast_to(np.asarray(effect, np.float32), (n,))
    table = jax.device_put(
        sweep_table(jnp.uint32(sim.block_seed), val_cfg.n_resamples, sim.n_val_groups), sharding.replicated(mesh)
    )
    outs = []
    done = 0
    while done < n:
        m = min(batch, n - done)
        idx = np.arange(start + done, start + done + batch, dtype=np.int32)  # tail rows discarded
        eff = np.concatenate([eff_all[done : done + m], np.repeat(eff_all[done + m - 1 : done + m], batch - m)])
        (idx_s, eff_s), _, _ = sharding.shard_batch((idx, eff), mesh)
        out = simulate_batch(idx_s, eff_s, jnp.uint32(seed), table, sim, rule_cfg, val_cfg)
        outs.append(sharding.unpad(out, m))
        done += m
        if progress is not None and task is not None:
            progress.update(task, advance=m)
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def run_null(n_candidates, seed, sim, rule_cfg, val_cfg, batch=4096, mesh=None, progress=None, max_datasets=None):
    """Simulate null datasets (effect 0) in fixed-size batches until
    ``n_candidates`` discovered candidates reached validation; returns the
    per-dataset arrays up to the one giving the last needed candidate."""
    mesh = sharding.batch_mesh() if mesh is None else mesh
    batch = int(math.ceil(min(batch, int(n_candidates * 1.05) + 8) / mesh.size) * mesh.size)
    max_datasets = 50 * n_candidates if max_datasets is None else max_datasets
    task = progress.add_task("null sweep", total=n_candidates) if progress is not None else None
    res, start, got = [], 0, 0
    while got < n_candidates and start < max_datasets:
        r = run_batches(batch, 0.0, seed, sim, rule_cfg, val_cfg, batch=batch, mesh=mesh, start=start)
        res.append(r)
        start += batch
        new = int(r["candidate"].sum())
        if progress is not None:
            progress.update(task, advance=min(new, n_candidates - got))
        got += new
    out = {k: np.concatenate([r[k] for r in res]) for k in res[0]}
    c = np.cumsum(out["candidate"])
    last = int(np.searchsorted(c, n_candidates)) + 1 if c[-1] >= n_candidates else len(c)
    return {k: v[:last] for k, v in out.items()}


# --------------------------------------------------------------------------
# Intervals for a binomial rate
# --------------------------------------------------------------------------


def clopper_pearson(k: int, n: int, conf: float = 0.95):
    from scipy import stats

    if n == 0:
        return (float("nan"), float("nan"))
    a = 1 - conf
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return (lo, hi)


def wilson(k: int, n: int, conf: float = 0.95):
    """``stats.wilson_interval`` with (nan, nan) for n = 0 (the sweep's JSON
    keeps two numbers per rate)."""
    from knowbody_jax.stats import wilson_interval

    w = wilson_interval(k, n, conf)
    return (float("nan"), float("nan")) if w is None else w


# --------------------------------------------------------------------------
# Boundary null: bootstrap alone at true improvement == margin
# --------------------------------------------------------------------------


# Boundary-null scenarios: rule and base predictions (p_r, p_b) on every slot
# and group outcome rates p_g = centre + U(-spread, spread) with the centre at
# (p_r + p_b) / 2, where E[(p_b - y)^2 - (p_r - y)^2] = 0 exactly.
BOUNDARY_SCENARIOS = {
    "common": (0.3, 0.5, 0.15),  # outcome rate 0.4: aggregates skewed to the left
    "rare": (0.2, 0.1, 0.10),  # outcome rate 0.15: skewed to the right
}


@functools.partial(jax.jit, static_argnames=("scenario", "m_max", "n", "slots", "B", "alpha", "level"))
def boundary_null_bounds(key, m, scenario: str, m_max: int, n: int, slots: int, B: int, alpha: float, level: float):
    """Bounds for n blocks of m (<= m_max) groups whose true mean Brier
    improvement is exactly 0 (the least favourable null; the bound is
    shift-equivariant, so this is "true improvement = margin" for any margin).

    Returns dict of (n,) bounds: ``plain`` (percentile at 1 - alpha),
    ``expanded`` (expanded percentile at 1 - alpha) and ``configured``
    (expanded percentile at ``level``).
    """
    pr, pb, spread = BOUNDARY_SCENARIOS[scenario]
    centre = 0.5 * (pr + pb)
    k1, k2, k3 = jax.random.split(key, 3)
    pg = centre + jax.random.uniform(k1, (n, m_max, 1), jnp.float32, -spread, spread)
    y = jax.random.bernoulli(k2, pg, (n, m_max, slots)).astype(jnp.float32)
    D = jnp.mean((pb - y) ** 2 - (pr - y) ** 2, axis=-1)
    table = R.bootstrap_count_table(R.bootstrap_uniforms(k3, B, m_max))
    mask = jnp.arange(m_max) < m

    def f(v):
        return dict(
            plain=R.group_bootstrap(v, mask, 1.0 - alpha, table=table, expanded=False)[0],
            expanded=R.group_bootstrap(v, mask, 1.0 - alpha, table=table, expanded=True)[0],
            configured=R.group_bootstrap(v, mask, level, table=table, expanded=True)[0],
        )

    return jax.vmap(f)(D)


# --------------------------------------------------------------------------
# Throughput
# --------------------------------------------------------------------------


def throughput(D, gmask, val_cfg: R.ValidationConfig, n_scipy: int, seed: int = 0):
    """Candidates x resamples per second: jitted group bootstrap (shared
    count table and independent per-candidate keys) vs scipy.stats.bootstrap
    on the same group aggregates (per-candidate calls on a subset, and one
    batched call per distinct group count on all)."""
    from scipy import stats

    B, level, ex = val_cfg.n_resamples, val_cfg.level, val_cfg.expanded
    N, G = D.shape
    mesh = sharding.batch_mesh()
    (Ds, Ms), _, _ = sharding.shard_batch((jnp.asarray(D, jnp.float32), jnp.asarray(gmask)), mesh)

    table = jax.device_put(sweep_table(jnp.uint32(seed), B, G), sharding.replicated(mesh))

    @jax.jit
    def _jax_table(Dv, Mv, tb):
        return jax.vmap(lambda v, mk: R.group_bootstrap(v, mk, level, table=tb, expanded=ex)[0])(Dv, Mv)

    jax_table = functools.partial(_jax_table, tb=table)

    @jax.jit
    def jax_keys(Dv, Mv):
        keys = jax.random.split(jax.random.key(seed), Dv.shape[0])
        f = lambda kk, v, mk: R.group_bootstrap(v, mk, level, key=kk, n_resamples=B, expanded=ex)[0]  # noqa: E731
        return jax.vmap(f)(keys, Dv, Mv)

    out = {}
    for name, fn in (("table", jax_table), ("keys", jax_keys)):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(Ds, Ms))
        comp = time.perf_counter() - t0
        reps = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(Ds, Ms))
            reps.append(time.perf_counter() - t0)
        dt = min(reps)
        out[f"jax_{name}_s"] = dt
        out[f"jax_{name}_compile_s"] = comp
        out[f"jax_{name}_resamples_per_s"] = N * B / dt
    rng = np.random.default_rng(seed)
    ns = min(n_scipy, N)
    lvl = 1 - R.expanded_alpha_table(level, G) if ex else None
    t0 = time.perf_counter()
    for i in range(ns):
        v = D[i][gmask[i]]
        if v.size < 2:
            continue
        cl = float(lvl[v.size]) if ex else level
        stats.bootstrap(
            (v,), np.mean, n_resamples=B, method="percentile", confidence_level=cl,
            alternative="greater", vectorized=True, rng=rng,
        )
    t_loop = time.perf_counter() - t0
    out["scipy_loop_candidates"] = ns
    out["scipy_loop_resamples_per_s"] = ns * B / t_loop
    m_all = gmask.sum(axis=1)
    t0 = time.perf_counter()
    for mm in np.unique(m_all):
        if mm < 2:
            continue
        sel = m_all == mm
        rows = np.stack([D[i][gmask[i]] for i in np.flatnonzero(sel)])
        cl = float(lvl[mm]) if ex else level
        stats.bootstrap(
            (rows,), np.mean, n_resamples=B, method="percentile", confidence_level=cl,
            alternative="greater", vectorized=True, axis=-1, rng=rng,
        )
    t_b = time.perf_counter() - t0
    out["scipy_batched_resamples_per_s"] = N * B / t_b
    out["resamples_per_s"] = out["jax_table_resamples_per_s"]
    out["scipy_ratio"] = out["resamples_per_s"] / out["scipy_loop_resamples_per_s"]
    out["scipy_batched_ratio"] = out["resamples_per_s"] / out["scipy_batched_resamples_per_s"]
    out["independent_keys_scipy_ratio"] = out["jax_keys_resamples_per_s"] / out["scipy_loop_resamples_per_s"]
    out["n_candidates"] = N
    out["n_resamples"] = B
    out["n_groups_max"] = G
    return out


# --------------------------------------------------------------------------
# library: config, run, summarize, report, plot
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Config:
    """The sweep's settings (the command-line flags); None = the default for ``quick``."""

    quick: bool = False
    n_candidates: int | None = None  # null candidates reaching validation (10000; quick 1000)
    resamples: int | None = None  # bootstrap resamples B (1000; quick 500)
    alpha: float = 0.05  # registered false-publication rate
    level: float = R.ValidationConfig().level  # nominal one-sided level of the bound
    margin: float = 0.0
    plain: bool = False  # plain percentile bound (no small-sample expansion)
    groups: int = 12
    slots: int = 3
    min_groups: int = 8
    boundary_groups: tuple | None = None  # (5 8 12; full 4 5 6 8 12 16 20 30)
    seed: int = 0
    batch: int = 4096
    power_per_cell: int | None = None  # 400; quick 100
    boundary_n: int | None = None  # 20000; quick 2000
    scipy_candidates: int | None = None  # 400; quick 100
    skip_power: bool = False
    skip_boundary: bool = False
    skip_throughput: bool = False


def run(config: Config = Config(), progress=None) -> C.StudyResult:
    """Null publication rate, boundary null, power and throughput (module
    docstring). ``arrays["null"]``: the per-dataset null-sweep results."""
    args = config
    prog = progress if progress is not None else C.NullProgress()
    q = args.quick
    n_cand = args.n_candidates or (1000 if q else 10_000)
    B = args.resamples or (500 if q else 1000)
    per_cell = args.power_per_cell or (100 if q else 400)
    nb = args.boundary_n or (2000 if q else 20_000)
    n_scipy = args.scipy_candidates or (100 if q else 400)
    sim = SimConfig(
        n_disc_groups=args.groups,
        n_val_groups=args.groups,
        slots_per_group=args.slots,
        margin=args.margin,
        min_groups=min(args.min_groups, args.groups),
    )
    rule_cfg = R.RuleConfig()
    val_cfg = R.ValidationConfig(n_resamples=B, level=args.level, expanded=not args.plain)
    alpha = args.alpha
    mesh = sharding.batch_mesh()
    device = C.device_line()
    fig = {"device": device, "n_devices": mesh.size, "alpha": alpha, "level": args.level, "margin": args.margin,
           "expanded": val_cfg.expanded, "n_resamples": B, "sim": dataclasses.asdict(sim)}

    t0 = time.perf_counter()
    null = run_null(n_cand, args.seed, sim, rule_cfg, val_cfg, batch=args.batch, mesh=mesh,
                    progress=progress)
    t_null = time.perf_counter() - t0
    cand = null["candidate"]
    k = int(null["published"].sum())
    n = int(cand.sum())
    rate = k / max(n, 1)
    fig.update(
        null_publication_rate=rate,
        null_publication_ci=list(clopper_pearson(k, n)),
        null_publication_ci_wilson=list(wilson(k, n)),
        null_published=k,
        n_candidates=n,
        n_datasets=int(cand.size),
        null_candidate_rate=n / max(cand.size, 1),
        null_publication_rate_per_dataset=k / max(cand.size, 1),
        null_published_with_positive_true_gain=int((null["published"] & (null["true_gain"] > args.margin)).sum()),
        null_val_reasons={R.ValidationReason(c).name: int(((null["val_reason"] == c) & cand).sum())
                          for c in np.unique(null["val_reason"][cand])},
        null_sweep_s=t_null,
    )

    if not args.skip_boundary:
        ms = list(args.boundary_groups or ([5, 8, 12] if q else [4, 5, 6, 8, 12, 16, 20, 30]))
        rows = []
        task = prog.add_task("boundary null", total=len(ms) * len(BOUNDARY_SCENARIOS))
        for si, scen in enumerate(BOUNDARY_SCENARIOS):
            for i, m in enumerate(ms):
                key = jax.random.key(1000 + 100 * si + i)
                bs = boundary_null_bounds(key, m, scen, max(ms), nb, args.slots, B, alpha, args.level)
                row = {"scenario": scen, "m": m, "n": nb}
                for name, b in bs.items():
                    kk = int((np.asarray(b) > 0.0).sum())
                    row[name] = {"rate": kk / nb, "ci": list(clopper_pearson(kk, nb))}
                rows.append(row)
                prog.update(task, advance=1)
        fig["boundary_null"] = rows
        ok = [r for r in rows if r["m"] >= sim.min_groups]
        worst = max(ok, key=lambda r: r["configured"]["rate"]) if ok else None
        if worst is not None:
            fig["boundary_null_worst_configured"] = {"scenario": worst["scenario"], "m": worst["m"],
                                                     **worst["configured"]}

    if not args.skip_power:
        gs = [6, 12] if q else [6, 10, 16, 24]
        effs = [0.0, 0.3, 0.6] if q else [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
        power = []
        task = prog.add_task("power", total=len(gs) * len(effs) * per_cell)
        for g in gs:
            s2 = dataclasses.replace(sim, n_disc_groups=g, n_val_groups=g, min_groups=min(sim.min_groups, g))
            eff = np.repeat(np.asarray(effs, np.float32), per_cell)
            r = run_batches(eff.size, eff, args.seed + 7, s2, rule_cfg, val_cfg, batch=args.batch, mesh=mesh,
                            progress=prog, task=task)
            for j, e in enumerate(effs):
                sl = slice(j * per_cell, (j + 1) * per_cell)
                kk = int(r["published"][sl].sum())
                power.append({"groups": g, "effect": e, "power": kk / per_cell,
                              "ci": list(clopper_pearson(kk, per_cell)),
                              "candidate_rate": float(r["candidate"][sl].mean())})
        fig["power"] = power

    if not args.skip_throughput:
        D, gm = null["D"], null["group_mask"]
        tp = throughput(D, gm, val_cfg, n_scipy, seed=args.seed)
        fig["throughput"] = tp
        fig["resamples_per_s"] = tp["resamples_per_s"]
        fig["scipy_ratio"] = tp["scipy_ratio"]
        fig["scipy_batched_ratio"] = tp["scipy_batched_ratio"]
    else:
        fig["resamples_per_s"] = None
        fig["scipy_ratio"] = None
    return C.StudyResult(fig, {"null": null})


def summarize(result: C.StudyResult) -> dict:
    """The figures, JSON-ready (non-finite floats as None)."""
    return C.finite_json(result.figures)


def print_report(summary: dict, con=None) -> None:
    """Null rate, boundary null, power and throughput lines (from ``summarize``)."""
    con = con or C.console()
    fig = summary
    alpha, level, device = fig["alpha"], fig["level"], fig["device"]
    con.print(f"[bold]{NAME}[/] on {device}; mesh {fig['n_devices']} device(s)")
    k, n, rate = fig["null_published"], fig["n_candidates"], fig["null_publication_rate"]
    ci = fig["null_publication_ci"]
    if None in ci:
        verdict = "no candidates"
    else:
        verdict = "below alpha" if ci[1] <= alpha else ("ABOVE alpha" if ci[0] > alpha else "consistent with alpha")
    con.print(
        f"null: {k}/{n} candidates published = {rate:.4f} (95% CP [{C.fmt(ci[0], '.4f')}, {C.fmt(ci[1], '.4f')}]) "
        f"vs alpha {alpha:.3f}: {verdict}; {fig['n_datasets']} datasets, {fig['null_sweep_s']:.1f} s "
        f"(level {level}, expanded {fig['expanded']})"
    )
    if "boundary_null" in fig:
        rows = fig["boundary_null"]
        con.print(f"boundary null (true gain = margin), rate of bound > margin, n={rows[0]['n']} blocks per cell, "
                  f"alpha {alpha}:")
        for r in rows:
            con.print(
                f"  {r['scenario']:6s} m={r['m']:2d}: plain@{1 - alpha:.2f} {r['plain']['rate']:.4f}  "
                f"expanded@{1 - alpha:.2f} {r['expanded']['rate']:.4f}  "
                f"configured (expanded@{level:.3f}) {r['configured']['rate']:.4f}"
            )
        worst = fig.get("boundary_null_worst_configured")
        if worst is not None:
            con.print(
                f"  worst configured rate for m >= min_groups {fig['sim']['min_groups']}: {worst['rate']:.4f}"
                f" (CP {worst['ci'][0]:.4f}-{worst['ci'][1]:.4f}) at {worst['scenario']} m={worst['m']}"
            )
    if "power" in fig:
        for g in sorted({p["groups"] for p in fig["power"]}):
            con.print(f"power G={g:2d}: " + "  ".join(f"{p['effect']:.1f}:{p['power']:.2f}" for p in fig["power"]
                                                      if p["groups"] == g))
    if "throughput" in fig:
        tp = fig["throughput"]
        con.print(
            f"throughput ({tp['n_candidates']} candidates x {tp['n_resamples']} resamples, G<={tp['n_groups_max']}): "
            f"jax shared-draws {tp['jax_table_resamples_per_s']:.3g}/s, independent keys "
            f"{tp['jax_keys_resamples_per_s']:.3g}/s; scipy per-call {tp['scipy_loop_resamples_per_s']:.3g}/s, "
            f"batched {tp['scipy_batched_resamples_per_s']:.3g}/s"
        )
        con.print(
            f"ratio vs scipy per-call: {tp['scipy_ratio']:.1f}x (independent keys {tp['independent_keys_scipy_ratio']:.1f}x);"
            f" vs scipy batched: {tp['scipy_batched_ratio']:.1f}x  [{device}]"
        )


def plot(result: C.StudyResult, out: str) -> list[str]:
    """power.png and boundary_null.png in ``out`` (those computed); returns the paths."""
    fig = result.figures
    alpha = fig["alpha"]
    paths = []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    if "power" in fig:
        pw = fig["power"]
        gs = sorted({p["groups"] for p in pw})
        f, ax = plt.subplots(1, 2, figsize=(10, 4))
        for g in gs:
            rows = [p for p in pw if p["groups"] == g]
            e = [p["effect"] for p in rows]
            ax[0].errorbar(e, [p["power"] for p in rows],
                           yerr=np.abs(np.array([p["ci"] for p in rows]).T - [p["power"] for p in rows]),
                           marker="o", capsize=2, label=f"{g} groups")
        ax[0].axhline(alpha, color="k", ls=":", lw=1, label=f"alpha {alpha:.2f}")
        ax[0].set_xlabel("effect: P(y | x >= tau*) - P(y | x < tau*)")
        ax[0].set_ylabel("publication rate (discover + validate)")
        ax[0].legend()
        effs = sorted({p["effect"] for p in pw})
        for e in effs:
            rows = [p for p in pw if p["effect"] == e]
            ax[1].plot([p["groups"] for p in rows], [p["power"] for p in rows], marker="o", label=f"effect {e:.1f}")
        ax[1].set_xlabel("groups (discovery = validation)")
        ax[1].set_ylabel("publication rate")
        ax[1].legend(fontsize=7)
        f.suptitle("Power of discovery + frozen group-bootstrap validation")
        f.tight_layout()
        paths.append(os.path.join(out, "power.png"))
        f.savefig(paths[-1], dpi=120)
        plt.close(f)
    if "boundary_null" in fig:
        bn = fig["boundary_null"]
        scens = sorted({r["scenario"] for r in bn})
        f, axes = plt.subplots(1, len(scens), figsize=(5 * len(scens), 4), squeeze=False)
        for ax, sc in zip(axes[0], scens):
            rows = [r for r in bn if r["scenario"] == sc]
            ms = [r["m"] for r in rows]
            for kind in ("plain", "expanded", "configured"):
                rt = np.array([r[kind]["rate"] for r in rows])
                ci = np.array([r[kind]["ci"] for r in rows]).T
                ax.errorbar(ms, rt, yerr=np.abs(ci - rt), marker="o", capsize=2, label=kind)
            ax.axhline(alpha, color="k", ls=":", lw=1, label=f"alpha {alpha:.2f}")
            ax.set_xlabel("groups m")
            ax.set_ylabel("P(bound > margin | true gain = margin)")
            ax.set_title(f"boundary null: {sc} outcome")
            ax.legend()
        f.tight_layout()
        paths.append(os.path.join(out, "boundary_null.png"))
        f.savefig(paths[-1], dpi=120)
        plt.close(f)
    return paths


# --------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------


def build_parser():
    p = argparse.ArgumentParser(
        prog="calibration_sweep",
        description="Calibration, power and throughput of conditional-rule validation (group bootstrap).",
    )
    C.add_quick(p, "small sizes (< 1 min on a 2-core CPU)")
    C.add_output(p, NAME, plot=False)
    p.add_argument("--n-candidates", type=int, help="null candidates reaching validation (default 10000; quick 1000)")
    p.add_argument("--resamples", type=int, help="bootstrap resamples B (default 1000; quick 500)")
    p.add_argument("--alpha", type=float, default=0.05, help="registered false-publication rate (default 0.05)")
    p.add_argument("--level", type=float, default=R.ValidationConfig().level,
                   help="nominal one-sided level of the bootstrap bound (default %(default)s, calibrated)")
    p.add_argument("--margin", type=float, default=0.0, help="registered Brier-improvement margin (default 0)")
    p.add_argument("--plain", action="store_true", help="plain percentile bound (no small-sample expansion)")
    p.add_argument("--groups", type=int, default=12, help="discovery and validation groups (default 12)")
    p.add_argument("--slots", type=int, default=3, help="slots per validation group (default 3)")
    p.add_argument("--min-groups", type=int, default=8, help="registered minimum of scored groups (default 8)")
    p.add_argument("--boundary-groups", type=int, nargs="+", help="group counts of the boundary null")
    C.add_seed(p)
    p.add_argument("--batch", type=int, default=4096, help="candidates per jitted call")
    p.add_argument("--power-per-cell", type=int, help="datasets per power cell (default 400; quick 100)")
    p.add_argument("--boundary-n", type=int, help="blocks per boundary-null cell (default 20000; quick 2000)")
    p.add_argument("--scipy-candidates", type=int, help="candidates for the scipy per-call loop (default 400; quick 100)")
    p.add_argument("--skip-power", action="store_true")
    p.add_argument("--skip-boundary", action="store_true")
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--save-arrays", metavar="PATH", help="save per-candidate null results (.npz)")
    return p



def config_from_args(args: argparse.Namespace) -> Config:
    """The ``Config`` of parsed command-line flags."""
    return Config(
        quick=args.quick, n_candidates=args.n_candidates, resamples=args.resamples, alpha=args.alpha,
        level=args.level, margin=args.margin, plain=args.plain, groups=args.groups, slots=args.slots,
        min_groups=args.min_groups, boundary_groups=tuple(args.boundary_groups) if args.boundary_groups else None,
        seed=args.seed, batch=args.batch, power_per_cell=args.power_per_cell, boundary_n=args.boundary_n,
        scipy_candidates=args.scipy_candidates, skip_power=args.skip_power, skip_boundary=args.skip_boundary,
        skip_throughput=args.skip_throughput)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    con = C.console()
    with C.progress(con) as prog:
        result = run(config_from_args(args), progress=prog)
    summary = summarize(result)
    print_report(summary, con)
    if args.save_arrays:
        np.savez(args.save_arrays, **{kk: v for kk, v in result.arrays["null"].items()})
    if not args.no_plot:
        plot(result, args.out)
        con.print(f"plots in {args.out}/")
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"figures -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
