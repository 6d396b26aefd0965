"""Issue #16, hardening of the estimators: garbage in never comes out as
``supported``. One test per defect; each first builds the input that main
answered wrongly (quoted in the docstring), then checks the status, the
reason and that no inf/NaN point is labelled supported.

The paper's rule: a body query answers supported only inside its support D
with a validated error bound; otherwise unknown / invalid with a reason.
"""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from knowbody_jax.estimators import calibration as CAL
from knowbody_jax.estimators import functional as F
from knowbody_jax.estimators import offsets as O
from knowbody_jax.estimators import response as R
from knowbody_jax.estimators.synthetic import random_rotation, synthetic_transitions
from knowbody_jax.status import REASON_TEXT, Status, describe

_O0 = {"xla_backend_optimization_level": 0}  # see tests/test_response.py
fit = jax.jit(R.fit_response, static_argnames="config", compiler_options=_O0)
fit_masks = jax.jit(R.fit_response_with_masks, static_argnames="config", compiler_options=_O0)
query = jax.jit(R.direction_query, static_argnames="config", compiler_options=_O0)
tresp = jax.jit(R.translation_response, static_argnames="config", compiler_options=_O0)
synth = jax.jit(synthetic_transitions, static_argnames=("n_transitions", "n_landmarks", "image_size"),
                compiler_options=_O0)
pool = jax.jit(O.pool_offsets, static_argnames="config", compiler_options=_O0)
point = jax.jit(F.functional_point, static_argnames="config", compiler_options=_O0)
inverse = jax.jit(F.functional_inverse, static_argnames="config", compiler_options=_O0)
rel = jax.jit(F.relations, compiler_options=_O0)

T, N = 20, 48
IMG = (1280, 720)
CFG = R.ResponseConfig(image_size=IMG, holdout_folds=4)


def _noise_transitions(key, T=T, N=N):
    """Pure noise: before/after points, depths and motions all independent."""
    k = jax.random.split(key, 4)
    return R.Transitions(
        xi=jax.random.uniform(k[0], (T, N, 2)), xi_next=jax.random.uniform(k[1], (T, N, 2)),
        depth_next=jax.random.uniform(k[2], (T, N), minval=0.3, maxval=1.0), corr_valid=jnp.ones((T, N), bool),
        d_ee=0.02 * jax.random.normal(k[3], (T, 3)), rotvec_ee=jnp.zeros((T, 3)),
        group=jnp.arange(T, dtype=jnp.int32), valid=jnp.ones((T,), bool))


def _good_model(key, noise=1.0):
    R_cam = random_rotation(key, 2.5)
    K_n = R.normalized_intrinsics(640.0, 620.0, 655.0, 350.0, IMG[0], IMG[1], dtype=jnp.float64)
    tr = synth(jax.random.fold_in(key, 1), R_cam, K_n, jnp.eye(3), noise, 0.2, 0.0, n_transitions=T,
               n_landmarks=N, image_size=IMG)
    return tr, fit(tr, CFG)


def _table(G=3):
    return F.PartOffsetTable(
        openings=jnp.array([0.0, 0.04, 0.085])[:G], r_ee=jnp.array([[0.0, 0.0, 0.144], [0.001, 0.0, 0.138],
                                                                   [0.0, 0.0, 0.130]])[:G],
        envelope=jnp.full((3, 3), 0.001)[:G], valid=jnp.ones((3,), bool)[:G])


def test_reason_texts_are_described():
    for enum_cls in (R.Reason, O.Reason, F.Reason, CAL.Reason):
        for member in enum_cls:
            text = describe(enum_cls, member)
            assert text.startswith(member.name.lower().replace("_", " "))
            if member.name in REASON_TEXT:
                assert text.endswith(REASON_TEXT[member.name])
    assert describe(R.Reason, 999) == "unrecognised reason code 999"


# ------------------------------------------------------------------ response


def test_response_fit_on_pure_noise_is_not_supported(getkey):
    """main: SUPPORTED with an 89-104 deg holdout direction error."""
    m = fit(_noise_transitions(getkey()), CFG)
    hold = float(m.stats.holdout_direction_error_deg)
    assert hold > CFG.max_holdout_direction_error_deg  # the garbage really scores badly
    assert float(m.stats.inlier_fraction) >= CFG.min_inlier_fraction  # the older checks pass it
    assert int(m.status) == Status.UNKNOWN and int(m.reason) == R.Reason.HOLDOUT_ERROR_EXCEEDS_BOUND
    q = query(m, jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0]), jnp.eye(3), CFG)
    assert int(q.status) == Status.UNKNOWN and int(q.reason) == R.Reason.MODEL_NOT_SUPPORTED
    assert np.all(np.isnan(q.d_base))
    # the default bound keeps real fits (1 px and 4 px noise, 20 % outliers);
    # the bound is the config field: a tighter one refuses the 4 px fit
    for noise in (1.0, 4.0):
        _, good = _good_model(getkey(), noise)
        assert int(good.status) == Status.SUPPORTED, R.Reason(int(good.reason)).name
        assert 0 < float(good.stats.holdout_direction_error_deg) < CFG.max_holdout_direction_error_deg
    tr, good = _good_model(getkey(), 4.0)
    tight = R.ResponseConfig(image_size=IMG, holdout_folds=4,
                             max_holdout_direction_error_deg=0.5 * float(good.stats.holdout_direction_error_deg))
    m = fit(tr, tight)
    assert int(m.status) == Status.UNKNOWN and int(m.reason) == R.Reason.HOLDOUT_ERROR_EXCEEDS_BOUND
    # holdouts off: the bound is not applied (the caller's choice, documented)
    assert int(fit(_noise_transitions(getkey()), R.ResponseConfig(image_size=IMG, holdout_folds=0)).status) == 0


def test_a_100_m_motion_record_is_excluded_not_fitted(getkey):
    """main: one transition whose recorded d_ee is 100 m (a unit mix-up)
    dominated the motion-balanced fit: (a, b, c) off by ~0.8 (unit-scale
    entries), SUPPORTED."""
    tr, good = _good_model(getkey())
    bad = tr.replace(d_ee=tr.d_ee.at[0].set(100.0))
    loose = R.ResponseConfig(image_size=IMG, holdout_folds=4, max_translation_m=1e3)  # main's behaviour
    m = fit(bad, loose)
    assert np.abs(np.stack([m.a, m.b, m.c]) - np.stack([good.a, good.b, good.c])).max() > 0.1
    m = fit(bad, CFG)  # max_translation_m = 10 m: excluded and counted, the rest fits
    assert int(m.status) == Status.SUPPORTED and int(m.stats.n_nonfinite_motion) == 1
    assert int(m.stats.n_transitions_used) == int(good.stats.n_transitions_used) - 1
    np.testing.assert_allclose(np.stack([m.a, m.b, m.c]), np.stack([good.a, good.b, good.c]), atol=0.02)


def test_out_of_range_correspondences_are_masked_not_overflowed(getkey):
    """main (float32): five correspondences at u' = 1e20 (a tracker glitch)
    or Z' = 1e-20 overflowed the pixel arithmetic and the whole fit was
    INVALID (FIT_NONFINITE); in float64 the same happened at 1e200."""
    R_cam = random_rotation(getkey(), 2.5).astype(jnp.float32)
    K_n = R.normalized_intrinsics(640.0, 620.0, 655.0, 350.0, IMG[0], IMG[1], dtype=jnp.float32)
    tr = synth(getkey(), R_cam, K_n, jnp.eye(3, dtype=jnp.float32), 1.0, 0.2, 0.0, n_transitions=T,
               n_landmarks=N, image_size=IMG)
    truth = np.stack(R.response_from_camera(R_cam, K_n))
    clean = fit(tr, CFG)
    assert int(clean.status) == Status.SUPPORTED
    for bad in (tr.replace(xi_next=tr.xi_next.at[0, :5, 0].set(1e20)),
                tr.replace(depth_next=tr.depth_next.at[0, :5].set(1e-20))):
        m = fit(bad, CFG)
        assert int(m.status) == Status.SUPPORTED and int(m.stats.n_masked_nonfinite) == 5
        np.testing.assert_allclose(np.stack([m.a, m.b, m.c]), truth, atol=0.03)
    # every correspondence out of range: invalid, and the reason says so
    m = fit(tr.replace(xi=tr.xi * 1e20), CFG)
    assert int(m.status) == Status.INVALID and int(m.reason) == R.Reason.OVERFLOW
    m = fit(tr.replace(xi=tr.xi.at[0, 0, 0].set(jnp.nan) * 1e20), CFG)  # one NaN among them
    assert int(m.status) == Status.INVALID and int(m.reason) == R.Reason.NONFINITE_INPUT


def test_holdouts_that_cannot_be_scored_are_not_a_validation(getkey):
    """3 transitions, rank 3, leave-one-out: every training fold has 2
    transitions (singular), so no holdout value exists (main: SUPPORTED)."""
    tr, _ = _good_model(getkey(), 0.0)
    few = jnp.zeros((T,), bool).at[:3].set(True)
    m = fit(tr.replace(valid=few), R.ResponseConfig(image_size=IMG, holdout_folds=T))
    assert int(m.rank) == 3 and int(m.stats.n_holdout_transitions) == 0
    assert int(m.status) == Status.UNKNOWN and int(m.reason) == R.Reason.HOLDOUT_UNAVAILABLE


def test_direction_query_refuses_a_non_rotation_R_t(getkey):
    """main: R_t = 10 I gave a "unit" direction of length 10 (1000 for 1000 I),
    SUPPORTED; a reflection flipped the direction silently."""
    _, m = _good_model(getkey())
    xi, s = jnp.array([0.5, 0.5]), jnp.array([1.0, 0.3]) / jnp.asarray(IMG, jnp.float64)
    Rt = random_rotation(getkey(), 3.0)
    ok = query(m, xi, s, Rt, CFG)
    assert int(ok.status) == Status.SUPPORTED
    assert abs(float(jnp.linalg.norm(ok.d_base)) - 1) < 1e-12
    bad = jnp.stack([10 * jnp.eye(3), 1000 * jnp.eye(3), jax.random.normal(getkey(), (3, 3)),
                     Rt @ jnp.diag(jnp.array([1.0, 1.0, -1.0])), 1.01 * Rt, jnp.zeros((3, 3))])
    # inside jit and vmap: a status, never an exception
    out = jax.jit(jax.vmap(lambda r: R.direction_query(m, xi, s, r, CFG)), compiler_options=_O0)(bad)
    assert np.all(np.asarray(out.status) == Status.INVALID)
    assert np.all(np.asarray(out.reason) == R.Reason.NOT_A_ROTATION)
    assert np.all(np.isnan(np.asarray(out.d_base))) and np.all(np.isnan(np.asarray(out.d_ee)))
    # within rotation_tol (float32 rounding of a rotation) is still a rotation
    r32 = Rt.astype(jnp.float32).astype(jnp.float64)
    assert int(query(m, xi, s, r32, CFG).status) == Status.SUPPORTED
    assert "orthonormal" in describe(R.Reason, R.Reason.NOT_A_ROTATION)


def test_queries_with_huge_finite_inputs_do_not_overflow(getkey):
    """main: s = 1e300 (a valid direction) overflowed in the reach test:
    unknown / NOT_REACHABLE for a well-posed query; d = (1e308, -1e308, 1e308)
    overflowed |d|, so the subspace test was NaN: unknown / OUT_OF_SUBSPACE
    instead of saying that J d is not representable."""
    _, m = _good_model(getkey())
    xi = jnp.array([0.5, 0.5])
    s = jnp.array([1.0, 0.3]) / jnp.asarray(IMG, jnp.float64)
    ref = query(m, xi, s, jnp.eye(3), CFG)
    big = query(m, xi, 1e300 * s, jnp.eye(3), CFG)
    assert int(big.status) == Status.SUPPORTED
    np.testing.assert_allclose(big.d_ee, ref.d_ee, atol=1e-12)
    d = jnp.array([0.01, -0.02, 0.015])
    t_ref = tresp(m, xi, d, CFG)
    t_big = tresp(m, xi, 1e10 * d, CFG)  # large but representable: exact scaling
    assert int(t_big.status) == Status.SUPPORTED
    np.testing.assert_allclose(t_big.z_dxi, 1e10 * np.asarray(t_ref.z_dxi), rtol=1e-12)
    t_ovf = tresp(m, xi, jnp.array([1e308, -1e308, 1e308]), CFG)  # J d is not representable
    assert int(t_ovf.status) == Status.INVALID and int(t_ovf.reason) == R.Reason.OVERFLOW
    assert np.all(np.isnan(t_ovf.z_dxi))


def test_empty_response_inputs_answer_instead_of_raising(getkey):
    """main: T = 0 raised "zero-size array to reduction operation max";
    N = 0 raised a gather slice-size error from inside JAX."""
    tr = _noise_transitions(getkey(), T=4, N=8)
    empty_T = jax.tree.map(lambda x: x[:0], tr)
    empty_N = tr.replace(xi=tr.xi[:, :0], xi_next=tr.xi_next[:, :0], depth_next=tr.depth_next[:, :0],
                         corr_valid=tr.corr_valid[:, :0])
    for e in (empty_T, empty_N):
        m, masks = fit_masks(e, CFG)
        assert int(m.status) == Status.INVALID and int(m.reason) == R.Reason.EMPTY_INPUT
        assert masks.used.shape == e.valid.shape and masks.inlier.shape == e.corr_valid.shape
        q = query(m, jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0]), jnp.eye(3), CFG)
        assert int(q.status) == Status.UNKNOWN and int(q.reason) == R.Reason.MODEL_NOT_SUPPORTED
    # wrong static shapes still raise at trace time, naming the expected shape
    with pytest.raises(ValueError, match=r"d_ee must be \(4, 3\)"):
        fit(tr.replace(d_ee=tr.d_ee[:, :2]), CFG)
    with pytest.raises(ValueError, match=r"R_t \(3, 3\)"):
        query(m, jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0]), jnp.eye(2), CFG)


# ------------------------------------------------------------------- pooling


def test_pooling_huge_values_never_gives_an_inf_point():
    """main: sources at 1e308 and -1e308 pooled to an inf point with a 1e308
    envelope, SUPPORTED (the median's sum and |p - m| overflowed)."""
    e = jnp.zeros((3, 3))
    p = jnp.array([[1.7e308, 0.0, 0.0], [1.6e308, 1.0, 0.0], [1.7e308, 2.0, 0.0]])
    r = pool(p, e, jnp.ones((3,), bool))  # median of two 1.7e308 values: the sum overflows
    assert int(r.status) == Status.SUPPORTED
    np.testing.assert_allclose(r.point, [1.7e308, 1.0, 0.0], rtol=1e-15)
    np.testing.assert_allclose(r.envelope, [0.1e308, 1.0, 0.0], rtol=1e-12)
    # float32: values whose squares (and sums) overflow, exact result
    p32 = jnp.array([[3e38, 1e20, -1e20], [3e38, 2e20, -3e20], [2e38, 3e20, -2e20]], jnp.float32)
    r = pool(p32, jnp.full((3, 3), 1e19, jnp.float32), jnp.ones((3,), bool))
    assert int(r.status) == Status.SUPPORTED and r.point.dtype == jnp.float32
    np.testing.assert_allclose(r.point, np.array([3e38, 2e20, -2e20], np.float32), rtol=1e-6)
    assert np.all(np.isfinite(r.envelope))
    # the disagreement itself is not representable: invalid, NaN, not inf
    p = jnp.array([[1e308, 0.0, 0.0], [-1e308, 0.0, 0.0], [1e308, 0.0, 0.0]])
    r = pool(p, e, jnp.ones((3,), bool))
    assert int(r.status) == Status.INVALID and int(r.reason) == O.Reason.OVERFLOW
    assert np.all(np.isnan(r.point)) and np.all(np.isnan(r.envelope))
    # ordinary values are unchanged by the rescaling (exact powers of two)
    p = jnp.array([[0.001, 0.0, 0.15], [0.0, 0.002, 0.149], [-0.001, 0.0, 0.151]])
    r = pool(p, jnp.full((3, 3), 0.0005), jnp.ones((3,), bool))
    np.testing.assert_array_equal(r.point, np.median(np.asarray(p), axis=0))


def test_pooling_zero_sources_answers_instead_of_raising():
    """main: n = 0 raised IndexError from inside JAX."""
    r = pool(jnp.zeros((0, 3)), jnp.zeros((0, 3)), jnp.zeros((0,), bool))
    assert int(r.status) == Status.UNKNOWN and int(r.reason) == O.Reason.EMPTY_INPUT
    assert int(r.n_sources) == 0 and np.all(np.isnan(r.point))
    with pytest.raises(ValueError, match=r"points \(n, 3\)"):
        pool(jnp.zeros((3, 2)), jnp.zeros((3, 2)), jnp.ones((3,), bool))


# ---------------------------------------------------------------- functional


def test_functional_point_refuses_a_non_rotation(getkey):
    """main: R_base_ee = 10 I scaled the offset tenfold, SUPPORTED."""
    tab = _table()
    p = jnp.array([0.3, 0.1, 0.4])
    Rb = random_rotation(getkey(), 3.0)
    assert int(point(p, Rb, tab, 0.04).status) == Status.SUPPORTED
    for bad in (10 * jnp.eye(3), jax.random.normal(getkey(), (3, 3)), Rb @ jnp.diag(jnp.array([-1.0, 1.0, 1.0]))):
        for f in (point, inverse):
            r = f(p, bad, tab, 0.04)
            assert int(r.status) == Status.INVALID and int(r.reason) == F.Reason.NOT_A_ROTATION
            assert np.all(np.isnan(r.x))
    # NaN input keeps its own reason (first in priority)
    assert int(point(p, Rb.at[0, 0].set(jnp.nan), tab, 0.04).reason) == F.Reason.INVALID_INPUT


def test_relations_are_scale_free_and_overflow_is_invalid():
    """main: an approach direction n = (0, 0, 1e200) overflowed |n| to inf, so
    n / |n| = 0 and h = 0 was SUPPORTED for a 0.1 m gap; a 1e200 m offset gave
    e_perp = inf, SUPPORTED (|delta|^2 overflowed); points at +-1e308 gave
    an inf gap, SUPPORTED."""
    x_o, x_j, z = jnp.array([0.02, 0.0, 0.1]), jnp.array([0.0, 0.0, 0.0]), jnp.zeros(3)
    ref = rel(x_o, z, x_j, z, jnp.array([0.0, 0.0, 1.0]))
    for scale in (1e200, 1e-200):
        r = rel(x_o, z, x_j, z, jnp.array([0.0, 0.0, scale]))
        assert int(r.status) == Status.SUPPORTED
        np.testing.assert_allclose([r.h, r.e_perp], [ref.h, ref.e_perp], rtol=1e-15)
    np.testing.assert_allclose([ref.h, ref.e_perp], [0.1, 0.02], rtol=1e-15)
    r = rel(jnp.array([1e200, 0.0, 0.0]), z, x_j, z, jnp.array([0.0, 0.0, 1.0]))  # |delta|^2 overflows
    assert int(r.status) == Status.SUPPORTED and float(r.e_perp) == 1e200
    r = rel(jnp.array([1e308, 0.0, 0.0]), z, jnp.array([-1e308, 0.0, 0.0]), z, jnp.array([1.0, 0.0, 0.0]))
    assert int(r.status) == Status.INVALID and int(r.reason) == F.Reason.OVERFLOW
    assert np.isnan(float(r.h))


def test_empty_offset_table_answers_instead_of_raising(getkey):
    """main: G = 0 raised IndexError from inside JAX (offset_at,
    functional_point, functional_inverse)."""
    empty = _table(0)
    off = F.offset_at(empty, 0.04)
    assert int(off.status) == Status.UNKNOWN and int(off.reason) == F.Reason.EMPTY_INPUT
    Rb = random_rotation(getkey(), 3.0)
    for f in (point, inverse):
        r = f(jnp.zeros(3), Rb, empty, 0.04)
        assert int(r.status) == Status.UNKNOWN and int(r.reason) == F.Reason.EMPTY_INPUT
        assert np.all(np.isnan(r.x))
    # all entries flagged off is still the old EMPTY_TABLE (a table, no valid entry)
    off = F.offset_at(_table().replace(valid=jnp.zeros((3,), bool)), 0.04)
    assert int(off.reason) == F.Reason.EMPTY_TABLE
    with pytest.raises(ValueError, match=r"r_ee \(G, 3\)"):
        F.offset_at(_table().replace(r_ee=jnp.zeros((3, 2))), 0.04)


# --------------------------------------------------------------- calibration


@pytest.fixture(scope="module")
def chain():
    from knowbody_jax.kinematics import Chain
    from knowbody_jax.sim.assets import load_model

    return Chain.from_mjmodel(load_model(), dtype=jnp.float64)


def test_mount_calibration_empty_one_view_and_non_rotation(chain):
    """main: V = 0 raised IndexError and a single view raised "argmin of an
    empty sequence" from inside JAX; N = 0 ran the optimizer on nothing; a
    nominal mount of 10 I was optimized as if it were a rotation."""
    cal = jax.jit(CAL.calibrate_mount, static_argnames=("config", "site"), compiler_options=_O0)
    f0, pp = jnp.array([640.0, 640.0]), jnp.array([640.0, 360.0])
    R0, p0 = jnp.eye(3), jnp.array([0.05, 0.0, 0.05])
    for V, N in ((0, 8), (3, 0), (0, 0)):
        out = cal(chain, jnp.zeros((V, chain.nq)), jnp.zeros((V, N, 2)), jnp.zeros((V, N), bool), R0, p0, f0, pp)
        assert int(out.status) == Status.INVALID and int(out.reason) == CAL.Reason.EMPTY_INPUT
        assert out.landmarks_base.shape == (N, 3) and out.landmark_used.shape == (N,)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(out))
    q1 = jnp.zeros((1, chain.nq))
    px1 = jnp.tile(jnp.array([[600.0, 300.0]]), (4, 1))[None]
    v1 = jnp.ones((1, 4), bool)
    out = cal(chain, q1, px1, v1, R0, p0, f0, pp)  # one view: answered, too few views
    assert int(out.status) == Status.UNKNOWN and int(out.reason) == CAL.Reason.TOO_FEW_VIEWS
    out = cal(chain, q1, px1, v1, 10 * R0, p0, f0, pp)  # same shapes: no new compile
    assert int(out.status) == Status.INVALID and int(out.reason) == CAL.Reason.NOT_A_ROTATION
    out = cal(chain, q1, px1, v1, R0, p0, jnp.array([640.0, jnp.nan]), pp)
    assert int(out.status) == Status.INVALID and int(out.reason) == CAL.Reason.NON_FINITE_INPUT
    out = cal(chain, q1, px1, v1, R0, p0, jnp.array([640.0, -640.0]), pp)
    assert int(out.status) == Status.INVALID and int(out.reason) == CAL.Reason.NONPOSITIVE_FOCAL
    with pytest.raises(ValueError, match=r"R_flange_cam0 \(3, 3\)"):
        cal(chain, q1, px1, v1, jnp.eye(2), p0, f0, pp)


# ------------------------------------------------------------ shared checks


def test_rotation_check_and_scale_aware_norm():
    from knowbody_jax.geometry import is_rotation, pow2_scale, scaled_norm

    Rt = random_rotation(jax.random.key(3), 3.0)
    assert bool(is_rotation(Rt, 1e-3)) and bool(is_rotation(Rt.astype(jnp.float32), 1e-3))
    for bad in (10 * Rt, -Rt, Rt.at[0, 0].add(0.01), Rt.at[1, 2].set(jnp.nan), jnp.full((3, 3), 1e200)):
        assert not bool(is_rotation(bad, 1e-3))
    for x, want in (([3.0, 4.0, 0.0], 5.0), ([3e200, 4e200, 0.0], 5e200), ([3e-200, -4e-200, 0.0], 5e-200),
                    ([1.7e308, 0.0, 0.0], 1.7e308)):
        np.testing.assert_allclose(float(scaled_norm(jnp.array(x))), want, rtol=1e-15)
    assert not np.isfinite(float(jnp.linalg.norm(jnp.array([3e200, 4e200, 0.0]))))  # the naive norm overflows
    assert float(scaled_norm(jnp.zeros(3))) == 0
    np.testing.assert_array_equal(jax.grad(lambda v: scaled_norm(v))(jnp.zeros(3)), np.zeros(3))
    s, inv = pow2_scale(jnp.asarray(1.7e308))
    assert np.isfinite(float(s)) and float(inv) > 0 and float(s) * float(inv) == 1.0
    assert 1 <= 1.7e308 * float(inv) < 4
