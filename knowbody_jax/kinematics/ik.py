"""The one IK solver: saturated Levenberg-Marquardt on the folded arm.

Used by gates S (``feasibility``: per-sample warm-started solves and the
multi-seed cold solves) and by anything else that needs joints for a tip
pose (``solve``). Damping lambda_0 + |e|^2 / 2 (error-scaled, Sugihara);
each iteration's step is capped to ``max_iteration_step`` and then scaled so
q stays in [lo, hi] (saturation, never a clamp after the fact); joints
pinned at a bound whose last step pushed outward leave the Jacobian.

``cfg`` arguments are any object with ``damping`` and ``max_iteration_step``
(``feasibility.FeasibilityConfig`` is one). Pure JAX; unbatched over q.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax import geometry as geo
from knowbody_jax.kinematics.arm import Arm, arm_tip, arm_tip_jacobian

HIGHEST = jax.lax.Precision.HIGHEST

__all__ = ["pose_error", "residual", "cholesky_solve", "bound_eps", "lm_step", "lm_iterations", "halton",
           "seeds", "seed", "solve"]


def _mm(A, B):
    """A @ B as a broadcast product and sum: fused by XLA with its
    neighbours (a dot is a kernel call of its own on the CPU)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def _mv(A, x):
    return jnp.sum(A * x[..., None, :], axis=-1)


def pose_error(R_t, p_t, R, p):
    """6D error (position, world-frame rotation vector so3_log(R_t R^T))."""
    e_r = geo.so3_log(_mm(R_t, R.T))
    return jnp.concatenate([p_t - p, e_r])


def cholesky_solve(A, b):
    """Solve A x = b for a small SPD A given as nested lists of scalars
    (A[i][j], b[i]), by an unrolled Cholesky factorisation. Scalar form: under
    vmap every entry is one contiguous batch vector, so XLA emits flat
    vectorised loops (small batched dots and LAPACK calls are slow on CPU and
    GPU alike). Returns a list of scalars."""
    n = len(b)
    L = [[None] * n for _ in range(n)]
    inv = [None] * n
    for j in range(n):
        s = A[j][j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = jnp.sqrt(jnp.maximum(s, jnp.finfo(s.dtype).tiny))
        L[j][j], inv[j] = d, 1.0 / d
        for i in range(j + 1, n):
            s = A[i][j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv[j]
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s * inv[i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s * inv[i]
    return x


def bound_eps(dtype) -> float:
    return 1e-9 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def lm_step(q, outward, R, p, J, R_t, p_t, lo, hi, cfg, null_gain: float = 0.0, q_ref=None):
    """One saturated LM step. Returns (q_new, outward_new).

    Joints at a bound whose previous step pushed outward are pinned (their
    Jacobian column removed); the step is capped to ``max_iteration_step``
    and then scaled by the largest alpha in [0, 1] keeping q in [lo, hi].

    ``null_gain`` > 0 (static) adds a joint-centring term in the null space
    of the damped task: dq = J^T A^-1 e + (I - J^T A^-1 J) z with
    z = null_gain (4 push - (q - mid) / half^2) (mid, half: centre and
    half-width of [lo, hi]; push in [-1, 1] grows linearly inside a band of
    min(0.3 rad, half / 2) from either bound, pointing inward): a weak pull to
    the middle and a strong one off the bounds. It keeps a redundant arm's
    self-motion off its joint limits without changing the tip's first-order
    motion (the tracker's branch-consistent continuation); a pinned joint
    may be moved inward, never outward.
    0 (default) is the plain LM step, bit for bit.

    ``q_ref`` (nq,), optional: the weak pull goes to q_ref instead of the
    middle (a posture term, - (q - q_ref) / half^2: the self-motion stays
    near a reference configuration, e.g. the path's start); the push off
    the bounds is the same.
    """
    eps = bound_eps(q.dtype)
    e = pose_error(R_t, p_t, R, p)
    g = _mv(J.T, e)  # steepest-descent direction
    pinned = outward
    Jm = jnp.where(pinned[None, :], jnp.zeros_like(J), J)
    lam = cfg.damping + 0.5 * jnp.sum(e * e)
    # J J^T as a sum of column outer products: no (6, nq, 6) intermediate
    A = lam * jnp.eye(6, dtype=q.dtype)
    for k in range(Jm.shape[1]):
        A = A + Jm[:, k, None] * Jm[None, :, k]
    A_l = [[A[i, j] for j in range(6)] for i in range(6)]
    dq = _mv(Jm.T, jnp.stack(cholesky_solve(A_l, [e[i] for i in range(6)])))
    if null_gain:
        mid, half = 0.5 * (lo + hi), jnp.maximum(0.5 * (hi - lo), 1e-6)
        band = jnp.minimum(0.3, 0.5 * half)
        push = (jnp.maximum(band - (q - lo), 0.0) - jnp.maximum(band - (hi - q), 0.0)) / band
        centre = mid if q_ref is None else q_ref
        z = null_gain * (4.0 * push - (q - centre) / (half * half))
        # a pinned joint may still be moved inward (off its bound), never out
        z = jnp.where(pinned & ((z > 0) == (q >= mid)), jnp.zeros_like(z), z)
        Jz = _mv(Jm, z)
        dq = dq + z - _mv(Jm.T, jnp.stack(cholesky_solve(A_l, [Jz[i] for i in range(6)])))
    big = jnp.max(jnp.abs(dq))
    dq = dq * jnp.minimum(1.0, cfg.max_iteration_step / jnp.maximum(big, 1e-30))
    # saturation: largest alpha in [0, 1] with lo <= q + alpha dq <= hi
    room = jnp.where(dq > 0, hi - q, lo - q)
    moving = jnp.abs(dq) > 0
    ratio = jnp.where(moving, room / jnp.where(moving, dq, jnp.ones_like(dq)), jnp.full_like(dq, jnp.inf))
    alpha = jnp.clip(jnp.min(ratio), 0.0, 1.0)
    # the clip only absorbs the rounding of q + alpha dq (alpha already saturates)
    q_new = jnp.clip(q + alpha * dq, lo, hi)
    # pin for the next step: at a bound and pushing out (by this step, or,
    # for a pinned joint, by the descent direction)
    at_hi, at_lo = q_new >= hi - eps, q_new <= lo + eps
    out_hi = (dq > 0) | (pinned & (g > 0))
    out_lo = (dq < 0) | (pinned & (g < 0))
    return q_new, (at_hi & out_hi) | (at_lo & out_lo)


def lm_iterations(arm: Arm, q_init, R_t, p_t, lo, hi, iters: int, cfg, unroll: bool = False,
                  null_gain: float = 0.0, q_ref=None):
    """``iters`` saturated LM iterations from q_init (kinematics evaluated at
    the top of each iteration, so the loop body holds one copy); returns q.
    ``null_gain`` / ``q_ref``: the joint-centring (or posture) null-space
    term of ``lm_step``."""

    def body(_, c):
        q, outward = c
        R, p, J = arm_tip_jacobian(arm, q)
        return lm_step(q, outward, R, p, J, R_t, p_t, lo, hi, cfg, null_gain, q_ref)

    q, _ = jax.lax.fori_loop(0, iters, body, (q_init, jnp.zeros(q_init.shape, bool)), unroll=bool(unroll))
    return q


def residual(R_t, p_t, R, p):
    return geo.safe_norm(p_t - p), geo.rotation_angle(R, R_t)


def halton(n: int, dim: int) -> np.ndarray:
    """First ``n`` points (index 1..n) of the Halton sequence in [0, 1)^dim
    (radical inverse in the first ``dim`` primes); deterministic."""
    primes, c = [], 2
    while len(primes) < dim:
        if all(c % p for p in primes):
            primes.append(c)
        c += 1
    out = np.zeros((n, dim))
    for d, b in enumerate(primes):
        for i in range(n):
            f, r, k = 1.0, 0.0, i + 1
            while k > 0:
                f /= b
                r += f * (k % b)
                k //= b
            out[i, d] = r
    return out


def seeds(q0, lo, hi, n_seeds: int):
    """(n_seeds, nq): q0 (saturated into [lo, hi]) then Halton restarts."""
    h = jnp.asarray(halton(n_seeds - 1, q0.shape[0]), q0.dtype).reshape(n_seeds - 1, q0.shape[0])
    rest = lo[None, :] + h * (hi - lo)[None, :]
    return jnp.concatenate([jnp.clip(q0, lo, hi)[None, :], rest], axis=0)



def seed(q0, lo, hi, k, n_seeds: int):
    """Seed k (int32 scalar) of ``seeds`` (same arithmetic) without building
    the (n_seeds, nq) table: the Halton table is held as one (n_seeds - 1,)
    constant per joint, so no buffer exceeds a few hundred bytes."""
    nq = q0.shape[0]
    if n_seeds == 1:
        return jnp.clip(q0, lo, hi)
    h = halton(n_seeds - 1, nq)
    kk = jnp.clip(k - 1, 0, n_seeds - 2)
    row = jnp.stack([jnp.asarray(h[:, d], q0.dtype)[kk] for d in range(nq)])
    return jnp.where(k == 0, jnp.clip(q0, lo, hi), lo + row * (hi - lo))



@functools.partial(jax.jit, static_argnames=("iterations", "cfg"))
def solve(arm: Arm, q_seed, R_t, p_t, lo, hi, cfg, iterations: int = 16):
    """Warm-started IK of one tip target from ``q_seed`` (nq,): ``iterations``
    saturated LM iterations inside [lo, hi] (nq,). Returns (q (nq,),
    position error (m), rotation error (rad)) of the arm's tip."""
    q = lm_iterations(arm, q_seed, R_t, p_t, lo, hi, iterations, cfg)
    R, p = arm_tip(arm, q)
    pe, re = residual(R_t, p_t, R, p)
    return q, pe, re
