"""SE(3)/SO(3) helpers in JAX: quaternions (wxyz, MuJoCo's order), rotation
matrices, axis-angle, slerp and NaN-safe norms and angles.

All functions are unbatched over their documented trailing shapes; use
``jax.vmap`` for batches. Dtype follows the inputs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

HIGHEST = jax.lax.Precision.HIGHEST


def _eps(x) -> float:
    return float(jnp.finfo(jnp.asarray(x).dtype).eps)


def safe_norm(x, axis: int = -1, keepdims: bool = False):
    """Euclidean norm whose gradient at 0 is 0 instead of NaN (double-where)."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    tiny = jnp.finfo(sq.dtype).tiny
    pos = sq > tiny
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, jnp.ones_like(sq))), jnp.zeros_like(sq))


def angle_between(a, b):
    """Angle (rad) between vectors ``a`` and ``b`` (..., 3): atan2(|a x b|, a.b)."""
    return jnp.arctan2(safe_norm(jnp.cross(a, b)), jnp.sum(a * b, axis=-1))


def quat_to_mat(q):
    """Unit quaternion (4,) wxyz -> rotation matrix (3, 3)."""
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def mat_to_quat(R):
    """Rotation matrix (3, 3) -> unit quaternion (4,) wxyz with w >= 0.

    Branch-free: the four Shepperd candidates are formed and the best
    conditioned one is selected, so it is jit- and vmap-friendly.
    """
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
            jnp.stack([R[2, 1] - R[1, 2], 1 + m00 - m11 - m22, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
            jnp.stack([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 - m00 + m11 - m22, R[1, 2] + R[2, 1]]),
            jnp.stack([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - m00 - m11 + m22]),
        ]
    )
    diag = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22])
    q = cands[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def quat_mul(a, b):
    """Hamilton product of wxyz quaternions (4,)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q):
    return q * jnp.array([1, -1, -1, -1], q.dtype)


def axis_angle_to_mat(axis, angle):
    """Rodrigues: rotation by ``angle`` (rad, scalar) about unit ``axis`` (3,)."""
    x, y, z = axis[0], axis[1], axis[2]
    c, s = jnp.cos(angle), jnp.sin(angle)
    C = 1 - c
    return jnp.stack(
        [
            jnp.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s]),
            jnp.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s]),
            jnp.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C]),
        ]
    )


def skew(v):
    z = jnp.zeros((), v.dtype)
    return jnp.stack(
        [jnp.stack([z, -v[2], v[1]]), jnp.stack([v[2], z, -v[0]]), jnp.stack([-v[1], v[0], z])]
    )


def so3_exp(w):
    """Rotation vector (3,) -> rotation matrix (3, 3); smooth at 0."""
    th = safe_norm(w)
    small = th < 1e-4
    th_s = jnp.where(small, jnp.ones_like(th), th)
    A = jnp.where(small, 1 - th * th / 6, jnp.sin(th_s) / th_s)
    B = jnp.where(small, 0.5 - th * th / 24, (1 - jnp.cos(th_s)) / (th_s * th_s))
    K = skew(w)
    return jnp.eye(3, dtype=w.dtype) + A * K + B * (K @ K)


def so3_log(R):
    """Rotation matrix (3, 3) -> rotation vector (3,), via the quaternion
    (stable near 0 and near pi)."""
    q = mat_to_quat(R)
    v = q[1:]
    s = safe_norm(v)
    ang = 2 * jnp.arctan2(s, q[0])
    small = s < 1e-7
    scale = jnp.where(small, 2.0 / jnp.where(small, q[0], 1.0), ang / jnp.where(small, 1.0, s))
    return v * scale


def rotation_angle(R_a, R_b):
    """Geodesic angle (rad) between two rotations."""
    return safe_norm(so3_log(R_a.T @ R_b))


def slerp(q0, q1, t):
    """Spherical linear interpolation of unit wxyz quaternions, shortest arc."""
    dot = jnp.sum(q0 * q1)
    q1 = jnp.where(dot < 0, -q1, q1)
    dot = jnp.abs(dot)
    theta = jnp.arctan2(safe_norm(q1 - dot * q0), dot)  # angle between q0 and q1
    near = theta < 1e-6
    st = jnp.sin(jnp.where(near, jnp.ones_like(theta), theta))
    w0 = jnp.where(near, 1 - t, jnp.sin((1 - t) * theta) / st)
    w1 = jnp.where(near, t, jnp.sin(t * theta) / st)
    q = w0 * q0 + w1 * q1
    return q / jnp.linalg.norm(q)


def transform_point(R, p, x):
    """Apply pose (R (3,3), p (3,)) to point x (3,)."""
    return jnp.matmul(R, x, precision=HIGHEST) + p


def project_pinhole(p_cam, focal_px, principal_px, min_depth: float = 1e-9):
    """Pinhole projection of camera-frame points (..., 3), OpenCV axes (x
    right, y down, z forward), to pixels (..., 2): ``u = f_x x / z + c_x``,
    ``v = f_y y / z + c_y`` (continuous coordinates, pixel centres at index
    + 0.5). Returns (px, z). focal_px (2,) = (f_x, f_y), principal_px (2,) =
    (c_x, c_y), both in pixels of the image mode used. A depth with
    ``|z| <= min_depth`` gives a finite but meaningless pixel (mask by z).
    ``_host.project_pinhole`` is the NumPy twin."""
    z = p_cam[..., 2]
    zs = jnp.where(jnp.abs(z) > min_depth, z, jnp.ones_like(z))
    lead = (1,) * (p_cam.ndim - 1)  # explicit broadcasting (rank promotion may be an error)
    f, c = jnp.reshape(focal_px, lead + (2,)), jnp.reshape(principal_px, lead + (2,))
    return f * p_cam[..., :2] / zs[..., None] + c, z


def is_rotation(R, tol):
    """Whether R (3, 3) is a rotation: ``max |R^T R - I| <= tol`` and det > 0
    (orthonormal, so det = +1 to first order in tol). False for NaN/inf or
    overflowing entries; a traced bool, usable inside jit."""
    err = jnp.max(jnp.abs(jnp.matmul(R.T, R, precision=HIGHEST) - jnp.eye(3, dtype=R.dtype)))
    return (err <= tol) & (jnp.linalg.det(R) > 0)


def pow2_scale(top):
    """Power-of-two scale ``(s, 1/s)`` for data with max magnitude ``top`` >= 0:
    ``x * (1/s)`` is exact and within [-4, 4] for |x| <= top, and both s and
    1/s are normal numbers (XLA's CPU flushes subnormals, so dividing by a
    huge s directly would give 0). ``(1, 1)`` for top = 0. A constant under
    differentiation (stop_gradient)."""
    top = jax.lax.stop_gradient(jnp.asarray(top))
    fi = jnp.finfo(top.dtype)
    _, ex = jnp.frexp(top)
    k = jnp.clip(ex, fi.minexp + 2, fi.maxexp - 2)
    one = jnp.ones_like(top)
    return jnp.ldexp(one, k), jnp.ldexp(one, -k)


def scaled_norm(x, axis: int = -1):
    """Euclidean norm along ``axis`` without overflow or underflow of the
    squares (rescaled by a power of two near max |x|); 0 for x = 0, with a
    zero gradient there."""
    top = jnp.max(jnp.abs(x), axis=axis, keepdims=True)
    s, inv = pow2_scale(jnp.where(jnp.isfinite(top), top, jnp.zeros_like(top)))
    return jnp.squeeze(s, axis) * safe_norm(x * inv, axis=axis)
