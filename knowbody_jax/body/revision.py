"""Dependency-aware cross-episode revision over the stores (alg:revision),
and the one evaluation of K's applicability.

Paper: section "Dependency-Aware Revision" (eq:gap_revision, eq:dependency),
appendix "Candidate, Validation, and Publication" (algorithm alg:revision)
and "What Changes Under a Body Revision"; appendix "Conditional Rule
Estimation" ("Revalidation after a body correction").

The numbers come from ``estimators.rules`` (``discover``,
``dependent_rules``, ``revise_rule``, ``register_block``,
``freeze_predictions``, ``validate``, ``publish``, ``gap_feature``); this
module moves them between E, K and the body registry:

* ``approach_event`` / ``record_approach_event``: the event-time record of an
  approach interaction (measured flange pose, target, approach direction,
  opening, outcome, physical group) as an ``outcome`` evidence record. The
  recorded event never changes; features are recomputed from it.
* ``discover_rule``: a rule of K from recorded events under a body
  (``rules.discover`` on phi(e; B)), with its body dependencies (the
  component versions the feature was computed under) and the frozen
  candidate in its payload.
* ``revise_between_episodes``: alg:revision after a completed episode.
  Given a body candidate with its validation verdict (or a body already
  published at the boundary), B_{e+1} is published only on PASS; every
  rule whose dependencies intersect the changed components (eq:dependency,
  ``rules.dependent_rules`` on component bitmasks) is withheld under
  B_{e+1}; when all its discovery sources can be remeasured, its
  body-dependent feature is recomputed from the original events under
  B_{e+1} (an ``interpretation`` record citing them), refitted
  (``rules.revise_rule``: threshold, support and statistics change, the
  feature, outcomes and context do not), frozen and given a newly
  registered validation block (a ``validation`` record); independent rules
  are retained unchanged. (B_{e+1}, K_{e+1}) is published at this boundary
  (no episode may be open), so the next episode pins it.
* ``validate_withheld_rule``: score a withheld refit on its registered block
  (``rules.freeze_predictions`` then ``rules.validate``) and, on PASS,
  submit it as an eligible candidate; the registry publishes it at the next
  episode boundary.

Applicability (section "Body-Conditioned Interaction": "Rule applicability
is checked before relevance: a rule must match the current configuration,
body dependencies, and observed conditions"; appendix "Conditional Rule
Estimation", *Uncertain conditions*): ``applicable`` checks, in order and
stopping at the first failure, status, in-episode suspension (unresolved
counterevidence), configuration and body dependencies (eq:dependency,
``store.changed_components``); only an eligible rule has its conditions
evaluated, three-valued through ``estimators.intervals`` (any false -> not
applicable; else any unknown -> undetermined, the unknown conditions name
the evidence to acquire; else applicable). ``evaluate_interval_condition``
is the interval test (``intervals.interval_lt`` / ``_le`` / ``_gt`` /
``_ge`` / ``_in``), ``interval_evaluator`` a condition evaluator over
measured feature intervals, ``select_rules`` sorts K by verdict
(``store.Knowledge.select`` calls it). The store keeps no logic of its own.

Features: ``gap`` (eq:relations h = n^T (x_o - x_j), x_j by
eq:functional_point with r_j(g) from G at the event's opening; depends on C
and G) and ``gripper_opening`` (the measured opening; no body dependency).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

import knowbody_jax  # noqa: F401
import jax
import jax.numpy as jnp

from knowbody_jax.body.codec import decode_body
from knowbody_jax.body.snapshot import empty_table
from knowbody_jax.estimators import functional as fn
from knowbody_jax.estimators import intervals as iv
from knowbody_jax.estimators import rules as rl
from knowbody_jax.status import Status
from knowbody_jax.store.knowledge import Rule, RuleStatus, changed_components

__all__ = [
    "Applicability",
    "Selection",
    "applicable",
    "evaluate_interval_condition",
    "interval_evaluator",
    "select_rules",
    "FEATURES",
    "COMPONENT_BITS",
    "approach_event",
    "record_approach_event",
    "load_events",
    "feature_values",
    "discover_rule",
    "candidate_to_json",
    "candidate_from_json",
    "RevisionReport",
    "revise_between_episodes",
    "validate_withheld_rule",
    "RevisionError",
]

#: feature name -> (rules.Feature id, components it depends on)
FEATURES = {"gap": (int(rl.Feature.GAP), ("C", "G")),
            "gripper_opening": (int(rl.Feature.GRIPPER_OPENING), ()),
            "tilt": (int(rl.Feature.TILT), ())}
COMPONENT_BITS = {"C": int(rl.RuleDependency.CONFIGURATION), "G": int(rl.RuleDependency.GEOMETRY),
                  "R": int(rl.RuleDependency.RESPONSE), "D": int(rl.RuleDependency.SUPPORT),
                  "V": int(rl.RuleDependency.VALIDATION)}
OPENING_ERR_M = 5e-4  # half-width of a measured gripper opening (tendon length)
TILT_ERR_RAD = 5e-3  # half-width of a commanded flange tilt (the executor's orientation tracking)


class RevisionError(RuntimeError):
    pass


def _mask(components: Sequence[str]) -> int:
    m = 0
    for c in components:
        m |= COMPONENT_BITS[c]
    return m


def _bucket(n: int) -> int:
    return max(8, 1 << max(0, n - 1).bit_length())


# ------------------------------------------------------------------ events
def approach_event(p_base_ee, R_base_ee, x_o, n_approach, opening_m: float, outcome: bool | None, group: int,
                   *, h_meas_err: float = 0.002, context: int = 0, t: float = 0.0,
                   part: str = "fingertip_center", note: str = "") -> dict:
    """Content of an approach-event ``outcome`` record (base frame, m).

    ``outcome``: the specified outcome occurred (True), was not observed to
    occur (False) or is unobserved (None: unknown)."""
    R = np.asarray(R_base_ee, float).reshape(3, 3)
    return {"event": "approach", "part": part, "p_base_ee": np.asarray(p_base_ee, float).reshape(3).tolist(),
            "R_base_ee": R.tolist(), "x_o": np.asarray(x_o, float).reshape(3).tolist(),
            "n_approach": np.asarray(n_approach, float).reshape(3).tolist(), "h_meas_err": float(h_meas_err),
            "opening_m": float(opening_m), "outcome": None if outcome is None else bool(outcome),
            "group": int(group), "context": int(context), "t": float(t), "frame": "base", "ee_frame": "flange",
            "note": note}


def record_approach_event(evidence, episode_id: str | None, content: Mapping, *, observation_id: str | None = None,
                          source_ids: Sequence[str] = ()):
    """Append an approach event (``approach_event`` content) to E."""
    return evidence.append("outcome", dict(content), episode_id=episode_id, observation_id=observation_id,
                           source_ids=list(source_ids))


def load_events(evidence, event_ids: Sequence[str], n_pad: int | None = None):
    """(records (ApproachRecords, openings (n,)), y, group, context, t, ok (n,)) from
    E, padded to ``n_pad`` (default a power-of-two bucket >= 8). ``ok`` is
    False for padding and for records that are missing or not approach
    events (they cannot be remeasured)."""
    n = len(event_ids)
    N = _bucket(n) if n_pad is None else n_pad
    if N < n:
        raise ValueError(f"n_pad {N} < {n} events")
    p = np.zeros((N, 3))
    R = np.tile(np.eye(3), (N, 1, 1))
    xo = np.zeros((N, 3))
    nn = np.tile(np.array([0.0, 0.0, 1.0]), (N, 1))
    he = np.zeros(N)
    g = np.zeros(N)
    y = np.full(N, int(iv.UNKNOWN))
    grp = np.full(N, -1)
    ctx = np.zeros(N, int)
    t = np.zeros(N)
    ok = np.zeros(N, bool)
    for i, eid in enumerate(event_ids):
        try:
            c = evidence.get(eid).content
        except Exception:
            continue
        if not isinstance(c, Mapping) or c.get("event") != "approach":
            continue
        try:
            p[i], R[i], xo[i], nn[i] = c["p_base_ee"], c["R_base_ee"], c["x_o"], c["n_approach"]
            he[i], g[i] = c["h_meas_err"], c["opening_m"]
            grp[i], ctx[i], t[i] = c["group"], c["context"], c["t"]
        except (KeyError, ValueError, TypeError):
            continue
        y[i] = int(iv.UNKNOWN) if c["outcome"] is None else int(iv.TRUE if c["outcome"] else iv.FALSE)
        ok[i] = True
    dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    recs = rl.ApproachRecords(p_base_ee=jnp.asarray(p, dt), R_base_ee=jnp.asarray(R, dt), x_o=jnp.asarray(xo, dt),
                              n_approach=jnp.asarray(nn, dt), h_meas_err=jnp.asarray(he, dt))
    return (recs, jnp.asarray(g, dt)), y, grp, ctx, t, ok


def _gap_at_openings(records_g, table: fn.PartOffsetTable):
    """``feature_fn`` for ``rules.revise_rule``: the gap of each event with
    r_j(g) at that event's opening (``functional.offset_at``), through
    ``rules.gap_feature`` (eq:relations, eq:functional_point)."""
    records, g = records_g
    off = jax.vmap(lambda gg: fn.offset_at(table, gg))(g)

    def one(rec, r, e):
        h, he, ok = rl.gap_feature(jax.tree_util.tree_map(lambda a: a[None], rec), rl.FingertipGeometry(r, e))
        return h[0], he[0], ok[0]

    r = jnp.where(jnp.isfinite(off.r_ee), off.r_ee, jnp.zeros_like(off.r_ee))
    e = jnp.where(jnp.isfinite(off.envelope), off.envelope, jnp.zeros_like(off.envelope))
    h, he, ok = jax.vmap(one)(records, r, e)
    ok = ok & (off.status == Status.SUPPORTED)
    nan = jnp.asarray(jnp.nan, h.dtype)
    return jnp.where(ok, h, nan), jnp.where(ok, he, nan), ok


def _opening_feature(records_g, table):
    del table
    _, g = records_g
    return g, jnp.full_like(g, OPENING_ERR_M), jnp.isfinite(g)


def _tilt_feature(records_g, table):
    """Flange tilt from tool-down (rad), ``arccos(-R[2, 2])`` of the
    event's flange orientation: no body component."""
    del table
    records, _ = records_g
    c = -records.R_base_ee[:, 2, 2]
    ok = jnp.isfinite(c)
    return jnp.arccos(jnp.clip(jnp.where(ok, c, 1.0), -1.0, 1.0)), jnp.full_like(c, TILT_ERR_RAD), ok


_FEATURE_FNS = {"gap": _gap_at_openings, "gripper_opening": _opening_feature, "tilt": _tilt_feature}


@functools.partial(jax.jit, static_argnames=("feature",))
def _features_jit(records_g, table, feature: str):
    return _FEATURE_FNS[feature](records_g, table)


def _table(body, part: str) -> fn.PartOffsetTable:
    view = decode_body(body)
    if part not in view.parts:
        raise RevisionError(f"body {body.body_id} has no functional part {part!r}")
    return view.parts[part]


def feature_values(body, records_g, feature: str = "gap", part: str = "fingertip_center"):
    """phi(e; B) for padded events: (x (n,), x_err (n,), ok (n,)) as numpy."""
    table = _table(body, part) if FEATURES[feature][1] else empty_table()
    return tuple(np.asarray(a) for a in _features_jit(records_g, table, feature))


def _events(x, x_err, y, grp, ctx, t, ok):
    dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    x = np.where(ok, x, 0.0)
    x_err = np.where(ok, x_err, 0.0)
    return rl.Events(x=jnp.asarray(x, dt), x_err=jnp.asarray(x_err, dt), y=jnp.asarray(y, iv.TRUTH_DTYPE),
                     group=jnp.asarray(grp, jnp.int32), context=jnp.asarray(ctx, jnp.int32),
                     t=jnp.asarray(t, dt), event_id=jnp.arange(len(x), dtype=jnp.int32),
                     valid=jnp.asarray(ok))


# ------------------------------------------------------- candidate payloads
def candidate_to_json(c: rl.RuleCandidate) -> dict:
    """A RuleCandidate as JSON (NaN as null), for a rule's payload."""
    out = {}
    for f in dataclasses.fields(c):
        v = getattr(c, f.name)
        if f.name == "effect_window_s":
            out[f.name] = float(v)
            continue
        a = np.asarray(v)
        kind = a.dtype.kind
        lst = a.tolist()

        def clean(z):
            if isinstance(z, list):
                return [clean(q) for q in z]
            if isinstance(z, float) and not math.isfinite(z):
                return None
            return z

        out[f.name] = {"dtype": "bool" if kind == "b" else ("int32" if kind in "iu" else "float"), "value": clean(lst)}
    return out


def candidate_from_json(d: Mapping) -> rl.RuleCandidate:
    dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    kw = {}
    for f in dataclasses.fields(rl.RuleCandidate):
        if f.name == "effect_window_s":
            kw[f.name] = float(d.get(f.name, 12.0))
            continue
        spec = d[f.name]
        val = spec["value"]

        def fill(z):
            if isinstance(z, list):
                return [fill(q) for q in z]
            return np.nan if z is None else z

        if spec["dtype"] == "bool":
            kw[f.name] = jnp.asarray(np.asarray(val, bool))
        elif spec["dtype"] == "int32":
            kw[f.name] = jnp.asarray(np.asarray(val, np.int32))
        else:
            kw[f.name] = jnp.asarray(np.asarray(fill(val), float), dt)
    return rl.RuleCandidate(**kw)


def _sources(mask, event_ids) -> list[str]:
    m = np.asarray(mask)
    return [e for i, e in enumerate(event_ids) if i < m.shape[0] and m[i]]


def discover_rule(store, event_ids: Sequence[str], body, *, rule_id: str, feature: str = "gap",
                  part: str = "fingertip_center", context_id: int = 0, effect: str = "",
                  action_relation: str = "approach", config: rl.RuleConfig = rl.RuleConfig()):
    """Discover a threshold rule from recorded events under ``body``.

    Returns ``(rule, candidate)``: ``rule`` is a ``store.Rule`` (ELIGIBLE:
    publish it only after it passed validation) or None when discovery found
    no improving threshold; ``candidate`` is the ``rules.RuleCandidate``.
    """
    if feature not in FEATURES:
        raise ValueError(f"feature must be one of {sorted(FEATURES)}")
    fid, deps = FEATURES[feature]
    records_g, y, grp, ctx, t, ok = load_events(store.evidence, event_ids)
    x, x_err, fok = feature_values(body, records_g, feature, part)
    ok = ok & fok
    ev = _events(x, x_err, y, grp, ctx, t, ok)
    cand = rl.discover(ev, context_id, fid, _mask(deps), config)
    if int(cand.state) != rl.RuleState.CANDIDATE:
        return None, cand
    rule = _rule_from(rule_id, feature, part, deps, body, cand, list(event_ids), ev, effect, action_relation,
                      version=1, parent=None, status="eligible", reason="")
    return rule, cand


def _rule_from(rule_id, feature, part, deps, body, cand, event_ids, ev, effect, action_relation, *, version,
               parent, status, reason, extra: Mapping | None = None):
    thr = float(cand.threshold)
    lo, hi = float(cand.support_lo), float(cand.support_hi)
    payload = {"estimator": "rules.discover (eq:rule_probability)", "feature": feature, "part": part,
               "threshold": thr, "branch": "1[x >= threshold]",
               "p": [float(v) for v in np.asarray(cand.p)], "n_groups": int(cand.n_groups),
               "revision": int(cand.revision), "discovery_event_ids": list(event_ids),
               "n_padded": int(ev.x.shape[0]), "candidate": candidate_to_json(cand),
               "features": {"x": _clean_list(ev.x, ev.valid), "x_err": _clean_list(ev.x_err, ev.valid)},
               **(dict(extra) if extra else {})}
    versions = body.component_versions
    return Rule(
        rule_id=rule_id, feature=feature, config_id=body.config_id,
        body_dependencies={c: versions[c] for c in deps},
        conditions=({"name": f"{feature}_in_support", "feature": feature, "op": "in", "threshold": [lo, hi]},)
        if math.isfinite(lo) and math.isfinite(hi) else (),
        context={"context_id": int(cand.context), "part": part}, action_relation=action_relation, effect=effect,
        payload=payload, support={"interval": [lo, hi] if math.isfinite(lo) else None,
                                  "n_groups": int(cand.n_groups)},
        status=status, status_reason=reason, version=version, parent_rule_version=parent,
        source_event_ids=tuple(_sources(cand.source_mask, event_ids)),
        counterexample_ids=tuple(_sources(cand.counterexample_mask, event_ids)))


def _clean_list(x, valid) -> list:
    x, v = np.asarray(x, float), np.asarray(valid, bool)
    return [float(a) if (b and math.isfinite(a)) else None for a, b in zip(x, v)]


# -------------------------------------------------------------- revision
@dataclasses.dataclass(frozen=True)
class RevisionReport:
    """What ``revise_between_episodes`` did (ids of everything it wrote)."""

    completed_episode: str
    parent_body_id: str
    body_id: str
    body_published: bool
    changed_components: tuple[str, ...]
    knowledge_id: str
    retained: tuple[str, ...]
    refitted: tuple[dict, ...]
    withheld: tuple[dict, ...]
    record_ids: tuple[str, ...]
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"refitted": list(self.refitted), "withheld": list(self.withheld)}


@dataclasses.dataclass(frozen=True)
class BlockPlan:
    """The validation plan registered for a refitted rule (fixed before any
    validation outcome): groups x slots of earliest attempts, margin and
    minimum counts (``rules.register_block``)."""

    n_groups: int = 8
    slots_per_group: int = 1
    margin: float = 0.0
    min_groups: int = 8
    min_per_branch: int = 2
    min_coverage: float = 0.5
    seed: int = 0


def revise_between_episodes(store, completed_episode_id: str, candidate=None, validation: Mapping | None = None, *,
                            rule_config: rl.RuleConfig = rl.RuleConfig(), block_plan: BlockPlan = BlockPlan(),
                            note: str = "") -> RevisionReport:
    """alg:revision after episode ``completed_episode_id`` (module docstring).

    ``candidate``: a frozen ``store.Body`` proposed from the episode's
    evidence (its parent is the episode's pin) and ``validation`` its frozen
    verdict (a mapping with ``passed``; the component validation itself is
    the caller's, e.g. independent geometric observations for G). Without a
    candidate, the currently published body is B_{e+1} (e.g. one that
    ``Registry.end_episode`` published from a submitted candidate).
    Raises ``RevisionError`` while an episode is open or before this one ended.
    """
    from knowbody_jax.store import Knowledge

    reg, ev = store.registry, store.evidence
    pin = reg.pin(completed_episode_id)
    if pin.ended_at is None:
        raise RevisionError(f"episode {completed_episode_id!r} is still open: alg:revision runs between "
                            "episodes (end it first; its pin is never changed under it)")
    if reg.open_episode() is not None:
        raise RevisionError(f"episode {reg.open_episode().episode_id!r} is open: publish only at a boundary")
    B_e = reg.get_body(pin.body_id)
    head = reg.published_body()
    written: list[str] = []
    notes: list[str] = []
    published_body = False
    if candidate is not None:
        v = dict(validation or {})
        passed = v.get("passed") is True
        cand_rec = ev.append("body_candidate", {
            "what": "body candidate (frozen)", "body_id": candidate.body_id, "parent_body_id": B_e.body_id,
            "changed_components": list(candidate.changed_components(B_e)), "validation": v, "passed": passed,
            "component_versions": candidate.component_versions}, episode_id=completed_episode_id,
            source_ids=[s for s in v.get("source_ids", ()) if isinstance(s, str) and s in ev])
        written.append(cand_rec.record_id)
        if passed:
            B_next = candidate
            published_body = candidate.body_id != head.body_id
        else:
            B_next = head
            notes.append(f"candidate {candidate.body_id} did not pass validation: B_(e+1) = {head.body_id}")
    else:
        B_next = head
    changed = B_next.changed_components(B_e)
    changed_mask = _mask(changed)
    new_versions = B_next.component_versions
    K = reg.published_knowledge()
    retained, refitted, withheld, new_rules = [], [], [], []
    for k_i, rule in enumerate(K.rules):
        if rule.status is RuleStatus.RETIRED:
            new_rules.append(rule)
            continue
        dep_mask = _mask([c for c in rule.body_dependencies if c in COMPONENT_BITS])
        dependent = bool(rl.dependent_rules(dep_mask, changed_mask))
        stale = bool(changed_components(rule.body_dependencies, new_versions))
        if not (dependent or stale):
            retained.append(rule.rule_id)
            new_rules.append(rule)
            continue
        hit = sorted(set(changed) & set(rule.body_dependencies)) or sorted(
            changed_components(rule.body_dependencies, new_versions))
        outcome = _revise_one(store, completed_episode_id, rule, B_e, B_next, changed_mask, hit, rule_config,
                              block_plan, k_i)
        written += outcome["record_ids"]
        new_rules.append(outcome["rule"])
        (refitted if outcome["refitted"] else withheld).append(
            {k: v for k, v in outcome.items() if k not in ("rule", "refitted")})
    K_next = Knowledge.of(new_rules)
    if published_body or K_next.knowledge_id != K.knowledge_id:
        reg.publish(B_next, K_next, note=note or f"alg:revision after {completed_episode_id}: changed "
                                              f"{','.join(changed) or 'none'}")
    h = reg.head()
    pub = ev.append("publication", {
        "what": "alg:revision", "completed_episode": completed_episode_id, "parent_body_id": B_e.body_id,
        "body_id": B_next.body_id, "body_published": published_body, "knowledge_id": h[1],
        "changed_components": list(changed), "retained": retained,
        "refitted": [r["rule_id"] for r in refitted], "withheld": [r["rule_id"] for r in withheld]},
        episode_id=completed_episode_id, source_ids=written)
    written.append(pub.record_id)
    return RevisionReport(completed_episode_id, B_e.body_id, B_next.body_id, published_body, tuple(changed), h[1],
                          tuple(retained), tuple(refitted), tuple(withheld), tuple(written), tuple(notes))


def _revise_one(store, episode_id, rule, B_e, B_next, changed_mask, hit, rule_config, plan: BlockPlan, k_i):
    """Withhold one dependent rule; recompute + refit + register when possible."""
    ev = store.evidence
    p = rule.payload
    feature, part = p.get("feature", rule.feature), p.get("part", "fingertip_center")
    event_ids = list(p.get("discovery_event_ids", ()))
    base = {"rule_id": rule.rule_id, "changed": hit, "record_ids": []}

    def withhold(why: str):
        r = dataclasses.replace(rule, status="withheld", status_reason=why)
        return {**base, "rule": r, "refitted": False, "reason": why}

    if feature not in FEATURES or "candidate" not in p or not event_ids:
        return withhold(f"depends on changed {','.join(hit)}; no recorded discovery sources to remeasure "
                        f"under {B_next.body_id}")
    records_g, y, grp, ctx, t, ok = load_events(ev, event_ids, int(p.get("n_padded", 0)) or None)
    cand = candidate_from_json(p["candidate"])
    sel = np.asarray(cand.selected_mask)
    if sel.shape[0] != ok.shape[0] or np.any(sel & ~ok):
        return withhold(f"depends on changed {','.join(hit)}; a discovery source cannot be read from E, so the "
                        "rule cannot be remeasured under the new body")
    try:
        table = _table(B_next, part) if FEATURES[feature][1] else empty_table()
    except RevisionError as e:
        return withhold(f"depends on changed {','.join(hit)}; {e}")
    x_old = np.asarray(p.get("features", {}).get("x", []), dtype=object)
    x_new, err_new, fok = (np.asarray(a) for a in _features_jit(records_g, table, feature))
    events = _events(np.where(ok, x_new, 0.0), np.where(ok, err_new, 0.0), y, grp, ctx, t, ok)
    refit = rl.revise_rule(cand, events, records_g, table, jnp.int32(changed_mask),
                           feature_fn=_FEATURE_FNS[feature], config=rule_config)
    n = len(event_ids)
    old_branch = [None if x_old[i] is None else bool(float(x_old[i]) >= float(cand.threshold))
                  for i in range(min(n, len(x_old)))]
    new_branch = [bool(x_new[i] >= float(refit.threshold)) if (fok[i] and math.isfinite(float(refit.threshold)))
                  else None for i in range(n)]
    interp = ev.interpret(event_ids, {
        "what": "body-dependent features recomputed from the original events", "rule_id": rule.rule_id,
        "feature": feature, "part": part, "under_body_id": B_next.body_id, "previous_body_id": B_e.body_id,
        "changed_components": hit, "x_previous": [None if v is None else float(v) for v in x_old[:n]],
        "x": [float(v) if fok[i] else None for i, v in enumerate(x_new[:n])],
        "x_err": [float(v) if fok[i] else None for i, v in enumerate(err_new[:n])],
        "outcomes_unchanged": True, "note": "recorded events, actions and outcomes are not modified"},
        episode_id=episode_id, observation_id=None)
    base["record_ids"].append(interp.record_id)
    if int(refit.reason) == rl.DiscoveryReason.NOT_REMEASURABLE or not np.all(fok[:n][sel[:n]]):
        r = dataclasses.replace(rule, status="withheld", status_reason=(
            f"depends on changed {','.join(hit)}; a discovery source cannot be remeasured under {B_next.body_id}"))
        return {**base, "rule": r, "refitted": False, "reason": r.status_reason}
    blk = rl.register_block(plan.n_groups, plan.slots_per_group, margin=plan.margin, min_groups=plan.min_groups,
                            min_per_branch=plan.min_per_branch, min_coverage=plan.min_coverage, seed=plan.seed,
                            rule_revision=int(refit.revision), block_id=k_i)
    block_json = {"n_groups": plan.n_groups, "slots_per_group": plan.slots_per_group, "margin": plan.margin,
                  "min_groups": plan.min_groups, "min_per_branch": plan.min_per_branch,
                  "min_coverage": plan.min_coverage, "seed": plan.seed, "rule_revision": int(refit.revision),
                  "block_id": int(blk.block_id)}
    moved = [event_ids[i] for i in range(min(n, len(old_branch))) if old_branch[i] is not None
             and new_branch[i] is not None and old_branch[i] != new_branch[i]]
    reg_rec = ev.append("validation", {
        "what": "validation block registration (frozen before outcomes)", "rule_id": rule.rule_id,
        "rule_version": rule.version + 1, "rule_revision": int(refit.revision), "block": block_json,
        "frozen_candidate": candidate_to_json(refit), "threshold": float(refit.threshold),
        "feature": feature, "part": part, "body_id": B_next.body_id,
        "requires": "new independent groups (not the discovery groups, not earlier validation outcomes)"},
        episode_id=episode_id, source_ids=[interp.record_id])
    base["record_ids"].append(reg_rec.record_id)
    why = (f"refitted under {B_next.body_id} (changed {','.join(hit)}); withheld until validation block "
           f"{reg_rec.record_id} passes")
    new_rule = _rule_from(rule.rule_id, feature, part, FEATURES[feature][1], B_next, refit, event_ids, events,
                          rule.effect, rule.action_relation, version=rule.version + 1, parent=rule.version,
                          status="withheld", reason=why,
                          extra={"validation_block_record_id": reg_rec.record_id, "block": block_json,
                                 "previous_threshold": float(cand.threshold)})
    return {**base, "rule": new_rule, "refitted": True, "reason": why, "old_threshold": float(cand.threshold),
            "new_threshold": float(refit.threshold), "moved_events": moved,
            "validation_block_record_id": reg_rec.record_id}


def validate_withheld_rule(store, rule_id: str, block_event_ids: Sequence[Sequence[str | None]],
                           config: rl.ValidationConfig = rl.ValidationConfig()) -> dict:
    """Score a withheld refit on its registered block; submit it on PASS.

    ``block_event_ids``: (G, S) event ids of the registered slots in slot
    order (None: the slot has no recorded attempt). Each slot's feature is
    computed under the published body before its outcome is read
    (``rules.freeze_predictions`` then ``rules.validate``). Returns the
    report as JSON; on PASS the rule is submitted as an ELIGIBLE candidate
    (``Registry.submit_rule_candidate``) and publishes at the next boundary.
    """
    import dataclasses as dc

    reg, ev = store.registry, store.evidence
    K = reg.published_knowledge()
    rule = K.get(rule_id)
    if rule.status is not RuleStatus.WITHHELD or "validation_block_record_id" not in rule.payload:
        raise RevisionError(f"rule {rule_id} is not a withheld refit with a registered block")
    blk_rec = ev.get(rule.payload["validation_block_record_id"])
    bj = blk_rec.content["block"]
    G, S = bj["n_groups"], bj["slots_per_group"]
    if len(block_event_ids) != G or any(len(r) != S for r in block_event_ids):
        raise ValueError(f"block_event_ids must be {G} x {S} (the registered block)")
    blk = rl.register_block(G, S, margin=bj["margin"], min_groups=bj["min_groups"],
                            min_per_branch=bj["min_per_branch"], min_coverage=bj["min_coverage"], seed=bj["seed"],
                            rule_revision=bj["rule_revision"], block_id=bj["block_id"])
    flat = [e for row in block_event_ids for e in row]
    ids = [e if e is not None else "" for e in flat]
    records_g, y, _, _, _, ok = load_events(ev, ids, n_pad=_bucket(len(ids)))
    body = reg.published_body()
    x, x_err, fok = feature_values(body, records_g, rule.payload["feature"],
                                   rule.payload.get("part", "fingertip_center"))
    m = len(ids)
    dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    good = ok[:m] & fok[:m]
    bf = rl.BlockFeatures(x=jnp.asarray(np.where(good, x[:m], 0.0).reshape(G, S), dt),
                          x_err=jnp.asarray(np.where(good, x_err[:m], 0.0).reshape(G, S), dt))
    cand = candidate_from_json(blk_rec.content["frozen_candidate"])
    frozen = rl.freeze_predictions(cand, bf)
    status = np.where(good, int(rl.SlotStatus.OBSERVED), np.where(ok[:m], int(rl.SlotStatus.UNOBSERVED),
                                                                   int(rl.SlotStatus.PENDING)))
    out = rl.BlockOutcomes(y=jnp.asarray(y[:m].reshape(G, S), iv.TRUTH_DTYPE),
                           status=jnp.asarray(status.reshape(G, S), jnp.int32))
    report = rl.validate(frozen, out, blk, config)
    rep = {f.name: np.asarray(getattr(report, f.name)).tolist() for f in dc.fields(report)}
    rep = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in rep.items()}
    rep_rec = ev.append("validation", {"what": "validation report", "rule_id": rule_id,
                                       "rule_version": rule.version, "report": rep,
                                       "block_record_id": blk_rec.record_id},
                        source_ids=[blk_rec.record_id] + sorted({e for e in flat if e and e in ev}))
    passed = bool(report.passed)
    result = {"passed": passed, "report": rep, "report_record_id": rep_rec.record_id, "candidate_id": None}
    if passed:
        eligible = dc.replace(rule, status="eligible", status_reason="", validation_report_id=rep_rec.record_id)
        result["candidate_id"] = reg.submit_rule_candidate(eligible, {"passed": True,
                                                                      "report_record_id": rep_rec.record_id})
    return result


# ------------------------------------------------------------ applicability
ConditionEvaluator = Callable[[Rule, Mapping[str, Any]], "bool | None"]


@dataclasses.dataclass(frozen=True)
class Applicability:
    """Outcome of ``applicable``.

    ``verdict``: ``ineligible`` (status, suspension, configuration or body
    dependency; conditions not evaluated), ``not_applicable`` (a condition is
    false), ``undetermined`` (no condition false, some unknown) or
    ``applicable`` (all true).
    """

    rule_id: str
    eligible: bool
    verdict: str
    reason: str
    false_conditions: tuple[str, ...] = ()
    unknown_conditions: tuple[str, ...] = ()

    @property
    def applies(self) -> bool:
        return self.verdict == "applicable"

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"false_conditions": list(self.false_conditions),
                                           "unknown_conditions": list(self.unknown_conditions)}


@dataclasses.dataclass(frozen=True)
class Selection:
    """Rules sorted by verdict; ``ineligible`` keeps withheld rules visible."""

    applicable: tuple[Applicability, ...]
    undetermined: tuple[Applicability, ...]
    not_applicable: tuple[Applicability, ...]
    ineligible: tuple[Applicability, ...]

    @property
    def evidence_to_acquire(self) -> dict[str, tuple[str, ...]]:
        return {a.rule_id: a.unknown_conditions for a in self.undetermined}


_TRUTH = {int(iv.TRUE): True, int(iv.FALSE): False}


def _truth(code) -> bool | None:
    return _TRUTH.get(int(np.asarray(code)))


def _as_truth(v, rid: str, name: str) -> int:
    """An evaluator's True / False / None as an intervals truth code."""
    if isinstance(v, np.bool_):
        v = bool(v)
    if v is None:
        return int(iv.UNKNOWN)
    if v is True or v is False:
        return int(iv.TRUE if v else iv.FALSE)
    raise TypeError(f"condition evaluator returned {v!r} for {rid}/{name}; expected True, False or None")


def applicable(rule: Rule, config_id: str, body_component_versions: Mapping[str, str],
               condition_evaluator: ConditionEvaluator | None,
               suspended: Mapping[str, str] | None = None) -> Applicability:
    """Is ``rule`` eligible under this configuration and body, and do its
    conditions hold (module docstring)? Eligibility is decided before any
    condition is evaluated.

    ``condition_evaluator(rule, condition) -> True | False | None`` (None =
    unknown); a rule with conditions and no evaluator is undetermined.
    ``suspended``: rule id -> reason for rules with unresolved in-episode
    counterevidence (``WorkingState.suspended()``).
    """
    rid = rule.rule_id
    if rule.status is not RuleStatus.ELIGIBLE:
        return Applicability(rid, False, "ineligible", f"{rule.status.value}: {rule.status_reason}")
    if suspended and rid in suspended:
        return Applicability(rid, False, "ineligible", f"suspended in this episode: {suspended[rid]}")
    if rule.config_id != config_id:
        return Applicability(rid, False, "ineligible",
                             f"configuration mismatch: rule learned under {rule.config_id}, "
                             f"current configuration {config_id}")
    changed = changed_components(rule.body_dependencies, body_component_versions)
    if changed:
        parts = [f"{c} {rule.body_dependencies[c]} -> {body_component_versions.get(c, 'absent')}" for c in changed]
        return Applicability(rid, False, "ineligible",
                             "body dependency changed (withheld until revalidated): " + ", ".join(parts))
    names = [c["name"] for c in rule.conditions]
    codes = np.asarray([int(iv.UNKNOWN) if condition_evaluator is None
                        else _as_truth(condition_evaluator(rule, c), rid, c["name"]) for c in rule.conditions],
                       np.int8)
    false_c = tuple(n for n, k in zip(names, codes) if k == iv.FALSE)
    unknown_c = tuple(n for n, k in zip(names, codes) if k == iv.UNKNOWN)
    verdict = _truth(iv.kleene_all(codes)) if len(codes) else True  # Kleene conjunction of the conditions
    if verdict is False:
        return Applicability(rid, True, "not_applicable", "condition false: " + ", ".join(false_c), false_c,
                             unknown_c)
    if verdict is None:
        return Applicability(rid, True, "undetermined", "condition unknown: " + ", ".join(unknown_c), (),
                             unknown_c)
    return Applicability(rid, True, "applicable", "all conditions hold")


_OPS = {"<": iv.interval_lt, "<=": iv.interval_le, ">": iv.interval_gt, ">=": iv.interval_ge}


def evaluate_interval_condition(lo: float, hi: float, op: str, threshold) -> bool | None:
    """Three-valued test of a measured interval [lo, hi] against a condition
    (appendix "Conditional Rule Estimation", *Uncertain conditions*): true
    when the whole interval satisfies it, false when the interval excludes
    it, unknown (None) otherwise, and for non-finite bounds or lo > hi.
    ``op`` is one of ``< <= > >=`` (scalar threshold) or ``in`` ([a, b]).
    Evaluated by ``estimators.intervals`` under XLA, whose CPU backend
    flushes subnormal numbers (|x| < 2.2e-308) to zero: such bounds compare
    as 0."""
    if op != "in" and op not in _OPS:
        raise ValueError(f"op must be one of {(*_OPS, 'in')}, got {op!r}")
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return None
    if op == "in":
        a, b = (float(x) for x in threshold)
        return _truth(iv.interval_in(lo, hi, a, b))
    return _truth(_OPS[op](lo, hi, float(threshold)))


def interval_evaluator(intervals: Mapping[str, tuple[float, float] | None]) -> ConditionEvaluator:
    """A condition evaluator over measured feature intervals
    ``{feature: (lo, hi) or None}``; conditions read ``feature``, ``op`` and
    ``threshold``. A feature that is absent or None is unknown."""

    def evaluate(rule: Rule, cond: Mapping[str, Any]) -> bool | None:
        feat = cond.get("feature", rule.feature)
        v = intervals.get(feat)
        if v is None or "op" not in cond or "threshold" not in cond:
            return None
        return evaluate_interval_condition(v[0], v[1], cond["op"], cond["threshold"])

    return evaluate


def select_rules(rules, config_id: str, body_component_versions: Mapping[str, str],
                 condition_evaluator: ConditionEvaluator | None, suspended: Mapping[str, str] | None = None,
                 include_retired: bool = False) -> Selection:
    """K's rules (a ``Knowledge`` or an iterable of rules) sorted by verdict."""
    groups: dict[str, list[Applicability]] = {
        "applicable": [], "undetermined": [], "not_applicable": [], "ineligible": []}
    for r in getattr(rules, "rules", rules):
        if r.status is RuleStatus.RETIRED and not include_retired:
            continue
        a = applicable(r, config_id, body_component_versions, condition_evaluator, suspended)
        groups[a.verdict].append(a)
    return Selection(*(tuple(groups[k]) for k in ("applicable", "undetermined", "not_applicable", "ineligible")))
