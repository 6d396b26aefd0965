"""Pooling of independently sourced functional-point estimates.

Paper: appendix "Body Estimation", *Permanent functional geometry*: at a
fixed gripper opening, point estimates aligned to a common frame are pooled
from at least three independently sourced observations with a componentwise
median and an error envelope formed from observed disagreement and input
measurement error.

Envelope formula (per component k, over valid sources i)::

    m_k = median_i p_ik
    E_k = max_i ( |p_ik - m_k| + e_ik )

Guarantee: if at least one valid source i has its truth within its stated
half-width (|p_ik - t_k| <= e_ik), then |m_k - t_k| <= |m_k - p_ik| + e_ik
<= E_k, so the envelope covers the truth. It is the observed disagreement
(max |p - m|) plus input error, evaluated jointly per source, and never
exceeds ``max_i |p_ik - m_k| + max_i e_ik``.

Numerics: the sources are divided by a power of two s near max_i(|p_i|,
e_i) (``geometry.pow2_scale``: exact), pooled in [-4, 4] (the median as
0.5 a + 0.5 b, so no sum overflows) and multiplied back, so any finite
input whose pooled point and envelope are representable gives them, to the
last bit of the unscaled computation; a result that is not (e.g. sources at
+-1e308, whose disagreement is 2e308) is INVALID / OVERFLOW, never an inf
point labelled supported. Zero sources (n = 0) are UNKNOWN / EMPTY_INPUT,
answered at trace time.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp

from knowbody_jax._pytree import pytree_dataclass
from knowbody_jax.geometry import pow2_scale
from knowbody_jax.status import Status, first_reason


class Reason(enum.IntEnum):
    OK = 0
    TOO_FEW_SOURCES = 1  # unknown: fewer than min_sources valid estimates
    NO_VALID_SOURCES = 2  # unknown: nothing valid (all masked or flagged off)
    OVERFLOW = 3  # invalid: finite sources, but the point or envelope is not finite in this dtype
    EMPTY_INPUT = 4  # unknown: zero sources (n = 0)


@dataclasses.dataclass(frozen=True)
class PoolConfig:
    min_sources: int = 3


@pytree_dataclass
class PooledOffset:
    """Pooled point with a half-width envelope (same frame and unit as input)."""

    point: jax.Array  # (3,) componentwise median (NaN unless supported)
    envelope: jax.Array  # (3,) half-widths (NaN unless supported)
    n_sources: jax.Array  # int32 valid sources used
    n_masked: jax.Array  # int32 flagged-valid sources dropped: NaN/inf or error < 0
    status: jax.Array  # int32 Status
    reason: jax.Array  # int32 Reason


def _masked_median(x, mask):
    """Median over axis 0 of x (n, k) where mask (n,); NaN if none."""
    dtype = x.dtype
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    xs = jnp.sort(jnp.where(mask[:, None], x, big), axis=0)
    n = jnp.sum(mask, dtype=jnp.int32)
    lo = jnp.maximum((n - 1) // 2, 0)
    hi = jnp.maximum(n // 2, 0)
    med = 0.5 * xs[lo] + 0.5 * xs[hi]  # no overflow of the sum
    return jnp.where(n > 0, med, jnp.full_like(med, jnp.nan))


@functools.partial(jax.jit, static_argnames=("config",))
def pool_offsets(points, errors, valid, config: PoolConfig = PoolConfig()) -> PooledOffset:
    """Median of independently sourced estimates, with an error envelope.

    Args:
      points: (n, 3) estimates in one common frame (e.g. ee frame, m).
      errors: (n, 3) input half-widths (>= 0), same unit.
      valid: (n,) bool.
    Returns:
      PooledOffset; status unknown when fewer than ``config.min_sources``
      valid sources remain after masking NaN/inf points or errors and
      negative errors (those are counted in ``n_masked``), or when n = 0
      (EMPTY_INPUT); invalid when the pooled point or envelope is not
      representable (OVERFLOW; module docstring).
    """
    points = jnp.asarray(points)
    errors = jnp.asarray(errors, points.dtype)
    valid = jnp.asarray(valid, bool)
    n = points.shape[0]
    if points.shape != (n, 3) or errors.shape != (n, 3) or valid.shape != (n,):
        raise ValueError(
            f"expected points (n, 3), errors (n, 3), valid (n,); got "
            f"{points.shape}, {errors.shape}, {valid.shape}"
        )
    if n == 0:  # nothing to pool: one masked slot keeps the structure
        out = pool_offsets(jnp.zeros((1, 3), points.dtype), jnp.zeros((1, 3), points.dtype),
                           jnp.zeros((1,), bool), config)
        return out.replace(reason=jnp.int32(Reason.EMPTY_INPUT))
    good = (jnp.all(jnp.isfinite(points), -1) & jnp.all(jnp.isfinite(errors), -1)
            & jnp.all(errors >= 0, -1))
    ok = valid & good
    n_ok = jnp.sum(ok, dtype=jnp.int32)
    n_masked = jnp.sum(valid & ~good, dtype=jnp.int32)
    p = jnp.where(ok[:, None], points, jnp.zeros_like(points))
    e = jnp.where(ok[:, None], errors, jnp.zeros_like(errors))
    # scale-aware: pool in units of a power of two near max |p|, e (exact)
    unit, inv = pow2_scale(jnp.maximum(jnp.max(jnp.abs(p)), jnp.max(e)))
    p, e = p * inv, e * inv
    med = _masked_median(p, ok)
    dev = jnp.abs(p - jnp.where(jnp.isfinite(med), med, jnp.zeros_like(med))[None, :]) + e
    env = jnp.max(jnp.where(ok[:, None], dev, jnp.zeros_like(dev)), axis=0)
    med, env = med * unit, env * unit
    fin = jnp.all(jnp.isfinite(med)) & jnp.all(jnp.isfinite(env))
    reason = first_reason([
        (n_ok == 0, Reason.NO_VALID_SOURCES),
        (n_ok < config.min_sources, Reason.TOO_FEW_SOURCES),
        (~fin, Reason.OVERFLOW),
    ])
    status = jnp.where(reason == 0, jnp.int32(Status.SUPPORTED),
                       jnp.where(reason == Reason.OVERFLOW, jnp.int32(Status.INVALID), jnp.int32(Status.UNKNOWN)))
    good_out = status == Status.SUPPORTED
    nan3 = jnp.full((3,), jnp.nan, points.dtype)
    return PooledOffset(
        point=jnp.where(good_out, med, nan3), envelope=jnp.where(good_out, env, nan3),
        n_sources=n_ok, n_masked=n_masked, status=status, reason=reason.astype(jnp.int32),
    )
