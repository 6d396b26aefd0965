"""Three-valued logic and interval conditions (estimators.intervals)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knowbody_jax.estimators import intervals as iv

F, T, U = iv.FALSE, iv.TRUE, iv.UNKNOWN
VALUES = (F, T, U)


def _completions(v):
    """Boolean values a truth value may stand for."""
    return {F: (False,), T: (True,), U: (False, True)}[v]


def _supervaluation(op, *args):
    """Reference semantics: TRUE if every completion of the unknowns gives
    True, FALSE if every completion gives False, UNKNOWN otherwise (equals
    Kleene's strong connectives for not / and / or / implies)."""
    outs = {op(*c) for c in itertools.product(*(_completions(a) for a in args))}
    return T if outs == {True} else F if outs == {False} else U


BINARY = {
    "and": (iv.kleene_and, lambda a, b: a and b),
    "or": (iv.kleene_or, lambda a, b: a or b),
    "implies": (iv.kleene_implies, lambda a, b: (not a) or b),
}


@pytest.mark.parametrize("dtype", [jnp.int8, jnp.int32])
@pytest.mark.parametrize("name", sorted(BINARY))
def test_binary_truth_tables_exhaustive(name, dtype):
    fn, ref = BINARY[name]
    a = jnp.asarray([p[0] for p in itertools.product(VALUES, VALUES)], dtype)
    b = jnp.asarray([p[1] for p in itertools.product(VALUES, VALUES)], dtype)
    got = np.asarray(jax.jit(fn)(a, b))
    want = [_supervaluation(ref, x, y) for x, y in itertools.product(VALUES, VALUES)]
    assert got.dtype == np.dtype(dtype)
    assert got.tolist() == want


@pytest.mark.parametrize("dtype", [jnp.int8, jnp.int32])
def test_not_truth_table(dtype):
    got = np.asarray(iv.kleene_not(jnp.asarray(VALUES, dtype)))
    assert got.tolist() == [_supervaluation(lambda a: not a, v) for v in VALUES]


def test_kleene_laws_exhaustive():
    a, b, c = (jnp.asarray(x, jnp.int8) for x in zip(*itertools.product(VALUES, VALUES, VALUES)))
    n = iv.kleene_not
    # De Morgan, double negation, distributivity, commutativity
    assert np.array_equal(n(iv.kleene_and(a, b)), iv.kleene_or(n(a), n(b)))
    assert np.array_equal(n(iv.kleene_or(a, b)), iv.kleene_and(n(a), n(b)))
    assert np.array_equal(n(n(a)), a)
    assert np.array_equal(iv.kleene_and(a, iv.kleene_or(b, c)),
                          iv.kleene_or(iv.kleene_and(a, b), iv.kleene_and(a, c)))
    assert np.array_equal(iv.kleene_and(a, b), iv.kleene_and(b, a))
    # excluded middle fails exactly on UNKNOWN
    lem = np.asarray(iv.kleene_or(a, n(a)))
    assert np.array_equal(lem == U, np.asarray(a) == U)


def test_unrecognised_codes_are_unknown():
    junk = jnp.asarray([3, 7, -1, 100], jnp.int32)
    assert np.all(np.asarray(iv.kleene_not(junk)) == U)
    assert np.all(np.asarray(iv.kleene_and(junk, jnp.full(4, T, jnp.int32))) == U)
    assert np.all(np.asarray(iv.kleene_and(junk, jnp.full(4, F, jnp.int32))) == F)
    assert np.all(np.asarray(iv.is_unknown(junk)))


def test_mixed_dtypes_give_int32():
    out = iv.kleene_and(jnp.asarray([T], jnp.int8), jnp.asarray([T], jnp.int32))
    assert out.dtype == jnp.int32 and int(out[0]) == T


def test_reductions_match_pairwise_folds():
    rows = jnp.asarray(list(itertools.product(VALUES, repeat=3)), jnp.int8)  # (27, 3)
    fold_and = iv.kleene_and(iv.kleene_and(rows[:, 0], rows[:, 1]), rows[:, 2])
    fold_or = iv.kleene_or(iv.kleene_or(rows[:, 0], rows[:, 1]), rows[:, 2])
    assert np.array_equal(iv.kleene_all(rows, axis=1), fold_and)
    assert np.array_equal(iv.kleene_any(rows, axis=1), fold_or)
    where = jnp.asarray([True, False, True])[None, :]
    assert np.array_equal(iv.kleene_all(rows, axis=1, where=where), iv.kleene_and(rows[:, 0], rows[:, 2]))
    empty = jnp.zeros((0,), jnp.int8)
    assert int(iv.kleene_all(empty)) == T and int(iv.kleene_any(empty)) == F


def test_from_bool():
    out = iv.from_bool(jnp.asarray([True, False, True]), jnp.asarray([True, True, False]))
    assert out.tolist() == [T, F, U]


def _ref_condition(lo, hi, pred, edges=()):
    """TRUE / FALSE / UNKNOWN by checking the predicate over the interval at
    its endpoints, the condition's edges (and their neighbours) inside it and
    a dense grid: exact for threshold and range conditions."""
    if np.isnan(lo) or np.isnan(hi) or lo > hi:
        return U
    near = [np.nextafter(e, d) for e in edges for d in (-np.inf, np.inf)]
    inside = [p for p in list(edges) + near if lo <= p <= hi]
    pts = np.concatenate([[lo, hi], inside, np.linspace(lo, hi, 257)])
    vals = {bool(pred(p)) for p in pts}
    return T if vals == {True} else F if vals == {False} else U


# XLA on the CPU flushes subnormals to zero: keep them out of the reference check
finite = st.floats(-10, 10, allow_nan=False, allow_subnormal=False, width=64)


@settings(max_examples=150, deadline=None)
@given(finite, st.floats(0, 3, allow_subnormal=False, width=64), finite)
def test_interval_ge_lt_match_reference(c, w, tau):
    lo, hi = c - w, c + w
    ge = int(iv.interval_ge(lo, hi, tau))
    lt = int(iv.interval_lt(lo, hi, tau))
    e = (tau,)
    assert ge == _ref_condition(lo, hi, lambda x: x >= tau, e)
    assert lt == _ref_condition(lo, hi, lambda x: x < tau, e)
    assert int(iv.interval_gt(lo, hi, tau)) == _ref_condition(lo, hi, lambda x: x > tau, e)
    assert int(iv.interval_le(lo, hi, tau)) == _ref_condition(lo, hi, lambda x: x <= tau, e)


@settings(max_examples=150, deadline=None)
@given(finite, st.floats(0, 3, allow_subnormal=False, width=64), finite, st.floats(0, 4, allow_subnormal=False, width=64))
def test_interval_in_matches_reference(c, w, a, span):
    lo, hi, b = c - w, c + w, a + span
    assert int(iv.interval_in(lo, hi, a, b)) == _ref_condition(lo, hi, lambda x: a <= x <= b, (a, b))


def test_interval_edges_and_bad_bounds():
    tau = 1.0
    assert int(iv.interval_ge(1.0, 2.0, tau)) == T  # closed at tau
    assert int(iv.interval_ge(0.0, 1.0, tau)) == U  # touches tau
    assert int(iv.interval_lt(0.0, 0.999, tau)) == T
    assert int(iv.interval_ge(-np.inf, 0.5, tau)) == F  # half-line below
    assert int(iv.interval_ge(2.0, np.inf, tau)) == T
    for lo, hi, t in [(np.nan, 2.0, 1.0), (0.0, np.nan, 1.0), (0.0, 2.0, np.nan), (3.0, 2.0, 1.0)]:
        assert int(iv.interval_ge(lo, hi, t)) == U
        assert int(iv.interval_lt(lo, hi, t)) == U
        assert int(iv.interval_in(lo, hi, 0.0, t)) == U
    assert int(iv.interval_in(0.2, 0.3, 1.0, 0.0)) == F  # empty target range
    lo, hi = iv.value_interval(jnp.asarray([1.0, 1.0]), jnp.asarray([0.5, -0.1]))
    assert float(lo[0]) == 0.5 and float(hi[0]) == 1.5
    assert np.isnan(float(lo[1])) and int(iv.interval_ge(lo[1], hi[1], 0.0)) == U


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_interval_dtypes_jit_vmap(dtype, getkey):
    c = jax.random.normal(getkey(), (64,), dtype)
    w = jnp.abs(jax.random.normal(getkey(), (64,), dtype))
    tau = jnp.asarray(0.1, dtype)
    f = jax.jit(jax.vmap(iv.interval_ge, in_axes=(0, 0, None)))
    got = f(c - w, c + w, tau)
    assert got.dtype == iv.TRUTH_DTYPE
    assert np.array_equal(got, iv.interval_ge(c - w, c + w, tau))
    want = np.where(np.asarray(c - w) >= 0.1, T, np.where(np.asarray(c + w) < 0.1, F, U))
    assert np.array_equal(got, want)
