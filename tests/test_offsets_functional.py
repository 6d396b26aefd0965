"""Offset pooling and functional-part relations (eqs. functional_point,
relations, functional_inverse; appendix "Body Estimation")."""

import numpy as np
import jax
import jax.numpy as jnp

from knowbody_jax.estimators import functional as F
from knowbody_jax.estimators import intervals as iv
from knowbody_jax.estimators import offsets as O
from knowbody_jax.estimators.synthetic import random_rotation
from knowbody_jax.geometry import so3_exp
from knowbody_jax.status import Status

_O0 = {"xla_backend_optimization_level": 0}  # see tests/test_response.py
pool = jax.jit(O.pool_offsets, static_argnames="config", compiler_options=_O0)
point = jax.jit(F.functional_point, static_argnames="config", compiler_options=_O0)
inverse = jax.jit(F.functional_inverse, static_argnames="config", compiler_options=_O0)
rel = jax.jit(F.relations, compiler_options=_O0)


def _table():
    # 2F-85-like: tip about 144 mm closed, 130 mm fully open (FACTS), three openings
    return F.PartOffsetTable(
        openings=jnp.array([0.085, 0.0, 0.04, 0.06]),  # unsorted on purpose
        r_ee=jnp.array([[0.0, 0.0, 0.130], [0.0, 0.0, 0.144], [0.001, 0.0, 0.138], [9.0, 9.0, 9.0]]),
        envelope=jnp.array([[0.002] * 3, [0.001] * 3, [0.0015] * 3, [0.0] * 3]),
        valid=jnp.array([True, True, True, False]),
    )


# -------------------------------------------------------------------- pooling


def test_pooling_below_three_sources_is_unknown():
    p = jnp.array([[0.0, 0.0, 0.15], [0.001, 0.0, 0.151], [0.0, 0.0, 0.149], [jnp.nan, 0.0, 0.0]])
    e = jnp.full((4, 3), 0.001)
    r = pool(p[:2], e[:2], jnp.array([True, True]))
    assert int(r.status) == Status.UNKNOWN and int(r.reason) == O.Reason.TOO_FEW_SOURCES
    assert np.all(np.isnan(r.point))
    # three flagged, one of them NaN: masked, counted, still below three
    r = pool(p[1:], e[1:], jnp.array([True, True, True]))
    assert int(r.status) == Status.UNKNOWN and int(r.n_masked) == 1 and int(r.n_sources) == 2
    r = pool(p, e, jnp.array([True, True, True, True]))
    assert int(r.status) == Status.SUPPORTED and int(r.n_sources) == 3
    np.testing.assert_allclose(r.point, [0.0, 0.0, 0.15])
    r = pool(p, e.at[0, 1].set(-1.0), jnp.array([True, True, True, True]))  # negative error: masked
    assert int(r.status) == Status.UNKNOWN and int(r.n_masked) == 2


def test_pooled_point_is_the_masked_componentwise_median(getkey):
    p = jax.random.normal(getkey(), (7, 3))
    valid = jnp.array([True, False, True, True, True, False, True])
    r = pool(p, jnp.zeros((7, 3)), valid)
    np.testing.assert_allclose(r.point, np.median(np.asarray(p)[np.asarray(valid)], axis=0), atol=1e-15)
    dev = np.max(np.abs(np.asarray(p)[np.asarray(valid)] - np.asarray(r.point)), axis=0)
    np.testing.assert_allclose(r.envelope, dev, atol=1e-15)  # zero input error: disagreement only


def test_envelope_covers_the_truth_over_many_seeds(getkey):
    """Gaussian sources, stated errors = their 1-sigma; one gross outlier source
    in half the trials. Coverage of all three components jointly >= 95 %."""
    M = 1000
    for n in (3, 5):
        truth = jax.random.uniform(getkey(), (M, 3), minval=-0.1, maxval=0.1)
        sig = jax.random.uniform(getkey(), (M, n, 3), minval=0.0005, maxval=0.003)
        pts = truth[:, None, :] + sig * jax.random.normal(getkey(), (M, n, 3))
        bad = jnp.zeros((M,), bool)
        if n == 5:  # a biased source that under-states its error
            bad = jax.random.bernoulli(getkey(), 0.5, (M,))
            pts = pts.at[:, 0, :].add(jnp.where(bad[:, None], 0.05, 0.0))
        r = jax.vmap(lambda a, b: pool(a, b, jnp.ones((n,), bool)))(pts, sig)
        assert np.all(np.asarray(r.status) == Status.SUPPORTED)
        covered = np.all(np.abs(np.asarray(r.point) - np.asarray(truth)) <= np.asarray(r.envelope), axis=1)
        assert covered.mean() >= 0.95, (n, covered.mean())
        # not vacuous: without the outlier, envelopes stay within a few sigma
        # (with it, the observed disagreement widens them, by design)
        clean = ~np.asarray(bad)
        ratio = np.asarray(r.envelope)[clean] / np.asarray(sig).mean(1)[clean]
        assert np.median(ratio) < 4.0


# ----------------------------------------------------------------- functional


def test_offset_table_interpolates_and_refuses_to_extrapolate():
    tab = _table()
    off = F.offset_at(tab, 0.02)
    np.testing.assert_allclose(off.r_ee, [0.0005, 0.0, 0.141], atol=1e-15)
    np.testing.assert_allclose(off.envelope, [0.00125] * 3, atol=1e-15)
    np.testing.assert_allclose(F.offset_at(tab, 0.085).r_ee, [0.0, 0.0, 0.130], atol=1e-15)
    for g in (0.09, -0.01):
        off = F.offset_at(tab, g)
        assert int(off.status) == Status.UNKNOWN and int(off.reason) == F.Reason.OPENING_OUTSIDE_TABLE
    empty = tab.replace(valid=jnp.zeros((4,), bool))
    assert int(F.offset_at(empty, 0.04).reason) == F.Reason.EMPTY_TABLE
    assert int(F.offset_at(tab, jnp.nan).status) == Status.INVALID


def test_functional_point_and_inverse_round_trip(getkey):
    tab = _table()
    for _ in range(5):
        Rb = random_rotation(getkey(), 3.0)
        p = jax.random.normal(getkey(), (3,)) * 0.3
        g = float(jax.random.uniform(getkey(), (), maxval=0.085))
        fp = point(p, Rb, tab, g)
        r = F.offset_at(tab, g).r_ee
        np.testing.assert_allclose(fp.x, p + Rb @ r, atol=1e-14)
        back = inverse(fp.x, Rb, tab, g)
        assert int(back.status) == Status.SUPPORTED
        np.testing.assert_allclose(back.x, p, atol=1e-14)
    assert int(point(p, Rb, tab, 0.2).status) == Status.UNKNOWN
    assert int(point(p.at[0].set(jnp.inf), Rb, tab, 0.04).status) == Status.INVALID


def test_functional_point_error_box_contains_perturbed_points(getkey):
    """Perturbing p and r inside their boxes, or the orientation by at most
    rot_err, keeps x_j inside the propagated box (both parts are rigorous)."""
    tab = _table()
    Rb = random_rotation(getkey(), 3.0)
    p = jnp.array([0.4, -0.1, 0.3])
    g = 0.03
    pe = jnp.array([0.001, 0.002, 0.0005])
    rot_err = np.radians(1.0)
    off = F.offset_at(tab, g)
    fp_box = point(p, Rb, tab, g, pe, 0.0)
    fp_rot = point(p, Rb, tab, g, jnp.zeros(3), rot_err)
    for _ in range(200):
        dp = jax.random.uniform(getkey(), (3,), minval=-1, maxval=1) * pe
        dr = jax.random.uniform(getkey(), (3,), minval=-1, maxval=1) * off.envelope
        x = p + dp + Rb @ (off.r_ee + dr)
        assert np.all(np.abs(np.asarray(x - fp_box.x)) <= np.asarray(fp_box.err) + 1e-15)
        ax = jax.random.normal(getkey(), (3,))
        ang = jax.random.uniform(getkey(), (), maxval=rot_err)
        x = p + so3_exp(ax / jnp.linalg.norm(ax) * ang) @ Rb @ off.r_ee
        assert np.all(np.abs(np.asarray(x - fp_rot.x)) <= np.asarray(fp_rot.err) + 1e-15)


def test_relations_values_and_rigorous_intervals(getkey):
    for _ in range(4):
        n = jax.random.normal(getkey(), (3,))
        x_o = jax.random.normal(getkey(), (3,)) * 0.1
        x_j = x_o - jax.random.normal(getkey(), (3,)) * 0.02
        wo = jax.random.uniform(getkey(), (3,), maxval=0.002)
        wj = jax.random.uniform(getkey(), (3,), maxval=0.002)
        r = rel(x_o, wo, x_j, wj, 3.0 * n)  # n is normalized inside
        nu = np.asarray(n) / np.linalg.norm(n)
        d = np.asarray(x_o - x_j)
        np.testing.assert_allclose(r.h, nu @ d, atol=1e-15)
        np.testing.assert_allclose(r.e_perp, np.linalg.norm(d - (nu @ d) * nu), atol=1e-15)
        for _ in range(100):
            a = jax.random.uniform(getkey(), (3,), minval=-1, maxval=1) * wo
            b = jax.random.uniform(getkey(), (3,), minval=-1, maxval=1) * wj
            d2 = d + np.asarray(a - b)
            h2 = nu @ d2
            e2 = np.linalg.norm(d2 - h2 * nu)
            assert abs(h2 - float(r.h)) <= float(r.h_err) + 1e-15
            assert float(r.e_perp_lo) - 1e-15 <= e2 <= float(r.e_perp_hi) + 1e-15
    # on-axis target: e_perp = 0 with a finite interval and finite gradients
    z = jnp.array([0.0, 0.0, 1.0])
    r = rel(jnp.array([0.0, 0.0, 0.05]), jnp.full(3, 0.001), jnp.zeros(3), jnp.zeros(3), z)
    assert float(r.e_perp) == 0.0 and float(r.e_perp_lo) == 0.0 and 0 < float(r.e_perp_hi) < 0.002
    g = jax.grad(lambda x: F.relations(x, jnp.full(3, 0.001), jnp.zeros(3), jnp.zeros(3), z).e_perp)(
        jnp.array([0.0, 0.0, 0.05]))
    assert np.all(np.isfinite(g))
    bad = rel(jnp.ones(3), jnp.zeros(3), jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
    assert int(bad.status) == Status.INVALID and np.isnan(float(bad.h))


def test_gap_condition_is_three_valued():
    thr = 0.01
    assert int(F.gap_condition(0.005, 0.002, thr)) == iv.TRUE  # [0.003, 0.007] <= 0.01
    assert int(F.gap_condition(0.015, 0.002, thr)) == iv.FALSE  # [0.013, 0.017]
    assert int(F.gap_condition(0.009, 0.002, thr)) == iv.UNKNOWN  # crosses
    assert int(F.gap_condition(0.009, 0.002, thr, op="ge")) == iv.UNKNOWN
    assert int(F.gap_condition(0.02, 0.002, thr, op="gt")) == iv.TRUE
    assert int(F.gap_condition(jnp.nan, 0.002, thr)) == iv.UNKNOWN
    assert int(F.gap_condition(0.005, -1.0, thr)) == iv.UNKNOWN
    # composed with relations: a supported gap decides, a wide envelope does not
    z = jnp.array([0.0, 0.0, 1.0])
    tight = rel(jnp.array([0.0, 0.0, 0.004]), jnp.full(3, 0.0005), jnp.zeros(3), jnp.full(3, 0.0005), z)
    loose = rel(jnp.array([0.0, 0.0, 0.004]), jnp.full(3, 0.004), jnp.zeros(3), jnp.full(3, 0.004), z)
    assert int(F.gap_condition(tight.h, tight.h_err, thr)) == iv.TRUE
    assert int(F.gap_condition(loose.h, loose.h_err, thr)) == iv.UNKNOWN


def test_pooled_table_feeds_the_functional_point(getkey):
    """Pool three sources per opening, build the table, query x_j."""
    openings = jnp.array([0.0, 0.085])
    truth = jnp.array([[0.0, 0.0, 0.144], [0.0, 0.0, 0.130]])
    pts = truth[:, None, :] + 0.0005 * jax.random.normal(getkey(), (2, 3, 3))
    pooled = jax.vmap(lambda a: pool(a, jnp.full((3, 3), 0.0005), jnp.ones((3,), bool)))(pts)
    tab = F.table_from_pooled(openings, pooled)
    fp = point(jnp.zeros(3), jnp.eye(3), tab, 0.0)
    assert int(fp.status) == Status.SUPPORTED
    assert np.all(np.abs(np.asarray(fp.x - truth[0])) <= np.asarray(fp.err))
    two = jax.vmap(lambda a: pool(a[:2], jnp.full((2, 3), 0.0005), jnp.ones((2,), bool)))(pts)
    tab2 = F.table_from_pooled(openings, two)
    assert int(point(jnp.zeros(3), jnp.eye(3), tab2, 0.0).reason) == F.Reason.EMPTY_TABLE
