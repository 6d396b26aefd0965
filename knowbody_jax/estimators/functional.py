"""Functional-part geometry: point, gap / lateral offset, control target.

Paper: eq:functional_point ``x_j = p_t + R_t r_j(g_t)``; eq:relations
``delta = x_o - x_j``, ``h = n^T delta``, ``e_perp = |(I - n n^T) delta|``;
eq:functional_inverse ``p* = x_j* - R* r_j(g*)``; appendix "Uncertain
conditions": a condition is true when its full interval satisfies it, false
when the interval excludes it, unknown otherwise.

Errors are interval half-widths per component (boxes), propagated to first
order (exact for the linear parts):

- offset table: r_j(g) and its envelope are interpolated linearly in the
  gripper opening g between the bracketing valid table entries (no
  extrapolation: g outside [g_min - opening_tol, g_max + opening_tol] is
  unknown; inside the tolerance the end value is used). The envelope is
  interpolated the same way (no extra interpolation term: the table must be
  measured densely enough for the use).
- x_j: ``err = p_err + |R| env_r + rot_err |r|`` (|R| elementwise: the exact
  image of a box under R; a rotation error of at most ``rot_err`` rad moves
  R r by at most ``rot_err |r|`` in every component, first order).
- h: ``h_err = sum_k |n_k| w_k`` with ``w = err(x_o) + err(x_j)`` (exact for
  a box). e_perp: ``E = max over the 8 box vertices s of |(I - n n^T)(s * w)|``
  (the exact maximum of that convex function over the box), and
  ``|e_perp(delta') - e_perp(delta)| <= E`` by the triangle inequality, so
  [max(e_perp - E, 0), e_perp + E] is a rigorous interval (no singularity at
  e_perp = 0, where first-order gradients are undefined).
- p*: ``err = x_err + |R*| env_r + rot_err |r|``.

Hardening (issue #16): rotation inputs (R_base_ee, R*) must be rotations
(``geometry.is_rotation`` with ``rotation_tol``), else INVALID /
NOT_A_ROTATION; norms are scale-aware (max-abs rescaled), so large finite
inputs do not overflow, and any answer that is still not finite is INVALID /
OVERFLOW (never an inf point labelled supported); an empty table (G = 0) is
UNKNOWN / EMPTY_INPUT.

Three-valued conditions use ``knowbody_jax.estimators.intervals`` (Kleene
encoding FALSE = 0, TRUE = 1, UNKNOWN = 2).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import itertools

import jax
import jax.numpy as jnp

from knowbody_jax._pytree import pytree_dataclass
from knowbody_jax.estimators import intervals
from knowbody_jax.geometry import is_rotation, pow2_scale, safe_norm, scaled_norm
from knowbody_jax.status import Status, first_reason

_HI = jax.lax.Precision.HIGHEST


class Reason(enum.IntEnum):
    OK = 0
    INVALID_INPUT = 1  # invalid: NaN/inf input, negative error, zero n
    EMPTY_TABLE = 2  # unknown: no valid offset entry
    OPENING_OUTSIDE_TABLE = 3  # unknown: g outside the measured openings
    NOT_A_ROTATION = 4  # invalid: R not orthonormal with det +1 (rotation_tol)
    OVERFLOW = 5  # invalid: finite inputs, but the answer is not finite in this dtype
    EMPTY_INPUT = 6  # unknown: the offset table has no entries (G = 0)


@dataclasses.dataclass(frozen=True)
class FunctionalConfig:
    opening_tol: float = 1e-3  # m beyond the table ends still accepted
    rotation_tol: float = 1e-3  # max |R^T R - I| of a rotation input


@pytree_dataclass
class PartOffsetTable:
    """End-effector-frame offset r_j over gripper openings (G entries)."""

    openings: jax.Array  # (G,) gripper opening (m), any order
    r_ee: jax.Array  # (G, 3) offset in the ee frame (m)
    envelope: jax.Array  # (G, 3) half-widths (m)
    valid: jax.Array  # (G,) bool


@pytree_dataclass
class Offset:
    r_ee: jax.Array  # (3,)
    envelope: jax.Array  # (3,)
    status: jax.Array
    reason: jax.Array


@pytree_dataclass
class PartPoint:
    x: jax.Array  # (3,) base frame (eq:functional_point) or p* (eq:functional_inverse)
    err: jax.Array  # (3,) half-widths
    status: jax.Array
    reason: jax.Array


@pytree_dataclass
class Relations:
    h: jax.Array  # axial gap n . (x_o - x_j)
    h_err: jax.Array  # half-width
    e_perp: jax.Array  # lateral offset |(I - n n^T)(x_o - x_j)|
    e_perp_lo: jax.Array  # rigorous interval
    e_perp_hi: jax.Array
    status: jax.Array
    reason: jax.Array


def table_from_pooled(openings, pooled) -> PartOffsetTable:
    """Table from pooled offsets (a PooledOffset batched over G openings)."""
    ok = pooled.status == Status.SUPPORTED
    return PartOffsetTable(
        openings=jnp.asarray(openings), r_ee=jnp.where(ok[:, None], pooled.point, 0),
        envelope=jnp.where(ok[:, None], pooled.envelope, 0), valid=ok,
    )


def _status(reason):
    invalid = (reason == Reason.INVALID_INPUT) | (reason == Reason.NOT_A_ROTATION) | (reason == Reason.OVERFLOW)
    return jnp.where(reason == 0, jnp.int32(Status.SUPPORTED),
                     jnp.where(invalid, jnp.int32(Status.INVALID), jnp.int32(Status.UNKNOWN)))


def _finite(*xs):
    out = jnp.asarray(True)
    for x in xs:
        out = out & jnp.all(jnp.isfinite(x))
    return out


@functools.partial(jax.jit, static_argnames=("config",))
def offset_at(table: PartOffsetTable, g, config: FunctionalConfig = FunctionalConfig()) -> Offset:
    """r_j(g) and envelope by linear interpolation over valid table entries."""
    o = jnp.asarray(table.openings)
    dtype = table.r_ee.dtype
    G = o.shape[0]
    if table.r_ee.shape != (G, 3) or table.envelope.shape != (G, 3) or table.valid.shape != (G,):
        raise ValueError("table: openings (G,), r_ee (G, 3), envelope (G, 3), valid (G,)")
    if G == 0:  # no entries: one masked slot keeps the structure
        one = PartOffsetTable(openings=jnp.zeros((1,), o.dtype), r_ee=jnp.zeros((1, 3), dtype),
                              envelope=jnp.zeros((1, 3), dtype), valid=jnp.zeros((1,), bool))
        out = offset_at(one, g, config)
        reason = jnp.where(out.reason == Reason.EMPTY_TABLE, jnp.int32(Reason.EMPTY_INPUT), out.reason)
        return out.replace(reason=reason, status=_status(reason))
    g = jnp.asarray(g, dtype)
    entry_ok = (table.valid.astype(bool) & jnp.isfinite(o) & jnp.all(jnp.isfinite(table.r_ee), -1)
                & jnp.all(jnp.isfinite(table.envelope), -1) & jnp.all(table.envelope >= 0, -1))
    n = jnp.sum(entry_ok, dtype=jnp.int32)
    big = jnp.asarray(jnp.inf, dtype)
    key = jnp.where(entry_ok, o.astype(dtype), big)
    order = jnp.argsort(key)
    os_ = key[order]
    rs = table.r_ee[order]
    es = table.envelope[order]
    last = jnp.maximum(n - 1, 0)
    omin, omax = os_[0], os_[last]
    gc = jnp.clip(g, omin, omax)
    i = jnp.clip(jnp.searchsorted(os_, gc, side="right") - 1, 0, jnp.maximum(n - 2, 0))
    i1 = jnp.minimum(i + 1, last)
    span = os_[i1] - os_[i]
    t = jnp.where(span > 0, (gc - os_[i]) / jnp.where(span > 0, span, jnp.ones_like(span)),
                  jnp.zeros_like(span))
    r = (1 - t) * rs[i] + t * rs[i1]
    e = (1 - t) * es[i] + t * es[i1]
    tol = config.opening_tol
    reason = first_reason([
        (~jnp.isfinite(g), Reason.INVALID_INPUT),
        (n == 0, Reason.EMPTY_TABLE),
        ((g < omin - tol) | (g > omax + tol), Reason.OPENING_OUTSIDE_TABLE),
        (~_finite(r, e), Reason.OVERFLOW),
    ])
    status = _status(reason)
    good = status == Status.SUPPORTED
    nan3 = jnp.full((3,), jnp.nan, dtype)
    return Offset(r_ee=jnp.where(good, r, nan3), envelope=jnp.where(good, e, nan3),
                  status=status, reason=reason.astype(jnp.int32))


def _abs_map(R, w):
    return jnp.matmul(jnp.abs(R), w, precision=_HI)


def _point_reason(offset_reason, config, R, x, err, bad):
    """Reason of functional_point / functional_inverse, in priority order:
    bad input, not a rotation, the offset's own reason, non-finite answer."""
    return first_reason([
        (bad, Reason.INVALID_INPUT),
        (~is_rotation(R, config.rotation_tol), Reason.NOT_A_ROTATION),
        (offset_reason != Reason.OK, offset_reason),
        (~_finite(x, err), Reason.OVERFLOW),
    ])


@functools.partial(jax.jit, static_argnames=("config",))
def functional_point(p_base, R_base_ee, table: PartOffsetTable, g, p_err=None, rot_err_rad=0.0,
                     config: FunctionalConfig = FunctionalConfig()) -> PartPoint:
    """eq:functional_point: x_j = p + R r_j(g), with a half-width box.

    p_base (3,), R_base_ee (3, 3) measured ee pose; g gripper opening (m);
    p_err (3,) position half-widths (default 0); rot_err_rad orientation
    error bound (rad).
    """
    dtype = table.r_ee.dtype
    p = jnp.asarray(p_base, dtype)
    R = jnp.asarray(R_base_ee, dtype)
    pe = jnp.zeros((3,), dtype) if p_err is None else jnp.asarray(p_err, dtype)
    re = jnp.asarray(rot_err_rad, dtype)
    if p.shape != (3,) or R.shape != (3, 3) or pe.shape != (3,):
        raise ValueError("functional_point: p_base (3,), R_base_ee (3, 3), p_err (3,)")
    off = offset_at(table, g, config)
    r = jnp.where(jnp.isfinite(off.r_ee), off.r_ee, jnp.zeros_like(off.r_ee))
    env = jnp.where(jnp.isfinite(off.envelope), off.envelope, jnp.zeros_like(off.envelope))
    x = p + jnp.matmul(R, r, precision=_HI)
    err = pe + _abs_map(R, env) + re * scaled_norm(r)
    reason = _point_reason(off.reason, config, R, x, err, bad=~_finite(p, R, pe, re) | jnp.any(pe < 0) | (re < 0))
    status = _status(reason)
    good = status == Status.SUPPORTED
    nan3 = jnp.full((3,), jnp.nan, dtype)
    return PartPoint(x=jnp.where(good, x, nan3), err=jnp.where(good, err, nan3),
                     status=status, reason=reason)


@functools.partial(jax.jit, static_argnames=("config",))
def functional_inverse(x_star, R_star, table: PartOffsetTable, g_star, x_err=None,
                       rot_err_rad=0.0, config: FunctionalConfig = FunctionalConfig()) -> PartPoint:
    """eq:functional_inverse: control target p* = x_j* - R* r_j(g*), with errors."""
    dtype = table.r_ee.dtype
    xs = jnp.asarray(x_star, dtype)
    R = jnp.asarray(R_star, dtype)
    xe = jnp.zeros((3,), dtype) if x_err is None else jnp.asarray(x_err, dtype)
    re = jnp.asarray(rot_err_rad, dtype)
    if xs.shape != (3,) or R.shape != (3, 3) or xe.shape != (3,):
        raise ValueError("functional_inverse: x_star (3,), R_star (3, 3), x_err (3,)")
    off = offset_at(table, g_star, config)
    r = jnp.where(jnp.isfinite(off.r_ee), off.r_ee, jnp.zeros_like(off.r_ee))
    env = jnp.where(jnp.isfinite(off.envelope), off.envelope, jnp.zeros_like(off.envelope))
    p = xs - jnp.matmul(R, r, precision=_HI)
    err = xe + _abs_map(R, env) + re * scaled_norm(r)
    reason = _point_reason(off.reason, config, R, p, err, bad=~_finite(xs, R, xe, re) | jnp.any(xe < 0) | (re < 0))
    status = _status(reason)
    good = status == Status.SUPPORTED
    nan3 = jnp.full((3,), jnp.nan, dtype)
    return PartPoint(x=jnp.where(good, p, nan3), err=jnp.where(good, err, nan3),
                     status=status, reason=reason)


_VERTICES = tuple(itertools.product((-1.0, 1.0), repeat=3))


@jax.jit
def relations(x_o, x_o_err, x_j, x_j_err, n) -> Relations:
    """eq:relations: axial gap h and lateral offset e_perp with intervals.

    x_o (3,) target, x_j (3,) functional point, n (3,) approach direction
    (normalized here, scale-free), all in one base frame; *_err (3,)
    half-widths. Invalid for NaN/inf, negative errors or n = 0
    (INVALID_INPUT) and for an answer that is not finite (OVERFLOW, e.g.
    points at +-1e308 whose difference is not representable).
    """
    x_o, x_o_err, x_j, x_j_err, n = (jnp.asarray(v) for v in (x_o, x_o_err, x_j, x_j_err, n))
    dtype = x_o.dtype
    for name, v in (("x_o", x_o), ("x_o_err", x_o_err), ("x_j", x_j), ("x_j_err", x_j_err), ("n", n)):
        if v.shape != (3,):
            raise ValueError(f"relations: {name} must be (3,), got {v.shape}")
    nn = scaled_norm(jnp.where(jnp.isfinite(n), n, jnp.zeros_like(n)))
    bad = (~_finite(x_o, x_o_err, x_j, x_j_err, n) | ~(nn > 0)
           | jnp.any(x_o_err < 0) | jnp.any(x_j_err < 0))
    n_s = jnp.where(bad, jnp.asarray([0.0, 0.0, 1.0], dtype), n)
    n_u = n_s * pow2_scale(jnp.max(jnp.abs(n_s)))[1]  # exact, entries in [-4, 4]
    nu = n_u / safe_norm(n_u)
    delta = x_o - x_j
    w = x_o_err + x_j_err
    P = jnp.eye(3, dtype=dtype) - nu[:, None] * nu[None, :]
    h = jnp.dot(nu, delta, precision=_HI)
    h_err = jnp.dot(jnp.abs(nu), w, precision=_HI)
    pd = jnp.matmul(P, delta, precision=_HI)
    e = scaled_norm(pd)
    V = jnp.asarray(_VERTICES, dtype) * w[None, :]  # (8, 3)
    PV = jnp.matmul(V, P, precision=_HI)  # P symmetric
    E = jnp.max(scaled_norm(PV, axis=-1))
    reason = first_reason([
        (bad, Reason.INVALID_INPUT),
        (~_finite(h, h_err, e, E), Reason.OVERFLOW),
    ])
    status = _status(reason)
    good = status == Status.SUPPORTED
    nan = jnp.asarray(jnp.nan, dtype)
    return Relations(
        h=jnp.where(good, h, nan), h_err=jnp.where(good, h_err, nan),
        e_perp=jnp.where(good, e, nan), e_perp_lo=jnp.where(good, jnp.maximum(e - E, 0), nan),
        e_perp_hi=jnp.where(good, e + E, nan), status=status, reason=reason,
    )


_OPS = {"le": intervals.interval_le, "lt": intervals.interval_lt,
        "ge": intervals.interval_ge, "gt": intervals.interval_gt}


@functools.partial(jax.jit, static_argnames=("op",))
def gap_condition(h, h_err, threshold, op: str = "le"):
    """Three-valued ``h <op> threshold`` for h known to lie in [h - h_err, h + h_err].

    op: "le", "lt", "ge", "gt". TRUE when the whole interval satisfies the
    condition, FALSE when it excludes it, UNKNOWN otherwise (and for NaN or a
    negative h_err). Kleene codes of ``estimators.intervals`` (int8).
    """
    if op not in _OPS:
        raise ValueError(f"op must be one of {sorted(_OPS)}")
    lo, hi = intervals.value_interval(jnp.asarray(h), jnp.asarray(h_err))
    return _OPS[op](lo, hi, jnp.asarray(threshold, lo.dtype))
