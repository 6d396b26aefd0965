"""Harness contracts, clocks / budgets and the context compiler (paper appendices
"Harness Execution and Timescales", "Representations and Model-Facing
Contracts", "Context Construction and Canonical Prompts")."""

import base64
import copy
import hashlib
import json
import math

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from knowbody_jax.harness import (
    BLOCK_NAMES,
    DEFAULT_DROP_ORDER,
    ERROR_CODES,
    MANDATORY_BLOCKS,
    PLANNER_INSTRUCTION,
    REASONING_ROUND_LIMITS,
    Budget,
    BodyPin,
    Clocks,
    ContextConfig,
    ContextError,
    ContextOverflow,
    ContractError,
    DecisionBinding,
    DoneDecision,
    EvidenceRecord,
    GiveUpDecision,
    ImageInput,
    MotionDecision,
    MotionLimits,
    ObserveDecision,
    PlannerInputs,
    Resource,
    TaskContract,
    compile_context,
    decision_schema,
    evidence_request_schema,
    parse_decision,
    parse_task_contract,
    task_contract_schema,
)

OBS = "obs_0007"
BODY = "body_3f2a"

# ------------------------------------------------------------------ fixtures


def shared(kind):
    return {"kind": kind, "observation_id": OBS, "body_id": BODY, "rationale": "the duck is left of the gripper",
            "cited_evidence_ids": ["ev_a"], "previous_outcome": None, "state_updates": [],
            "release_assessment": None, "expected_observation": None}


def segment(translation=(0.0, 0.0, -0.02), frame="tip", rotation=None, gripper=None):
    return {"frame": frame,
            "target": {"kind": "displacement", "translation_m": list(translation), "rotation": rotation},
            "gripper": gripper, "phase": "descent", "expected_effect": "fingertips level with the duck",
            "observe_after": True, "functional_contract": None}


def motion(**over):
    d = shared("motion") | {
        "expected_observation": "tip 2 cm lower in the wrist view",
        "plan": {"plan_id": "plan_1", "source_observation_id": OBS, "strategy": "descend, then close",
                 "segments": [segment()]},
        "evidence_request": None, "reobserve_condition": "after the descent segment"}
    d.update(over)
    return d


EVIDENCE_REQUEST = {"question": "is the duck inside the box?", "alternatives": ["inside", "on the rim"],
                    "expected_observation": "the duck below the rim in the left view",
                    "stopping_condition": "one view shows the rim unoccluded"}


def good_decisions():
    pose_seg = {"frame": "base", "target": {"kind": "pose", "position_m": [0.5, 0.0, 0.2],
                                            "orientation": {"quaternion_wxyz": [0.0, 1.0, 0.0, 0.0]}},
                "gripper": {"opening_m": 0.04}, "phase": "approach", "expected_effect": "above the duck",
                "observe_after": False,
                "functional_contract": {"relation": "grasp", "functional_part": "fingertip_centre",
                                        "target_ref": "duck", "clearance_m": None, "source_ids": ["ev_a"]}}
    return [
        motion(),
        motion(plan={"plan_id": "p2", "source_observation_id": OBS, "strategy": "two steps",
                     "segments": [pose_seg, segment(rotation={"rotation_vector_rad": [0.0, 0.0, 0.3]})]},
               evidence_request=EVIDENCE_REQUEST),
        shared("observe") | {"evidence_request": EVIDENCE_REQUEST, "wait_s": 0.5},
        shared("done") | {"expected_observation": "duck inside the box in both views",
                          "state_updates": [{"subject_refs": ["duck", "box"], "relation": "inside", "value": "true",
                                             "epistemic_status": "model_assessed", "source_ids": ["ev_a"]}]},
        shared("give_up") | {"blocker": "the duck fell off the table",
                             "why_unresolvable": "no admissible motion reaches the floor"},
    ]


# ------------------------------------------------------------------ schema


def _walk(schema):
    if isinstance(schema, dict):
        yield schema
        for v in schema.values():
            yield from _walk(v)
    elif isinstance(schema, list):
        for v in schema:
            yield from _walk(v)


def test_schemas_are_draft_2020_12_and_closed():
    for s in (decision_schema(), task_contract_schema(), evidence_request_schema()):
        assert s["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        jsonschema.Draft202012Validator.check_schema(s)
    objects = [s for s in _walk(decision_schema()) if s.get("type") == "object"]
    assert len(objects) > 10
    assert all(s.get("additionalProperties") is False for s in objects)
    model = decision_schema(for_model=True)
    assert not any(k.startswith("x-") for s in _walk(model) for k in s)
    # the union is discriminated on "kind"
    kinds = {model["$defs"][f"{k}_decision"]["properties"]["kind"]["const"] for k in
             ("motion", "observe", "done", "give_up")}
    assert kinds == {"motion", "observe", "done", "give_up"}


@pytest.mark.parametrize("j", range(5))
def test_good_decisions_parse_and_round_trip(j):
    d = good_decisions()[j]
    dec, errors = parse_decision(json.dumps(d), DecisionBinding(OBS, BODY, {"ev_a"}, MotionLimits(0.1, 1.0, 4)))
    assert errors == []
    assert type(dec) is {"motion": MotionDecision, "observe": ObserveDecision, "done": DoneDecision,
                         "give_up": GiveUpDecision}[d["kind"]]
    assert dec.kind == d["kind"]
    out = dec.to_json()
    jsonschema.validate(out, decision_schema())  # the dataclass writes valid JSON
    assert parse_decision(out)[0] == dec
    assert json.loads(json.dumps(out)) == json.loads(json.dumps(d))


def _mut(fn):
    d = motion()
    fn(d)
    return d


MALFORMED = [
    ("truncated json", '{"kind": "motion", "observation_id": ', "json", "$"),
    ("duplicate key", '{"kind": "done", "kind": "motion"}', "json", "duplicate key"),
    ("top-level array", "[1, 2]", "json", "top level"),
    ("not text", 17, "json", "got int"),
    ("NaN literal", json.dumps(motion()).replace("-0.02", "NaN"), "non_finite", "translation_m[2]"),
    ("Infinity literal", json.dumps(motion()).replace("-0.02", "-Infinity"), "non_finite", "translation_m[2]"),
    ("overflowing number", json.dumps(motion()).replace("-0.02", "1e999"), "non_finite", "translation_m[2]"),
    ("python nan", _mut(lambda d: d["plan"]["segments"][0]["target"]["translation_m"].__setitem__(0, math.nan)),
     "non_finite", "translation_m[0]"),
    ("unknown kind", _mut(lambda d: d.update(kind="publish_body")), "schema", "$.kind"),
    ("missing kind", _mut(lambda d: d.pop("kind")), "schema", "$.kind"),
    ("extra field", _mut(lambda d: d.update(bypass_gates=True)), "schema", "bypass_gates"),
    ("missing rationale", _mut(lambda d: d.pop("rationale")), "schema", "rationale"),
    ("empty rationale", _mut(lambda d: d.update(rationale="")), "schema", "$.rationale"),
    ("missing plan", _mut(lambda d: d.pop("plan")), "schema", "'plan'"),
    ("no segments", _mut(lambda d: d["plan"].update(segments=[])), "schema", "$.plan.segments"),
    ("bad frame", _mut(lambda d: d["plan"]["segments"][0].update(frame="world")), "schema", "frame"),
    ("bad target kind", _mut(lambda d: d["plan"]["segments"][0]["target"].update(kind="twist")), "schema",
     "target.kind"),
    ("short vector", _mut(lambda d: d["plan"]["segments"][0]["target"].update(translation_m=[0.0, 0.1])), "schema",
     "translation_m"),
    ("string number", _mut(lambda d: d["plan"]["segments"][0]["target"].update(translation_m=["0", 0, 0])),
     "schema", "translation_m[0]"),
    ("bool number", _mut(lambda d: d["plan"]["segments"][0]["target"].update(translation_m=[True, 0, 0])),
     "schema", "translation_m[0]"),
    ("two rotation forms", _mut(lambda d: d["plan"]["segments"][0]["target"].update(
        rotation={"quaternion_wxyz": [1, 0, 0, 0], "rotation_vector_rad": [0, 0, 0]})), "schema", "exactly one"),
    ("3-vector quaternion", _mut(lambda d: d["plan"]["segments"][0]["target"].update(
        rotation={"quaternion_wxyz": [1, 0, 0]})), "schema", "quaternion_wxyz"),
    ("non-unit quaternion", _mut(lambda d: d["plan"]["segments"][0]["target"].update(
        rotation={"quaternion_wxyz": [2.0, 0, 0, 0]})), "geometry", "unit quaternion"),
    ("negative opening", _mut(lambda d: d["plan"]["segments"][0].update(gripper={"opening_m": -0.01})), "schema",
     "opening_m"),
    ("observe_after not bool", _mut(lambda d: d["plan"]["segments"][0].update(observe_after="yes")), "schema",
     "observe_after"),
    ("one alternative", _mut(lambda d: d.update(evidence_request=EVIDENCE_REQUEST | {"alternatives": ["x"]})),
     "schema", "alternatives"),
    ("motion without prediction", _mut(lambda d: d.update(expected_observation=None)), "schema",
     "expected_observation"),
    ("observe without request", shared("observe") | {"evidence_request": None, "wait_s": None}, "schema",
     "evidence_request"),
    ("done with a plan", shared("done") | {"plan": motion()["plan"]}, "schema", "plan"),
    ("bad id", _mut(lambda d: d.update(observation_id="obs 7; rm -rf")), "schema", "observation_id"),
    ("bad epistemic status", _mut(lambda d: d.update(state_updates=[{
        "subject_refs": ["duck"], "relation": "inside", "value": "true", "epistemic_status": "certain",
        "source_ids": []}])), "schema", "epistemic_status"),
    ("huge text", "x" * 200_001, "json", "exceeds"),
]


@pytest.mark.parametrize("label,payload,code,where", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_decisions_rejected_with_a_reason(label, payload, code, where):
    dec, errors = parse_decision(payload)
    assert dec is None
    assert errors, label
    assert all(e.split(":", 1)[0] in ERROR_CODES for e in errors)
    assert any(e.startswith(code + ":") and where in e for e in errors), errors


@settings(max_examples=150, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                    max_leaves=20)
       | st.text(max_size=40) | st.binary(max_size=40))
def test_parse_decision_never_raises(obj):
    dec, errors = parse_decision(obj)
    assert (dec is None) == bool(errors)


@settings(max_examples=40, deadline=None)
@given(st.builds(lambda a, b, c: (a, b, c), *(st.floats(-0.3, 0.3) for _ in range(3))))
def test_displacement_limit_is_the_declared_norm(v):
    limit = 0.15
    dec, errors = parse_decision(motion(plan={**motion()["plan"], "segments": [segment(v)]}),
                                 DecisionBinding(limits=MotionLimits(max_translation_m=limit)))
    norm = math.sqrt(sum(x * x for x in v))
    assert (dec is not None) == (norm <= limit)
    if dec is None:
        assert any(e.startswith("limit:") and "0.15 m" in e for e in errors)


def test_binding_checks_ids_and_limits():
    b = DecisionBinding(OBS, BODY, {"ev_a"}, MotionLimits(max_translation_m=0.1, max_rotation_rad=0.5,
                                                          max_segments=2, gripper_opening_m=(0.0, 0.085),
                                                          workspace_base_m=((0.2, 0.8), (-0.4, 0.4), (0.0, 0.6))))
    assert parse_decision(motion(), b)[0] is not None
    cases = {
        "stale_observation": motion(observation_id="obs_0006"),
        "body_pin_mismatch": motion(body_id="body_other"),
        "unknown_evidence": motion(cited_evidence_ids=["ev_a", "ev_hallucinated"]),
    }
    for code, d in cases.items():
        dec, errors = parse_decision(d, b)
        assert dec is None and any(e.startswith(code + ":") for e in errors), (code, errors)
    # the plan's own source observation is checked too
    d = motion()
    d["plan"]["source_observation_id"] = "obs_0001"
    assert any(e.startswith("stale_observation: $.plan.source_observation_id") for e in parse_decision(d, b)[1])
    # ids cited inside state updates
    d = motion(state_updates=[{"subject_refs": ["duck"], "relation": "held", "value": "true",
                               "epistemic_status": "hypothesis", "source_ids": ["ev_zzz"]}])
    assert any("state_updates[0].source_ids[0]" in e for e in parse_decision(d, b)[1])
    seg = segment
    limits = {
        "rotation": [seg(rotation={"rotation_vector_rad": [0.0, 0.0, 0.6]})],
        "segments": [seg(), seg(), seg()],
        "gripper": [seg(gripper={"opening_m": 0.09})],
        "workspace": [{**seg(frame="base"), "target": {"kind": "pose", "position_m": [0.5, 0.0, 0.9],
                                                       "orientation": None}}],
        "flange-frame pose": [{**seg(frame="flange"), "target": {"kind": "pose", "position_m": [0.2, 0.0, 0.0],
                                                         "orientation": None}}],
    }
    for label, segs in limits.items():
        d = motion(plan={**motion()["plan"], "segments": segs})
        dec, errors = parse_decision(d, b)
        assert dec is None and any(e.startswith("limit:") for e in errors), (label, errors)
    # a predicate works as the evidence lookup, and a failing predicate means unknown, not an exception
    assert parse_decision(motion(), DecisionBinding(known_evidence=lambda i: i == "ev_a"))[0] is not None

    def boom(_):
        raise RuntimeError("db closed")

    assert parse_decision(motion(), DecisionBinding(known_evidence=boom))[0] is None


def test_rotation_vector_and_quaternion_agree():
    d = motion(plan={**motion()["plan"], "segments": [
        segment(rotation={"rotation_vector_rad": [0.0, 0.0, 0.4]}),
        segment(rotation={"quaternion_wxyz": [math.cos(0.2), 0.0, 0.0, math.sin(0.2)]})]})
    dec, _ = parse_decision(d)
    r0, r1 = (s.target.rotation for s in dec.plan.segments)
    np.testing.assert_allclose(r0.as_quaternion_wxyz(), r1.as_quaternion_wxyz(), atol=1e-12)
    assert r0.angle_rad() == pytest.approx(0.4) and r1.angle_rad() == pytest.approx(0.4)


# ------------------------------------------------------------------ task / evidence


def test_task_contract_round_trip_and_rejection(tmp_path):
    tc = TaskContract("duck_box_0", "Put the yellow duck into the paper box", ("duck inside the box",),
                      "grasp and placement", None, 20, None, 5, 30, MotionLimits(max_translation_m=0.15))
    again, errors = parse_task_contract(json.dumps(tc.to_json()))
    assert errors == [] and again == tc
    for bad in ({"success_criteria": []}, {"max_model_calls": -1}, {"stagnation_window": 0},
                {"motion_limits": {"max_translation_m": 0.0}}, {"extra": 1}):
        obj = tc.to_json() | bad
        assert parse_task_contract(obj)[0] is None, bad
    with pytest.raises(ContractError, match="success_criteria"):
        TaskContract("t", "x", ())
    # null count limits are explicit and legal (accounting stays active)
    d = tc.to_json()
    d.pop("max_reasoning_rounds")
    d.pop("motion_limits")
    assert parse_task_contract(d)[0].max_reasoning_rounds is None


def test_evidence_record_from_store(tmp_path):
    from knowbody_jax.store import EvidenceStore

    with EvidenceStore.open(tmp_path / "e.sqlite", create=True) as E:
        r0 = E.append("observation", {"views": 3}, observation_id="obs_1", episode_id="ep_1",
                      images={"wrist": np.zeros((4, 4, 3), np.uint8)})
        r1 = E.append("outcome", [1, 2], source_ids=[r0.record_id], episode_id="ep_1")
        e0 = EvidenceRecord.from_store(r0, "this episode")
        e1 = EvidenceRecord.from_store(r1)
    assert e0.evidence_id == r0.record_id and e0.observation_id == "obs_1"
    assert e0.value["blobs"]["wrist"]["sha256"] == r0.blobs["wrist"].sha256
    assert e1.value == {"content": [1, 2]} and e1.source_ids == (r0.record_id,)
    with pytest.raises(ContractError):
        EvidenceRecord("ev bad id", "observation", {})
    with pytest.raises(ContractError, match="non_finite"):
        EvidenceRecord("ev_1", "observation", {"x": math.inf})


# ------------------------------------------------------------------ clocks


def test_round_limits_follow_the_paper():
    assert dict(REASONING_ROUND_LIMITS) == {"duck_box": 30, "push_apple": 30, "marker_write": 80, "pour": 100}
    tc = TaskContract("t", "x", ("c",))
    for name, lim in REASONING_ROUND_LIMITS.items():
        assert Budget.for_task(tc, name).limits[Resource.REASONING_ROUND] == lim
    assert Budget.for_task(TaskContract("t", "x", ("c",), max_reasoning_rounds=7), "pour").limits[
        Resource.REASONING_ROUND] == 7


def test_budget_charges_rounds_until_exhausted():
    tc = TaskContract("duck_box_3", "duck", ("c",), max_model_calls=None, max_analysis_calls=2)
    b = Budget.for_task(tc, "duck_box")
    for k in range(29):
        c = b.charge(Resource.REASONING_ROUND)
        assert c.ok and not c.exhausted and c.remaining == 29 - k
    c = b.charge("reasoning_round")
    assert c.ok and c.exhausted and "30" in c.reason and "duck_box_3" in c.reason
    assert b.exhausted[0]
    c = b.charge(Resource.REASONING_ROUND)
    assert not c.ok and c.exhausted and "reasoning-round limit 30" in c.reason
    assert b.used[Resource.REASONING_ROUND] == 30 and b.clocks.i == 30 and b.clocks.calls_of("planner") == 30
    # analysis calls: counted apart, and they advance neither i nor t
    assert b.charge(Resource.ANALYSIS_CALL).ok and b.charge(Resource.ANALYSIS_CALL).exhausted
    assert not b.charge(Resource.ANALYSIS_CALL).ok
    assert (b.clocks.i, b.clocks.t) == (30, 0)


def test_model_call_limit_binds_planner_rounds_too():
    b = Budget(max_reasoning_rounds=None, max_model_calls=3)
    assert b.charge(Resource.MODEL_CALL, role="verifier").ok
    assert b.charge(Resource.REASONING_ROUND).ok
    c = b.charge(Resource.REASONING_ROUND)
    assert c.ok and c.exhausted and "model-call" in c.reason
    refused = b.charge(Resource.REASONING_ROUND)
    assert not refused.ok and "model-call limit 3" in refused.reason
    assert b.used[Resource.REASONING_ROUND] == 2  # a refused charge counts nothing
    assert b.clocks.calls_of("verifier") == 1 and b.clocks.i == 3
    with pytest.raises(ValueError):
        b.charge(Resource.MODEL_CALL, role="executor")


def test_clocks_and_persistence():
    b = Budget(max_reasoning_rounds=5, stagnation_window=2, task_id="t")
    b.charge(Resource.REASONING_ROUND)
    b.charge(Resource.INTERACTION)
    assert (b.clocks.i, b.clocks.t, b.clocks.e) == (1, 1, 0) and not b.stagnant
    b.charge(Resource.INTERACTION)
    assert b.stagnant
    b.note_progress()
    assert not b.stagnant
    b.new_episode()  # a new evidence group of the same task: t restarts, i carries (shared accounting)
    assert (b.clocks.i, b.clocks.t, b.clocks.e, b.clocks.tau) == (1, 0, 1, 0)
    summ = b.summary()
    assert summ["remaining"]["reasoning_round"] == 4 and summ["remaining"]["analysis_call"] is None
    again = Budget.from_json(json.loads(json.dumps(b.to_json())))
    assert again.to_json() == b.to_json()
    assert again.charge(Resource.REASONING_ROUND).remaining == 3
    c = Clocks().new_task()
    assert (c.tau, c.e, c.i) == (1, 1, 0)


# ------------------------------------------------------------------ context

#: Table tab:context_blocks, transcribed.
PAPER_BLOCKS = [
    "STABLE CONTROL CONTRACT", "WRIST DIRECTION MEMORY", "RIG FACTS", "CONTROLLER FACTS", "SCALE FACTS",
    "RUNTIME LIMITS", "COVERAGE", "GRASP ATTEMPT MILESTONES", "TASK", "CURRENT SCENE", "CURRENT BODY STATE",
    "RETRIEVED EMBODIMENT EVIDENCE", "RECENT CAUSAL MEMORY", "CONTRADICTIONS", "EFFICIENCY TARGET", "MODE",
    "DECISION REQUIREMENTS", "AUTHORITATIVE TASK METHOD CONTEXT",
]

TASK = TaskContract("duck_box_1", "Put the yellow duck into the paper box", ("duck inside the box",),
                    "grasp", None, None, None, 5, 30, MotionLimits(max_translation_m=0.15))
PIN = BodyPin(BODY, "kn_5c", "cfg_1", {"G": "G-1", "R": "R-1"})


def image(role, obs=OBS, mandatory=True, seed=0, evidence_id=None):
    rgb = np.random.default_rng(seed).integers(0, 255, (12, 16, 3), dtype=np.uint8)
    return ImageInput.from_rgb(rgb, obs, role, "2025-06-01T12:00:00Z", mandatory=mandatory, evidence_id=evidence_id)


def inputs(**over):
    base = dict(task=TASK, observation_id=OBS, captured_at="2025-06-01T12:00:00Z", pin=PIN,
                images=(image("wrist"), image("left", seed=1), image("right", seed=2)),
                body_state={"p_base_ee": [0.5, 0.0, 0.3], "gripper_opening_m": 0.085},
                rig_facts={"cameras": ["wrist", "left", "right"]})
    base.update(over)
    return PlannerInputs(**base)


def ev(j, size=200):
    return EvidenceRecord(f"ev_{j:04d}", "outcome", {"note": "x" * size, "j": j}, f"obs_{j:04d}")


def test_blocks_are_the_papers_in_order():
    assert list(BLOCK_NAMES) == PAPER_BLOCKS
    assert set(DEFAULT_DROP_ORDER) | set(MANDATORY_BLOCKS) == set(PAPER_BLOCKS)
    assert not set(DEFAULT_DROP_ORDER) & set(MANDATORY_BLOCKS)
    for must in ("TASK", "CURRENT SCENE", "CURRENT BODY STATE", "CONTRADICTIONS",
                 "AUTHORITATIVE TASK METHOD CONTEXT"):
        assert must in MANDATORY_BLOCKS
    ctx = compile_context(inputs())
    text = ctx.text()
    pos = [text.index(f"[{k + 1}] {name}\n") for k, name in enumerate(PAPER_BLOCKS)]
    assert pos == sorted(pos)
    assert [b.name for b in ctx.blocks] == PAPER_BLOCKS
    assert ctx.messages[0] == {"role": "system", "content": PLANNER_INSTRUCTION}
    assert ctx.n_chars <= 12_000 and not ctx.over_target
    assert f'observation_id="{OBS}"' in text and BODY in text  # decision requirements bind the call


def test_images_carry_provenance_and_hash():
    imgs = (image("wrist"), image("left", seed=1), image("goal", obs="goal_0", seed=3))
    ctx = compile_context(inputs(images=imgs))
    parts = ctx.messages[1]["content"]
    urls = [p["image_url"]["url"] for p in parts if p["type"] == "image_url"]
    assert len(urls) == 3
    for k, (url, im) in enumerate(zip(urls, imgs)):
        png = base64.b64decode(url.split(",", 1)[1])
        assert url.startswith("data:image/png;base64,") and png == im.png
        assert hashlib.sha256(png).hexdigest() == im.sha256 == ctx.images[k]["sha256"]
        j = next(i for i, p in enumerate(parts) if p.get("image_url", {}).get("url") == url)
        cap = parts[j - 1]["text"]  # each image is announced right before it
        for field in (im.observation_id, im.camera_role, im.captured_at, im.sha256):
            assert field in cap
    with pytest.raises(ContextError, match="sha256"):
        ImageInput(OBS, "wrist", "t", imgs[0].png, sha256="0" * 64)
    with pytest.raises(ContextError, match="PNG"):
        ImageInput(OBS, "wrist", "t", b"GIF89a...")


def test_image_cap_keeps_current_frames_and_fails_loudly():
    hist = tuple(image("left", obs=f"obs_{j:04d}", mandatory=False, seed=10 + j, evidence_id=f"ev_{j:04d}")
                 for j in range(12))
    ctx = compile_context(inputs(images=inputs().images + hist))
    assert len(ctx.images) == 10
    assert [m["mandatory"] for m in ctx.images[:3]] == [True] * 3
    assert [m["observation_id"] for m in ctx.images[3:]] == [f"obs_{j:04d}" for j in range(7)]
    with pytest.raises(ContextOverflow, match="10-image") as exc:
        compile_context(inputs(images=tuple(image("wrist", seed=j) for j in range(11))))
    assert exc.value.blocks


def test_optional_blocks_trimmed_lowest_priority_first():
    retrieved = [ev(j) for j in range(60)]  # ~15k characters of history
    causal = [{"evidence_id": f"ev_c{j}", "requested": [0.0, 0.0, -0.01], "achieved": [0.0, 0.0, -0.009]}
              for j in range(5)]
    ctx = compile_context(inputs(retrieved_evidence=retrieved, causal_memory=causal))
    rep = {b.name: b for b in ctx.blocks}
    assert ctx.n_chars <= 12_000
    assert rep["RETRIEVED EMBODIMENT EVIDENCE"].status == "trimmed"
    kept = rep["RETRIEVED EMBODIMENT EVIDENCE"].n_kept
    assert 0 < kept < 60
    assert rep["RECENT CAUSAL MEMORY"].status == "full" and rep["RIG FACTS"].status == "full"
    # the first (most relevant) records are kept; the omitted ones are named for read_evidence
    text = ctx.text()
    assert "ev_0000" in text and f"ev_{kept - 1:04d}" in text
    assert rep["RETRIEVED EMBODIMENT EVIDENCE"].omitted_ids == tuple(f"ev_{j:04d}" for j in range(kept, 60))
    assert f"+{60 - kept} more omitted" in text and "read_evidence: ev_" in text
    assert f"ev_{kept:04d}" not in ctx.evidence_ids and "ev_0000" in ctx.evidence_ids
    # more history than the target: everything optional may go, in drop order, mandatory blocks never
    ctx = compile_context(inputs(retrieved_evidence=retrieved, causal_memory=[ev(j, 400) for j in range(40)],
                                 coverage={"x": "y" * 3000}))
    rep = {b.name: b for b in ctx.blocks}
    assert rep["RETRIEVED EMBODIMENT EVIDENCE"].status == "omitted" and rep["COVERAGE"].status == "omitted"
    assert rep["RECENT CAUSAL MEMORY"].status == "trimmed"
    assert all(rep[m].status in ("full", "empty") for m in MANDATORY_BLOCKS)


def test_mandatory_overflow_fails_loudly_and_over_target_is_allowed():
    big = [{"counter_id": f"ce_{j}", "description": "z" * 1000} for j in range(30)]  # 30k chars of risks
    with pytest.raises(ContextOverflow) as exc:
        compile_context(inputs(contradictions=big, retrieved_evidence=[ev(j) for j in range(10)]))
    assert exc.value.blocks[0] == "CONTRADICTIONS"
    assert "CONTRADICTIONS" in str(exc.value) and "24000" in str(exc.value)
    assert exc.value.n_chars > 24_000
    # between target and hard bound: compiles, every optional block dropped, flagged over target
    mid = [{"counter_id": f"ce_{j}", "description": "z" * 1000} for j in range(13)]
    ctx = compile_context(inputs(contradictions=mid, retrieved_evidence=[ev(j) for j in range(10)]))
    assert 12_000 < ctx.n_chars <= 24_000 and ctx.over_target
    rep = {b.name: b for b in ctx.blocks}
    assert rep["CONTRADICTIONS"].status == "full" and rep["CONTRADICTIONS"].n_kept == 13
    assert all(rep[n].status in ("omitted", "empty") for n in DEFAULT_DROP_ORDER)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(0, 3000), max_size=12), st.lists(st.integers(0, 3000), max_size=12),
       st.integers(0, 30_000))
def test_bounds_hold_or_compilation_fails(retrieved_sizes, risk_sizes, scene_size):
    inp = inputs(retrieved_evidence=[ev(j, s) for j, s in enumerate(retrieved_sizes)],
                 contradictions=[{"counter_id": f"ce_{j}", "d": "r" * s} for j, s in enumerate(risk_sizes)],
                 scene={"notes": "s" * scene_size}, images=())
    try:
        ctx = compile_context(inp)
    except ContextOverflow as exc:
        assert exc.n_chars > 24_000
        return
    assert ctx.n_chars <= 24_000
    rep = {b.name: b for b in ctx.blocks}
    if ctx.n_chars > 12_000:
        assert all(rep[n].status in ("omitted", "empty") for n in DEFAULT_DROP_ORDER)
    assert rep["CONTRADICTIONS"].n_kept == len(risk_sizes)
    assert ctx.n_chars == len(PLANNER_INSTRUCTION) + sum(len(p["text"]) for p in ctx.messages[1]["content"]
                                                         if p["type"] == "text")


def test_bad_inputs_fail_loudly():
    with pytest.raises(ContextError, match="CURRENT BODY STATE"):
        compile_context(inputs(body_state={"q": [0.1, math.nan]}))
    with pytest.raises(ContextError, match="mode"):
        inputs(mode="panic")
    with pytest.raises(ValueError):
        ContextConfig(drop_order=("TASK",))
    small = ContextConfig(target_chars=3000, hard_chars=4000)
    with pytest.raises(ContextOverflow):
        compile_context(inputs(), small)
    # the summary for E carries hashes, not pixels
    s = compile_context(inputs()).summary()
    assert "base64" not in json.dumps(s) and len(s["images"]) == 3 and len(s["blocks"]) == 18
    assert copy.deepcopy(s) == json.loads(json.dumps(s))
