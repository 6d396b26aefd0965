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
