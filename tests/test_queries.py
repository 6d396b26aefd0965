"""Body queries: binding (stale observation, body pin), support, the common
response schema, malformed input, compile-once, and the numbers against the
analytic relations they wrap (eq:motion_query, eq:functional_point,
eq:relations, eq:functional_inverse)."""

import math

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from knowbody_jax import queries as Q
from knowbody_jax.body import codec
from knowbody_jax.body.init import declared_body, declared_fingertip
from knowbody_jax.estimators import response as rsp
from knowbody_jax.sim import control
from knowbody_jax.sim.tasks import TASKS
from knowbody_jax.store import Knowledge, Store, WorkingState

W, H = 320, 180


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    model = TASKS["bread_basket"].load_model()
    chain = control.chain_for(model)
    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 0)
    body = declared_body(model, W, H)
    store = Store.open(tmp_path_factory.mktemp("qstore"), create=True)
    store.registry.publish(body, Knowledge(), note="test body")
    pin = store.registry.begin_episode("qep1")
    obs = control.observe(model, data, None)
    rec = codec.record_observation(store.evidence, "qep1", obs, "qep1:o0")
    yield {"store": store, "pin": pin, "body": body, "obs": obs, "rec": rec, "model": model, "data": data,
           "chain": chain}
    store.close()


@pytest.fixture
def ctx(world):
    c = Q.QueryContext(world["store"], "qep1", validate_output="jsonschema")
    return c


def _latest(ctx):
    return ctx.latest_observation().observation_id


def _req(ctx, **kw):
    return {"observation_id": _latest(ctx), "body_id": ctx.body_id, **kw}


def _check(resp):
    assert Q.validate_response(resp) == [], resp
    return resp


def _angle_deg(p, q):
    p, q = np.asarray(p, float), np.asarray(q, float)
    return math.degrees(math.atan2(abs(p[0] * q[1] - p[1] * q[0]), float(p @ q)))


# ------------------------------------------------------------ image_direction
def test_image_direction_supported_moves_the_point_along_s(world, ctx):
    v = ctx.view
    for s in ([1.0, 0.0], [0.3, -1.0], [-2.0, 0.7]):
        for pt in ([160.0, 90.0], [80.0, 40.0]):
            r = _check(ctx.image_direction(_req(ctx, direction_image=s, point_image=pt)))
            assert r["status"] == "supported" and r["frame"] == "base" and r["executed"] is False
            d_base = np.array(r["result"]["direction_base"])
            assert abs(np.linalg.norm(d_base) - 1) < 1e-5
            # the exact pinhole response: image motion J(xi) d_ee, in pixels, is along s
            d_ee = world["obs"]["R_t"].T @ d_base
            xi = np.array(pt) / np.array([W, H])
            J = np.asarray(rsp.jacobian_at(v.response.a, v.response.b, v.response.c, jnp.asarray(xi)))
            flow_px = (J @ d_ee) * np.array([W, H])
            assert _angle_deg(flow_px, s) < 1e-3
            assert set(r["component_versions"]) == {"C", "R", "D"}
            assert r["source_ids"][0] == ctx.latest_observation().record_id


def test_image_direction_outside_support_is_unknown(ctx):
    for pt in ([5.0, 90.0], [160.0, 175.0], [319.0, 1.0]):  # inside the image, outside the fitted box
        r = _check(ctx.image_direction(_req(ctx, direction_image=[1.0, 0.0], point_image=pt)))
        assert r["status"] == "unknown" and r["result"] is None
        assert "outside" in r["limitations"][0]
    r = _check(ctx.image_direction(_req(ctx, direction_image=[1.0, 0.0], camera_role="left")))
    assert r["status"] == "unknown" and "left" in r["limitations"][0]
    r = _check(ctx.image_direction(_req(ctx, direction_image=[1.0, 0.0], point_image=[400.0, 90.0])))
    assert r["status"] == "invalid"
    r = _check(ctx.image_direction(_req(ctx, direction_image=[0.0, 0.0])))
    assert r["status"] == "invalid"


def test_stale_observation_and_wrong_body_are_invalid(world, ctx):
    store = world["store"]
    old = _latest(ctx)
    ok = _check(ctx.image_direction(_req(ctx, direction_image=[1.0, 0.0])))
    assert ok["status"] == "supported" and ok["observation_id"] == old
    codec.record_observation(store.evidence, "qep1", world["obs"], f"{old}.next")
    r = _check(ctx.image_direction({"observation_id": old, "body_id": ctx.body_id, "direction_image": [1.0, 0.0]}))
    assert r["status"] == "invalid" and "stale" in r["limitations"][0] and f"{old}.next" in r["limitations"][0]
    assert r["observation_id"] == old and r["result"] is None
    r = _check(ctx.image_direction(_req(ctx, direction_image=[1.0, 0.0])))
    assert r["status"] == "supported"
    # an observation of another episode is not this episode's latest
    codec.record_observation(store.evidence, "other-episode", world["obs"], "other:o0")
    r = _check(ctx.image_direction({"observation_id": "other:o0", "body_id": ctx.body_id,
                                    "direction_image": [1.0, 0.0]}))
    assert r["status"] == "invalid" and "stale" in r["limitations"][0]
    for q, extra in (("image_direction", {"direction_image": [1.0, 0.0]}),
                     ("active_part_relation", {"functional_part": "fingertip_center"}),
                     ("motion_feasibility", {"segments": [{"frame": "base", "target": {
                         "kind": "displacement", "translation_m": [0, 0, 0.01], "rotation": None}}]})):
        r = _check(Q.query(ctx, q, {"observation_id": _latest(ctx), "body_id": "body_notthepin", **extra}))
        assert r["status"] == "invalid" and r["limitations"][0].startswith("body_pin_mismatch: ")
    r = _check(Q.query(ctx, "teleport", _req(ctx)))
    assert r["status"] == "invalid"


def test_cores_compile_once_and_work_in_float32(world, ctx):
    ctx.image_direction(_req(ctx, direction_image=[1.0, 0.0]))
    ctx.active_part_relation(_req(ctx, functional_part="fingertip_center"))
    before = Q.trace_counts()
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = rng.normal(size=2).tolist()
        ctx.image_direction(_req(ctx, direction_image=s, point_image=rng.uniform(60, 120, 2).tolist()))
        ctx.active_part_relation(_req(ctx, functional_part="fingertip_center",
                                      target={"frame": "base", "point_m": rng.normal(size=3).tolist()}))
    assert Q.trace_counts() == before
    # float32 body arrays through the same cores
    v32 = codec.decode_body(world["body"], dtype=jnp.float32)
    v64 = ctx.view
    args = (np.array([150.0, 80.0]), np.array([0.4, -1.0]), world["obs"]["R_t"])
    r32 = Q.unpack_direction(Q.image_direction_core(v32.response, *args, v32.response_config))
    r64 = Q.unpack_direction(Q.image_direction_core(v64.response, *args, v64.response_config))
    assert r32["status"] == r64["status"] == 0
    assert np.asarray(Q.image_direction_core(v32.response, *args, v32.response_config)[0]).dtype == np.float32
    assert np.degrees(np.arccos(np.clip(r32["d_base"] @ r64["d_base"], -1, 1))) < 0.05


# ----------------------------------------------------- active_part_relation
def test_active_part_relation_gap_and_control_target(world, ctx):
    obs = world["obs"]
    R_t, p_t, g = obs["R_t"], obs["p_t"], obs["opening"]
    x_o = p_t + R_t @ np.array([0.01, -0.02, 0.25])
    r = _check(ctx.active_part_relation(_req(ctx, functional_part="fingertip_center",
                                             target={"frame": "base", "point_m": x_o.tolist(),
                                                     "error_m": [0.001, 0.001, 0.001]})))
    assert r["status"] == "supported" and r["unit"] == "m"
    res, err = r["result"], r["error"]
    r_j = declared_fingertip(world["body"].C.data, g)
    x_j = p_t + R_t @ r_j
    np.testing.assert_allclose(res["functional_point_base"], x_j, atol=2e-6)
    n = np.array(res["approach_base"])
    np.testing.assert_allclose(n, R_t @ ctx.view.R_ee_tcp[:, 2], atol=1e-6)
    assert res["gap_m"] == pytest.approx(float(n @ (x_o - x_j)), abs=2e-6)
    perp = (np.eye(3) - np.outer(n, n)) @ (x_o - x_j)
    assert res["lateral_offset_m"] == pytest.approx(float(np.linalg.norm(perp)), abs=2e-6)
    lo, hi = err["lateral_offset_interval_m"]
    assert lo <= res["lateral_offset_m"] <= hi
    p_star = np.array(res["control_target_base"])
    np.testing.assert_allclose(p_star + R_t @ r_j, x_o, atol=2e-6)  # eq:functional_inverse
    assert err["gap_half_width_m"] >= 0.001
    # no target: the functional point only
    r = _check(ctx.active_part_relation(_req(ctx, functional_part="fingertip_center")))
    assert r["status"] == "supported" and r["result"]["gap_m"] is None
    # unknown part, opening outside the measured table
    r = _check(ctx.active_part_relation(_req(ctx, functional_part="elbow_tip")))
    assert r["status"] == "unknown" and "elbow_tip" in r["limitations"][0]
    r = _check(ctx.active_part_relation(_req(ctx, functional_part="fingertip_center",
                                             target={"frame": "base", "point_m": [0.5, 0.0, 0.0]},
                                             gripper_opening_m=0.2)))
    assert r["status"] == "supported" and r["result"]["control_target_base"] is None


def test_active_part_relation_through_the_attachment(world, ctx):
    M = WorkingState.fresh("qep1").set_attachment("marker", tool="marker", functional_part="marker_tip",
                                                  r_tip_ee=(0.0, 0.0, 0.25), envelope=(0.002, 0.002, 0.004))
    ctx.set_state(M)
    r = _check(ctx.active_part_relation(_req(ctx, functional_part="marker_tip")))
    assert r["status"] == "supported" and r["support"]["offset_source"]["source"] == "attachment"
    obs = world["obs"]
    np.testing.assert_allclose(r["result"]["functional_point_base"], obs["p_t"] + obs["R_t"] @ [0, 0, 0.25],
                               atol=2e-6)
    assert "G" not in r["component_versions"]
    ctx.set_state(M.set_attachment("marker", tool="marker", functional_part="marker_tip", status="uncertain",
                                   r_tip_ee=(0.0, 0.0, 0.25)))
    r = _check(ctx.active_part_relation(_req(ctx, functional_part="marker_tip")))
    assert r["status"] == "unknown" and "uncertain" in r["limitations"][0]
    ctx.set_state(None)


# ------------------------------------------------------- motion_feasibility
def test_motion_feasibility_verdicts(world, ctx):
    seg = lambda frame, t: {"frame": frame, "target": {"kind": "displacement", "translation_m": t,  # noqa: E731
                                                        "rotation": None}, "phase": "approach"}
    r = _check(ctx.motion_feasibility(_req(ctx, segments=[seg("base", [0.0, 0.0, 0.04])])))
    assert r["status"] == "supported"
    res = r["result"]
    assert res["endpoint_reachable"] and res["path_feasible"] and res["first_failed_stage"] == "none"
    assert res["scene_clearance"] == "unknown" and r["executed"] is False and r["safety_checked"] is False
    np.testing.assert_allclose(res["waypoints_flange_base"][0]["position_m"], world["obs"]["p_t"] + [0, 0, 0.04],
                               atol=1e-6)
    r = _check(ctx.motion_feasibility(_req(ctx, segments=[seg("base", [0.6, 0.0, 0.0])])))  # beyond the reach
    assert r["status"] == "supported" and not r["result"]["endpoint_reachable"] and not r["result"]["path_feasible"]
    assert r["result"]["fail_segment"] == 0 and r["result"]["first_failed_stage"] != "none"
    # tip frame: the fingertip target maps to the flange by eq:functional_inverse
    x_tip = world["obs"]["p_t"] + world["obs"]["R_t"] @ declared_fingertip(
        world["body"].C.data, world["obs"]["opening"])
    tip = {"frame": "tip", "target": {"kind": "pose", "position_m": (x_tip + [0, 0, -0.03]).tolist(),
                                      "orientation": None}}
    r = _check(ctx.motion_feasibility(_req(ctx, segments=[tip])))
    assert r["status"] == "supported" and "G" in r["component_versions"]
    np.testing.assert_allclose(r["result"]["waypoints_flange_base"][0]["position_m"],
                               world["obs"]["p_t"] + [0, 0, -0.03], atol=1e-6)
    bad = {"frame": "base", "target": {"kind": "pose", "position_m": [0.5, 0, 0.3],
                                       "orientation": {"quaternion_wxyz": [1.0, 0.5, 0, 0]}}}
    r = _check(ctx.motion_feasibility(_req(ctx, segments=[bad])))
    assert r["status"] == "invalid" and "unit" in r["limitations"][0]


def test_toolbox_protocol_serves_harness_calls(world, ctx):
    from knowbody_jax.harness.planners import ToolBox

    assert isinstance(ctx, ToolBox)
    assert ctx.has_evidence(world["rec"].record_id) and not ctx.has_evidence("ev_nope")
    r = _check(ctx.call("image_direction", {"direction_image": [0.0, 1.0]}, observation_id=_latest(ctx),
                        body_id=ctx.body_id))
    assert r["status"] == "supported" and r["bundle_id"] == world["pin"].knowledge_id
    r = _check(ctx.call("read_evidence", {"evidence_id": world["rec"].record_id}, observation_id=_latest(ctx),
                        body_id=ctx.body_id))
    assert r["status"] == "supported" and r["result"]["evidence_id"] == world["rec"].record_id
    r = _check(ctx.call("read_evidence", {"evidence_id": "ev_missing"}, observation_id=_latest(ctx),
                        body_id=ctx.body_id))
    assert r["status"] == "invalid"
    # measure_depth: a rendered wrist depth image; the back-projected point reprojects to the pixel
    from knowbody_jax.sim.render import Renderer

    with Renderer(world["model"], W, H) as rend:
        o = control.observe(world["model"], world["data"], rend)
    oid = _latest(ctx) + ".d"
    codec.record_observation(world["store"].evidence, "qep1", o, oid)
    r = _check(ctx.call("measure_depth", {"camera_role": "wrist", "pixel_uv": [100.5, 40.5]}, observation_id=oid,
                        body_id=ctx.body_id))
    assert r["status"] == "supported", r["limitations"]
    X, Y, Z = r["result"]["point_camera_m"]
    K = o["K"]
    assert abs(K[0, 0] * X / Z + K[0, 2] - 100.5) < 1e-3 and abs(K[1, 1] * Y / Z + K[1, 2] - 40.5) < 1e-3  # um rounding
    assert Z == pytest.approx(float(o["depth"][40, 100]), rel=1e-6)
    # the base-frame point lies on the ray from the measured camera centre
    Rc, pc = o["R_cam"] @ np.diag([1.0, -1.0, -1.0]), o["p_cam"]
    np.testing.assert_allclose(r["result"]["point_base_m"], pc + Rc @ np.array([X, Y, Z]), atol=2e-6)


# ----------------------------------------------------- malformed requests
_junk = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
                     lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
                     max_leaves=6)
_bad_num = st.sampled_from([math.nan, math.inf, -math.inf, "1.0", None, [1.0], {"x": 1}])


def _bases(ctx):
    seg = {"frame": "base", "target": {"kind": "displacement", "translation_m": [0.0, 0.0, 0.02], "rotation": None}}
    return {"image_direction": _req(ctx, direction_image=[1.0, 0.0], point_image=[160.0, 90.0]),
            "active_part_relation": _req(ctx, functional_part="fingertip_center",
                                         target={"frame": "base", "point_m": [0.5, 0.0, 0.1]}),
            "motion_feasibility": _req(ctx, segments=[seg]),
            "visibility": _req(ctx, point_base_m=[0.5, 0.0, 0.1])}


@st.composite
def _defect(draw):
    kind = draw(st.sampled_from(["drop", "extra", "vector", "id", "whole", "nested"]))
    return kind, draw(_junk), draw(_bad_num), draw(st.text(min_size=1, max_size=20)), draw(st.integers(0, 5))


def _apply(base: dict, qtype: str, defect):
    kind, junk, bad, text, k = defect
    r = {key: (dict(v) if isinstance(v, dict) else list(v) if isinstance(v, list) else v) for key, v in base.items()}
    required = {"image_direction": "direction_image", "active_part_relation": "functional_part",
                "motion_feasibility": "segments", "visibility": "point_base_m"}[qtype]
    if kind == "drop":
        r.pop(["observation_id", "body_id", required][k % 3])
    elif kind == "extra":
        r[f"unexpected_{text}"] = junk
    elif kind == "vector":
        key = {"image_direction": "direction_image", "active_part_relation": "target",
               "motion_feasibility": "segments", "visibility": "point_base_m"}[qtype]
        if qtype == "visibility":
            p = list(r[key])
            p[k % 3] = bad
            r[key] = p if k < 4 else p[:2]
        elif qtype == "image_direction":
            vec = list(r[key])
            vec[k % 2] = bad
            r[key] = vec if k < 4 else vec + [1.0]
        elif qtype == "active_part_relation":
            p = list(r[key]["point_m"])
            p[k % 3] = bad
            r[key] = {**r[key], "point_m": p if k < 4 else p[:2]}
        else:
            t = list(r[key][0]["target"]["translation_m"])
            t[k % 3] = bad
            r[key] = [{**r[key][0], "target": {**r[key][0]["target"], "translation_m": t}}] if k < 5 else []
    elif kind == "id":
        field = ["observation_id", "body_id"][k % 2]
        if text == base[field]:
            text = text + "x"
        r[field] = text
    elif kind == "whole":
        return junk if not isinstance(junk, dict) or junk == base else {"junk": junk}
    else:  # nested: a required field replaced by junk of the wrong type
        r[required] = junk if not isinstance(junk, type(base[required])) else [junk, junk, junk, junk, junk]
        if qtype == "motion_feasibility":
            r[required] = [{"frame": text, "target": junk}]
    return r


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(qtype=st.sampled_from(Q.QUERY_TYPES), defect=_defect())
def test_malformed_requests_never_raise_nor_get_supported(ctx, qtype, defect):
    base = _bases(ctx)[qtype]
    req = _apply(base, qtype, defect)
    r = Q.query(ctx, qtype, req)
    assert Q.validate_response(r) == []
    assert r["status"] != "supported", (req, r)
    assert r["result"] is None and r["limitations"]
    assert not any("internal error" in x for x in r["limitations"]), r["limitations"]


def test_fast_checks_agree_with_the_json_schemas(ctx):
    """The fast request check accepts only schema-valid requests, and the fast
    response check agrees with jsonschema on real and broken responses."""
    from jsonschema import Draft202012Validator

    for q, base in _bases(ctx).items():
        val = Draft202012Validator(Q.REQUEST_SCHEMAS[q])
        variants = [base, {**base, "point_image": [1, 2, 3]}, {**base, "camera_role": ""},
                    {**base, "target": {"frame": "camera", "point_m": [0, 0, 1], "error_m": [0, 0]}},
                    {**base, "gripper_opening_m": -1}, {**base, "approach_base": [0, 0, True]},
                    {**base, "observation_id": "bad id"}]
        if q == "motion_feasibility":
            s0 = base["segments"][0]
            variants += [{**base, "segments": [{**s0, "gripper": {"opening_m": 0.02}, "observe_after": True}]},
                         {**base, "segments": [{**s0, "observe_after": 1}]},
                         {**base, "segments": [{**s0, "target": {"kind": "pose", "position_m": [0, 0, 1],
                                                                 "orientation": {"quaternion_wxyz": [1, 0, 0]}}}]},
                         {**base, "segments": [{**s0, "gripper": {"opening_m": -0.1}}]},
                         {**base, "segments": [s0] * 17}]
        for v in variants:
            assert Q._fast_request_ok(q, v) <= val.is_valid(v), v  # fast-accept implies schema-valid
        assert Q._fast_request_ok(q, base) and val.is_valid(base)
        r = Q.query(ctx, q, base)
        assert Q._fast_response_errors(r) == [] and Q.validate_response(r) == []
        broken = [dict(r, executed=True), dict(r, status="maybe"), {k: v for k, v in r.items() if k != "unit"},
                  dict(r, status="unknown", limitations=[]), dict(r, source_ids=[1])]
        for b in broken:
            assert Q._fast_response_errors(b) and Q.validate_response(b)
