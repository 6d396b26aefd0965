"""Conditional rules: discovery, frozen validation, group bootstrap, revision."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from knowbody_jax.estimators import intervals as iv
from knowbody_jax.estimators import rules as R
from knowbody_jax.status import Status

G_DISC, K_EV = 12, 2  # discovery: 12 groups x 2 events (n = 24)
G_VAL, S_VAL = 10, 3  # validation block shape
DEP_GAP = R.FEATURE_DEPENDENCIES[R.Feature.GAP]
CFG = R.RuleConfig()
VCFG = R.ValidationConfig(n_resamples=400)


def _disc_events(rng, effect=0.8, err=0.02, tau=0.0, dtype=np.float64):
    """12 groups x 2 events; outcome probability 0.5 +- effect/2 across tau."""
    n = G_DISC * K_EV
    group = np.repeat(np.arange(G_DISC), K_EV)
    x = rng.normal(size=n)
    p = np.where(x >= tau, 0.5 + effect / 2, 0.5 - effect / 2)
    y = rng.random(n) < p
    t = rng.random(n)
    return R.make_events(jnp.asarray(x, dtype), jnp.full(n, err, dtype), jnp.asarray(y), group, t=jnp.asarray(t, dtype))


def _block(rng, effect=0.8, tau=0.0, err=0.02, n_groups=G_VAL, x_shift=0.0):
    x = rng.normal(size=(G_VAL, S_VAL)) + x_shift
    p = np.where(x >= tau, 0.5 + effect / 2, 0.5 - effect / 2)
    y = rng.random((G_VAL, S_VAL)) < p
    feats = R.BlockFeatures(jnp.asarray(x), jnp.full((G_VAL, S_VAL), err))
    status = np.full((G_VAL, S_VAL), int(R.SlotStatus.OBSERVED))
    status[n_groups:] = int(R.SlotStatus.PENDING)  # padding rows (unregistered)
    outcomes = R.BlockOutcomes(iv.from_bool(jnp.asarray(y)), jnp.asarray(status, jnp.int32))
    block = R.register_block(n_groups, S_VAL, margin=0.0, min_groups=5, max_groups=G_VAL, seed=7, dtype=jnp.float64)
    return feats, outcomes, block


def _np_selected(ev, context=0):
    x, e, y, g, c, t, v = (np.asarray(a) for a in (ev.x, ev.x_err, ev.y, ev.group, ev.context, ev.t, ev.valid))
    elig = v & (c == context) & ((y == iv.TRUE) | (y == iv.FALSE)) & np.isfinite(x) & np.isfinite(e) & (e >= 0)
    sel = np.zeros(len(x), bool)
    for grp in np.unique(g[elig]):
        idx = np.flatnonzero(elig & (g == grp))
        sel[idx[np.lexsort((idx, t[idx]))[0]]] = True
    return sel


# --------------------------------------------------------------------------
# Discovery
# --------------------------------------------------------------------------


def test_discovery_statistics_match_numpy(getkey):
    rng = np.random.default_rng(1)
    ev = _disc_events(rng)
    c = R.discover(ev, 0, int(R.Feature.GAP), DEP_GAP, CFG)
    assert int(c.state) == R.RuleState.CANDIDATE and int(c.reason) == R.DiscoveryReason.OK
    assert int(c.status) == Status.SUPPORTED
    sel = _np_selected(ev)
    assert np.array_equal(np.asarray(c.selected_mask), sel) and int(c.n_groups) == G_DISC
    x, e, y = np.asarray(ev.x), np.asarray(ev.x_err), np.asarray(ev.y) == iv.TRUE
    tau = float(c.threshold)
    # threshold is a midpoint of consecutive selected feature values
    xs = np.sort(x[sel])
    assert np.any(np.isclose(tau, 0.5 * (xs[:-1] + xs[1:])))
    src = sel & ((x - e >= tau) | (x + e < tau))
    assert np.array_equal(np.asarray(c.source_mask), src)
    assert np.array_equal(np.asarray(c.crossing_mask), sel & ~src)
    up = src & (x >= tau)
    dn = src & (x < tau)
    n = np.array([dn.sum(), up.sum()])
    npos = np.array([(dn & y).sum(), (up & y).sum()])
    assert np.array_equal(np.asarray(c.n), n) and np.array_equal(np.asarray(c.n_pos), npos)
    assert n.min() >= CFG.min_groups_per_side
    p = (npos + 1) / (n + 2)  # eq:rule_probability
    np.testing.assert_allclose(np.asarray(c.p), p, rtol=1e-12)
    pb = (npos.sum() + 1) / (n.sum() + 2)
    pe = np.where(up, p[1], p[0])
    np.testing.assert_allclose(float(c.brier), np.mean((pe[src] - y[src]) ** 2), rtol=1e-12)
    np.testing.assert_allclose(float(c.brier_base), np.mean((pb - y[src]) ** 2), rtol=1e-12)
    assert float(c.brier) < float(c.brier_base)
    np.testing.assert_allclose([float(c.support_lo), float(c.support_hi)], [x[src].min(), x[src].max()])
    assert np.array_equal(np.asarray(c.counterexample_mask), src & (np.abs(pe - y) > 0.5))
    assert np.array_equal(np.asarray(c.source_ids), np.where(src, np.arange(len(x)), -1))
    assert int(c.dep_mask) == DEP_GAP and float(c.effect_window_s) == 12.0


def test_earliest_eligible_event_per_group_and_context():
    rng = np.random.default_rng(2)
    ev = _disc_events(rng)
    n = ev.x.shape[0]
    # make the earliest event of groups 0-3 ineligible (unknown outcome, other context, NaN feature, invalid)
    first = [int(np.flatnonzero(np.asarray(ev.group) == gi)[np.argmin(np.asarray(ev.t)[np.asarray(ev.group) == gi])])
             for gi in range(4)]
    y = np.asarray(ev.y).copy()
    ctx = np.zeros(n, np.int32)
    x = np.asarray(ev.x).copy()
    valid = np.ones(n, bool)
    y[first[0]] = iv.UNKNOWN
    ctx[first[1]] = 5
    x[first[2]] = np.nan
    valid[first[3]] = False
    ev2 = ev.replace(y=jnp.asarray(y), context=jnp.asarray(ctx), x=jnp.asarray(x), valid=jnp.asarray(valid))
    c = R.discover(ev2, 0, 0, DEP_GAP, CFG)
    sel = np.asarray(c.selected_mask)
    assert np.array_equal(sel, _np_selected(ev2))
    assert not sel[first].any() and sel.sum() == G_DISC  # the later event of each group stands in
    # events of another context do not influence the rule
    x3 = x.copy()
    x3[first[1]] = 1e6
    c3 = R.discover(ev2.replace(x=jnp.asarray(x3)), 0, 0, DEP_GAP, CFG)
    assert float(c3.threshold) == float(c.threshold) and np.array_equal(c3.n, c.n)


def test_crossing_intervals_are_excluded():
    rng = np.random.default_rng(3)
    ev = _disc_events(rng)
    c0 = R.discover(ev, 0, 0, DEP_GAP, CFG)
    tau = float(c0.threshold)
    sel = np.asarray(c0.selected_mask)
    i = int(np.flatnonzero(sel)[np.argmin(np.abs(np.asarray(ev.x)[sel] - tau))])  # closest to tau
    err = np.asarray(ev.x_err).copy()
    err[i] = 10.0  # crosses every threshold
    c = R.discover(ev.replace(x_err=jnp.asarray(err)), 0, 0, DEP_GAP, CFG)
    assert bool(c.crossing_mask[i]) and not bool(c.source_mask[i])
    assert int(np.asarray(c.n).sum()) == int(c.n_groups) - int(np.asarray(c.crossing_mask).sum())


def test_too_few_groups_gives_no_candidate():
    rng = np.random.default_rng(4)
    ev = _disc_events(rng)
    g = np.asarray(ev.group)
    c = R.discover(ev.replace(valid=jnp.asarray(g < 3)), 0, 0, DEP_GAP, CFG)  # 3 groups
    assert int(c.state) == R.RuleState.NONE and int(c.reason) == R.DiscoveryReason.TOO_FEW_GROUPS
    assert int(c.status) == Status.UNKNOWN and np.isnan(float(c.threshold))
    # 4 groups but wide intervals leave < 2 groups on a side of every threshold
    ev4 = ev.replace(valid=jnp.asarray(g < 4), x_err=jnp.full(g.shape, 5.0))
    c4 = R.discover(ev4, 0, 0, DEP_GAP, CFG)
    assert int(c4.reason) == R.DiscoveryReason.TOO_FEW_GROUPS
    c0 = R.discover(ev.replace(valid=jnp.zeros(g.shape, bool)), 0, 0, DEP_GAP, CFG)
    assert int(c0.reason) == R.DiscoveryReason.NO_ELIGIBLE_EVENTS


def test_no_split_and_no_improvement():
    rng = np.random.default_rng(5)
    ev = _disc_events(rng)
    tied = R.discover(ev.replace(x=jnp.ones_like(ev.x)), 0, 0, DEP_GAP, CFG)
    assert int(tied.reason) == R.DiscoveryReason.NO_SPLIT and int(tied.state) == R.RuleState.NONE
    const = R.discover(ev.replace(y=jnp.full_like(ev.y, iv.FALSE)), 0, 0, DEP_GAP, CFG)
    assert int(const.reason) == R.DiscoveryReason.NO_IMPROVEMENT and int(const.state) == R.RuleState.NONE
    assert float(const.brier) >= float(const.brier_base)


def test_threshold_set_is_bounded():
    rng = np.random.default_rng(6)
    ev = _disc_events(rng)
    assert int(R.discover(ev, 0, 0, DEP_GAP, R.RuleConfig(max_thresholds=1)).n_thresholds) == 1
    # 12 groups, >= 2 a side: 9 admissible midpoints, the default keeps them all
    c = R.discover(ev, 0, 0, DEP_GAP, CFG)
    assert int(c.n_thresholds) == G_DISC - 3 <= CFG.max_thresholds


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_discovery_dtype_follows_input(dtype):
    ev = _disc_events(np.random.default_rng(7), dtype=dtype)
    c = R.discover(ev, 0, 0, DEP_GAP, CFG)
    assert c.threshold.dtype == dtype and c.p.dtype == dtype and int(c.state) == R.RuleState.CANDIDATE


# --------------------------------------------------------------------------
# Group bootstrap
# --------------------------------------------------------------------------


M_PAD = 30  # one compile for every group count


@functools.partial(jax.jit, static_argnames=("B", "level"))
def _boot(v, mask, key, B, level):
    return R.group_bootstrap(v, mask, level, key=key, n_resamples=B)


@pytest.mark.parametrize("m", [5, 12, 30])
def test_group_bootstrap_agrees_with_scipy(m, getkey):
    rng = np.random.default_rng(m)
    v = rng.gamma(1.5, 1.0, size=m) - 1.0  # skewed group aggregates
    vp = jnp.asarray(np.concatenate([v, np.full(M_PAD - m, 99.0)]))  # padded
    mask = jnp.asarray(np.arange(M_PAD) < m)
    B, level, reps = 2000, 0.9, 8
    runs = [_boot(vp, mask, getkey(), B, level) for _ in range(reps)]
    ours = np.array([float(r[0]) for r in runs])
    ref = np.array([
        stats.bootstrap((v,), np.mean, n_resamples=B, method="percentile", confidence_level=level,
                        alternative="greater", rng=np.random.default_rng(100 + r)).confidence_interval.low
        for r in range(reps)
    ])
    se = np.sqrt(ours.var(ddof=1) / reps + ref.var(ddof=1) / reps)
    assert abs(ours.mean() - ref.mean()) <= 4 * se + 1e-9, (ours.mean(), ref.mean(), se)
    # the Monte Carlo spread itself is comparable (same B)
    assert 0.3 < ours.std(ddof=1) / ref.std(ddof=1) < 3.0
    np.testing.assert_allclose(float(runs[0][1]), v.mean(), rtol=1e-12)
    assert int(runs[0][2]) == m


@functools.partial(jax.jit, static_argnames=("level",))
def _boot_variants(v, mask, u, level):
    tb = R.bootstrap_count_table(u)
    return dict(
        gather=R.group_bootstrap(v, mask, level, u=u),
        table=R.group_bootstrap(v, mask, level, table=tb),
        expanded=R.group_bootstrap(v, mask, level, u=u, expanded=True),
        empty=R.group_bootstrap(v, jnp.zeros_like(mask), level, u=u),
        counts=jnp.sum(tb, axis=2),
    )


def test_group_bootstrap_is_numpy_percentile_of_resample_means(getkey):
    m, G, B, level = 7, 10, 301, 0.95
    rng = np.random.default_rng(11)
    v = np.zeros(G)
    mask = np.zeros(G, bool)
    pos = rng.choice(G, m, replace=False)  # padded, scattered scored groups
    mask[pos] = True
    v[pos] = rng.normal(size=m)
    v[~mask] = 1e3  # padding must not leak in
    u = R.bootstrap_uniforms(getkey(), B, G, jnp.float64)
    out = _boot_variants(jnp.asarray(v), jnp.asarray(mask), u, level)
    bound, est, mm = out["gather"]
    vc = v[np.sort(pos)]  # compacted in index order
    idx = np.minimum(np.floor(np.asarray(u)[:, :m] * m).astype(int), m - 1)
    means = vc[idx].mean(axis=1)
    np.testing.assert_allclose(float(bound), np.quantile(means, 1 - level), rtol=1e-12)
    assert int(mm) == m and np.isclose(float(est), vc.mean())
    # shared count table gives the same resample means (sweep path)
    np.testing.assert_allclose(float(out["table"][0]), float(bound), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(out["counts"]), np.arange(1, G + 1)[:, None] * np.ones((1, B)))
    # expanded percentile: lower position alpha'(m) <= alpha, so a lower bound
    alpha_m = R.expanded_alpha_table(level, G)[m]
    assert alpha_m < 1 - level
    b3 = float(out["expanded"][0])
    np.testing.assert_allclose(b3, np.quantile(means, alpha_m), rtol=1e-12)
    assert b3 <= float(bound)
    nb, ne, n0 = out["empty"]
    assert np.isnan(float(nb)) and np.isnan(float(ne)) and int(n0) == 0


# --------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def strong_rule():
    return R.discover(_disc_events(np.random.default_rng(21), effect=0.9), 0, 0, DEP_GAP, CFG)


def _validate(rule, feats, outcomes, block):
    return R.validate(R.freeze_predictions(rule, feats), outcomes, block, VCFG)


def test_strong_rule_passes_and_reports(strong_rule):
    feats, outcomes, block = _block(np.random.default_rng(22), effect=0.9, tau=float(strong_rule.threshold))
    rep = _validate(strong_rule, feats, outcomes, block)
    assert bool(rep.passed) and int(rep.reason) == R.ValidationReason.OK and int(rep.status) == Status.SUPPORTED
    assert float(rep.bound) > 0 and float(rep.estimate) >= float(rep.bound)
    assert int(rep.n_groups_scored) == G_VAL and int(rep.n_slots_scored) == G_VAL * S_VAL
    assert np.isclose(float(rep.estimate), float(rep.brier_base) - float(rep.brier_rule))
    pub = R.publish(strong_rule, rep)
    assert int(pub.state) == R.RuleState.ELIGIBLE


def test_scoring_averages_within_groups_then_weights_groups_equally(strong_rule):
    feats, outcomes, block = _block(np.random.default_rng(23), effect=0.9, tau=float(strong_rule.threshold))
    st = np.asarray(outcomes.status).copy()
    st[0, 1:] = int(R.SlotStatus.REJECTED)  # group 0 keeps one scored slot
    st[1, 2] = int(R.SlotStatus.INTERRUPTED)
    out = outcomes.replace(status=jnp.asarray(st))
    frozen = R.freeze_predictions(strong_rule, feats)
    rep = R.validate(frozen, out, block, VCFG)
    y = (np.asarray(out.y) == iv.TRUE).astype(float)
    d = (np.asarray(frozen.p_base) - y) ** 2 - (np.asarray(frozen.p_rule) - y) ** 2
    scored = st == int(R.SlotStatus.OBSERVED)
    group_means = [d[g][scored[g]].mean() for g in range(G_VAL)]
    np.testing.assert_allclose(float(rep.estimate), np.mean(group_means), rtol=1e-12)
    assert not np.isclose(np.mean(group_means), d[scored].mean())  # differs from slot weighting
    assert int(rep.n_slots_consumed) == 3 and int(rep.n_slots_scored) == G_VAL * S_VAL - 3


def test_incomplete_block_fails(strong_rule):
    feats, outcomes, block = _block(np.random.default_rng(24), effect=0.9, tau=float(strong_rule.threshold))
    st = np.asarray(outcomes.status).copy()
    st[3, 2] = int(R.SlotStatus.PENDING)  # a registered slot never attempted
    rep = _validate(strong_rule, feats, outcomes.replace(status=jnp.asarray(st)), block)
    assert not bool(rep.passed) and int(rep.reason) == R.ValidationReason.INCOMPLETE_BLOCK
    assert int(rep.n_slots_pending) == 1
    # the same data complete passes: the failure is the missing slot only
    assert bool(_validate(strong_rule, feats, outcomes, block).passed)


def test_consumed_slots_are_not_replaced(strong_rule):
    """Rejected / unobserved attempts consume their slot: with most slots
    consumed, coverage fails even though every consumed slot is recorded."""
    feats, outcomes, block = _block(np.random.default_rng(25), effect=0.9, tau=float(strong_rule.threshold))
    st = np.asarray(outcomes.status).copy()
    st[:, 1:] = int(R.SlotStatus.UNOBSERVED)
    rep = _validate(strong_rule, feats, outcomes.replace(status=jnp.asarray(st)), block)
    assert int(rep.reason) == R.ValidationReason.LOW_COVERAGE and int(rep.n_slots_pending) == 0
    assert int(rep.n_slots_consumed) == 2 * G_VAL


def test_uncovered_branch_fails(strong_rule):
    tau = float(strong_rule.threshold)
    feats, outcomes, block = _block(np.random.default_rng(26), effect=0.9, tau=tau)
    x = np.abs(np.asarray(feats.x)) + tau + 0.5  # every slot above the threshold
    rep = _validate(strong_rule, feats.replace(x=jnp.asarray(x)), outcomes, block)
    assert not bool(rep.passed) and int(rep.reason) == R.ValidationReason.BRANCH_UNCOVERED
    assert int(rep.n_groups_branch[0]) == 0 and int(rep.n_groups_branch[1]) == G_VAL


def test_too_few_groups_and_wrong_block_fail(strong_rule):
    tau = float(strong_rule.threshold)
    feats, outcomes, block = _block(np.random.default_rng(27), effect=0.9, tau=tau, n_groups=4)
    rep = _validate(strong_rule, feats, outcomes, block)
    assert int(rep.reason) == R.ValidationReason.TOO_FEW_GROUPS and int(rep.n_groups_registered) == 4
    feats, outcomes, block = _block(np.random.default_rng(27), effect=0.9, tau=tau)
    stale = _validate(strong_rule, feats, outcomes, block.replace(rule_revision=jnp.asarray(3, jnp.int32)))
    assert int(stale.reason) == R.ValidationReason.STALE_BLOCK and int(stale.status) == Status.INVALID
    none = strong_rule.replace(state=jnp.asarray(R.RuleState.NONE, jnp.int32))
    assert int(_validate(none, feats, outcomes, block).reason) == R.ValidationReason.NOT_A_CANDIDATE


def test_feature_independent_outcomes_fail_with_bound_below_margin(strong_rule):
    feats, outcomes, block = _block(np.random.default_rng(28), effect=0.0)
    rep = _validate(strong_rule, feats, outcomes, block)
    assert int(rep.reason) == R.ValidationReason.BOUND_BELOW_MARGIN and not bool(rep.passed)
    assert float(rep.bound) <= 0.0
    assert int(R.publish(strong_rule, rep).state) == R.RuleState.REJECTED


def test_crossing_slots_abstain_and_nan_features_are_unknown(strong_rule):
    tau = float(strong_rule.threshold)
    feats, outcomes, block = _block(np.random.default_rng(29), effect=0.9, tau=tau)
    x = np.asarray(feats.x).copy()
    e = np.asarray(feats.x_err).copy()
    x[0, 0], e[0, 0] = tau, 0.5  # crosses
    x[1, 0] = np.nan
    fr = R.freeze_predictions(strong_rule, R.BlockFeatures(jnp.asarray(x), jnp.asarray(e)))
    assert int(fr.branch[0, 0]) == iv.UNKNOWN and int(fr.branch[1, 0]) == iv.UNKNOWN
    assert float(fr.p_rule[0, 0]) == float(fr.p_base[0, 0]) == float(strong_rule.p_base)
    rep = R.validate(fr, outcomes, block, VCFG)
    assert int(rep.n_slots_abstained) == 2


def test_batched_validation_equals_unbatched(strong_rule):
    blocks = [_block(np.random.default_rng(40 + i), effect=e, tau=float(strong_rule.threshold))
              for i, e in enumerate([0.9, 0.0, 0.5])]
    feats = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[b[0] for b in blocks])
    outs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[b[1] for b in blocks])
    blks = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[b[2] for b in blocks])
    f = jax.vmap(lambda fe, o, b: _validate(strong_rule, fe, o, b))
    batched = f(feats, outs, blks)
    for i, (fe, o, b) in enumerate(blocks):
        single = _validate(strong_rule, fe, o, b)
        for name in ("passed", "reason", "n_groups_scored", "n_groups_branch"):
            assert np.array_equal(np.asarray(getattr(batched, name))[i], np.asarray(getattr(single, name)))
        np.testing.assert_allclose(np.asarray(batched.bound)[i], float(single.bound), rtol=1e-10)


def test_batched_discovery_equals_unbatched():
    evs = [_disc_events(np.random.default_rng(50 + i), effect=e) for i, e in enumerate([0.9, 0.0, 0.5])]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *evs)
    batched = jax.vmap(lambda e: R.discover(e, 0, 0, DEP_GAP, CFG))(stacked)
    for i, e in enumerate(evs):
        single = R.discover(e, 0, 0, DEP_GAP, CFG)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_array_equal(np.asarray(b)[i], np.asarray(a))


# --------------------------------------------------------------------------
# Dependency-aware revision (eq:gap_revision, eq:dependency, alg:revision)
# --------------------------------------------------------------------------


def _rotations(rng, n):
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


R_OLD = np.array([0.0, 0.0, 0.15])
DELTA_R = np.array([0.004, -0.003, 0.02])
GEOM_ERR = np.full(3, 5e-4)


def _approach_episode(rng, n_groups, per_group):
    """Approach events whose true gap under r_true = R_OLD + DELTA_R decides
    the outcome (no translation when h_true >= 0, i.e. not reached). The
    approach runs roughly along the tool axis R_t e_z, so the biased offset
    shifts every old gap by about +2 cm (varying with the pose)."""
    n = n_groups * per_group
    Rt = _rotations(rng, n)
    nrm = Rt[:, :, 2] + 0.3 * rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    p = rng.normal(scale=0.3, size=(n, 3))
    h_true = rng.uniform(-0.03, 0.03, size=n)
    perp = np.cross(nrm, rng.normal(size=(n, 3))) * 0.01
    x_o = p + np.einsum("nab,b->na", Rt, R_OLD + DELTA_R) + nrm * h_true[:, None] + perp
    rec = R.ApproachRecords(jnp.asarray(p), jnp.asarray(Rt), jnp.asarray(x_o), jnp.asarray(nrm), jnp.full(n, 5e-4))
    y = h_true >= 0
    return rec, y, np.repeat(np.arange(n_groups), per_group)


def _events_under(rec, geom, y, group):
    h, h_err, _ = R.gap_feature(rec, geom)
    return R.make_events(h, h_err, jnp.asarray(y), group)


@pytest.fixture(scope="module")
def revision_case():
    rng = np.random.default_rng(61)
    rec, y, group = _approach_episode(rng, G_DISC, K_EV)  # same n as the other tests: one compile
    old = R.FingertipGeometry(jnp.asarray(R_OLD), jnp.asarray(GEOM_ERR))
    new = R.FingertipGeometry(jnp.asarray(R_OLD + DELTA_R), jnp.asarray(GEOM_ERR))
    ev_old = _events_under(rec, old, y, group)
    rule = R.discover(ev_old, 0, int(R.Feature.GAP), DEP_GAP, CFG)
    assert int(rule.state) == R.RuleState.CANDIDATE
    rule = rule.replace(state=jnp.asarray(R.RuleState.ELIGIBLE, jnp.int32))  # published under the old body
    revised = R.revise_rule(rule, ev_old, rec, new, int(R.RuleDependency.GEOMETRY), R.gap_feature, CFG)
    return dict(rec=rec, y=y, group=group, old=old, new=new, ev_old=ev_old, rule=rule, revised=revised)


def test_gap_revision_shift_for_every_source_event(revision_case):
    c = revision_case
    h_old, _, ok_old = R.gap_feature(c["rec"], c["old"])
    h_new, _, ok_new = R.gap_feature(c["rec"], c["new"])
    assert bool(jnp.all(ok_old)) and bool(jnp.all(ok_new))
    dh = np.asarray(R.gap_revision(c["rec"], jnp.asarray(DELTA_R)))
    # eq:gap_revision, computed independently in numpy: -n^T R_t delta_r
    want = -np.einsum("na,nab,b->n", np.asarray(c["rec"].n_approach), np.asarray(c["rec"].R_base_ee), DELTA_R)
    np.testing.assert_allclose(dh, want, rtol=1e-12, atol=1e-15)
    src = np.asarray(c["rule"].selected_mask)
    np.testing.assert_allclose((np.asarray(h_new) - np.asarray(h_old))[src], dh[src], atol=1e-12)
    assert np.ptp(dh) > 0.005  # the shift differs between events (rotations differ)


def test_correction_moves_events_across_the_threshold(revision_case):
    c = revision_case
    rule, rev = c["rule"], c["revised"]
    tau = rule.threshold
    h_old, e_old, _ = R.gap_feature(c["rec"], c["old"])
    h_new, e_new, _ = R.gap_feature(c["rec"], c["new"])
    b_old = np.asarray(iv.interval_ge(h_old - e_old, h_old + e_old, tau))
    b_new = np.asarray(iv.interval_ge(h_new - e_new, h_new + e_new, tau))
    dh = np.asarray(R.gap_revision(c["rec"], jnp.asarray(DELTA_R)))
    x = np.asarray(h_old)
    src = np.asarray(rule.source_mask)
    moved_expected = (x >= float(tau)) != (x + dh >= float(tau))
    definite = (b_old != iv.UNKNOWN) & (b_new != iv.UNKNOWN)
    assert (moved_expected & src).sum() >= 2
    assert np.array_equal((b_old != b_new)[definite], moved_expected[definite])
    # moved events sit on the wrong side of the old threshold under the new body
    y = c["y"]
    above_pred = float(rule.p[1]) > float(rule.p[0])
    wrong_naive = src & definite & (((b_new == iv.TRUE) == above_pred) != y)
    assert wrong_naive.sum() >= 2 and np.all(moved_expected[wrong_naive])
    # the refit on corrected features separates the outcomes again, near h = 0
    assert int(np.asarray(rev.counterexample_mask).sum()) == 0
    assert float(rev.brier) <= float(rule.brier) + 1e-12
    assert abs(float(rev.threshold)) < 0.01 and float(tau) - float(rev.threshold) > 0.01
    assert np.array_equal(np.asarray(rev.selected_mask), np.asarray(rule.selected_mask))  # same sources
    assert int(rev.feature) == int(rule.feature) and int(rev.context) == int(rule.context)
    assert int(rev.dep_mask) == int(rule.dep_mask)


def test_revised_rule_withheld_until_new_block_passes(revision_case):
    c = revision_case
    rev = c["revised"]
    assert int(rev.state) == R.RuleState.WITHHELD and int(rev.revision) == 1
    rng = np.random.default_rng(62)
    rec, y, _ = _approach_episode(rng, G_VAL, S_VAL)
    h, h_err, _ = R.gap_feature(rec, c["new"])
    feats = R.BlockFeatures(h.reshape(G_VAL, S_VAL), h_err.reshape(G_VAL, S_VAL))
    outcomes = R.BlockOutcomes(iv.from_bool(jnp.asarray(y.reshape(G_VAL, S_VAL))),
                               jnp.full((G_VAL, S_VAL), int(R.SlotStatus.OBSERVED), jnp.int32))
    old_block = R.register_block(G_VAL, S_VAL, seed=3, rule_revision=0, dtype=jnp.float64)
    rep_old = _validate(rev, feats, outcomes, old_block)
    assert int(rep_old.reason) == R.ValidationReason.STALE_BLOCK
    assert int(R.publish(rev, rep_old).state) == R.RuleState.WITHHELD
    new_block = R.register_block(G_VAL, S_VAL, seed=4, rule_revision=1, block_id=1, dtype=jnp.float64)
    rep = _validate(rev, feats, outcomes, new_block)
    assert bool(rep.passed), R.ValidationReason(int(rep.reason)).name
    assert int(R.publish(rev, rep).state) == R.RuleState.ELIGIBLE
    # the old rule reused unchanged under the new body predicts this block worse
    naive = c["rule"].replace(state=jnp.asarray(R.RuleState.CANDIDATE, jnp.int32))
    rep_naive = _validate(naive, feats, outcomes, old_block)
    assert float(rep_naive.brier_rule) > float(rep.brier_rule)


def test_independent_rules_stay_eligible_and_batched_revision(revision_case):
    c = revision_case
    indep = c["rule"].replace(dep_mask=jnp.asarray(R.FEATURE_DEPENDENCIES[R.Feature.GRIPPER_OPENING], jnp.int32),
                              feature=jnp.asarray(int(R.Feature.GRIPPER_OPENING), jnp.int32))
    config_only = c["rule"].replace(dep_mask=jnp.asarray(int(R.RuleDependency.CONFIGURATION), jnp.int32))
    rules = jax.tree_util.tree_map(lambda *a: jnp.stack(a), c["rule"], indep, config_only)
    changed = int(R.RuleDependency.GEOMETRY)
    assert np.array_equal(np.asarray(R.dependent_rules(rules.dep_mask, changed)), [True, False, False])
    f = jax.vmap(lambda r: R.revise_rule(r, c["ev_old"], c["rec"], c["new"], changed, R.gap_feature, CFG))
    out = f(rules)
    for i, want in enumerate([c["revised"], indep, config_only]):
        for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(out)):
            np.testing.assert_array_equal(np.asarray(b)[i], np.asarray(a))
    assert np.array_equal(np.asarray(out.state), [R.RuleState.WITHHELD, R.RuleState.ELIGIBLE, R.RuleState.ELIGIBLE])


def test_unremeasurable_sources_leave_rule_withheld(revision_case):
    c = revision_case
    bad_n = np.asarray(c["rec"].n_approach).copy()
    src = int(np.flatnonzero(np.asarray(c["rule"].selected_mask))[0])
    bad_n[src] *= 2.0  # not a unit approach direction: cannot be remeasured
    rec = c["rec"].replace(n_approach=jnp.asarray(bad_n))
    out = R.revise_rule(c["rule"], c["ev_old"], rec, c["new"], int(R.RuleDependency.GEOMETRY), R.gap_feature, CFG)
    assert int(out.state) == R.RuleState.WITHHELD and int(out.reason) == R.DiscoveryReason.NOT_REMEASURABLE
    assert float(out.threshold) == float(c["rule"].threshold)  # old numbers kept, not reused as eligible
