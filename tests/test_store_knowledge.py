"""Knowledge K: eligibility before relevance, three-valued conditions, withheld rules visible
(the store keeps K; ``body.revision`` evaluates it through ``estimators.intervals``)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knowbody_jax.body.revision import applicable, evaluate_interval_condition, interval_evaluator
from knowbody_jax.store import Knowledge, Rule, canonical_json

CFG = "cfg_a"
BODY = {"C": "C-1", "G": "G-1", "R": "R-1", "D": "D-1", "V": "V-1"}


def _rule(rid="push_gap", deps=None, conds=None, **kw):
    return Rule(rule_id=rid, feature="h", config_id=kw.pop("config_id", CFG),
                body_dependencies=deps if deps is not None else {"G": "G-1"},
                conditions=conds if conds is not None else (
                    {"name": "gap_small", "feature": "h", "op": "<", "threshold": 0.01},
                    {"name": "lateral_ok", "feature": "e_perp", "op": "<=", "threshold": 0.005}),
                context={"action": "push", "surface": "paper"}, effect="no_translation",
                payload={"p_branch": [0.2, 0.9], "tau": 0.01}, **kw)


class Spy:
    def __init__(self, values):
        self.values, self.calls = values, []

    def __call__(self, rule, cond):
        self.calls.append(cond["name"])
        return self.values.get(cond["name"])


@pytest.mark.parametrize("rule_kw,config,body,reason", [
    (dict(status="withheld", status_reason="counterexample ev_9"), CFG, BODY, "withheld"),
    (dict(status="retired", status_reason="superseded by v2"), CFG, BODY, "retired"),
    ({}, "cfg_b", BODY, "configuration mismatch"),
    ({}, CFG, BODY | {"G": "G-2"}, "body dependency changed"),
    (dict(deps={"G": "G-1", "X": "X-1"}), CFG, BODY, "X X-1 -> absent"),
])
def test_ineligible_rules_never_have_their_conditions_evaluated(rule_kw, config, body, reason):
    rule = _rule(**rule_kw)
    spy = Spy({"gap_small": True, "lateral_ok": True})
    a = applicable(rule, config, body, spy)
    assert a.verdict == "ineligible" and not a.eligible and reason in a.reason
    assert spy.calls == []


def test_suspension_from_counterevidence_makes_a_rule_ineligible():
    spy = Spy({"gap_small": True, "lateral_ok": True})
    a = applicable(_rule(), CFG, BODY, spy, suspended={"push_gap": "apple moved at h=0.004"})
    assert a.verdict == "ineligible" and "apple moved" in a.reason and spy.calls == []


@pytest.mark.parametrize("values,verdict,false_c,unknown_c", [
    ({"gap_small": True, "lateral_ok": True}, "applicable", (), ()),
    ({"gap_small": False, "lateral_ok": None}, "not_applicable", ("gap_small",), ("lateral_ok",)),
    ({"gap_small": None, "lateral_ok": False}, "not_applicable", ("lateral_ok",), ("gap_small",)),
    ({"gap_small": None, "lateral_ok": True}, "undetermined", (), ("gap_small",)),
    ({}, "undetermined", (), ("gap_small", "lateral_ok")),
    ({"gap_small": np.bool_(True), "lateral_ok": np.bool_(True)}, "applicable", (), ()),
])
def test_conditions_are_three_valued_and_false_dominates_unknown(values, verdict, false_c, unknown_c):
    a = applicable(_rule(), CFG, BODY, Spy(values))
    assert a.eligible and a.verdict == verdict
    assert a.false_conditions == false_c and a.unknown_conditions == unknown_c


def test_evaluator_must_answer_true_false_or_none():
    with pytest.raises(TypeError, match="True, False or None"):
        applicable(_rule(), CFG, BODY, lambda r, c: 0.7)
    assert applicable(_rule(), CFG, BODY, None).verdict == "undetermined"


def test_selection_keeps_withheld_rules_visible_and_names_evidence_to_acquire():
    k = Knowledge.of([_rule("a"), _rule("b", deps={"R": "R-1"}), _rule("c"), _rule("d")])
    k = k.withhold("c", "contradicted in ep4 (ev_12)").retire("d", "replaced")
    ev = interval_evaluator({"h": (0.002, 0.006), "e_perp": None})
    sel = k.select(CFG, BODY | {"G": "G-2"}, ev)
    assert [x.rule_id for x in sel.ineligible] == ["a", "c"]
    assert "contradicted in ep4" in sel.ineligible[1].reason and "withheld" in sel.ineligible[1].reason
    assert [x.rule_id for x in sel.undetermined] == ["b"]  # depends on R only: unaffected by the G change
    assert sel.evidence_to_acquire == {"b": ("lateral_ok",)}
    assert "d" in [x.rule_id for x in k.select(CFG, BODY, ev, include_retired=True).ineligible]
    assert [r.rule_id for r in k.dependent_on(BODY | {"G": "G-2"})] == ["a", "c", "d"]


def test_knowledge_snapshot_ids_are_content_hashes_and_round_trip():
    k1 = Knowledge.of([_rule("a"), _rule("b")])
    k2 = Knowledge.of([_rule("b"), _rule("a")])
    assert k1.knowledge_id == k2.knowledge_id
    back = Knowledge.from_json(json.loads(canonical_json(k1.to_json())))
    assert back == k1 and back.knowledge_id == k1.knowledge_id
    assert k1.withhold("a", "x").knowledge_id != k1.knowledge_id
    with pytest.raises(ValueError, match="status_reason"):
        _rule(status="withheld")
    with pytest.raises(ValueError, match="duplicate"):
        Knowledge.of([_rule("a"), _rule("a")])


ops = st.sampled_from(["<", "<=", ">", ">="])
#: no subnormals: XLA on the CPU flushes them to zero (documented in evaluate_interval_condition)
reals = st.floats(-10, 10, allow_nan=False, allow_subnormal=False)


def _holds(x, op, t):
    return {"<": x < t, "<=": x <= t, ">": x > t, ">=": x >= t}[op]


@settings(max_examples=300, deadline=None)
@given(reals, reals, ops, st.one_of(reals, st.sampled_from([0.0, 1.0])))
def test_interval_condition_is_true_false_or_unknown_as_the_interval_says(a, b, op, t):
    lo, hi = min(a, b), max(a, b)
    v = evaluate_interval_condition(lo, hi, op, t)
    pts = [lo, hi, 0.5 * (lo + hi)] + ([t] if lo <= t <= hi else [])
    holds = [_holds(x, op, t) for x in pts]
    if v is True:
        assert all(holds)
    elif v is False:
        assert not any(holds)
    else:  # unknown: the interval straddles the threshold
        assert any(holds) and not all(holds)


def test_interval_condition_handles_bad_intervals_and_ranges():
    assert evaluate_interval_condition(float("nan"), 1.0, "<", 0.5) is None
    assert evaluate_interval_condition(2.0, 1.0, "<", 0.5) is None
    assert evaluate_interval_condition(0.1, 0.2, "in", (0.0, 0.3)) is True
    assert evaluate_interval_condition(0.4, 0.5, "in", (0.0, 0.3)) is False
    assert evaluate_interval_condition(0.2, 0.5, "in", (0.0, 0.3)) is None
    with pytest.raises(ValueError):
        evaluate_interval_condition(0.0, 1.0, "~", 0.5)
