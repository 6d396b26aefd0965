"""Conditional rules: discovery, frozen validation, dependency-aware revision.

Paper: appendix "Conditional Rule Estimation" (eq:rule_probability), section
"Dependency-Aware Revision" (eq:gap_revision, eq:dependency) and algorithm
alg:revision. Everything here is pure JAX: fixed shapes, padding + masks,
``status``/``reason`` codes instead of exceptions, so every function jits and
vmaps (over candidate rules, contexts, features or whole simulated datasets).

Data layout
-----------
* :class:`Events` - ``n`` padded discovery events of one scalar feature
  ``x = phi(e; B_k)`` with a half-width error ``x_err``, the outcome ``y``
  (three-valued, ``intervals.TRUE/FALSE/UNKNOWN``), physical episode group,
  context id (matched action / orientation / support / appearance / role),
  event time, id and a validity mask.
* :func:`discover` -> :class:`RuleCandidate` (one context, one feature).
* :func:`freeze_predictions` (rule + block features, no outcomes) ->
  :class:`FrozenPredictions`; then :func:`validate` (frozen predictions +
  outcomes of a registered :class:`ValidationBlock`) ->
  :class:`ValidationReport`; :func:`publish` applies the verdict.
* :func:`dependent_rules` (eq:dependency), :func:`revise_rule` (recompute
  body-dependent features from the original events under the new body and
  refit, withheld until a block registered for the new revision passes),
  :func:`gap_feature` / :func:`gap_revision` (eq:relations, eq:gap_revision).

Branch convention: branch 1 is ``x >= threshold`` (``b = 1[x >= tau]``),
branch 0 is ``x < threshold``; arrays indexed by branch have shape ``(2,)``
ordered ``[below, above]``.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax._pytree import pytree_dataclass, static_field
from knowbody_jax.estimators import intervals as iv
from knowbody_jax.status import Status, first_reason

_HI = jax.lax.Precision.HIGHEST

__all__ = [
    "RuleDependency",
    "Feature",
    "FEATURE_DEPENDENCIES",
    "RuleState",
    "DiscoveryReason",
    "ValidationReason",
    "SlotStatus",
    "RuleConfig",
    "ValidationConfig",
    "Events",
    "RuleCandidate",
    "BlockFeatures",
    "BlockOutcomes",
    "ValidationBlock",
    "FrozenPredictions",
    "ValidationReport",
    "ApproachRecords",
    "FingertipGeometry",
    "make_events",
    "select_earliest",
    "discover",
    "register_block",
    "freeze_predictions",
    "score_groups",
    "validate",
    "publish",
    "bootstrap_uniforms",
    "bootstrap_count_table",
    "group_bootstrap",
    "expanded_alpha_table",
    "dependent_rules",
    "revise_rule",
    "gap_feature",
    "gap_revision",
]


# --------------------------------------------------------------------------
# Codes
# --------------------------------------------------------------------------


class RuleDependency(enum.IntFlag):
    """Bits of a rule's body-dependency mask D_r (B_k = (C, G, R, D, V)).

    Bits 5..30 are free for finer components (e.g. one bit per functional
    part of G); eq:dependency only needs the masks to intersect.
    """

    CONFIGURATION = 1 << 0  # C: chain, cameras, installation
    GEOMETRY = 1 << 1  # G: functional points r_j(g) and envelopes
    RESPONSE = 1 << 2  # R: local image response (a, b, c, U)
    SUPPORT = 1 << 3  # D: support domain
    VALIDATION = 1 << 4  # V: provenance / validation


class Feature(enum.IntEnum):
    """Scalar relation features phi(e; B_k) with known body dependencies."""

    GAP = 0  # axial gap h = n^T (x_o - x_j)        (eq:relations)
    LATERAL_OFFSET = 1  # e_perp = |(I - n n^T)(x_o - x_j)|
    GRIPPER_OPENING = 2  # measured g_t: no body component
    TILT = 3  # flange tilt from tool-down, arccos(-e_z^T R e_z): no body component


FEATURE_DEPENDENCIES = {
    Feature.GAP: int(RuleDependency.CONFIGURATION | RuleDependency.GEOMETRY),
    Feature.LATERAL_OFFSET: int(RuleDependency.CONFIGURATION | RuleDependency.GEOMETRY),
    Feature.GRIPPER_OPENING: 0,
    Feature.TILT: 0,
}


class RuleState(enum.IntEnum):
    NONE = 0  # discovery produced no candidate
    CANDIDATE = 1  # improving candidate, awaiting validation
    ELIGIBLE = 2  # validated: usable under the current body
    WITHHELD = 3  # refitted after a body change, awaiting a new block
    REJECTED = 4  # a candidate that failed validation


class DiscoveryReason(enum.IntEnum):
    OK = 0
    NO_ELIGIBLE_EVENTS = 1  # no event of the context with an observed outcome
    TOO_FEW_GROUPS = 2  # no threshold has >= min_groups_per_side a side
    NO_SPLIT = 3  # feature values tied: no midpoint splits the groups
    NO_IMPROVEMENT = 4  # no threshold beats the same-context base rate
    NOT_REMEASURABLE = 5  # revision: a discovery source cannot be remeasured


class ValidationReason(enum.IntEnum):
    OK = 0
    NOT_A_CANDIDATE = 1  # rule state is neither CANDIDATE nor WITHHELD
    STALE_BLOCK = 2  # block registered for another rule revision
    INCOMPLETE_BLOCK = 3  # a registered slot has no recorded attempt
    LOW_COVERAGE = 4  # too few registered slots observed
    TOO_FEW_GROUPS = 5  # fewer scored groups than registered minimum
    BRANCH_UNCOVERED = 6  # a branch has fewer groups than registered
    INVALID_PREDICTIONS = 7  # NaN prediction on a scored slot
    BOUND_BELOW_MARGIN = 8  # bootstrap lower bound <= margin


class SlotStatus(enum.IntEnum):
    """Outcome status of one registered validation slot.

    REJECTED / INTERRUPTED / UNOBSERVED attempts consume their slot (they are
    recorded, not scored, never replaced by later attempts); PENDING (or any
    unrecognised code) means the slot has no recorded attempt yet.
    """

    PENDING = 0
    OBSERVED = 1
    REJECTED = 2
    INTERRUPTED = 3
    UNOBSERVED = 4


# --------------------------------------------------------------------------
# Configs (static, hashable)
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RuleConfig:
    """Discovery settings (static).

    max_thresholds: size of the bounded midpoint set tested (evenly spread
      over the admissible sorted midpoints when there are more).
    min_groups_per_side: groups required on each side of a threshold.
    effect_window_s: outcome effect window (appendix: 12 s).
    min_improvement: a candidate must beat the base rate's Brier loss by more
      than this (0: any strict improvement).
    """

    max_thresholds: int = 16
    min_groups_per_side: int = 2
    effect_window_s: float = 12.0
    min_improvement: float = 0.0

    def __post_init__(self):
        if self.max_thresholds < 1 or self.min_groups_per_side < 1:
            raise ValueError("max_thresholds and min_groups_per_side must be >= 1")


@dataclasses.dataclass(frozen=True)
class ValidationConfig:
    """Group-bootstrap settings (static; part of the registered plan).

    n_resamples: B bootstrap resamples of groups (with replacement).
    level: nominal one-sided level of the percentile lower bound.
    expanded: widen the percentile interval for few groups (Hesterberg's
      "expanded percentile": the lower percentile is taken at
      ``alpha'(m) = Phi(sqrt(m / (m - 1)) * t_{1 - level, m - 1})`` for m
      scored groups); False gives the plain percentile bound of
      ``scipy.stats.bootstrap(method='percentile')``.

    Calibration (``studies.calibration_sweep``, boundary null = true
    improvement equal to the margin, 20 000 blocks per cell, 3 slots per
    group, discrete Brier aggregates): the plain percentile bound at level
    0.95 over-rejects with few groups - 18 % at 4 groups, 15 % at 5, 8-12 %
    at 6-16 and still 7-8 % at 20-30 when the outcome is common; the
    expanded one at 0.95 reaches 5-6.5 % from 8 groups on. The defaults
    (expanded, level 0.97, with ``register_block(min_groups=8)``) kept every
    tested cell with 8-30 groups at or below 4.2 % for a registered alpha of
    0.05 (7 % at 6 groups, 11 % at 5, 17 % at 4: not calibrated below 8);
    the feature-independent end-to-end null published 1.3 % (CP 1.1-1.5 %)
    of 10 000 candidates.
    """

    n_resamples: int = 1000
    level: float = 0.97
    expanded: bool = True

    def __post_init__(self):
        if self.n_resamples < 2 or not (0.0 < self.level < 1.0):
            raise ValueError("n_resamples >= 2 and 0 < level < 1 required")

    @property
    def nominal_alpha(self) -> float:
        return 1.0 - self.level


# --------------------------------------------------------------------------
# Pytrees
# --------------------------------------------------------------------------


@pytree_dataclass
class Events:
    """Padded discovery events (all shape ``(n,)``).

    x: feature value phi(e; B_k); x_err: half-width error (>= 0);
    y: outcome, ``intervals`` truth code (TRUE = outcome occurred in the
    effect window, FALSE = not observed to occur, UNKNOWN = unobserved);
    group: physical episode group id; context: matched-context id;
    t: event time (earliest per group is kept); event_id: stable id;
    valid: padding mask.
    """

    x: jax.Array
    x_err: jax.Array
    y: jax.Array
    group: jax.Array
    context: jax.Array
    t: jax.Array
    event_id: jax.Array
    valid: jax.Array


@pytree_dataclass
class RuleCandidate:
    """A conditional rule (candidate, eligible or withheld).

    Scalars unless noted; ``n`` is the padded event count of discovery.

    feature, context: ids (fixed for life, also across revisions).
    threshold: tau; branch 1 is x >= tau.
    support_lo, support_hi: feature range of the supporting events.
    p: (2,) Laplace branch probabilities (n_b^+ + 1)/(n_b + 2), [below, above].
    n, n_pos: (2,) supporting groups and outcome occurrences per branch.
    p_base, n_base, n_base_pos: same-context base rate without the feature.
    brier, brier_base: in-sample Brier loss of rule and base rate.
    n_groups: groups selected (earliest eligible event each); n_thresholds:
      thresholds tested.
    selected_mask: (n,) the discovery sources (earliest eligible per group).
    source_mask: (n,) sources supporting the rule at tau (interval does not
      cross tau); source_ids: (n,) their event ids, -1 elsewhere.
    crossing_mask: (n,) sources excluded because x +- x_err crosses tau.
    counterexample_mask: (n,) supporting events whose outcome disagrees with
      their branch's majority (|p_b - y| > 1/2).
    dep_mask: body-dependency bitmask D_r (``RuleDependency`` bits).
    revision: 0 at discovery, +1 for each dependency-aware refit.
    state: ``RuleState``; status: ``Status``; reason: ``DiscoveryReason``.
    effect_window_s: static, seconds.
    """

    feature: jax.Array
    context: jax.Array
    threshold: jax.Array
    support_lo: jax.Array
    support_hi: jax.Array
    p: jax.Array
    n: jax.Array
    n_pos: jax.Array
    p_base: jax.Array
    n_base: jax.Array
    n_base_pos: jax.Array
    brier: jax.Array
    brier_base: jax.Array
    n_groups: jax.Array
    n_thresholds: jax.Array
    selected_mask: jax.Array
    source_mask: jax.Array
    source_ids: jax.Array
    crossing_mask: jax.Array
    counterexample_mask: jax.Array
    dep_mask: jax.Array
    revision: jax.Array
    state: jax.Array
    status: jax.Array
    reason: jax.Array
    effect_window_s: float = static_field(default=12.0)


@pytree_dataclass
class BlockFeatures:
    """Features of the registered validation slots, known before outcomes.

    x, x_err: (G, S) feature value and half-width error per slot.
    """

    x: jax.Array
    x_err: jax.Array


@pytree_dataclass
class BlockOutcomes:
    """Outcomes revealed after freezing. y: (G, S) truth codes; status:
    (G, S) ``SlotStatus``."""

    y: jax.Array
    status: jax.Array


@pytree_dataclass
class ValidationBlock:
    """A registered validation block (fixed before validation evidence).

    registered: (G, S) bool, the registered slots (earliest S attempts of each
      registered group; padding False).
    margin: Brier-improvement margin the lower bound must exceed.
    min_groups: scored groups required; min_per_branch: groups required in
      each branch; min_coverage: fraction of registered slots that must be
      observed (scored).
    seed: registered bootstrap seed; rule_revision: the rule revision this
      block was registered for; block_id: registry id.
    """

    registered: jax.Array
    margin: jax.Array
    min_groups: jax.Array
    min_per_branch: jax.Array
    min_coverage: jax.Array
    seed: jax.Array
    rule_revision: jax.Array
    block_id: jax.Array


@pytree_dataclass
class FrozenPredictions:
    """The rule and its per-slot predictions, fixed before outcomes.

    branch: (G, S) truth code of ``x >= tau`` (UNKNOWN: the rule abstains and
    the slot is scored with the base rate, contributing zero improvement);
    p_rule, p_base: (G, S) predicted probabilities of the outcome.
    """

    rule: RuleCandidate
    branch: jax.Array
    p_rule: jax.Array
    p_base: jax.Array


@pytree_dataclass
class ValidationReport:
    """Result of :func:`validate` (scalars unless noted).

    passed, status (``Status``), reason (``ValidationReason``, 0 on pass).
    bound: group-bootstrap percentile lower bound of the Brier improvement
    (base - rule), at ``level``; estimate: its point estimate (group means,
    groups weighted equally); brier_rule, brier_base: group-weighted Brier.
    margin, level (static value echoed as array).
    n_groups_registered, n_groups_scored, n_groups_branch (2,) [below, above];
    n_slots_registered, n_slots_scored, n_slots_consumed (recorded but not
    scored), n_slots_pending, n_slots_abstained (scored, branch unknown).
    coverage: n_slots_scored / n_slots_registered.
    rule_revision, block_id.
    """

    passed: jax.Array
    status: jax.Array
    reason: jax.Array
    bound: jax.Array
    estimate: jax.Array
    brier_rule: jax.Array
    brier_base: jax.Array
    margin: jax.Array
    level: jax.Array
    n_groups_registered: jax.Array
    n_groups_scored: jax.Array
    n_groups_branch: jax.Array
    n_slots_registered: jax.Array
    n_slots_scored: jax.Array
    n_slots_consumed: jax.Array
    n_slots_pending: jax.Array
    n_slots_abstained: jax.Array
    coverage: jax.Array
    rule_revision: jax.Array
    block_id: jax.Array


@pytree_dataclass
class ApproachRecords:
    """Event-time records of approach interactions (all base frame).

    p_base_ee: (n, 3) measured end-effector position p_t.
    R_base_ee: (n, 3, 3) measured end-effector rotation R_t.
    x_o: (n, 3) target point; n_approach: (n, 3) unit approach direction n.
    h_meas_err: (n,) half-width error of h from pose and target measurement.
    """

    p_base_ee: jax.Array
    R_base_ee: jax.Array
    x_o: jax.Array
    n_approach: jax.Array
    h_meas_err: jax.Array


@pytree_dataclass
class FingertipGeometry:
    """Functional-point geometry used by the gap feature (part of G).

    r_j: (3,) end-effector-frame offset of the functional part;
    r_err: (3,) half-width envelope of r_j per axis.
    """

    r_j: jax.Array
    r_err: jax.Array


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------


def make_events(x, x_err, y, group, context=None, t=None, event_id=None, valid=None):
    """Build :class:`Events` with defaults (context 0, t = index, ids = index,
    all valid). ``y`` may be bool/int 0/1 or truth codes."""
    x = jnp.asarray(x)
    n = x.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    y = jnp.asarray(y)
    if y.dtype == bool:
        y = iv.from_bool(y)
    return Events(
        x=x,
        x_err=jnp.asarray(x_err, x.dtype),
        y=y.astype(iv.TRUTH_DTYPE),
        group=jnp.asarray(group, jnp.int32),
        context=jnp.zeros((n,), jnp.int32) if context is None else jnp.asarray(context, jnp.int32),
        t=idx.astype(x.dtype) if t is None else jnp.asarray(t, x.dtype),
        event_id=idx if event_id is None else jnp.asarray(event_id, jnp.int32),
        valid=jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool),
    )


def _observed(y):
    return iv.is_true(y) | iv.is_false(y)


def _eligible(events: Events, context_id):
    e = events
    finite = jnp.isfinite(e.x) & jnp.isfinite(e.x_err) & (e.x_err >= 0) & jnp.isfinite(e.t)
    return e.valid & (e.context == context_id) & _observed(e.y) & finite


def select_earliest(eligible, group, t):
    """Earliest eligible event per group (ties broken by index).

    eligible: (n,) bool; group: (n,) int; t: (n,) float. Returns (n,) bool.
    """
    n = eligible.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    same = group[None, :] == group[:, None]  # [i, j]
    earlier = (t[None, :] < t[:, None]) | ((t[None, :] == t[:, None]) & (idx[None, :] < idx[:, None]))
    beaten = jnp.any(same & earlier & eligible[None, :], axis=1)
    return eligible & ~beaten


def _laplace(n_pos, n, dtype):
    """eq:rule_probability: (n^+ + 1) / (n + 2)."""
    return (n_pos + 1).astype(dtype) / (n + 2).astype(dtype)


def _threshold_set(x, selected, config: RuleConfig):
    """Bounded set of admissible midpoint thresholds.

    Midpoints between consecutive distinct sorted feature values of the
    selected events with at least ``min_groups_per_side`` values on each side;
    when there are more than ``max_thresholds``, an evenly spread subset.
    Returns taus (T,), valid (T,), n_admissible ().
    """
    n = x.shape[0]
    T = config.max_thresholds
    k_side = config.min_groups_per_side
    inf = jnp.asarray(jnp.inf, x.dtype)
    s = jnp.sort(jnp.where(selected, x, inf))
    m = jnp.sum(selected, dtype=jnp.int32)
    k = jnp.arange(n - 1, dtype=jnp.int32)
    mid = 0.5 * (s[:-1] + s[1:])
    ok = (k + 1 < m) & (s[:-1] < s[1:]) & (k + 1 >= k_side) & (m - 1 - k >= k_side)
    order = jnp.argsort(~ok, stable=True)  # admissible first, ascending
    mid, n_ok = mid[order], jnp.sum(ok, dtype=jnp.int32)
    j = jnp.arange(T, dtype=jnp.int32)
    if T == 1:
        pick = jnp.maximum(n_ok - 1, 0) // 2 + 0 * j
    else:
        spread = jnp.round(j.astype(x.dtype) * (n_ok - 1).astype(x.dtype) / (T - 1)).astype(jnp.int32)
        pick = jnp.where(n_ok > T, spread, j)
    pick = jnp.clip(pick, 0, max(n - 2, 0))
    taus = mid[pick]
    valid = j < jnp.minimum(n_ok, T)
    return jnp.where(valid, taus, jnp.asarray(jnp.nan, x.dtype)), valid, n_ok


def _fit(x, x_err, y, selected, config: RuleConfig):
    """Threshold search on the selected events (one per group)."""
    dt = x.dtype
    k_side = config.min_groups_per_side
    yb = iv.is_true(y)
    yf = yb.astype(dt)
    m = jnp.sum(selected, dtype=jnp.int32)
    taus, tvalid, n_ok = _threshold_set(x, selected, config)
    lo, hi = iv.value_interval(x, x_err)
    A = iv.interval_ge(lo[None, :], hi[None, :], taus[:, None])  # (T, n)
    inc = selected[None, :] & ~iv.is_unknown(A)
    up = inc & iv.is_true(A)
    dn = inc & iv.is_false(A)
    n1, n0 = jnp.sum(up, axis=1, dtype=jnp.int32), jnp.sum(dn, axis=1, dtype=jnp.int32)
    n1p = jnp.sum(up & yb[None, :], axis=1, dtype=jnp.int32)
    n0p = jnp.sum(dn & yb[None, :], axis=1, dtype=jnp.int32)
    p1, p0 = _laplace(n1p, n1, dt), _laplace(n0p, n0, dt)
    n_inc = n1 + n0
    pb = _laplace(n1p + n0p, n_inc, dt)
    p_ev = jnp.where(up, p1[:, None], p0[:, None])
    denom = jnp.maximum(n_inc, 1).astype(dt)
    brier = jnp.sum(jnp.where(inc, (p_ev - yf[None, :]) ** 2, 0.0), axis=1) / denom
    brier_b = jnp.sum(jnp.where(inc, (pb[:, None] - yf[None, :]) ** 2, 0.0), axis=1) / denom
    gain = brier_b - brier
    ok_t = tvalid & (n0 >= k_side) & (n1 >= k_side)
    neg_inf = jnp.asarray(-jnp.inf, dt)
    # select by the total improvement over the included groups, so that a
    # threshold is not favoured for excluding the events its interval crosses
    best = jnp.argmax(jnp.where(ok_t, gain * n_inc.astype(dt), neg_inf))
    any_ok = jnp.any(ok_t)

    tau = taus[best]
    src = inc[best] & any_ok
    above = up[best]
    p = jnp.stack([p0[best], p1[best]])
    p_src = jnp.where(above, p[1], p[0])
    nan = jnp.asarray(jnp.nan, dt)
    reason = first_reason(
        [
            (m == 0, DiscoveryReason.NO_ELIGIBLE_EVENTS),
            ((n_ok == 0) & (m >= 2 * k_side), DiscoveryReason.NO_SPLIT),
            (~any_ok, DiscoveryReason.TOO_FEW_GROUPS),
            (gain[best] <= config.min_improvement, DiscoveryReason.NO_IMPROVEMENT),
        ]
    )
    ok = reason == DiscoveryReason.OK
    return dict(
        threshold=jnp.where(any_ok, tau, nan),
        support_lo=jnp.where(any_ok, jnp.min(jnp.where(src, x, jnp.inf)), nan),
        support_hi=jnp.where(any_ok, jnp.max(jnp.where(src, x, -jnp.inf)), nan),
        p=jnp.where(any_ok, p, nan),
        n=jnp.where(any_ok, jnp.stack([n0[best], n1[best]]), 0).astype(jnp.int32),
        n_pos=jnp.where(any_ok, jnp.stack([n0p[best], n1p[best]]), 0).astype(jnp.int32),
        p_base=jnp.where(any_ok, pb[best], nan),
        n_base=jnp.where(any_ok, n_inc[best], 0).astype(jnp.int32),
        n_base_pos=jnp.where(any_ok, n1p[best] + n0p[best], 0).astype(jnp.int32),
        brier=jnp.where(any_ok, brier[best], nan),
        brier_base=jnp.where(any_ok, brier_b[best], nan),
        n_groups=m,
        n_thresholds=jnp.sum(tvalid).astype(jnp.int32),
        selected_mask=selected,
        source_mask=src,
        crossing_mask=selected & iv.is_unknown(A[best]) & any_ok,
        counterexample_mask=src & (jnp.abs(p_src - yf) > 0.5),
        state=jnp.where(ok, RuleState.CANDIDATE, RuleState.NONE).astype(jnp.int32),
        status=jnp.where(ok, Status.SUPPORTED, Status.UNKNOWN).astype(jnp.int32),
        reason=reason,
    )


def _candidate(fit, events: Events, feature, context, dep_mask, revision, config):
    return RuleCandidate(
        feature=jnp.asarray(feature, jnp.int32),
        context=jnp.asarray(context, jnp.int32),
        source_ids=jnp.where(fit["source_mask"], events.event_id, -1).astype(jnp.int32),
        dep_mask=jnp.asarray(dep_mask, jnp.int32),
        revision=jnp.asarray(revision, jnp.int32),
        effect_window_s=float(config.effect_window_s),
        **fit,
    )


# --------------------------------------------------------------------------
# Discovery
# --------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("config",))
def discover(events: Events, context_id, feature_id, dep_mask, config: RuleConfig = RuleConfig()) -> RuleCandidate:
    """Discover a threshold rule for one feature within one matched context.

    Appendix "Conditional Rule Estimation", eq:rule_probability: keeps the
    earliest eligible event per group (valid, in ``context_id``, outcome
    observed, finite feature); tests a bounded set of midpoint thresholds;
    per threshold excludes events whose interval ``x +- x_err`` crosses it
    (``intervals.interval_ge`` is UNKNOWN) and requires
    ``min_groups_per_side`` groups on each side; branch probabilities
    ``(n_b^+ + 1)/(n_b + 2)``; keeps the threshold with the largest total
    Brier improvement (summed over its included groups, so excluding crossing
    events is not rewarded) over the same-context Laplace base rate on the
    same events; ``brier`` / ``brier_base`` are the per-group means.
    Only a strict improvement (> ``config.min_improvement``) gives state
    CANDIDATE; otherwise state NONE with a ``DiscoveryReason``.

    events: :class:`Events` of shape (n,), n >= 2. context_id, feature_id,
    dep_mask: int scalars. Returns :class:`RuleCandidate`.
    """
    if events.x.ndim != 1 or events.x.shape[0] < 2:
        raise ValueError(f"events must have shape (n,) with n >= 2, got {events.x.shape}")
    selected = select_earliest(_eligible(events, context_id), events.group, events.t)
    fit = _fit(events.x, events.x_err, events.y, selected, config)
    return _candidate(fit, events, feature_id, context_id, dep_mask, 0, config)


# --------------------------------------------------------------------------
# Group bootstrap
# --------------------------------------------------------------------------


def bootstrap_uniforms(key, n_resamples: int, n_groups: int, dtype=jnp.float32):
    """Registered bootstrap draws: (B, G) uniforms in [0, 1).

    Resample b draws group ``floor(u[b, i] * m)`` for i < m (m groups scored),
    i.e. m groups with replacement among the m scored groups.
    """
    return jax.random.uniform(key, (n_resamples, n_groups), dtype)


def _indices(u, m):
    mf = m.astype(u.dtype)
    return jnp.clip(jnp.floor(u * mf).astype(jnp.int32), 0, jnp.maximum(m - 1, 0))


def bootstrap_count_table(u):
    """Resample counts for every group count: (G, B, G) table.

    ``table[m - 1, b, j]`` = how often compacted group j is drawn in resample
    b when m groups are scored (from the same uniforms as the gather path, so
    both give the same resample means). Build once and share it across a
    batch of blocks registered with the same seed (common random numbers):
    the bootstrap becomes a matrix product. Build it in its own call and pass
    it into the jitted batch as an argument: built inside the same program it
    ran 2x slower on the CPU (XLA recomputation / constant handling).
    """
    B, G = u.shape
    ms = jnp.arange(1, G + 1, dtype=jnp.int32)
    g = jnp.arange(G, dtype=jnp.int32)

    def counts(m):
        idx = _indices(u, m)  # (B, G)
        use = (g < m)[None, :]
        onehot = (idx[:, :, None] == g[None, None, :]) & use[:, :, None]
        return jnp.sum(onehot, axis=1).astype(u.dtype)

    return jax.vmap(counts)(ms)


@functools.lru_cache(maxsize=64)
def expanded_alpha_table(level: float, n_max: int):
    """alpha'(m) for m = 0..n_max of the expanded percentile bound (numpy).

    ``alpha'(m) = Phi(sqrt(m/(m-1)) t_{1-level, m-1})`` for m >= 2 (always
    <= 1 - level); m < 2 maps to 0 (the minimum resample mean).
    """
    from scipy import stats

    a = 1.0 - level
    out = np.zeros(n_max + 1)
    for m in range(2, n_max + 1):
        out[m] = stats.norm.cdf(np.sqrt(m / (m - 1.0)) * stats.t.ppf(a, m - 1))
    return out


def _percentile_low(means, level: float, m=None, n_max: int = 0, expanded: bool = False):
    """Linear-interpolated lower percentile of the B resample means (numpy /
    scipy 'linear' quantile) at ``1 - level``, or at ``alpha'(m)`` when
    ``expanded`` (``m`` traced group count, ``n_max`` its static maximum)."""
    B = means.shape[-1]
    pos = (1.0 - level) * (B - 1)
    k1 = min(int(pos) + 1, B - 1)
    smallest = -jax.lax.top_k(-means, k1 + 1)[0]  # ascending, first k1 + 1
    if not expanded:
        k = int(pos)
        frac = pos - k
        return smallest[k] + frac * (smallest[k1] - smallest[k])
    table = jnp.asarray(expanded_alpha_table(float(level), int(n_max)), means.dtype)
    pos_m = table[jnp.clip(m, 0, n_max)] * (B - 1)  # <= pos
    k = jnp.clip(jnp.floor(pos_m).astype(jnp.int32), 0, k1)
    kk = jnp.minimum(k + 1, k1)
    frac = pos_m - k.astype(means.dtype)
    return smallest[k] + frac * (smallest[kk] - smallest[k])


def group_bootstrap(
    values, mask, level: float, *, key=None, n_resamples: int = 1000, u=None, table=None, expanded: bool = False
):
    """Percentile group-bootstrap lower bound of the mean of group values.

    values, mask: (G,) per-group aggregates and which groups are scored.
    Exactly one source of draws: ``key`` (with ``n_resamples``), registered
    uniforms ``u`` (B, G) or a shared ``bootstrap_count_table`` (G, B, G).
    Groups are resampled with replacement (m of the m scored groups); the
    bound is the linear-interpolated ``1 - level`` percentile of the B
    resample means (``scipy.stats.bootstrap(method='percentile',
    alternative='greater')``); with ``expanded`` at ``alpha'(m)`` instead
    (:func:`expanded_alpha_table`). Returns (bound, estimate, m); NaN for
    m == 0. Uniforms give indices ``floor(u m)`` (float resolution bias
    below m 2^-24, negligible).
    """
    G = values.shape[0]
    dt = values.dtype
    m = jnp.sum(mask, dtype=jnp.int32)
    order = jnp.argsort(~mask, stable=True)
    v = jnp.where(mask, values, 0.0)[order]
    mf = jnp.maximum(m, 1).astype(dt)
    estimate = jnp.sum(v) / mf
    if table is not None:
        if table.shape[0] != G or table.shape[2] != G:
            raise ValueError(f"table must have shape ({G}, B, {G}), got {table.shape}")
        C = table[jnp.maximum(m - 1, 0)]
        means = jnp.matmul(C, v, precision=_HI) / mf
    else:
        if u is None:
            if key is None:
                raise ValueError("group_bootstrap needs key, u or table")
            u = bootstrap_uniforms(key, n_resamples, G, dt)
        if u.shape[1] != G:
            raise ValueError(f"u must have shape (B, {G}), got {u.shape}")
        idx = _indices(u, m)
        use = (jnp.arange(G, dtype=jnp.int32) < m)[None, :]
        means = jnp.sum(jnp.where(use, v[idx], 0.0), axis=1) / mf
    bound = _percentile_low(means, level, m=m, n_max=G, expanded=expanded)
    nan = jnp.asarray(jnp.nan, dt)
    return jnp.where(m > 0, bound, nan), jnp.where(m > 0, estimate, nan), m


# --------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------


def register_block(
    n_groups: int,
    slots_per_group: int,
    margin: float = 0.0,
    min_groups: int = 8,
    min_per_branch: int = 2,
    min_coverage: float = 0.5,
    seed: int = 0,
    rule_revision: int = 0,
    block_id: int = 0,
    max_groups: int | None = None,
    max_slots: int | None = None,
    dtype=jnp.float32,
) -> ValidationBlock:
    """Register a block of ``n_groups`` x ``slots_per_group`` earliest
    attempts, padded to (max_groups, max_slots)."""
    G = n_groups if max_groups is None else max_groups
    S = slots_per_group if max_slots is None else max_slots
    if n_groups > G or slots_per_group > S:
        raise ValueError("block larger than its padded shape")
    reg = (np.arange(G)[:, None] < n_groups) & (np.arange(S)[None, :] < slots_per_group)
    reg = jnp.asarray(reg)
    return ValidationBlock(
        registered=reg,
        margin=jnp.asarray(margin, dtype),
        min_groups=jnp.asarray(min_groups, jnp.int32),
        min_per_branch=jnp.asarray(min_per_branch, jnp.int32),
        min_coverage=jnp.asarray(min_coverage, dtype),
        seed=jnp.asarray(seed, jnp.uint32),
        rule_revision=jnp.asarray(rule_revision, jnp.int32),
        block_id=jnp.asarray(block_id, jnp.int32),
    )


@jax.jit
def freeze_predictions(rule: RuleCandidate, block_features: BlockFeatures) -> FrozenPredictions:
    """Freeze the rule and its per-slot predictions before any outcome.

    Branch of each slot by the interval condition ``x +- x_err >= tau``
    (three-valued); a crossing interval makes the rule abstain (p_rule =
    p_base). Outcomes are not an argument, so they cannot shape predictions.
    """
    x = block_features.x
    lo, hi = iv.value_interval(x, block_features.x_err)
    branch = iv.interval_ge(lo, hi, rule.threshold.astype(x.dtype))
    p, pb = rule.p.astype(x.dtype), rule.p_base.astype(x.dtype)
    p_base = jnp.broadcast_to(pb, x.shape)
    p_rule = jnp.where(iv.is_true(branch), p[1], jnp.where(iv.is_false(branch), p[0], pb))
    return FrozenPredictions(rule=rule, branch=branch, p_rule=p_rule.astype(x.dtype), p_base=p_base)


def score_groups(frozen: FrozenPredictions, outcomes: BlockOutcomes, block: ValidationBlock) -> dict:
    """Group aggregates of a validation block (the bootstrap's data).

    Scored slots are registered, OBSERVED and have a TRUE/FALSE outcome. Per
    slot ``d = (p_base - y)^2 - (p_rule - y)^2``; per group the mean over
    scored slots. Returns dict with (G, S) ``scored``, ``pending``,
    ``recorded``; (G,) ``D`` (Brier improvement), ``brier_rule``,
    ``brier_base``, ``group_mask`` (>= 1 scored slot); () ``bad_pred``.
    """
    dt = frozen.p_rule.dtype
    reg = block.registered
    st = outcomes.status
    if st.shape != reg.shape or frozen.p_rule.shape != reg.shape:
        raise ValueError(f"outcomes and predictions must have the block shape {reg.shape}")
    recorded = (
        (st == SlotStatus.OBSERVED)
        | (st == SlotStatus.REJECTED)
        | (st == SlotStatus.INTERRUPTED)
        | (st == SlotStatus.UNOBSERVED)
    )
    scored = reg & (st == SlotStatus.OBSERVED) & _observed(outcomes.y)
    yf = iv.is_true(outcomes.y).astype(dt)
    d = (frozen.p_base - yf) ** 2 - (frozen.p_rule - yf) ** 2
    bad_pred = jnp.any(scored & ~(jnp.isfinite(frozen.p_rule) & jnp.isfinite(frozen.p_base)))
    d = jnp.where(scored, d, 0.0)
    n_s = jnp.sum(scored, axis=1, dtype=jnp.int32)
    ng = jnp.maximum(n_s, 1).astype(dt)
    return dict(
        scored=scored,
        pending=reg & ~recorded,
        recorded=recorded,
        D=jnp.sum(d, axis=1) / ng,
        brier_rule=jnp.sum(jnp.where(scored, (frozen.p_rule - yf) ** 2, 0.0), axis=1) / ng,
        brier_base=jnp.sum(jnp.where(scored, (frozen.p_base - yf) ** 2, 0.0), axis=1) / ng,
        group_mask=n_s > 0,
        bad_pred=bad_pred,
    )


@functools.partial(jax.jit, static_argnames=("config",))
def validate(
    frozen: FrozenPredictions,
    outcomes: BlockOutcomes,
    block: ValidationBlock,
    config: ValidationConfig = ValidationConfig(),
    table=None,
) -> ValidationReport:
    """Validate frozen predictions on a complete registered block.

    Appendix "Conditional Rule Estimation" (Validation) and "Independent Body
    Validation": every registered slot must hold a recorded attempt
    (REJECTED / INTERRUPTED / UNOBSERVED consume their slot and are not
    scored; PENDING makes the block incomplete); scored slots (OBSERVED with
    a TRUE/FALSE outcome) give a Brier improvement ``(p_base - y)^2 - (p_rule
    - y)^2``, averaged within each group, groups weighted equally; both
    branches need ``min_per_branch`` groups; the percentile group-bootstrap
    lower bound (level ``config.level``, ``config.n_resamples`` resamples
    drawn from the block's registered seed, or the shared ``table`` from
    :func:`bootstrap_count_table`) must exceed ``block.margin``.

    Shapes: (G, S) per slot. Returns :class:`ValidationReport`; every FAIL
    carries a ``ValidationReason``.
    """
    rule = frozen.rule
    dt = frozen.p_rule.dtype
    reg = block.registered
    sc = score_groups(frozen, outcomes, block)
    scored, D, gmask = sc["scored"], sc["D"], sc["group_mask"]
    if table is not None:
        if table.shape[1] != config.n_resamples:
            raise ValueError(f"table has {table.shape[1]} resamples, config says {config.n_resamples}")
        bound, est, m = group_bootstrap(D, gmask, config.level, table=table, expanded=config.expanded)
    else:
        key = jax.random.key(block.seed)
        bound, est, m = group_bootstrap(
            D, gmask, config.level, key=key, n_resamples=config.n_resamples, expanded=config.expanded
        )
    mf = jnp.maximum(m, 1).astype(dt)
    nan = jnp.asarray(jnp.nan, dt)
    pending, recorded, bad_pred = sc["pending"], sc["recorded"], sc["bad_pred"]
    br_rule, br_base = sc["brier_rule"], sc["brier_base"]

    up = jnp.any(scored & iv.is_true(frozen.branch), axis=1)
    dn = jnp.any(scored & iv.is_false(frozen.branch), axis=1)
    n_branch = jnp.stack([jnp.sum(dn), jnp.sum(up)]).astype(jnp.int32)
    n_reg = jnp.sum(reg).astype(jnp.int32)
    n_scored = jnp.sum(scored).astype(jnp.int32)
    coverage = n_scored.astype(dt) / jnp.maximum(n_reg, 1).astype(dt)
    is_cand = (rule.state == RuleState.CANDIDATE) | (rule.state == RuleState.WITHHELD)

    reason = first_reason(
        [
            (~is_cand, ValidationReason.NOT_A_CANDIDATE),
            (block.rule_revision != rule.revision, ValidationReason.STALE_BLOCK),
            (jnp.any(pending) | (n_reg == 0), ValidationReason.INCOMPLETE_BLOCK),
            (coverage < block.min_coverage.astype(dt), ValidationReason.LOW_COVERAGE),
            ((m < block.min_groups) | (m < 2), ValidationReason.TOO_FEW_GROUPS),
            (jnp.min(n_branch) < block.min_per_branch, ValidationReason.BRANCH_UNCOVERED),
            (bad_pred, ValidationReason.INVALID_PREDICTIONS),
            (~(bound > block.margin.astype(dt)), ValidationReason.BOUND_BELOW_MARGIN),
        ]
    )
    passed = reason == ValidationReason.OK
    invalid = (reason == ValidationReason.NOT_A_CANDIDATE) | (reason == ValidationReason.STALE_BLOCK) | (
        reason == ValidationReason.INVALID_PREDICTIONS
    )
    status = jnp.where(passed, Status.SUPPORTED, jnp.where(invalid, Status.INVALID, Status.UNKNOWN))
    return ValidationReport(
        passed=passed,
        status=status.astype(jnp.int32),
        reason=reason,
        bound=bound,
        estimate=est,
        brier_rule=jnp.where(m > 0, jnp.sum(jnp.where(gmask, br_rule, 0.0)) / mf, nan),
        brier_base=jnp.where(m > 0, jnp.sum(jnp.where(gmask, br_base, 0.0)) / mf, nan),
        margin=block.margin.astype(dt),
        level=jnp.asarray(config.level, dt),
        n_groups_registered=jnp.sum(jnp.any(reg, axis=1)).astype(jnp.int32),
        n_groups_scored=m,
        n_groups_branch=n_branch,
        n_slots_registered=n_reg,
        n_slots_scored=n_scored,
        n_slots_consumed=jnp.sum(reg & recorded & ~scored).astype(jnp.int32),
        n_slots_pending=jnp.sum(pending).astype(jnp.int32),
        n_slots_abstained=jnp.sum(scored & iv.is_unknown(frozen.branch)).astype(jnp.int32),
        coverage=coverage,
        rule_revision=block.rule_revision,
        block_id=block.block_id,
    )


@jax.jit
def publish(rule: RuleCandidate, report: ValidationReport) -> RuleCandidate:
    """Apply a validation verdict (alg:revision "publish only on PASS").

    A pass for the rule's own revision makes it ELIGIBLE; a failed CANDIDATE
    becomes REJECTED; a failed WITHHELD refit stays WITHHELD. Other states
    are unchanged.
    """
    ok = report.passed & (report.rule_revision == rule.revision)
    cand = rule.state == RuleState.CANDIDATE
    withheld = rule.state == RuleState.WITHHELD
    state = jnp.where(
        (cand | withheld) & ok,
        RuleState.ELIGIBLE,
        jnp.where(cand, RuleState.REJECTED, rule.state),
    ).astype(jnp.int32)
    return rule.replace(state=state)


# --------------------------------------------------------------------------
# Dependency-aware revision
# --------------------------------------------------------------------------


def dependent_rules(dep_mask, changed_mask):
    """eq:dependency: ``D_r intersect Delta D != {}`` as bitmask intersection.

    dep_mask: (...) int32 per rule; changed_mask: int. Returns (...) bool.
    """
    return (jnp.asarray(dep_mask, jnp.int32) & jnp.asarray(changed_mask, jnp.int32)) != 0


FeatureFn = Callable[..., tuple]


@functools.partial(jax.jit, static_argnames=("feature_fn", "config"))
def revise_rule(
    rule: RuleCandidate,
    events: Events,
    records,
    body,
    changed_mask,
    feature_fn: FeatureFn,
    config: RuleConfig = RuleConfig(),
) -> RuleCandidate:
    """Dependency-aware revision of one rule (alg:revision, eq:dependency).

    If ``rule.dep_mask`` intersects ``changed_mask``, the body-dependent
    feature is recomputed from the original event records under the new body
    (``feature_fn(records, body) -> (x (n,), x_err (n,), ok (n,) bool)``,
    e.g. :func:`gap_feature`), and threshold, support and statistics are
    refitted on the rule's original discovery sources (``selected_mask``)
    with feature id, outcomes and context fixed. The result is WITHHELD at
    ``revision + 1`` until a block registered for that revision passes
    (:func:`validate` then :func:`publish`). If a discovery source cannot be
    remeasured (``ok`` False) the rule keeps its numbers, is WITHHELD, with
    reason NOT_REMEASURABLE. Independent rules are returned unchanged.
    A rule in state NONE is never revised. vmap over rules for a knowledge
    base (``in_axes=(0, None, None, None, None)``).
    """
    x_new, err_new, ok = feature_fn(records, body)
    x_new = jnp.asarray(x_new, events.x.dtype)
    err_new = jnp.asarray(err_new, events.x.dtype)
    sel = rule.selected_mask
    remeasurable = jnp.all(ok | ~sel)
    fit = _fit(x_new, err_new, events.y, sel, config)
    refit = _candidate(fit, events, rule.feature, rule.context, rule.dep_mask, rule.revision + 1, config)
    withheld = jnp.asarray(RuleState.WITHHELD, jnp.int32)
    refit = refit.replace(state=withheld, effect_window_s=rule.effect_window_s)
    stale = rule.replace(
        state=withheld,
        revision=rule.revision + 1,
        status=jnp.asarray(Status.UNKNOWN, jnp.int32),
        reason=jnp.asarray(DiscoveryReason.NOT_REMEASURABLE, jnp.int32),
    )
    revised = jax.tree_util.tree_map(lambda a, b: jnp.where(remeasurable, a, b), refit, stale)
    act = dependent_rules(rule.dep_mask, changed_mask) & (rule.state != RuleState.NONE)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(act, a, b), revised, rule)


def gap_feature(records: ApproachRecords, geometry: FingertipGeometry):
    """Axial gap h = n^T (x_o - p_t - R_t r_j) per event (eq:relations,
    eq:functional_point), with an interval half-width

        h_err = h_meas_err + sum_k |(R_t^T n)_k| r_err_k.

    records: :class:`ApproachRecords` (n,); geometry: :class:`FingertipGeometry`.
    Returns (h (n,), h_err (n,), ok (n,) bool): ok is False for non-finite
    inputs or an approach direction that is not unit length (|1 - |n|| > 1e-3).
    """
    R = records.R_base_ee
    n = records.n_approach
    r = jnp.asarray(geometry.r_j, R.dtype)
    x_j = records.p_base_ee + jnp.einsum("nab,b->na", R, r, precision=_HI)
    h = jnp.sum(n * (records.x_o - x_j), axis=-1)
    nR = jnp.einsum("na,nab->nb", n, R, precision=_HI)  # (R^T n)^T
    h_err = records.h_meas_err + jnp.sum(jnp.abs(nR) * jnp.asarray(geometry.r_err, R.dtype)[None, :], axis=-1)
    unit = jnp.abs(jnp.linalg.norm(n, axis=-1) - 1.0) <= 1e-3
    ok = unit & jnp.isfinite(h) & jnp.isfinite(h_err) & (h_err >= 0)
    nan = jnp.asarray(jnp.nan, h.dtype)
    return jnp.where(ok, h, nan), jnp.where(ok, h_err, nan), ok


def gap_revision(records: ApproachRecords, delta_r):
    """eq:gap_revision: Delta h = -n^T R_t Delta r_j per event. (n,)"""
    R = records.R_base_ee
    return -jnp.einsum("na,nab,b->n", records.n_approach, R, jnp.asarray(delta_r, R.dtype), precision=_HI)
