"""Synthetic observation-motion pairs for the response fit (pure JAX).

A pinhole wrist camera (OpenCV frame: x right, y down, z forward) rigidly
mounted with rotation ``R_cam_ee``; normalized intrinsics ``K_n`` (see
``response.normalized_intrinsics``). Each transition draws fresh landmarks
uniformly in the image (inside ``margin``) at depths in ``depth_range``,
translates the end effector by ``d_ee`` (direction ``excitation @ g`` with
g ~ N(0, I), length uniform in ``step_range``), optionally rotates it by a
small ``rotvec_ee`` (rotation leakage), and projects again. Pixel noise
(N(0, noise_px) on every coordinate of xi and xi'), and gross outliers
(xi' replaced by a uniform image point with probability
``outlier_fraction``) follow. Truth: ``response_from_camera(R_cam_ee, K_n)``.

Sizes are static; noise, outlier fraction, leakage and the excitation
matrix are traced, so a study can vmap over them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from knowbody_jax.estimators.response import Transitions
from knowbody_jax.geometry import so3_exp

_HI = jax.lax.Precision.HIGHEST


def random_rotation(key, max_angle_rad, dtype=None):
    """Rotation about a uniform random axis by a uniform angle in [0, max]."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    k1, k2 = jax.random.split(key)
    axis = jax.random.normal(k1, (3,), dtype)
    axis = axis / jnp.linalg.norm(axis)
    ang = jax.random.uniform(k2, (), dtype) * jnp.asarray(max_angle_rad, dtype)
    return so3_exp(axis * ang)


@functools.partial(
    jax.jit,
    static_argnames=("n_transitions", "n_landmarks", "image_size", "depth_range",
                     "step_range", "margin"),
)
def synthetic_transitions(key, R_cam_ee, K_n, excitation, noise_px=0.0, outlier_fraction=0.0,
                          rotation_leak_rad=0.0, *, n_transitions=30, n_landmarks=64,
                          image_size=(1280, 720), depth_range=(0.4, 1.2),
                          step_range=(0.01, 0.03), margin=0.05) -> Transitions:
    """One synthetic episode: Transitions with T = n_transitions, N = n_landmarks.

    Args:
      key: PRNG key.
      R_cam_ee: (3, 3) camera-from-end-effector rotation; its dtype is used.
      K_n: (3, 3) normalized intrinsics.
      excitation: (3, 3) motion directions are ``excitation @ g``: identity =
        full 3D, a rank-2 projector = planar, ``e e^T`` = single axis.
      noise_px, outlier_fraction, rotation_leak_rad: scalars (traceable).
    """
    dtype = R_cam_ee.dtype
    T, N = n_transitions, n_landmarks
    W, H = image_size
    scale = jnp.asarray([W, H], dtype)
    ks = jax.random.split(key, 9)
    lo, hi = margin, 1 - margin
    xi = jax.random.uniform(ks[0], (T, N, 2), dtype, lo, hi)
    Z = jax.random.uniform(ks[1], (T, N), dtype, depth_range[0], depth_range[1])
    x = (xi[..., 0] - K_n[0, 2]) / K_n[0, 0]
    y = (xi[..., 1] - K_n[1, 2]) / K_n[1, 1]
    P = jnp.stack([x * Z, y * Z, Z], -1)  # (T, N, 3) camera frame, before
    g = jax.random.normal(ks[2], (T, 3), dtype)
    dirs = jnp.matmul(g, excitation.astype(dtype).T, precision=_HI)
    dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    mag = jax.random.uniform(ks[3], (T, 1), dtype, step_range[0], step_range[1])
    d_ee = dirs * mag
    ax = jax.random.normal(ks[4], (T, 3), dtype)
    ax = ax / jnp.linalg.norm(ax, axis=-1, keepdims=True)
    ang = jax.random.uniform(ks[5], (T, 1), dtype) * jnp.asarray(rotation_leak_rad, dtype)
    rotvec = ax * ang
    t_cam = jnp.matmul(d_ee, R_cam_ee.T, precision=_HI)  # (T, 3)
    w_cam = jnp.matmul(rotvec, R_cam_ee.T, precision=_HI)
    Rd = jax.vmap(so3_exp)(w_cam)  # camera rotation, new-from-old axes
    P1 = jnp.einsum("tji,tnj->tni", Rd, P - t_cam[:, None, :], precision=_HI)  # R^T (P - t)
    Z1 = P1[..., 2]
    safe = jnp.where(Z1 > 0, Z1, jnp.ones_like(Z1))
    u1 = K_n[0, 0] * P1[..., 0] / safe + K_n[0, 2]
    v1 = K_n[1, 1] * P1[..., 1] / safe + K_n[1, 2]
    xi1 = jnp.stack([u1, v1], -1)
    noise = jnp.asarray(noise_px, dtype)
    xi_n = xi + noise * jax.random.normal(ks[6], xi.shape, dtype) / scale[None, None, :]
    xi1_n = xi1 + noise * jax.random.normal(ks[7], xi1.shape, dtype) / scale[None, None, :]
    ko, ku = jax.random.split(ks[8])
    is_out = jax.random.uniform(ko, (T, N), dtype) < jnp.asarray(outlier_fraction, dtype)
    xi1_n = jnp.where(is_out[..., None], jax.random.uniform(ku, (T, N, 2), dtype), xi1_n)
    inside = jnp.all((xi1_n >= 0) & (xi1_n <= 1), -1) & (Z1 > 0)
    return Transitions(
        xi=xi_n, xi_next=xi1_n, depth_next=Z1, corr_valid=inside, d_ee=d_ee, rotvec_ee=rotvec,
        group=jnp.zeros((T,), jnp.int32), valid=jnp.ones((T,), bool),
    )
