"""Three-valued (Kleene) logic and interval conditions.

The paper (appendix "Conditional Rule Estimation", *Uncertain conditions*):
a scalar condition is **true** when its full error interval satisfies it,
**false** when the interval excludes it, and **unknown** otherwise. The same
rule assigns observations to rule branches (``estimators.rules``) and decides
whether a retrieved experience applies.

Encoding (integer arrays, int8 by default; int32 inputs are accepted)::

    FALSE = 0, TRUE = 1, UNKNOWN = 2

Any other code is read as UNKNOWN (a corrupt truth value never becomes a
definite one). The connectives are Kleene's strong ones: with the order
FALSE < UNKNOWN < TRUE, ``and`` is the minimum, ``or`` the maximum and
``not`` swaps TRUE and FALSE. Bounds that are NaN, an inverted interval
(lo > hi) or a NaN threshold give UNKNOWN. Infinite bounds are allowed
(``lo = -inf`` is a half-line).
"""

from __future__ import annotations

import jax.numpy as jnp

FALSE = 0
TRUE = 1
UNKNOWN = 2

TRUTH_DTYPE = jnp.int8

__all__ = [
    "FALSE",
    "TRUE",
    "UNKNOWN",
    "TRUTH_DTYPE",
    "from_bool",
    "is_true",
    "is_false",
    "is_unknown",
    "kleene_not",
    "kleene_and",
    "kleene_or",
    "kleene_implies",
    "kleene_all",
    "kleene_any",
    "interval_ge",
    "interval_gt",
    "interval_le",
    "interval_lt",
    "interval_in",
    "value_interval",
]


def _dtype(*xs):
    """Common integer dtype of truth arrays: shared dtype, else int32."""
    dts = {jnp.asarray(x).dtype for x in xs}
    if len(dts) == 1:
        (dt,) = dts
        if jnp.issubdtype(dt, jnp.integer):
            return dt
    return jnp.int32


def _rank(a):
    """FALSE -> 0, UNKNOWN (and any other code) -> 1, TRUE -> 2 (int32)."""
    a = jnp.asarray(a)
    return jnp.where(a == FALSE, 0, jnp.where(a == TRUE, 2, 1)).astype(jnp.int32)


def _from_rank(r, dtype):
    return jnp.where(r == 0, FALSE, jnp.where(r == 2, TRUE, UNKNOWN)).astype(dtype)


def from_bool(value, known=True, dtype=TRUTH_DTYPE):
    """TRUE/FALSE from a boolean array where ``known``, UNKNOWN elsewhere."""
    value = jnp.asarray(value, bool)
    known = jnp.asarray(known, bool)
    return jnp.where(known, jnp.where(value, TRUE, FALSE), UNKNOWN).astype(dtype)


def is_true(a):
    return jnp.asarray(a) == TRUE


def is_false(a):
    return jnp.asarray(a) == FALSE


def is_unknown(a):
    a = jnp.asarray(a)
    return (a != TRUE) & (a != FALSE)


def kleene_not(a):
    """Kleene negation: TRUE <-> FALSE, UNKNOWN stays UNKNOWN."""
    return _from_rank(2 - _rank(a), _dtype(a))


def kleene_and(a, b):
    """Kleene conjunction (minimum in FALSE < UNKNOWN < TRUE)."""
    return _from_rank(jnp.minimum(_rank(a), _rank(b)), _dtype(a, b))


def kleene_or(a, b):
    """Kleene disjunction (maximum in FALSE < UNKNOWN < TRUE)."""
    return _from_rank(jnp.maximum(_rank(a), _rank(b)), _dtype(a, b))


def kleene_implies(a, b):
    """Kleene material implication ``(not a) or b``."""
    return kleene_or(kleene_not(a), b)


def kleene_all(a, axis=None, where=None):
    """Conjunction along ``axis`` (TRUE for an empty reduction)."""
    r = _rank(a)
    if where is not None:
        r = jnp.where(where, r, 2)
    return _from_rank(jnp.min(r, axis=axis, initial=2), _dtype(a))


def kleene_any(a, axis=None, where=None):
    """Disjunction along ``axis`` (FALSE for an empty reduction)."""
    r = _rank(a)
    if where is not None:
        r = jnp.where(where, r, 0)
    return _from_rank(jnp.max(r, axis=axis, initial=0), _dtype(a))


def _bad_interval(lo, hi):
    return jnp.isnan(lo) | jnp.isnan(hi) | (lo > hi)


def interval_ge(lo, hi, tau, dtype=TRUTH_DTYPE):
    """Condition ``x >= tau`` for x known to lie in ``[lo, hi]``.

    TRUE when ``lo >= tau``, FALSE when ``hi < tau``, UNKNOWN otherwise or when
    any bound is NaN or ``lo > hi``. Arrays broadcast (same rank).
    """
    lo, hi, tau = jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(tau)
    bad = _bad_interval(lo, hi) | jnp.isnan(tau)
    out = jnp.where(lo >= tau, TRUE, jnp.where(hi < tau, FALSE, UNKNOWN))
    return jnp.where(bad, UNKNOWN, out).astype(dtype)


def interval_lt(lo, hi, tau, dtype=TRUTH_DTYPE):
    """Condition ``x < tau``: the Kleene negation of :func:`interval_ge`."""
    return kleene_not(interval_ge(lo, hi, tau, dtype))


def interval_gt(lo, hi, tau, dtype=TRUTH_DTYPE):
    """Condition ``x > tau``: TRUE when ``lo > tau``, FALSE when ``hi <= tau``."""
    lo, hi, tau = jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(tau)
    bad = _bad_interval(lo, hi) | jnp.isnan(tau)
    out = jnp.where(lo > tau, TRUE, jnp.where(hi <= tau, FALSE, UNKNOWN))
    return jnp.where(bad, UNKNOWN, out).astype(dtype)


def interval_le(lo, hi, tau, dtype=TRUTH_DTYPE):
    """Condition ``x <= tau``: the Kleene negation of :func:`interval_gt`."""
    return kleene_not(interval_gt(lo, hi, tau, dtype))


def interval_in(lo, hi, a, b, dtype=TRUTH_DTYPE):
    """Condition ``a <= x <= b`` (closed) for x in ``[lo, hi]``.

    TRUE when ``a <= lo`` and ``hi <= b``; FALSE when ``hi < a`` or ``lo > b``
    (or the target range is empty, ``a > b``); UNKNOWN otherwise, and when any
    bound is NaN or ``lo > hi``.
    """
    lo, hi, a, b = (jnp.asarray(v) for v in (lo, hi, a, b))
    bad = _bad_interval(lo, hi) | jnp.isnan(a) | jnp.isnan(b)
    inside = (a <= lo) & (hi <= b)
    outside = (hi < a) | (lo > b) | (a > b)
    out = jnp.where(outside, FALSE, jnp.where(inside, TRUE, UNKNOWN))
    return jnp.where(bad, UNKNOWN, out).astype(dtype)


def value_interval(x, err):
    """``(x - err, x + err)`` for a value with a half-width error ``err >= 0``.

    A negative or NaN ``err`` gives NaN bounds (hence UNKNOWN conditions).
    """
    x, err = jnp.asarray(x), jnp.asarray(err)
    ok = err >= 0
    nan = jnp.asarray(jnp.nan, x.dtype)
    return jnp.where(ok, x - err, nan), jnp.where(ok, x + err, nan)
