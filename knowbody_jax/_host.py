"""Small host-side (NumPy, no jax) helpers shared by the harness, the
queries' Python boundary and the skills: unit-quaternion arithmetic (wxyz,
base-frame conventions of ``geometry``) and the pinhole projection. JSON-able
copies are ``knowbody_jax.wire.jsonable`` (``plain`` is its old name)."""

from __future__ import annotations

import math

import numpy as np

from knowbody_jax.wire import jsonable

__all__ = ["plain", "quat_to_mat", "mat_to_quat", "slerp", "project_pinhole", "back_project"]


#: Deprecated name of ``wire.jsonable`` with its defaults (non-finite -> null,
#: unknown objects -> repr); new code calls ``wire.jsonable``.
plain = jsonable


def quat_to_mat(q) -> np.ndarray:
    """Quaternion wxyz (4,) -> rotation matrix (3, 3), normalised first."""
    w, x, y, z = (float(v) for v in np.asarray(q, float).reshape(4))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def slerp(q0, q1, t: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions wxyz (shortest arc), unit result."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    if q0 @ q1 < 0:
        q1 = -q1
    c = float(np.clip(q0 @ q1, -1.0, 1.0))
    th = math.atan2(math.sqrt(max(0.0, 1.0 - c * c)), c)
    q = q0 + t * (q1 - q0) if th < 1e-9 else (math.sin((1 - t) * th) * q0 + math.sin(t * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)

def mat_to_quat(R) -> np.ndarray:
    """Rotation matrix -> unit quaternion wxyz (w >= 0), Shepperd's method."""
    R = np.asarray(R, float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = [1 + tr, 1 + R[0, 0] - R[1, 1] - R[2, 2], 1 - R[0, 0] + R[1, 1] - R[2, 2], 1 - R[0, 0] - R[1, 1] + R[2, 2]]
    k = int(np.argmax(c))
    if k == 0:
        q = [c[0], R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]
    elif k == 1:
        q = [R[2, 1] - R[1, 2], c[1], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]
    elif k == 2:
        q = [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], c[2], R[1, 2] + R[2, 1]]
    else:
        q = [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], c[3]]
    q = np.asarray(q) / (2.0 * math.sqrt(c[k]))
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def project_pinhole(p_cam, focal_px, principal_px, min_depth: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """NumPy twin of ``geometry.project_pinhole``: camera-frame points (..., 3)
    in OpenCV axes -> pixels (..., 2) ``f * (x, y) / z + c`` and depth z
    (...,); ``|z| <= min_depth`` gives a finite, meaningless pixel."""
    p = np.asarray(p_cam, float)
    z = p[..., 2]
    zs = np.where(np.abs(z) > min_depth, z, 1.0)
    return np.asarray(focal_px, float) * p[..., :2] / zs[..., None] + np.asarray(principal_px, float), z


def back_project(px, depth, focal_px, principal_px) -> np.ndarray:
    """Inverse of ``project_pinhole`` at a known depth: pixels (..., 2)
    (continuous coordinates) and depths z (...,) -> camera-frame points
    (..., 3), OpenCV axes: ``(x, y) = (px - c) / f * z``."""
    px, z = np.asarray(px, float), np.asarray(depth, float)
    xy = (px - np.asarray(principal_px, float)) / np.asarray(focal_px, float) * z[..., None]
    return np.concatenate([xy, z[..., None]], axis=-1)
