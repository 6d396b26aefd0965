"""Revision study: old rule reused after a body correction vs dependency-aware refit (issue 5).

Paper: section "Dependency-Aware Revision" (eq:gap_revision, eq:dependency),
algorithm alg:revision, appendix "Conditional Rule Estimation".

Episodes: ``knowbody_jax.sim.push_episodes`` (MJX or C MuJoCo push
episodes: the closed-finger tip approaches a free box's face and stops at a
commanded gap; outcome y = TRUE when the box shows no discernible
translation; one event record per episode - its docstring gives the
details).

Library use: ``result = run(Config(quick=True))``, ``summary =
summarize(result)`` (the JSON figures), ``print_report(summary)``,
``plot(result, out_dir)``; ``run_protocol`` runs alg:revision on any block
simulator; ``main(argv)`` is ``knowbody study revision``.

Protocol (alg:revision):

1. features ``h`` under a **biased** fingertip offset ``r_biased = r_true +
   bias`` (default 12 mm along the tool axis = the approach axis, like the
   2F-85's opening-dependent tip; the biased body claims a 1 mm envelope);
   discover a rule on a discovery block, freeze it, validate it on an
   independently registered block (``rules.validate``), publish;
2. body correction: ``pool_offsets`` of 4 independent noisy tip
   measurements gives ``r_new`` with an envelope; ``delta_r = r_new -
   r_biased``; ``dependent_rules`` marks the rule (GEOMETRY changed);
   ``revise_rule`` recomputes the gap features of the original discovery
   events under the new body (eq:gap_revision) and refits - the refit is
   WITHHELD: a validation on the old block is STALE, on a registered but
   not yet run block INCOMPLETE; only the newly registered block, run after
   freezing, can publish it;
3. fresh episodes, features under the corrected body (as the harness would
   compute them at run time): Brier score of (a) the old rule reused
   unchanged and (b) the revalidated refit (the base rate if the refit did
   not pass), with group-bootstrap percentile intervals (one group per
   episode), their paired difference, and references (base rate; the old
   rule on the old body's features).

Every block's episodes are simulated only after the rule it evaluates was
frozen and the block registered.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from typing import Callable

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax.estimators import intervals as iv
from knowbody_jax.estimators import rules as R
from knowbody_jax.estimators.offsets import pool_offsets
from knowbody_jax.sim.push_episodes import (  # noqa: F401  (re-exported: the study's episode API)
    EE_SITE,
    Q_SEED,
    SCENE,
    TIP_SITE,
    Block,
    Episodes,
    MjxBackend,
    MujocoBackend,
    PushConfig,
    Simulator,
    approach_setpoints,
    build_simulator,
    measure,
    sample_episodes,
    tip_frames,
    true_tip_offset,
)
from knowbody_jax.studies import common as C

NAME = "revision_study"
DEFAULT_CACHE = C.DEFAULT_CACHE


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Block sizes, body bias and correction, validation plan."""

    n_disc: int = 128
    n_val: int = 96
    n_reval: int = 96
    n_fresh: int = 192
    bias: tuple = (0.0, 0.0, 0.012)  # ee frame: r_biased = r_true + bias
    r_err_biased: float = 0.001  # envelope the biased body claims (per axis)
    n_tip_meas: int = 4  # independent tip measurements pooled for the correction
    tip_meas_noise: float = 0.0008  # uniform half-width per axis
    tip_meas_err: float = 0.0008  # stated half-width of each measurement
    margin: float = 0.0
    min_groups: int = 8
    min_per_branch: int = 2
    max_thresholds: int = 32
    n_resamples: int = 1000  # validation bootstrap
    ci_resamples: int = 2000  # reporting intervals
    ci_level: float = 0.95

    @classmethod
    def from_total(cls, n: int, **kw) -> "StudyConfig":
        """Split ``n`` episodes 4 : 3 : 3 : 6 into discovery, validation,
        revalidation and fresh blocks."""
        d, v = n // 4, (3 * n) // 16
        return cls(n_disc=d, n_val=v, n_reval=v, n_fresh=n - d - 2 * v, **kw)

    @property
    def n_episodes(self) -> int:
        return self.n_disc + self.n_val + self.n_reval + self.n_fresh



# --------------------------------------------------------------------------
# Protocol (alg:revision) on simulated blocks
# --------------------------------------------------------------------------


def _block_io(block: Block, geometry: R.FingertipGeometry):
    """Features (G, 1) of a one-slot-per-group block and its outcomes."""
    x, e, ok = R.gap_feature(block.records, geometry)
    use = block.valid & ok
    feats = R.BlockFeatures(x=jnp.where(use, x, 0.0)[:, None], x_err=jnp.where(use, e, 0.0)[:, None])
    # a rejected motion (IK) or broken measurement consumes its slot
    status = jnp.where(use, int(R.SlotStatus.OBSERVED), int(R.SlotStatus.REJECTED)).astype(jnp.int32)
    outcomes = R.BlockOutcomes(y=iv.from_bool(block.y)[:, None], status=status[:, None])
    return feats, outcomes, use


def _report(rep: R.ValidationReport) -> dict:
    return {
        "passed": bool(rep.passed),
        "reason": R.ValidationReason(int(rep.reason)).name,
        "bound": float(rep.bound),
        "estimate": float(rep.estimate),
        "brier_rule": float(rep.brier_rule),
        "brier_base": float(rep.brier_base),
        "n_groups_scored": int(rep.n_groups_scored),
        "n_groups_branch": [int(v) for v in rep.n_groups_branch],
        "n_slots_abstained": int(rep.n_slots_abstained),
        "rule_revision": int(rep.rule_revision),
        "block_id": int(rep.block_id),
    }


def _rule(rule: R.RuleCandidate) -> dict:
    return {
        "state": R.RuleState(int(rule.state)).name,
        "reason": R.DiscoveryReason(int(rule.reason)).name,
        "revision": int(rule.revision),
        "threshold": float(rule.threshold),
        "p": [float(v) for v in rule.p],
        "n": [int(v) for v in rule.n],
        "p_base": float(rule.p_base),
        "n_groups": int(rule.n_groups),
        "n_sources": int(jnp.sum(rule.source_mask)),
        "n_crossing": int(jnp.sum(rule.crossing_mask)),
        "n_counterexamples": int(jnp.sum(rule.counterexample_mask)),
        "support": [float(rule.support_lo), float(rule.support_hi)],
    }


def bootstrap_interval(values, key, n_resamples: int, level: float = 0.95):
    """Mean of per-group values and its two-sided group-bootstrap percentile
    interval (``rules.group_bootstrap``, plain percentile, both tails from the
    same resamples). values (G,). Returns (estimate, lo, hi) floats."""
    v = jnp.asarray(values)
    mask = jnp.ones(v.shape, bool)
    q = 0.5 + 0.5 * level
    lo, est, _ = R.group_bootstrap(v, mask, q, key=key, n_resamples=n_resamples)
    neg_hi, _, _ = R.group_bootstrap(-v, mask, q, key=key, n_resamples=n_resamples)
    return float(est), float(lo), float(-neg_hi)


def run_protocol(simulate: Callable[[str, int], Block], r_true, cfg: StudyConfig, seed: int = 0) -> dict:
    """Discover under the biased body, validate, correct, revise, revalidate,
    compare on fresh episodes. ``simulate(label, n) -> Block`` runs a block's
    episodes; it is called only after that block's rule is frozen.

    Returns the figures (JSON-ready) and, under ``"arrays"``, the per-event
    data for plots and tests.
    """
    dt = jnp.asarray(r_true).dtype
    r_true = jnp.asarray(r_true, dt)
    rule_cfg = R.RuleConfig(max_thresholds=cfg.max_thresholds)
    val_cfg = R.ValidationConfig(n_resamples=cfg.n_resamples)
    gap_id, deps = int(R.Feature.GAP), R.FEATURE_DEPENDENCIES[R.Feature.GAP]
    key = jax.random.key(seed + 7919)
    fig: dict = {"config": dataclasses.asdict(cfg)}
    states = []

    def reg(n, revision, block_id):
        return R.register_block(n, 1, margin=cfg.margin, min_groups=min(cfg.min_groups, n),
                                min_per_branch=cfg.min_per_branch, seed=seed + 101 * block_id,
                                rule_revision=revision, block_id=block_id, dtype=dt)

    # 1. discovery + validation under the biased body ----------------------
    bias = jnp.asarray(cfg.bias, dt)
    geo_old = R.FingertipGeometry(r_j=r_true + bias, r_err=jnp.full((3,), cfg.r_err_biased, dt))
    disc = simulate("discovery", cfg.n_disc)
    x_old, e_old, ok_old = R.gap_feature(disc.records, geo_old)
    use_d = disc.valid & ok_old
    events = R.make_events(jnp.where(use_d, x_old, 0.0), jnp.where(use_d, e_old, 0.0),
                           iv.from_bool(disc.y, use_d), jnp.arange(cfg.n_disc, dtype=jnp.int32), valid=use_d)
    rule0 = R.discover(events, 0, gap_id, deps, rule_cfg)
    states.append(("discovered", R.RuleState(int(rule0.state)).name))
    fig["rule_discovered"] = _rule(rule0)
    if int(rule0.state) != R.RuleState.CANDIDATE:
        fig["stopped"] = "no candidate rule on the discovery block"
        return fig

    block1 = reg(cfg.n_val, 0, 1)  # registered before its episodes run
    val = simulate("validation", cfg.n_val)
    f1, o1, _ = _block_io(val, geo_old)
    rep1 = R.validate(R.freeze_predictions(rule0, f1), o1, block1, val_cfg)
    rule0 = R.publish(rule0, rep1)
    states.append(("validated", R.RuleState(int(rule0.state)).name))
    fig["validation"] = _report(rep1)
    if int(rule0.state) != R.RuleState.ELIGIBLE:
        fig["stopped"] = "the discovered rule failed validation"
        fig["states"] = states
        return fig

    # 2. body correction and dependency-aware revision --------------------
    key, k_tip = jax.random.split(key)
    tips = r_true[None, :] + jax.random.uniform(k_tip, (cfg.n_tip_meas, 3), dt, -cfg.tip_meas_noise,
                                                 cfg.tip_meas_noise)
    pooled = pool_offsets(tips, jnp.full((cfg.n_tip_meas, 3), cfg.tip_meas_err, dt),
                          jnp.ones((cfg.n_tip_meas,), bool))
    geo_new = R.FingertipGeometry(r_j=pooled.point, r_err=pooled.envelope)
    delta_r = pooled.point - geo_old.r_j
    changed = int(R.RuleDependency.GEOMETRY)
    marked = bool(R.dependent_rules(rule0.dep_mask, changed))
    rule1 = R.revise_rule(rule0, events, disc.records, geo_new, changed, R.gap_feature, rule_cfg)
    states.append(("revised", R.RuleState(int(rule1.state)).name))
    x_new, e_new, _ = R.gap_feature(disc.records, geo_new)
    dh = R.gap_revision(disc.records, delta_r)
    sel = rule0.selected_mask
    gap_rev_dev = float(jnp.max(jnp.where(sel, jnp.abs((x_new - x_old) - dh), 0.0)))

    def branch(x, e, tau):
        lo, hi = iv.value_interval(x, e)
        return iv.interval_ge(lo, hi, tau)

    b_old = branch(x_old, e_old, rule0.threshold)
    b_new_old_tau = branch(x_new, e_new, rule0.threshold)
    b_new_new_tau = branch(x_new, e_new, rule1.threshold)
    n_sel = max(int(jnp.sum(sel)), 1)

    def frac(a, b, det_only=False):
        ch = sel & (a != b)
        if det_only:
            ch = ch & ~iv.is_unknown(a) & ~iv.is_unknown(b)
        return float(jnp.sum(ch)) / n_sel

    fig["correction"] = {
        "r_true": [float(v) for v in r_true],
        "r_biased": [float(v) for v in geo_old.r_j],
        "r_new": [float(v) for v in pooled.point],
        "r_new_envelope": [float(v) for v in pooled.envelope],
        "r_new_covers_truth": bool(jnp.all(jnp.abs(pooled.point - r_true) <= pooled.envelope)),
        "delta_r": [float(v) for v in delta_r],
        "pool_status": int(pooled.status),
        "changed_mask": changed,
        "rule_marked_dependent": marked,
        "gap_revision_max_dev": gap_rev_dev,
        "mean_delta_h": float(jnp.sum(jnp.where(sel, dh, 0.0)) / n_sel),
    }
    fig["frac_branch_changed"] = frac(b_old, b_new_old_tau)
    fig["frac_branch_flipped"] = frac(b_old, b_new_old_tau, det_only=True)
    fig["frac_branch_changed_refit"] = frac(b_old, b_new_new_tau)

    # the refit is withheld: not publishable from the old block, nor from a
    # registered block whose episodes have not run
    f1n, _, _ = _block_io(val, geo_new)
    rep_stale = R.validate(R.freeze_predictions(rule1, f1n), o1, block1, val_cfg)
    after_stale = R.publish(rule1, rep_stale)
    block2 = reg(cfg.n_reval, 1, 2)
    pending = R.BlockOutcomes(y=jnp.full((cfg.n_reval, 1), iv.UNKNOWN, iv.TRUTH_DTYPE),
                              status=jnp.full((cfg.n_reval, 1), int(R.SlotStatus.PENDING), jnp.int32))
    dummy = R.BlockFeatures(x=jnp.zeros((cfg.n_reval, 1), dt), x_err=jnp.zeros((cfg.n_reval, 1), dt))
    rep_pending = R.validate(R.freeze_predictions(rule1, dummy), pending, block2, val_cfg)
    after_pending = R.publish(rule1, rep_pending)
    fig["withheld"] = {
        "after_revise": R.RuleState(int(rule1.state)).name,
        "old_block_reason": R.ValidationReason(int(rep_stale.reason)).name,
        "after_old_block": R.RuleState(int(after_stale.state)).name,
        "pending_block_reason": R.ValidationReason(int(rep_pending.reason)).name,
        "after_pending_block": R.RuleState(int(after_pending.state)).name,
    }
    fig["withheld_before_new_block"] = all(
        s == R.RuleState.WITHHELD for s in (int(rule1.state), int(after_stale.state), int(after_pending.state))
    )

    reval = simulate("revalidation", cfg.n_reval)
    f2, o2, _ = _block_io(reval, geo_new)
    rep2 = R.validate(R.freeze_predictions(rule1, f2), o2, block2, val_cfg)
    rule1 = R.publish(rule1, rep2)
    states.append(("revalidated", R.RuleState(int(rule1.state)).name))
    fig["revalidation"] = _report(rep2)
    fig["rule_refit"] = _rule(rule1)
    fig["rule_old"] = _rule(rule0)
    fig["threshold_old"] = float(rule0.threshold)
    fig["threshold_new"] = float(rule1.threshold)
    published = int(rule1.state) == R.RuleState.ELIGIBLE
    fig["refit_published"] = published

    # 3. fresh episodes under the corrected body ---------------------------
    fresh = simulate("fresh", cfg.n_fresh)
    ff, fo, use_f = _block_io(fresh, geo_new)
    ffo, _, use_fo = _block_io(fresh, geo_old)
    y = iv.is_true(fo.y[:, 0]).astype(dt)
    p_naive = R.freeze_predictions(rule0, ff).p_rule[:, 0]
    if published:
        p_reval = R.freeze_predictions(rule1, ff).p_rule[:, 0]
    else:  # withheld: the harness has no rule for this context; base rate
        p_reval = jnp.broadcast_to(rule1.p_base.astype(dt), y.shape)
    p_oldbody = R.freeze_predictions(rule0, ffo).p_rule[:, 0]
    p_base = jnp.broadcast_to(rule0.p_base.astype(dt), y.shape)
    use = np.asarray(use_f & use_fo)
    keys = jax.random.split(jax.random.key(seed + 31337), 1)[0]

    def per_group(p):
        return ((p - y) ** 2)[use]

    briers = {name: per_group(p) for name, p in
              (("naive_reuse", p_naive), ("revalidated", p_reval), ("base_rate", p_base),
               ("old_rule_old_body", p_oldbody))}
    for name, v in briers.items():
        est, lo, hi = bootstrap_interval(v, keys, cfg.ci_resamples, cfg.ci_level)
        fig[f"brier_{name}"] = est
        fig[f"brier_{name}_ci"] = [lo, hi]
    est, lo, hi = bootstrap_interval(briers["naive_reuse"] - briers["revalidated"], keys, cfg.ci_resamples,
                                     cfg.ci_level)
    fig["brier_difference"] = est
    fig["brier_difference_ci"] = [lo, hi]
    fig["n_fresh_scored"] = int(use.sum())
    fig["ci_level"] = cfg.ci_level
    fig["states"] = states
    fig["n_episodes"] = cfg.n_episodes
    fig["n_rejected"] = {name: int(jnp.sum(~b.valid)) for name, b in
                         (("discovery", disc), ("validation", val), ("revalidation", reval), ("fresh", fresh))}
    tr = fresh.h_true[use]
    fig["fresh_between_thresholds"] = float(jnp.mean(
        (tr >= min(fig["threshold_old"], fig["threshold_new"])) & (tr < max(fig["threshold_old"], fig["threshold_new"]))
    ))
    fig["arrays"] = {
        "disc_x_old": np.asarray(x_old), "disc_x_new": np.asarray(x_new), "disc_y": np.asarray(disc.y),
        "disc_sel": np.asarray(sel), "disc_h_true": np.asarray(disc.h_true), "disc_disp": np.asarray(disc.disp),
        "fresh_x_new": np.asarray(ff.x[:, 0]), "fresh_y": np.asarray(fresh.y), "fresh_use": use,
        "fresh_h_true": np.asarray(fresh.h_true), "p_naive": np.asarray(p_naive), "p_reval": np.asarray(p_reval),
    }
    return fig



# --------------------------------------------------------------------------
# Study driver
# --------------------------------------------------------------------------


build = build_simulator  # the old name


BLOCK_KEYS = {"discovery": 1, "validation": 2, "revalidation": 3, "fresh": 4}


def block_simulator(sim: Simulator, seed: int = 0) -> Callable[[str, int], Block]:
    """``simulate(label, n)`` for :func:`run_protocol`: block ``label``'s
    episodes from ``fold_in(key(seed), BLOCK_KEYS[label])``."""
    root = jax.random.key(seed)

    def simulate(label: str, n: int) -> Block:
        return sim.simulate(jax.random.fold_in(root, BLOCK_KEYS[label]), n, label)

    return simulate


def run_study(n_episodes: int, backend: str = "mjx", chunk: int = 32, seed: int = 0, bias_mm: float = 12.0,
              push: PushConfig = PushConfig(), progress=None, crosscheck: int = 0, **study_kw) -> dict:
    """Build the simulator, run the protocol; timings and the optional
    MJX-vs-C-MuJoCo cross-check on ``crosscheck`` discovery episodes."""
    cfg = StudyConfig.from_total(n_episodes, bias=(0.0, 0.0, bias_mm * 1e-3), **study_kw)
    sim, r_true = build(backend, chunk, push, progress)
    t0 = time.perf_counter()
    fig = run_protocol(block_simulator(sim, seed), r_true, cfg, seed)
    fig["total_s"] = time.perf_counter() - t0
    fig["sim_s"] = sim.sim_s
    fig["n_simulated"] = sim.n_simulated
    fig["ik_first_call_s"] = sim.ik_s
    fig["backend"] = backend
    fig["chunk"] = chunk
    fig["bias_mm"] = bias_mm
    fig["push"] = dataclasses.asdict(push)
    cs = getattr(sim.backend, "compile_s", None)
    fig["compile_s"] = cs  # mjx: first call = trace + compile (or cache load) + one chunk's rollout
    steady_n = sim.n_simulated - (chunk if cs is not None else 0)
    steady_s = sim.sim_s - (cs or 0.0)
    fig["episodes_per_s"] = steady_n / steady_s if steady_n > 0 and steady_s > 0 else None
    if crosscheck and backend == "mjx":
        fig["crosscheck"] = _crosscheck(sim, seed, min(crosscheck, chunk))
    return fig


def _crosscheck(sim: Simulator, seed: int, k: int) -> dict:
    """The first discovery chunk's first ``k`` episodes in C MuJoCo vs MJX."""
    key = jax.random.fold_in(jax.random.key(seed), BLOCK_KEYS["discovery"])
    ep = sample_episodes(key, jnp.arange(sim.chunk, dtype=jnp.int32), sim.cfg, sim.chain.dtype)
    q0, q1, _ = approach_setpoints(sim.chain, ep, sim.cfg)
    qa, oa, _ = sim.backend(q0, q1, ep.c)
    cm = MujocoBackend(sim.backend.model, sim.chain, sim.cfg)
    qb, ob, _ = cm(np.asarray(q0)[:k], np.asarray(q1)[:k], np.asarray(ep.c)[:k])
    dt = sim.chain.dtype
    sub = Episodes(*(a[:k] for a in ep))
    _, ya, ha, da = measure(sim.chain, sub, jnp.asarray(qa[:k], dt), jnp.asarray(oa[:k], dt), sim.cfg)
    _, yb, hb, db = measure(sim.chain, sub, jnp.asarray(qb, dt), jnp.asarray(ob, dt), sim.cfg)
    return {
        "n": k,
        "max_abs_h_true_diff_mm": float(jnp.max(jnp.abs(ha - hb))) * 1e3,
        "max_abs_disp_diff_mm": float(jnp.max(jnp.abs(da - db))) * 1e3,
        "outcome_agreement": float(jnp.mean(ya == yb)),
    }




# --------------------------------------------------------------------------
# library: config, run, summarize, report, plot


@dataclasses.dataclass(frozen=True)
class Config:
    """The study's settings (the command-line flags)."""

    quick: bool = False
    n_episodes: int | None = None  # total, split 4:3:3:6 (512; quick 64)
    backend: str = "mjx"  # physics: "mjx" or "mujoco"
    chunk: int = 32  # episodes per compiled MJX batch
    bias_mm: float = 12.0  # bias of the believed tip offset along the tool axis
    seed: int = 0
    resamples: int = 1000  # validation bootstrap resamples
    crosscheck: int = 8  # discovery episodes re-run in C MuJoCo (mjx backend; 0 = off)


def run(config: Config = Config(), progress=None) -> C.StudyResult:
    """``run_study`` at ``config``; figures (with ``wall_s`` and ``device``)
    and, in ``arrays``, the per-event data of ``plot``. A protocol that
    stopped early has a ``stopped`` figure."""
    n = config.n_episodes or (64 if config.quick else 512)
    t0 = time.perf_counter()
    fig = run_study(n, backend=config.backend, chunk=config.chunk, seed=config.seed, bias_mm=config.bias_mm,
                    progress=progress, crosscheck=config.crosscheck, n_resamples=config.resamples)
    fig["wall_s"] = time.perf_counter() - t0
    fig["device"] = C.device_line()
    arrays = fig.pop("arrays", None) or {}
    return C.StudyResult(fig, arrays)


def summarize(result: C.StudyResult) -> dict:
    """The figures, JSON-ready (non-finite floats as None)."""
    return C.finite_json(result.figures)


def print_report(summary: dict, con=None) -> None:
    """The protocol's steps and the Brier comparison (from ``summarize``)."""
    con = con or C.console()
    fig = summary
    if "stopped" in fig:
        con.print(f"[red]stopped:[/] {fig['stopped']}")
        return
    c = fig["correction"]
    con.print(f"rule (biased body): tau = {fig['threshold_old'] * 1e3:.1f} mm, p = {fig['rule_old']['p']}; "
              f"validation {fig['validation']['reason']} (bound {fig['validation']['bound']:.3f})")
    con.print(f"correction: delta_r = {np.round(np.array(c['delta_r']) * 1e3, 2)} mm, envelope "
              f"{np.round(np.array(c['r_new_envelope']) * 1e3, 2)} mm; marked dependent {c['rule_marked_dependent']}; "
              f"max |dh - (-n^T R dr)| = {c['gap_revision_max_dev']:.2e} m")
    con.print(f"branch changed for {fig['frac_branch_changed']:.1%} of discovery sources at the old threshold "
              f"({fig['frac_branch_flipped']:.1%} flipped TRUE<->FALSE; "
              f"{fig['frac_branch_changed_refit']:.1%} vs the refit)")
    w = fig["withheld"]
    con.print(f"refit: tau = {fig['threshold_new'] * 1e3:.1f} mm, {w['after_revise']}; old block -> "
              f"{w['old_block_reason']} ({w['after_old_block']}); pending block -> {w['pending_block_reason']} "
              f"({w['after_pending_block']}); new block {fig['revalidation']['reason']} -> "
              f"{fig['rule_refit']['state']}")
    lv = int(round(100 * fig["ci_level"]))
    for name in ("naive_reuse", "revalidated", "base_rate", "old_rule_old_body"):
        lo, hi = fig[f"brier_{name}_ci"]
        con.print(f"  Brier {name:18s} {fig[f'brier_{name}']:.4f}  [{lo:.4f}, {hi:.4f}] ({lv}% group bootstrap)")
    lo, hi = fig["brier_difference_ci"]
    con.print(f"  naive - revalidated {fig['brier_difference']:.4f}  [{lo:.4f}, {hi:.4f}]  "
              f"on {fig['n_fresh_scored']} fresh episodes; {fig['fresh_between_thresholds']:.1%} have a true gap "
              f"between the thresholds")
    cs, rate = fig.get("compile_s"), fig.get("episodes_per_s")
    con.print(f"{fig['n_simulated']} episodes simulated in {fig['sim_s']:.1f} s ({fig['backend']}"
              + (f", first call incl. trace + compile {cs:.1f} s" if cs is not None else "")
              + (f", then {rate:.1f} episodes/s" if rate else "") + f"); total {fig['wall_s']:.1f} s")
    if "crosscheck" in fig:
        x = fig["crosscheck"]
        con.print(f"MJX vs C MuJoCo on {x['n']} episodes: max |dh_true| {x['max_abs_h_true_diff_mm']:.2f} mm, "
                  f"max |ddisp| {x['max_abs_disp_diff_mm']:.2f} mm, outcome agreement {x['outcome_agreement']:.0%}")



def plot(result: C.StudyResult, out: str) -> str | None:
    """revision_study.png in ``out`` (None when the protocol stopped early)."""
    fig, a = result.figures, result.arrays
    if "stopped" in fig or not a:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    mm = 1e3
    t_old, t_new = fig["threshold_old"] * mm, fig["threshold_new"] * mm
    rng = np.random.default_rng(0)
    f, ax = plt.subplots(1, 3, figsize=(16, 4.6))
    sel = a["disc_sel"]
    jit = rng.uniform(-0.04, 0.04, sel.shape)
    yd = a["disc_y"].astype(float)
    ax[0].scatter(a["disc_x_old"][sel] * mm, yd[sel] + 0.06 + jit[sel], s=14, c="C0", label="old body (biased tip)")
    ax[0].scatter(a["disc_x_new"][sel] * mm, yd[sel] - 0.06 + jit[sel], s=14, c="C1", marker="x",
                  label="new body (recomputed)")
    ax[0].axvline(t_old, color="C0", ls="--", label=f"old threshold {t_old:.1f} mm")
    ax[0].axvline(t_new, color="C1", ls="--", label=f"refit threshold {t_new:.1f} mm")
    ax[0].set_xlabel("gap feature h (mm)")
    ax[0].set_ylabel("no discernible translation (1) / translated (0)")
    ax[0].set_title("discovery events: same outcomes, features under old and new body")
    ax[0].legend(fontsize=7, loc="center right")

    use = a["fresh_use"]
    xf = a["fresh_x_new"][use] * mm
    yf = a["fresh_y"][use].astype(float)
    ax[1].scatter(xf, yf + rng.uniform(-0.04, 0.04, xf.shape), s=12, c="k", alpha=0.6, label="fresh episodes")
    o = np.argsort(xf)
    ax[1].plot(xf[o], a["p_naive"][use][o], color="C0", marker="v", ms=4, lw=0.8, drawstyle="steps-mid",
               label="old rule reused: P(no translation)")
    ax[1].plot(xf[o], a["p_reval"][use][o], color="C1", marker="^", ms=4, lw=0.8, drawstyle="steps-mid",
               label="refit + revalidated: P(no translation)")
    ax[1].axvline(t_old, color="C0", ls="--")
    ax[1].axvline(t_new, color="C1", ls="--")
    ax[1].set_xlabel("gap feature h under the corrected body (mm)")
    ax[1].set_ylabel("P(no translation) / outcome")
    ax[1].set_title("fresh episodes")
    ax[1].legend(fontsize=7, loc="center right")

    names = [("naive_reuse", "old rule\nreused"), ("revalidated", "refit +\nrevalidated"),
             ("base_rate", "base rate\n(no feature)"), ("old_rule_old_body", "old rule,\nold body")]
    est = np.array([fig[f"brier_{n}"] for n, _ in names])
    ci = np.array([fig[f"brier_{n}_ci"] for n, _ in names]).T
    ax[2].bar(range(len(names)), est, color=["C0", "C1", "0.6", "0.8"],
              yerr=np.abs(ci - est[None, :]), capsize=4)
    ax[2].set_xticks(range(len(names)), [f"{lbl}\n{v:.3f}" for (_, lbl), v in zip(names, est)])
    ax[2].set_ylabel(f"Brier score, fresh episodes ({int(round(100 * fig['ci_level']))}% group bootstrap)")
    ax[2].set_title(f"n = {fig['n_fresh_scored']} fresh episodes, bias {fig['bias_mm']:.0f} mm")
    f.suptitle(f"Revision study ({fig['backend']}, {fig['n_episodes']} episodes): body correction "
               f"delta_r = {np.round(np.array(fig['correction']['delta_r']) * mm, 1)} mm")
    f.tight_layout()
    path = os.path.join(out, "revision_study.png")
    f.savefig(path, dpi=120)
    plt.close(f)
    return path

# --------------------------------------------------------------------------
# command line


def build_parser():
    p = argparse.ArgumentParser(
        prog=NAME,
        description="Revision study on MJX push episodes: Brier of an old gap rule reused after a fingertip-offset "
        "correction vs the dependency-aware refit + revalidation (alg:revision).",
    )
    C.add_quick(p, "64 episodes (< 1 min on a 2-core CPU after the first compile)")
    C.add_output(p, NAME, plot=False)
    p.add_argument("--n-episodes", type=int, help="total episodes, split 4:3:3:6 into discovery / validation / "
                   "revalidation / fresh blocks (default 512; quick 64)")
    p.add_argument("--backend", choices=("mjx", "mujoco"), default="mjx", help="physics (default mjx)")
    p.add_argument("--chunk", type=int, default=32, help="episodes per compiled MJX batch (default 32)")
    p.add_argument("--bias-mm", type=float, default=12.0,
                   help="bias of the believed tip offset along the tool (approach) axis, mm (default 12)")
    C.add_seed(p)
    p.add_argument("--resamples", type=int, default=1000, help="validation bootstrap resamples (default 1000)")
    p.add_argument("--crosscheck", type=int, default=8,
                   help="re-run this many discovery episodes in C MuJoCo and compare (mjx backend; 0 = off)")
    C.add_cache_dir(p)
    p.add_argument("--no-plot", action="store_true")
    return p



def config_from_args(args: argparse.Namespace) -> Config:
    """The ``Config`` of parsed command-line flags."""
    return Config(quick=args.quick, n_episodes=args.n_episodes, backend=args.backend, chunk=args.chunk,
                  bias_mm=args.bias_mm, seed=args.seed, resamples=args.resamples, crosscheck=args.crosscheck)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    C.setup_cache(args.cache_dir)
    con = C.console()
    cfg = config_from_args(args)
    n = cfg.n_episodes or (64 if cfg.quick else 512)
    con.print(f"[bold]{NAME}[/] on {C.device_line()}; backend {args.backend}, {n} episodes, bias {args.bias_mm} mm")
    with C.progress(con) as prog:
        result = run(cfg, progress=prog)
    summary = summarize(result)
    print_report(summary, con)
    if not args.no_plot:
        path = plot(result, args.out)
        if path:
            con.print(f"plot -> {path}")
    if args.json:
        C.write_json(args.json, summary)
        con.print(f"figures -> {args.json}")
    return 0 if "stopped" not in summary else 1


if __name__ == "__main__":
    raise SystemExit(main())
