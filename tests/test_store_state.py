"""Working state M: selective staleness, attachments, JSON round trip."""

import dataclasses
import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knowbody_jax.store import (
    Counterevidence,
    Dependency,
    EpistemicStatus,
    Hypothesis,
    PendingTest,
    SceneClaim,
    WorkingState,
    canonical_json,
)


def _claim(cid, deps, **kw):
    return SceneClaim(claim_id=cid, subject_refs=kw.pop("subjects", ("duck",)), relation=kw.pop("relation", "in"),
                      value=kw.pop("value", "box"), epistemic_status=kw.pop("status", "observed"),
                      depends_on=tuple(Dependency(k, n) for k, n in deps), **kw)


@pytest.fixture
def m():
    s = WorkingState.fresh("ep1")
    s = s.set_attachment("marker", tool="marker", functional_part="tip", r_tip_ee=(0.0, 0.0, 0.19),
                         envelope=(0.003, 0.003, 0.006), source_observation_id="obs0")
    s = s.add_claim(_claim("duck_in_box", [("entity", "duck"), ("entity", "box"), ("camera", "wrist")],
                           views=("wrist",)))
    s = s.add_claim(_claim("box_on_table", [("entity", "box"), ("camera", "third_left")], subjects=("box",),
                           relation="on", value="table"))
    s = s.add_claim(_claim("tip_gap", [("attachment", "marker"), ("gripper", "main"), ("entity", "paper")],
                           subjects=("marker", "paper"), relation="gap", value=0.012, frame="base", unit="m",
                           uncertainty=0.004, status="inferred"))
    s = s.add_claim(_claim("finger_width", [("gripper", "main")], subjects=("gripper",), relation="opening",
                           value=0.04, unit="m"))
    s = s.add_claim(_claim("sky_blue", [], subjects=("wall",), relation="color", value="blue"))
    return s


def _stale(s):
    return {c.claim_id for c in s.stale_claims()}


@pytest.mark.parametrize("kind,name,expected", [
    ("entity", "duck", {"duck_in_box"}),
    ("entity", "box", {"duck_in_box", "box_on_table"}),
    ("camera", "wrist", {"duck_in_box"}),
    ("camera", "third_left", {"box_on_table"}),
    ("gripper", "main", {"tip_gap", "finger_width"}),
    ("entity", "apple", set()),
])
def test_a_change_stales_only_the_claims_that_depend_on_it(m, kind, name, expected):
    assert _stale(m) == set()
    m2 = m.bump(kind, name)
    assert _stale(m2) == expected
    assert _stale(m) == set()  # the old state is unchanged
    for cid in expected:
        (why,) = [r for r in m2.stale_reasons(cid) if (r.kind, r.name) == (kind, name)]
        assert why.current == why.claimed + 1


def test_regrasp_is_a_new_attachment_revision_staling_only_attachment_claims(m):
    assert m.attachment("marker").revision == 1
    m2 = m.set_attachment("marker", tool="marker", functional_part="tip", r_tip_ee=(0.0, 0.01, 0.17),
                          source_observation_id="obs5")
    assert m2.attachment("marker").revision == 2 and m2.attachment("marker").revision_id == "marker@r2"
    assert _stale(m2) == {"tip_gap"}
    assert m2.claim("tip_gap").depends_on_attachment and not m2.claim("finger_width").depends_on_attachment
    m3 = m2.release_attachment("marker")
    assert m3.attachment("marker").status.value == "released" and m3.attachment("marker").r_tip_ee is None
    # a re-made claim against the new revision is current again
    m4 = m3.add_claim(_claim("tip_gap", [("attachment", "marker"), ("gripper", "main"), ("entity", "paper")],
                             value=None, status="unknown"))
    assert _stale(m4) == set()


def test_claims_cannot_be_born_stale_or_cite_unknown_attachments(m):
    m2 = m.bump("entity", "duck")
    with pytest.raises(ValueError, match="current revision"):
        m2.add_claim(SceneClaim(
            claim_id="late", subject_refs=("duck",), relation="in", value="box", epistemic_status="observed",
            depends_on=(Dependency("entity", "duck", 0),)))
    with pytest.raises(ValueError, match="unknown attachment"):
        m.add_claim(_claim("x", [("attachment", "spoon")]))
    with pytest.raises(ValueError):
        Dependency("robot_mood", "x")
    with pytest.raises(ValueError, match="set_attachment"):
        m.bump("attachment", "marker")


dep_keys = st.sampled_from([("entity", "duck"), ("entity", "box"), ("entity", "apple"), ("camera", "wrist"),
                            ("camera", "third_left"), ("gripper", "main"), ("body", "R")])


@settings(max_examples=80, deadline=None)
@given(st.lists(st.sets(dep_keys, max_size=4), min_size=1, max_size=8), st.lists(dep_keys, max_size=6))
def test_staleness_is_exactly_dependency_intersection(claim_deps, bumps):
    s = WorkingState.fresh("ep")
    for i, deps in enumerate(claim_deps):
        s = s.add_claim(_claim(f"c{i}", sorted(deps)))
    for k, n in bumps:
        s = s.bump(k, n)
    changed = set(bumps)
    expected = {f"c{i}" for i, deps in enumerate(claim_deps) if deps & changed}
    assert _stale(s) == expected
    assert {c.claim_id for c in s.current_claims()} == {f"c{i}" for i in range(len(claim_deps))} - expected


def test_json_round_trip_of_a_full_state(m):
    s = m.bump("camera", "wrist").advance()
    s = s.set_progress("duck in box", "unknown", source_ids=("ev_1",))
    s = s.add_hypothesis(Hypothesis("h_grip", "the marker slipped in the grip", source_ids=("ev_2",)))
    s = s.add_counterevidence(Counterevidence("ce1", "rule_push_gap", "apple did not move at small gap", ("ev_3",)))
    s = s.add_test(PendingTest("t1", "check grip", "tip visible at the expected pixel", "one wrist view",
                               hypothesis_ids=("h_grip",)))
    s = s.complete_test("t1", result_ids=("ev_4",)).set_hypothesis_status("h_grip", "refuted")
    text = canonical_json(s.to_json())
    back = WorkingState.from_json(json.loads(text))
    assert back == s
    assert canonical_json(back.to_json()) == text
    assert back.state_hash() == s.state_hash()
    row = [c for c in s.to_json()["claims"] if c["claim_id"] == "duck_in_box"][0]
    assert row["stale"] and row["stale_because"][0]["name"] == "wrist"
    assert s.suspended() == {"rule_push_gap": "unresolved counterevidence ce1: apple did not move at small gap"}
    assert s.resolve_counterevidence("ce1", "occluded view").suspended() == {}


def test_states_are_immutable_and_validate_inputs(m):
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.t = 5
    with pytest.raises(ValueError):
        m.set_attachment("spoon", tool="spoon", functional_part="bowl", r_tip_ee=(0, 0, float("nan")))
    with pytest.raises(ValueError, match=">= 0"):
        m.set_attachment("spoon", tool="spoon", functional_part="bowl", r_tip_ee=(0, 0, 0.1),
                         envelope=(0.01, -0.01, 0.0))
    with pytest.raises(ValueError):
        _claim("bad", [], status="certain")
    with pytest.raises(ValueError, match="go back"):
        m.advance(3).advance(1)
    assert EpistemicStatus("hypothesis") is EpistemicStatus.HYPOTHESIS
    bad = m.to_json()
    bad["attachments"][0]["revision"] = 7
    with pytest.raises(ValueError, match="revision"):
        WorkingState.from_json(bad)
