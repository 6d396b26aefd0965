"""Response fit J_B and direction query (eqs. method_projection,
response_parameterization, motion_query): properties on synthetic data."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from knowbody_jax.estimators import response as R
from knowbody_jax.estimators.synthetic import random_rotation, synthetic_transitions
from knowbody_jax.status import Status

T, N = 20, 48
IMG = (1280, 720)
CFG = R.ResponseConfig(image_size=IMG, holdout_folds=4)
SC = np.array(IMG, float)

# The public functions are jitted at XLA's default optimization level, whose
# LLVM pass costs ~10 s a compile on a shared 2-core CPU. Tests call them
# through an outer jit compiled at -O0 (same traced program, inner jits are
# inlined; numbers agree to rounding): ~4x faster to compile.
_O0 = {"xla_backend_optimization_level": 0}


def _fast(f, static=("config",)):
    return jax.jit(f, static_argnames=static, compiler_options=_O0)


fit = _fast(R.fit_response)
fit_masks = _fast(R.fit_response_with_masks)
query = _fast(R.direction_query)
tresp = _fast(R.translation_response)
synth = _fast(synthetic_transitions, ("n_transitions", "n_landmarks", "image_size"))


def _K(centered=False, dtype=jnp.float64):
    fx, fy = 640.0, 620.0
    cx, cy = (0.0, 0.0) if centered else (655.0, 350.0)
    return R.normalized_intrinsics(fx, fy, cx, cy, IMG[0], IMG[1], dtype=dtype)


def _data(key, R_cam, K_n, E=None, noise=0.0, out=0.0):
    E = jnp.eye(3) if E is None else E
    return synth(key, R_cam, K_n, E, noise, out, 0.0, n_transitions=T,
                                 n_landmarks=N, image_size=IMG)


def _truth(R_cam, K_n):
    return np.stack(R.response_from_camera(R_cam, K_n))


def _img_angle_deg(J_true, d, s):
    """Angle (deg, pixels) between s and the flow J_true d."""
    a = np.asarray(J_true @ d) * SC
    b = np.asarray(s) * SC
    return np.degrees(np.arctan2(abs(a[0] * b[1] - a[1] * b[0]), a @ b))


def _orth_basis(key):
    q, _ = jnp.linalg.qr(jax.random.normal(key, (3, 3)))
    return q


@pytest.fixture(scope="module")
def cam():
    k = jax.random.key(7)
    return random_rotation(k, 2.5), _K()


# --------------------------------------------------------------------------


def test_noise_free_recovers_abc_and_rows_are_scaled_rotation(getkey):
    for centered in (False, True):
        R_cam = random_rotation(getkey(), 3.0)
        K_n = _K(centered)
        m = fit(_data(getkey(), R_cam, K_n), CFG)
        assert int(m.status) == Status.SUPPORTED and int(m.rank) == 3
        est = np.stack([m.a, m.b, m.c])
        np.testing.assert_allclose(est, _truth(R_cam, K_n), atol=1e-9, rtol=0)
        # K_n^-1 [a; b; c] is the camera-from-ee rotation
        Rm = np.linalg.solve(np.asarray(K_n), est)
        np.testing.assert_allclose(Rm @ Rm.T, np.eye(3), atol=1e-9)
        assert abs(np.linalg.det(Rm) - 1) < 1e-9
        np.testing.assert_allclose(R.camera_rotation_from_response(m.a, m.b, m.c, K_n), R_cam, atol=1e-9)
        if centered:  # rows orthogonal with norms fx/W, fy/H, 1
            G = est @ est.T
            np.testing.assert_allclose(G, np.diag([(640 / 1280) ** 2, (620 / 720) ** 2, 1.0]), atol=1e-9)
        assert float(m.stats.holdout_residual_px) < 1e-6
        assert float(m.stats.excitation_condition) < 100


def test_a_second_call_with_same_shapes_compiles_nothing(cam, getkey):
    R_cam, K_n = cam
    fit(_data(getkey(), R_cam, K_n), CFG)
    n0 = fit._cache_size()
    m = fit(_data(getkey(), R_cam, K_n, noise=1.0), CFG)
    jax.block_until_ready(m)
    assert fit._cache_size() == n0


def test_planar_excitation_out_of_plane_unknown(cam, getkey):
    R_cam, K_n = cam
    Q = _orth_basis(getkey())
    P = Q[:, :2] @ Q[:, :2].T  # projector on the plane
    nrm = Q[:, 2]
    m = fit(_data(getkey(), R_cam, K_n, E=P), CFG)
    assert int(m.status) == Status.SUPPORTED and int(m.rank) == 2
    np.testing.assert_allclose(np.abs(np.asarray(m.U[:, :2]).T @ np.asarray(nrm)), 0, atol=1e-9)
    assert np.all(np.asarray(m.U[:, 2]) == 0)
    truth = _truth(R_cam, K_n)
    xi = jnp.array([0.4, 0.6])
    J_true = np.asarray(R.jacobian_at(*truth, xi))
    # in-plane translation: supported, equal to the truth
    d_in = Q[:, 0] * 0.02 + Q[:, 1] * 0.01
    tr = tresp(m, xi, d_in, CFG)
    assert int(tr.status) == Status.SUPPORTED
    np.testing.assert_allclose(tr.z_dxi, J_true @ np.asarray(d_in), atol=1e-10)
    # out of plane (pure normal, or tilted by 10 deg): unknown
    for d in (nrm * 0.02, d_in + 0.18 * jnp.linalg.norm(d_in) * nrm):
        tr = tresp(m, xi, d, CFG)
        assert int(tr.status) == Status.UNKNOWN and int(tr.reason) == R.Reason.OUT_OF_SUBSPACE
        assert np.all(np.isnan(tr.z_dxi))
    # direction query: in-plane answer that moves the point along s
    for th in np.linspace(0, 2 * np.pi, 7)[:-1]:
        s = jnp.array([np.cos(th), np.sin(th)]) / SC
        q = query(m, xi, s, jnp.eye(3), CFG)
        assert int(q.status) == Status.SUPPORTED
        assert abs(float(jnp.dot(q.d_ee, nrm))) < 1e-9
        assert _img_angle_deg(J_true, np.asarray(q.d_ee), s) < 1e-6


def test_planar_excitation_containing_the_ray_restricts_image_directions(cam, getkey):
    R_cam, K_n = cam
    xi0 = jnp.array([0.5, 0.5])
    ray = jnp.matmul(R_cam.T, jnp.linalg.solve(K_n, jnp.array([0.5, 0.5, 1.0])))
    ray = ray / jnp.linalg.norm(ray)
    other = jnp.cross(ray, jax.random.normal(getkey(), (3,)))
    other = other / jnp.linalg.norm(other)
    P = ray[:, None] * ray[None, :] + other[:, None] * other[None, :]
    m = fit(_data(getkey(), R_cam, K_n, E=P), CFG)
    assert int(m.status) == Status.SUPPORTED and int(m.rank) == 2
    J_true = np.asarray(R.jacobian_at(*_truth(R_cam, K_n), xi0))
    s_ok = jnp.asarray(J_true @ np.asarray(other))  # the only image line reachable
    q = query(m, xi0, s_ok, jnp.eye(3), CFG)
    assert int(q.status) == Status.SUPPORTED and int(q.image_rank) == 1
    assert abs(abs(float(jnp.dot(q.d_ee, other))) - 1) < 1e-9
    s_bad = jnp.array([-s_ok[1] * SC[1] / SC[0], s_ok[0] * SC[0] / SC[1]])  # perpendicular in pixels
    q = query(m, xi0, s_bad, jnp.eye(3), CFG)
    assert int(q.status) == Status.UNKNOWN and int(q.reason) == R.Reason.NOT_REACHABLE
    assert np.all(np.isnan(q.d_base))


def test_single_axis_excitation_everything_else_unknown(cam, getkey):
    R_cam, K_n = cam
    e = jax.random.normal(getkey(), (3,))
    e = e / jnp.linalg.norm(e)
    m = fit(_data(getkey(), R_cam, K_n, E=e[:, None] * e[None, :]), CFG)
    assert int(m.status) == Status.SUPPORTED and int(m.rank) == 1
    truth = _truth(R_cam, K_n)
    est = np.stack([m.a, m.b, m.c])
    np.testing.assert_allclose(est @ np.asarray(e), truth @ np.asarray(e), atol=1e-9)  # a e, b e, c e
    xi = jnp.array([0.3, 0.55])
    J_true = np.asarray(R.jacobian_at(*truth, xi))
    assert int(tresp(m, xi, 0.01 * e, CFG).status) == Status.SUPPORTED
    Q = _orth_basis(getkey())
    for v in Q.T:
        off = v - jnp.dot(v, e) * e
        if float(jnp.linalg.norm(off)) < 0.3:
            continue
        tr = tresp(m, xi, 0.01 * (e + 0.5 * off), CFG)
        assert int(tr.status) == Status.UNKNOWN and int(tr.reason) == R.Reason.OUT_OF_SUBSPACE
    s = jnp.asarray(J_true @ np.asarray(e))
    for sign in (1.0, -1.0):
        q = query(m, xi, sign * s, jnp.eye(3), CFG)
        assert int(q.status) == Status.SUPPORTED
        np.testing.assert_allclose(q.d_ee, sign * e, atol=1e-9)
    for th in (10.0, 45.0, 90.0):  # rotated image directions: not reachable
        c, sn = np.cos(np.radians(th)), np.sin(np.radians(th))
        sp = np.asarray(s) * SC
        s_rot = jnp.asarray(np.array([c * sp[0] - sn * sp[1], sn * sp[0] + c * sp[1]]) / SC)
        q = query(m, xi, s_rot, jnp.eye(3), CFG)
        assert int(q.status) == Status.UNKNOWN and int(q.reason) == R.Reason.NOT_REACHABLE


def test_query_outside_support_and_base_frame(cam, getkey):
    R_cam, K_n = cam
    m = fit(_data(getkey(), R_cam, K_n), CFG)
    s = jnp.array([1.0, 0.0]) / SC
    q = query(m, jnp.array([0.01, 0.5]), s, jnp.eye(3), CFG)  # landmarks in [0.05, 0.95]
    assert int(q.status) == Status.UNKNOWN and int(q.reason) == R.Reason.OUTSIDE_SUPPORT
    Rt = random_rotation(getkey(), 3.0)
    q = query(m, jnp.array([0.5, 0.5]), s, Rt, CFG)
    np.testing.assert_allclose(q.d_base, Rt @ q.d_ee, atol=1e-12)
    assert abs(float(jnp.linalg.norm(q.d_base)) - 1) < 1e-12
    for bad_s in (jnp.zeros(2), jnp.array([jnp.nan, 1.0])):
        q = query(m, jnp.array([0.5, 0.5]), bad_s, Rt, CFG)
        assert int(q.status) == Status.INVALID and int(q.reason) == R.Reason.INVALID_REQUEST


def test_gradients_through_fit_and_query_are_finite_and_correct(cam, getkey):
    R_cam, K_n = cam
    tr = _data(getkey(), R_cam, K_n)
    w = jax.random.normal(getkey(), (3,))
    xi = jnp.array([0.45, 0.5])
    s = jnp.array([0.6, 0.8]) / SC

    def loss_(xi_next):  # public functions, one top-level -O0 jit around them
        m = R.fit_response(tr.replace(xi_next=xi_next), CFG)
        q = R.direction_query(m, xi, s, jnp.eye(3), CFG)
        return jnp.dot(q.d_base, w) + jnp.sum(m.a * w) + jnp.sum(m.c)

    loss = jax.jit(loss_, compiler_options=_O0)
    g = jax.jit(jax.grad(loss_), compiler_options=_O0)(tr.xi_next)
    assert np.all(np.isfinite(g)) and float(jnp.max(jnp.abs(g))) > 0
    v = jax.random.normal(getkey(), tr.xi_next.shape) * tr.corr_valid[..., None].astype(jnp.float64)
    eps = 1e-7
    fd = (loss(tr.xi_next + eps * v) - loss(tr.xi_next - eps * v)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(g * v)), float(fd), rtol=1e-4)


def test_bad_input_masked_counted_and_reasoned(cam, getkey):
    R_cam, K_n = cam
    tr = _data(getkey(), R_cam, K_n)
    truth = _truth(R_cam, K_n)
    idx = np.argwhere(np.asarray(tr.corr_valid))[:12]
    xi = np.array(tr.xi)
    Z = np.array(tr.depth_next)
    for t, n in idx[:3]:
        xi[t, n, 0] = np.nan
    for t, n in idx[3:5]:
        Z[t, n] = np.inf
    for t, n in idx[5:9]:
        Z[t, n] = -0.5 if n % 2 else 0.0
    m = fit(tr.replace(xi=jnp.asarray(xi), depth_next=jnp.asarray(Z)), CFG)
    assert int(m.stats.n_masked_nonfinite) == 5
    assert int(m.stats.n_nonpositive_depth) == 4
    assert int(m.status) == Status.SUPPORTED
    np.testing.assert_allclose(np.stack([m.a, m.b, m.c]), truth, atol=1e-9)

    m = fit(tr.replace(depth_next=-jnp.abs(tr.depth_next)), CFG)
    assert int(m.status) == Status.INVALID and int(m.reason) == R.Reason.NONPOSITIVE_DEPTH
    m = fit(tr.replace(xi_next=jnp.full_like(tr.xi_next, jnp.inf)), CFG)
    assert int(m.status) == Status.INVALID and int(m.reason) == R.Reason.NONFINITE_INPUT
    assert int(m.stats.n_masked_nonfinite) == int(jnp.sum(tr.corr_valid))

    few = jnp.zeros((T,), bool).at[:2].set(True)
    m = fit(tr.replace(valid=few), CFG)
    assert int(m.status) == Status.UNKNOWN and int(m.reason) == R.Reason.TOO_FEW_TRANSITIONS
    q = query(m, jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0]), jnp.eye(3), CFG)
    assert int(q.status) == Status.UNKNOWN and int(q.reason) == R.Reason.MODEL_NOT_SUPPORTED
    assert np.all(np.isnan(q.d_base))

    rv = np.array(tr.rotvec_ee)
    rv[[1, 4, 9]] = np.radians(2.0) * np.array([0.0, 0.6, 0.8])
    d = np.array(tr.d_ee)
    d[5] = np.nan
    m = fit(tr.replace(rotvec_ee=jnp.asarray(rv), d_ee=jnp.asarray(d)), CFG)
    assert int(m.stats.n_rotation_excluded) == 3
    assert int(m.stats.n_nonfinite_motion) == 1
    assert int(m.stats.n_transitions_used) == T - 4
    np.testing.assert_allclose(np.stack([m.a, m.b, m.c]), truth, atol=1e-9)


def test_robust_fit_20pct_outliers_1px_noise_direction_error_below_1deg(getkey):
    """At the issue's episode size (30 transitions x 64 landmarks)."""
    errs = []
    for _ in range(3):
        R_cam = random_rotation(getkey(), np.radians(10.0))
        K_n = _K()
        tr = synth(getkey(), R_cam, K_n, jnp.eye(3), 1.0, 0.2, 0.0, n_transitions=30,
                                   n_landmarks=64, image_size=IMG)
        m = fit(tr, CFG)
        assert int(m.status) == Status.SUPPORTED
        assert 0.7 < float(m.stats.inlier_fraction) < 0.9
        truth = _truth(R_cam, K_n)
        for _ in range(8):
            xi = jax.random.uniform(getkey(), (2,), minval=0.25, maxval=0.75)
            th = float(jax.random.uniform(getkey(), (), maxval=2 * np.pi))
            s = jnp.array([np.cos(th), np.sin(th)]) / SC
            q = query(m, xi, s, jnp.eye(3), CFG)
            assert int(q.status) == Status.SUPPORTED
            errs.append(_img_angle_deg(np.asarray(R.jacobian_at(*truth, xi)), np.asarray(q.d_ee), s))
    assert max(errs) < 1.0 and np.median(errs) < 0.4, errs


def test_holdout_and_scale_match_the_noise(cam, getkey):
    R_cam, K_n = cam
    m = fit(_data(getkey(), R_cam, K_n, noise=1.0), CFG)
    # 1 px on both endpoints: residual components have sigma sqrt(2), |r| RMS 2
    assert 1.2 < float(m.stats.sigma_px) < 1.65
    assert 1.6 < float(m.stats.holdout_residual_px) < 2.5
    assert int(m.stats.n_holdout_transitions) == T
    assert 0 < float(m.stats.holdout_direction_error_deg) < 20


def test_earliest_eligible_transition_per_group(cam, getkey):
    R_cam, K_n = cam
    cfg = R.ResponseConfig(image_size=IMG, holdout_folds=4, earliest_per_group=True)
    tr = _data(getkey(), R_cam, K_n)
    groups = jnp.arange(T, dtype=jnp.int32) // 4  # 5 groups of 4, in time order
    rv = jnp.zeros((T, 3)).at[0].set(jnp.array([0.0, 0.0, np.radians(3.0)]))  # group 0's first is leaky
    model, masks = fit_masks(tr.replace(group=groups, rotvec_ee=rv), cfg)
    used = np.asarray(masks.used)
    assert used.sum() == T // 4 == int(model.stats.n_groups_used) == int(model.stats.n_transitions_used)
    np.testing.assert_array_equal(np.flatnonzero(used), [1, 4, 8, 12, 16])
    assert int(model.status) == Status.SUPPORTED
    np.testing.assert_allclose(np.stack([model.a, model.b, model.c]), _truth(R_cam, K_n), atol=1e-9)


def test_vmap_equals_unbatched(cam, getkey):
    R_cam, K_n = cam
    trs = [_data(getkey(), R_cam, K_n, noise=1.0, out=0.1) for _ in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *trs)
    mb = jax.vmap(lambda t: fit(t, CFG))(batch)
    for i, t in enumerate(trs):
        m = fit(t, CFG)
        for name in ("a", "b", "c", "cov_abc", "support_box"):
            np.testing.assert_allclose(getattr(mb, name)[i], getattr(m, name), rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(mb.stats.holdout_residual_px[i], m.stats.holdout_residual_px, rtol=1e-10)
        assert int(mb.status[i]) == int(m.status) and int(mb.stats.n_corr_inliers[i]) == int(m.stats.n_corr_inliers)


def test_float32_agrees_with_float64(cam, getkey):
    R_cam, K_n = cam
    tr = _data(getkey(), R_cam, K_n, noise=1.0, out=0.1)
    m64 = fit(tr, CFG)
    tr32 = jax.tree.map(lambda x: x.astype(jnp.float32) if x.dtype == jnp.float64 else x, tr)
    m32 = fit(tr32, CFG)
    assert m32.a.dtype == jnp.float32 and m32.cov_abc.dtype == jnp.float32
    assert int(m32.status) == int(m64.status) == Status.SUPPORTED
    est64 = np.stack([m64.a, m64.b, m64.c])
    est32 = np.stack([m32.a, m32.b, m32.c]).astype(float)
    assert np.max(np.abs(est32 - est64)) < 1e-3 * np.max(np.abs(est64))
    xi = jnp.array([0.5, 0.4])
    s = jnp.array([0.3, -0.9])
    q64 = query(m64, xi, s, jnp.eye(3), CFG)
    q32 = query(m32, xi.astype(jnp.float32), s.astype(jnp.float32), jnp.eye(3, dtype=jnp.float32), CFG)
    assert q32.d_base.dtype == jnp.float32
    cosang = float(jnp.dot(q64.d_base, q32.d_base.astype(jnp.float64)))
    assert np.degrees(np.arccos(min(cosang, 1.0))) < 0.05


def test_numpy_port_used_as_benchmark_baseline_agrees(cam, getkey):
    """The NumPy baseline of studies/bench_response is an independent port of
    the same algorithm: same fit on the same noisy, outlier-laden data."""
    from knowbody_jax.studies.bench_response import numpy_fit

    R_cam, K_n = cam
    for out in (0.0, 0.2):
        tr = _data(getkey(), R_cam, K_n, noise=1.0, out=out)
        m = fit(tr, CFG)
        ep = {k: np.asarray(getattr(tr, k)) for k in ("xi", "xi_next", "depth_next", "corr_valid", "d_ee",
                                                        "rotvec_ee", "valid")}
        ref = numpy_fit(ep, CFG)
        assert ref["rank"] == int(m.rank) == 3
        np.testing.assert_allclose(np.stack([m.a, m.b, m.c]), ref["abc"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(m.stats.holdout_residual_px, ref["holdout_residual_px"], rtol=1e-7)
        np.testing.assert_allclose(m.stats.holdout_direction_error_deg, ref["holdout_direction_error_deg"],
                                   rtol=1e-7)
