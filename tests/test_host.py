"""Host-side helpers shared by the harness and the queries' Python boundary."""

import json
import math

import numpy as np

from knowbody_jax._host import mat_to_quat, plain, quat_to_mat, slerp


def test_quaternion_round_trip_and_slerp_endpoints():
    rng = np.random.default_rng(0)
    for _ in range(500):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = quat_to_mat(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and abs(np.linalg.det(R) - 1) < 1e-12
        assert np.allclose(mat_to_quat(R), q, atol=1e-9)
    q0, q1 = mat_to_quat(np.eye(3)), np.array([math.cos(0.5), 0.0, 0.0, math.sin(0.5)])  # 1 rad about z
    assert np.allclose(slerp(q0, q1, 0.0), q0) and np.allclose(slerp(q0, q1, 1.0), q1)
    half = quat_to_mat(slerp(q0, q1, 0.5))
    assert abs(math.atan2(half[1, 0], half[0, 0]) - 0.5) < 1e-12


def test_plain_is_strict_json():
    out = plain({"a": np.arange(3), "b": np.float32(np.nan), "c": (np.int64(2), np.bool_(True)), 4: float("inf")})
    assert out == {"a": [0, 1, 2], "b": None, "c": [2, True], "4": None}
    json.dumps(out, allow_nan=False)


def test_one_pinhole_projection_host_jax_and_back_projection():
    """``_host.project_pinhole`` == ``geometry.project_pinhole``; ``back_project``
    inverts it at the known depth; the renderer's MuJoCo-axes projection is the
    same pinhole after the axis flip; ``geometry.slerp`` == ``_host.slerp``."""
    import jax.numpy as jnp

    from knowbody_jax import geometry as geo
    from knowbody_jax._host import back_project, project_pinhole
    from knowbody_jax.sim.render import Intrinsics, project

    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(0.2, 2.0, 50)])
    f, c = np.array([310.0, 290.0]), np.array([161.0, 88.5])
    px, z = project_pinhole(P, f, c)
    pj, zj = geo.project_pinhole(jnp.asarray(P), jnp.asarray(f), jnp.asarray(c))
    np.testing.assert_allclose(np.asarray(pj), px, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(zj), z)
    np.testing.assert_allclose(px[:, 0], f[0] * P[:, 0] / P[:, 2] + c[0], rtol=1e-12)
    np.testing.assert_allclose(back_project(px, z, f, c), P, atol=1e-12)
    # renderer: world points seen by a MuJoCo camera (columns: x right, y up, z backward)
    R_wc = quat_to_mat(rng.normal(size=4))
    p_wc = rng.normal(size=3)
    X = p_wc + (P * np.array([1.0, -1.0, -1.0])) @ R_wc.T
    K = Intrinsics(fx=f[0], fy=f[1], cx=c[0], cy=c[1], width=320, height=180)
    pr, zr = project(X, R_wc, p_wc, K)
    np.testing.assert_allclose(pr, px, atol=1e-9)
    np.testing.assert_allclose(zr, z, atol=1e-12)
    # depth 0 is finite (masked by z), never inf
    assert np.all(np.isfinite(project_pinhole(np.array([[0.1, 0.2, 0.0]]), f, c)[0]))
    for _ in range(50):
        q0, q1, t = rng.normal(size=4), rng.normal(size=4), float(rng.uniform())
        q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
        np.testing.assert_allclose(np.asarray(geo.slerp(jnp.asarray(q0), jnp.asarray(q1), t)), slerp(q0, q1, t),
                                   atol=1e-9)
