"""The wire contracts: the planner's tool specs accept exactly what the query
request schemas accept; one binding check gives one reason code on every path
(planner tool call, decision parse, query, executor); one ``jsonable`` with
an explicit non-finite policy."""

import enum
import json
import math

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

from knowbody_jax import queries as Q, wire
from knowbody_jax.body import codec as body_codec, init as init_body
from knowbody_jax.harness import (
    TOOL_SPECS,
    BodyPin,
    DecisionBinding,
    MotionDecision,
    PlannerInputs,
    TaskContract,
    compile_context,
    decision_schema,
    parse_decision,
)
from knowbody_jax.harness.executor import Executor
from knowbody_jax.harness.planners import OpenAIPlanner
from knowbody_jax.harness.testing_server import ScriptedServer, reply_content, reply_tool_calls
from knowbody_jax.sim import control
from knowbody_jax.sim.tasks import TASKS
from knowbody_jax.store import Knowledge, Store

OBS, BODY = "ep:o7", "body_abc"
TOOLS = {s["function"]["name"]: s["function"] for s in TOOL_SPECS}
TOOL_VALIDATORS = {k: Draft202012Validator(v["parameters"]) for k, v in TOOLS.items()}
QUERY_VALIDATORS = {k: Draft202012Validator(v) for k, v in wire.REQUEST_SCHEMAS.items()}


def _agree(q: str, args) -> bool:
    """Tool-spec verdict on the model's arguments == query verdict on the
    request the harness sends (the call's binding filled in where absent)."""
    tool_ok = TOOL_VALIDATORS[q].is_valid(args)
    req = {"observation_id": OBS, "body_id": BODY, **args} if isinstance(args, dict) else args
    query_ok = QUERY_VALIDATORS[q].is_valid(req)
    assert tool_ok == query_ok, (q, args, tool_ok, query_ok)
    return tool_ok


# ---------------------------------------------------------------- tool specs
def test_tool_specs_are_the_request_schemas_without_the_harness_binding():
    for q, schema in {**wire.REQUEST_SCHEMAS, **wire.READ_REQUEST_SCHEMAS}.items():
        p = TOOLS[q]["parameters"]
        Draft202012Validator.check_schema(p)
        assert set(p["properties"]) == set(schema["properties"])
        assert p["required"] == [k for k in schema["required"] if k not in ("observation_id", "body_id")]
        assert all(v.get("description") for v in p["properties"].values()), q
        assert "x-nullable" not in json.dumps(p)  # annotations stay local
    # the segment of the feasibility tool is the decision contract's segment
    seg_tool = TOOLS["motion_feasibility"]["parameters"]["$defs"]["segment"]
    seg_decision = decision_schema(for_model=True)["$defs"]["segment"]
    assert seg_tool["properties"] == seg_decision["properties"]
    assert seg_tool["required"] == ["frame", "target"] and set(seg_decision["required"]) == set(seg_decision[
        "properties"])


SEG = {"frame": "base", "target": {"kind": "displacement", "translation_m": [0, 0, 0.01]}}


@pytest.mark.parametrize("q, args, ok", [
    # fields the old hand-written tool specs rejected although the query accepts them
    ("image_direction", {"direction_image": [1, 0], "point_image": [100.5, 40.0]}, True),
    ("active_part_relation", {"functional_part": "fingertip_center", "approach_base": [0, 0, -1]}, True),
    ("active_part_relation", {"functional_part": "fingertip_center", "gripper_opening_m": 0.03}, True),
    ("active_part_relation", {"functional_part": "fingertip_center", "target": {
        "frame": "camera", "camera_role": "wrist", "point_m": [0, 0, 0.3], "error_m": [0.002, 0.002, 0.004]}}, True),
    ("motion_feasibility", {"segments": [SEG]}, True),  # a minimal segment: only frame and target
    ("motion_feasibility", {"segments": [SEG], "observation_id": OBS, "body_id": BODY}, True),
    # what both reject
    ("image_direction", {"direction_image": [1, 0], "point_image": [1, 2, 3]}, False),
    ("image_direction", {"direction_image": [1, 0], "extra": 1}, False),
    ("image_direction", {"direction_image": "left"}, False),
    ("image_direction", {"point_image": [1, 2], "sense": "towards"}, False),
    # the sense decides which of direction_image / point_image is needed: the query checks it (flat tool schema)
    ("image_direction", {"point_image": [1, 2], "sense": "toward"}, True),
    ("active_part_relation", {"functional_part": "fingertip_center", "gripper_opening_m": -0.01}, False),
    ("active_part_relation", {"functional_part": "fingertip_center", "target": {
        "frame": "base", "point_m": [0, 0, 0.3], "error_m": [0.01, 0.01]}}, False),
    ("active_part_relation", {"functional_part": "fingertip_center", "approach_base": [0, 0, True]}, False),
    ("motion_feasibility", {"segments": [{**SEG, "phase": ""}]}, False),
    ("motion_feasibility", {"segments": [{**SEG, "functional_contract": {"relation": "grasp"}}]}, False),
    ("motion_feasibility", {"segments": [SEG] * 17}, False),
    ("motion_feasibility", {"segments": [SEG], "observation_id": "bad id"}, False),
])
def test_tool_specs_and_query_schemas_agree_on_examples(q, args, ok):
    assert _agree(q, args) == ok


# hypothesis: field-aware requests. Each field is a pair (good, bad) of
# strategies; a request is all good, or all good but one defect (one field
# bad, a required field missing, an unknown field), at any depth.
_json = st.recursive(st.none() | st.booleans() | st.integers(-3, 3) | st.floats(-2, 2, width=32) | st.text(max_size=4),
                     lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=4), c, max_size=3),
                     max_leaves=6)
_num = st.floats(-1, 1, width=32) | st.integers(-1, 1)


def _vec(n, lo=-1.0):
    num = st.floats(lo, 1, width=32) | st.integers(int(lo), 1)
    return (st.lists(num, min_size=n, max_size=n),
            st.one_of(st.lists(_num, min_size=n + 1, max_size=n + 2), st.lists(_num, max_size=n - 1),
                      st.lists(st.text(max_size=2) | st.booleans(), min_size=n, max_size=n)))


def _obj(required: dict, optional: dict | None = None):
    optional = optional or {}
    good = st.fixed_dictionaries({k: g for k, (g, _) in required.items()},
                                 optional={k: g for k, (g, _) in optional.items()})
    fields = {**required, **optional}
    bad = [good.flatmap(lambda d, k=k, b=b: b.map(lambda v: {**d, k: v})) for k, (_, b) in fields.items()]
    bad += [good.map(lambda d, k=k: {x: v for x, v in d.items() if x != k}) for k in required]
    bad.append(good.flatmap(lambda d: _json.map(lambda v: {**d, "unknown_field": v})))
    return good, st.one_of(*bad, st.lists(_json, max_size=2), st.text(max_size=3))


def _either(*specs):
    return st.one_of(*(g for g, _ in specs)), st.one_of(*(b for _, b in specs))


def _nullable(spec):
    return st.none() | spec[0], spec[1]


def _array(item, lo, hi):
    good, bad = item
    return (st.lists(good, min_size=lo, max_size=hi),
            st.one_of(st.tuples(st.lists(good, max_size=hi - 1), bad).map(lambda t: t[0] + [t[1]]),
                      st.lists(good, min_size=hi + 1, max_size=hi + 2), st.just([]) if lo else st.nothing(), _json))


_ID = (st.sampled_from([OBS, BODY, "ev_1", "other:o0", "a.b-c_d"]), st.sampled_from(["", "bad id", "x" * 129, 7]))
_TEXT64 = (st.sampled_from(["approach", "descent", "x" * 64]), st.sampled_from(["", "x" * 65, 3, None]))
_TEXT = (st.sampled_from(["tip 3 cm lower", "a"]), st.sampled_from(["", "x" * 2001, 3, None]))
_SHORT = (st.sampled_from(["fingertip_center", "marker_tip"]), st.sampled_from(["", "x" * 201, 1, None]))
_ORIENT = _either(_obj({"quaternion_wxyz": _vec(4)}), _obj({"rotation_vector_rad": _vec(3)}))
_ORIENT = (_ORIENT[0], st.one_of(_ORIENT[1], st.just({"quaternion_wxyz": [1, 0, 0, 0],
                                                       "rotation_vector_rad": [0, 0, 0]})))
_TARGET = _either(_obj({"kind": (st.just("pose"), st.just("displacement")), "position_m": _vec(3)},
                       {"orientation": _nullable(_ORIENT)}),
                  _obj({"kind": (st.just("displacement"), st.just("move")), "translation_m": _vec(3)},
                       {"rotation": _nullable(_ORIENT)}))
_FC = _obj({"relation": (st.sampled_from(["grasp", "descent"]), st.just("poke")), "functional_part": _SHORT,
            "target_ref": _SHORT, "clearance_m": (st.none() | _num, st.just("far")),
            "source_ids": _array(_ID, 0, 3)})
_SEGMENT = _obj({"frame": (st.sampled_from(["base", "flange", "tip"]), st.just("world")), "target": _TARGET},
                {"gripper": _nullable(_obj({"opening_m": (st.floats(0, 0.08), st.just(-0.01))})),
                 "phase": _TEXT64, "expected_effect": _TEXT, "observe_after": (st.booleans(), st.just(1)),
                 "functional_contract": _nullable(_FC)})
_BINDING = {"observation_id": _ID, "body_id": _ID}
_OPENING = (st.floats(0, 0.08) | st.just(0), st.sampled_from([-0.01, "wide", None]))
_CAMERA = (st.sampled_from(["wrist", "left"]), st.sampled_from(["", "x" * 65, 0]))
_REQUEST_SPECS = {
    "image_direction": _obj({"direction_image": _vec(2)},
                            {"point_image": _vec(2), "camera_role": _CAMERA,
                             "sense": (st.sampled_from(["move_content", "toward"]), st.just("towards")),
                             **_BINDING}),
    "active_part_relation": _obj({"functional_part": (st.sampled_from(["fingertip_center", "x" * 128]),
                                                      st.sampled_from(["", "x" * 129, 3]))},
                                 {"approach_base": _vec(3), "gripper_opening_m": _OPENING,
                                  "target": _nullable(_obj({"frame": (st.sampled_from(["base", "camera"]),
                                                                      st.just("world")), "point_m": _vec(3)},
                                                           {"error_m": _vec(3, lo=0.0), "camera_role": _CAMERA})),
                                  "target_evidence_id": _nullable(_ID), **_BINDING}),
    "motion_feasibility": _obj({"segments": _array(_SEGMENT, 1, 16)}, _BINDING),
}
_REQUESTS = {q: st.booleans().flatmap(lambda ok, g=good, b=bad: g if ok else b)  # half good, half one defect
             for q, (good, bad) in _REQUEST_SPECS.items()}


@pytest.mark.filterwarnings("ignore:Generating overly large repr")  # the strategies' repr, not the data
@pytest.mark.parametrize("q", sorted(_REQUESTS))
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_tool_specs_and_query_schemas_agree_on_generated_requests(q, data):
    _agree(q, data.draw(_REQUESTS[q]))


def test_generated_requests_cover_both_verdicts():
    """The generators above reach valid and invalid requests of every query."""
    for q, strat in _REQUESTS.items():
        seen = set()

        @settings(max_examples=300, deadline=None, database=None)
        @given(st.data())
        def run(data):
            seen.add(_agree(q, data.draw(strat)))

        run()
        assert seen == {True, False}, q


# ------------------------------------------------------------------ binding
def test_check_binding_codes_and_order():
    assert wire.check_binding("o1", "b1", "o1", "b1") is None
    e = wire.check_binding("o0", "b1", "o1", "b1")
    assert (e.code, e.field) == (wire.STALE_OBSERVATION, "observation_id") and str(e).startswith("stale_observation: ")
    assert wire.check_binding("o1", "b0", "o1", "b1").code == wire.BODY_PIN_MISMATCH
    assert wire.check_binding("o1", "b1", None, "b1").code == wire.UNKNOWN_OBSERVATION
    both = wire.binding_errors("o0", "b0", "o1", "b1")
    assert [x.code for x in both] == [wire.STALE_OBSERVATION, wire.BODY_PIN_MISMATCH]
    assert wire.check_binding("o0", "b0", "o1", "b1").code == wire.STALE_OBSERVATION  # observation first
    assert wire.binding_errors("o0", "b0", wire.SKIP, wire.SKIP) == []


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    model = TASKS["bread_basket"].load_model()
    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 0)
    body = init_body.declared_body(model, 320, 180)
    store = Store.open(tmp_path_factory.mktemp("wire"), create=True)
    store.registry.publish(body, Knowledge(), note="test body")
    store.registry.begin_episode("wep")
    obs = control.observe(model, data, None)
    body_codec.record_observation(store.evidence, "wep", obs, "wep:o0")
    body_codec.record_observation(store.evidence, "wep", obs, "wep:o1")  # o0 is now stale
    ctx = Q.QueryContext(store, "wep", validate_output="jsonschema")
    yield {"store": store, "ctx": ctx, "old": "wep:o0", "new": "wep:o1", "body": body}
    store.close()


def _code(reason: str) -> str:
    return reason.split(":", 1)[0]


def _decision(obs, body, source_obs=None):
    return {"kind": "motion", "observation_id": obs, "body_id": body, "rationale": "move up a little",
            "cited_evidence_ids": [], "previous_outcome": None, "state_updates": [], "release_assessment": None,
            "expected_observation": "the tip 1 cm higher", "evidence_request": None,
            "reobserve_condition": "after the segment",
            "plan": {"plan_id": "p1", "source_observation_id": source_obs or obs, "strategy": "up",
                     "segments": [{"frame": "base", "target": {"kind": "displacement", "translation_m": [0, 0, 0.01],
                                                               "rotation": None},
                                   "gripper": None, "phase": "lift", "expected_effect": "1 cm higher",
                                   "observe_after": True, "functional_contract": None}]}}


def _context(obs, body, bundle):
    task = TaskContract("t1", "lift a little", ("lifted",), "", None, None, None, 5)
    return compile_context(PlannerInputs(task=task, observation_id=obs, captured_at="2026-01-01T00:00:00Z",
                                         pin=BodyPin(body, bundle)))


def _planner_tool_reasons(ctx, context, calls) -> list[str]:
    script = [reply_tool_calls(*calls), reply_content(_decision(context.observation_id, context.body_id))]
    with ScriptedServer(script) as srv:
        p = OpenAIPlanner("scripted", base_url=srv.base_url, api_key="k", timeout_s=10, sleep=lambda s: None)
        res = p.decide(context, ctx)
    return [t.result["limitations"][0] for t in res.tool_calls]


@pytest.mark.parametrize("case", ["stale", "pin"])
def test_binding_failures_have_one_code_on_every_path(world, case):
    ctx, old, new = world["ctx"], world["old"], world["new"]
    pin = ctx.body_id
    obs, body, code = (old, pin, wire.STALE_OBSERVATION) if case == "stale" else (new, "body_other",
                                                                                  wire.BODY_PIN_MISMATCH)
    seg = _decision(obs, body)["plan"]["segments"][0]
    reasons = {}
    # the query, called directly
    r = Q.query(ctx, "motion_feasibility", {"observation_id": obs, "body_id": body, "segments": [seg]})
    assert r["status"] == "invalid" and r["result"] is None
    reasons["query"] = r["limitations"][0]
    # the decision contract, bound to the current observation and the pin
    d, errs = parse_decision(_decision(obs, body), DecisionBinding(new, pin))
    assert d is None
    reasons["contract"] = errs[0]
    # the planner: a tool call naming another observation / body than its call
    context = _context(new, pin, ctx.bundle_id)
    (reasons["planner_tool"],) = _planner_tool_reasons(
        ctx, context, [("image_direction", {"direction_image": [1, 0], "observation_id": obs, "body_id": body})])
    # the planner call itself frozen at the stale observation / the wrong pin: the query rejects its tool calls
    (reasons["planner_via_query"],) = _planner_tool_reasons(
        ctx, _context(obs, body, ctx.bundle_id), [("motion_feasibility", {"segments": [seg]})])
    # the executor's binding gate
    dec, errs = parse_decision(_decision(obs, body))
    assert isinstance(dec, MotionDecision), errs
    rec = Executor(None, ctx).execute(dec)
    assert rec.status == "rejected" and rec.stage == "binding" and not rec.moved
    assert rec.planned["gates"]["binding"]["code"] == code
    reasons["executor"] = rec.reason
    assert {k: _code(v) for k, v in reasons.items()} == {k: code for k in reasons}, reasons
    assert all((old if case == "stale" else "body_other") in v for v in reasons.values()), reasons


def test_no_observation_is_unknown_observation_for_query_and_executor(world, tmp_path):
    store = Store.open(tmp_path / "empty", create=True)
    store.registry.publish(world["body"], Knowledge(), note="test body")
    store.registry.begin_episode("wep-empty")  # no observation recorded
    ctx = Q.QueryContext(store, "wep-empty")
    r = Q.query(ctx, "image_direction", {"observation_id": "wep-empty:o0", "body_id": ctx.body_id,
                                         "direction_image": [1, 0]})
    assert r["status"] == "invalid" and _code(r["limitations"][0]) == wire.UNKNOWN_OBSERVATION
    dec, _ = parse_decision(_decision("wep-empty:o0", ctx.body_id))
    rec = Executor(None, ctx).execute(dec)
    assert rec.stage == "binding" and _code(rec.reason) == wire.UNKNOWN_OBSERVATION
    store.close()


# ----------------------------------------------------------------- jsonable
class _Color(enum.Enum):
    RED = "red"


class _Level(enum.IntEnum):
    HIGH = 2


class _Rec:
    def to_json(self):
        return {"x": np.float32(0.5), "bad": float("nan")}


def test_jsonable_converts_numpy_and_nested_structures():
    x = {"a": np.arange(3, dtype=np.int64), "b": np.float32(1.5), "c": (np.int16(2), np.bool_(True), None),
         "d": {"e": np.eye(2)}, 4: "four", "f": np.array(3.25), "g": [_Color.RED, _Level.HIGH], "h": jnp.ones(2),
         "i": _Rec()}
    out = wire.jsonable(x)
    assert out == {"a": [0, 1, 2], "b": 1.5, "c": [2, True, None], "d": {"e": [[1.0, 0.0], [0.0, 1.0]]},
                   "4": "four", "f": 3.25, "g": ["red", 2], "h": [1.0, 1.0], "i": {"x": 0.5, "bad": None}}
    assert type(out["a"][0]) is int and type(out["b"]) is float and type(out["c"][1]) is bool
    json.dumps(out, allow_nan=False)


@pytest.mark.parametrize("value, word", [(float("nan"), "NaN"), (np.float32("inf"), "Infinity"),
                                         (-math.inf, "-Infinity")])
def test_jsonable_non_finite_policies(value, word):
    tree = {"p": [1.0, value], "q": np.array([value, 2.0])}
    assert wire.jsonable(tree) == {"p": [1.0, None], "q": [None, 2.0]}  # default: null
    assert wire.jsonable(tree, nan="null") == wire.jsonable(tree)
    assert wire.jsonable(tree, nan="string") == {"p": [1.0, word], "q": [word, 2.0]}
    with pytest.raises(wire.NonFiniteError, match=r"\$\.p\[1\]: non-finite"):
        wire.jsonable(tree, nan="raise")
    with pytest.raises(ValueError, match=r"\$\.q\[0\]"):
        wire.jsonable({"q": tree["q"]}, nan="raise")
    with pytest.raises(ValueError, match="nan must be"):
        wire.jsonable(tree, nan="zero")


def test_jsonable_unknown_objects_and_rounding():
    obj = object()
    assert wire.jsonable([obj]) == [repr(obj)]
    assert wire.jsonable([obj], unknown="str") == [str(obj)]
    with pytest.raises(TypeError, match=r"\$\[0\]: object is not JSON"):
        wire.jsonable([obj], unknown="raise")
    assert wire.jsonable([1.23456789, np.float64(-0.000004)], digits=5) == [1.23457, -0.0]
    assert wire.jsonable({"k": 7}, digits=2) == {"k": 7}  # ints untouched


def _has_non_finite(x) -> bool:
    if isinstance(x, float):
        return not math.isfinite(x)
    if isinstance(x, dict):
        return any(_has_non_finite(v) for v in x.values())
    return isinstance(x, list) and any(_has_non_finite(v) for v in x)


@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=3),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=3), c, max_size=3),
                    max_leaves=10))
def test_jsonable_null_and_string_are_strict_json_and_keep_finite_values(x):
    for policy in ("null", "string"):
        out = wire.jsonable(x, nan=policy)
        assert json.loads(json.dumps(out, allow_nan=False)) == out
    if not _has_non_finite(x):
        assert wire.jsonable(x, nan="raise") == json.loads(json.dumps(x))
    else:
        with pytest.raises(wire.NonFiniteError):
            wire.jsonable(x, nan="raise")
