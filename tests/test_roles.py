"""Issue #14 roles: the two senses of image_direction (checked on a rendered
MuJoCo scene), the native / knowbody planner variants, the VLM reviewer and
the evidence assistant over a local OpenAI-compatible server."""

import itertools

import numpy as np
import pytest

from knowbody_jax import queries as Q
from knowbody_jax.body.codec import record_observation
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness import contracts as C
from knowbody_jax.harness.executor import Executor
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.sim.render import Intrinsics, camera_pose, project
from knowbody_jax.sim.tasks import TASKS
from knowbody_jax.store import Knowledge, Store

W, H = 320, 180
_ids = itertools.count()


# ------------------------------------------------------------ image_direction
@pytest.fixture(scope="module")
def store(tmp_path_factory):
    s = Store.open(tmp_path_factory.mktemp("rolestore"), create=True)
    s.registry.publish(declared_body(TASKS["duck_box"].load_model(), W, H), Knowledge(), note="roles test body")
    yield s
    s.close()


class _Rig:
    def __init__(self, store):
        self.robot = MujocoRobot("duck_box", 0, width=W, height=H)
        self.store = store
        self.episode = f"roles{next(_ids)}"
        store.registry.begin_episode(self.episode)
        self.ctx = Q.QueryContext(store, self.episode, validate_output="jsonschema")
        self.n = 0
        self.K = Intrinsics.from_model(self.robot.model, "wrist", W, H)

    def observe(self) -> dict:
        obs = self.robot.observe(cameras=())
        record_observation(self.store.evidence, self.episode, obs, f"{self.episode}:o{self.n}", store_images=False)
        self.n += 1
        return obs

    def req(self, **kw) -> dict:
        return {"observation_id": self.ctx.latest_observation().observation_id, "body_id": self.ctx.body_id, **kw}

    def landmark(self, obs, uv) -> np.ndarray:
        """The world point seen at pixel uv (the rendered depth, back-projected)."""
        u, v = uv
        Z = float(obs["depth"][int(v), int(u)])
        x, y = (u - self.K.cx) / self.K.fx * Z, (v - self.K.cy) / self.K.fy * Z
        R, c = camera_pose(self.robot.model, self.robot.data, "wrist")
        return R @ np.array([x, -y, -Z]) + c  # MuJoCo camera axes: x right, y up, z back

    def pixel_of(self, X) -> tuple[np.ndarray, float]:
        R, c = camera_pose(self.robot.model, self.robot.data, "wrist")
        uv, Z = project(np.asarray(X)[None], R, c, self.K)
        return np.asarray(uv)[0], float(np.asarray(Z)[0])

    def move(self, d_base, dist=0.03):
        oid = self.ctx.latest_observation().observation_id
        seg = C.Segment("base", C.Displacement(tuple(float(x) * dist for x in d_base), None), None, "move",
                        "the camera moves", False)
        dec = C.MotionDecision(
            observation_id=oid, body_id=self.ctx.body_id, rationale="test", cited_evidence_ids=(),
            previous_outcome=None, state_updates=(), release_assessment=None, expected_observation="moved",
            plan=C.MotionPlan("plan", oid, "test", (seg,)), evidence_request=None, reobserve_condition="after")
        rec = Executor(self.robot, self.ctx, None).execute(dec)
        assert rec.status == "executed", rec.reason


@pytest.fixture
def rig(store):
    r = _Rig(store)
    yield r
    r.robot.close()
    store.registry.end_episode(r.episode)


def _angle_deg(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


@pytest.mark.parametrize("uv", [(0.78 * W, 0.32 * H), (0.25 * W, 0.7 * H)])
def test_image_direction_toward_brings_the_seen_point_to_the_image_centre(rig, uv):
    """Rendered scene: the point seen at uv (depth-back-projected landmark);
    sense toward; move the flange 3 cm along the answer through the executor;
    re-render: the landmark's pixel is nearer the image centre (and the
    re-rendered depth there is the landmark's depth: the same surface)."""
    obs = rig.observe()
    X = rig.landmark(obs, uv)
    p0, _ = rig.pixel_of(X)
    assert np.allclose(p0, uv, atol=1.0)  # back-projection and projection agree
    r = rig.ctx.image_direction(rig.req(sense="toward", point_image=list(uv)))
    assert r["status"] == "supported", r["limitations"]
    res = r["result"]
    assert res["sense"] == "toward" and "toward" in res["meaning"]
    centre = np.array([W / 2, H / 2])
    assert _angle_deg(res["direction_image_px"], centre - np.array(uv)) < 1e-3
    rig.move(res["direction_base"])
    obs1 = rig.observe()
    p1, Z1 = rig.pixel_of(X)
    d0, d1 = np.linalg.norm(p0 - centre), np.linalg.norm(p1 - centre)
    assert d1 < d0 - 5.0, (p0, p1)
    assert abs(float(obs1["depth"][int(p1[1]), int(p1[0])]) - Z1) < 0.02
    # the content moved toward the centre (not merely sideways)
    assert _angle_deg(p1 - p0, centre - p0) < 35.0


def test_image_direction_move_content_moves_the_content_along_s(rig):
    obs = rig.observe()
    uv = (0.5 * W + 30.0, 0.5 * H - 10.0)
    X = rig.landmark(obs, uv)
    s = np.array([1.0, 0.0])  # image right
    r = rig.ctx.image_direction(rig.req(direction_image=s.tolist(), point_image=list(uv)))
    assert r["status"] == "supported" and r["result"]["sense"] == "move_content"
    d_move = np.asarray(r["result"]["direction_base"])
    toward = rig.ctx.image_direction(rig.req(sense="toward", point_image=[0.5 * W + 60.0, 0.5 * H]))
    # "see what is right of the image" and "move the content right" are opposite motions
    assert _angle_deg(d_move, toward["result"]["direction_base"]) > 120.0
    p0, _ = rig.pixel_of(X)
    rig.move(d_move)
    rig.observe()
    p1, _ = rig.pixel_of(X)
    assert np.linalg.norm(p1 - p0) > 5.0 and _angle_deg(p1 - p0, s) < 25.0, (p0, p1)


def test_image_direction_sense_needs_its_own_fields(rig):
    rig.observe()
    bad = [dict(sense="toward", direction_image=[1.0, 0.0], point_image=[10.0, 10.0]),  # ambiguous
           dict(sense="toward"),  # no point
           dict(sense="toward", point_image=[W / 2, H / 2]),  # already at the centre
           dict(point_image=[10.0, 10.0]),  # move_content without a direction
           dict(sense="towards", point_image=[10.0, 10.0])]  # not a sense
    for kw in bad:
        r = rig.ctx.image_direction(rig.req(**kw))
        assert r["status"] == "invalid" and r["limitations"], kw


# ------------------------------------------------------------------ helpers
import json  # noqa: E402
import re  # noqa: E402

from knowbody_jax import run as run_mod  # noqa: E402
from knowbody_jax.harness.assistant import ASSISTANT_INSTRUCTION, AssistantBounds, EvidenceAssistant  # noqa: E402
from knowbody_jax.harness.context import (  # noqa: E402
    BodyPin, ImageInput, PlannerInputs, compile_context,
)
from knowbody_jax.harness.planners import OpenAIPlanner, offered_tools, tool_specs  # noqa: E402
from knowbody_jax.harness.verifier import Review as VerifierReview  # noqa: E402  (the one v type)
from knowbody_jax.harness.reviewer import (  # noqa: E402
    REVIEWER_INSTRUCTION, OpenAIReviewer, Review, ReviewerBounds,
)
from knowbody_jax.harness.testing_server import (  # noqa: E402
    ScriptedServer, reply_content, reply_raw, reply_tool_calls, tool_call,
)

PLANTED = "PLANTED-RATIONALE-7f3c91e2"  # a planner narrative that must never reach the reviewer
BODY_QUERIES = {"image_direction", "active_part_relation", "motion_feasibility", "visibility"}


@pytest.fixture(autouse=True)
def _env(monkeypatch):
    for k in ("OPENAI_API_KEY", "KNOWBODY_API_KEY", "KNOWBODY_BASE_URL", "OPENAI_BASE_URL", "KNOWBODY_MODEL"):
        monkeypatch.delenv(k, raising=False)


def _decision(kind, obs, body, **over):
    d = {"kind": kind, "observation_id": obs, "body_id": body, "rationale": PLANTED, "cited_evidence_ids": [],
         "previous_outcome": None, "state_updates": [], "release_assessment": None, "expected_observation": None}
    return d | over


def _binding(body):
    m = re.search(r'observation_id "([^"]+)" and body_id "([^"]+)"', body["messages"][0]["content"])
    return m.group(1), m.group(2)


def _role(body) -> str:
    sys_msg = body["messages"][0]["content"]
    if sys_msg.startswith(REVIEWER_INSTRUCTION[:60]):
        return "reviewer"
    if sys_msg.startswith(ASSISTANT_INSTRUCTION[:60]):
        return "assistant"
    return "planner"


def _text(body) -> str:
    out = []
    for m in body["messages"]:
        c = m.get("content")
        if isinstance(c, str):
            out.append(c)
        elif isinstance(c, list):
            out += [p["text"] for p in c if p.get("type") == "text"]
    return "\n".join(out)


def _images(body) -> int:
    return sum(1 for m in body["messages"] if isinstance(m.get("content"), list)
               for p in m["content"] if p.get("type") == "image_url")


def _tools(body) -> set[str]:
    return {t["function"]["name"] for t in body.get("tools") or ()}


def _run(tmp_path, srv, *extra, out="run"):
    argv = ["--planner", "openai", "--base-url", srv.base_url, "--model", "scripted-model", "--tasks", "duck_box",
            "--trials", "1", "--body", "declared", "--no-strips", "--quiet", "--out", str(tmp_path / out),
            "--max-retries", "0", "--json", str(tmp_path / f"{out}.json"), "--warmup", "off", *extra]
    rc = run_mod.main(argv)
    return rc, json.loads((tmp_path / f"{out}.json").read_text())


# ------------------------------------------------------------------ variants
def test_native_context_has_no_body_derived_block():
    task = C.TaskContract("duck_box_2", "Put the duck into the box", ("duck inside the box",), "grasp", None, None,
                          None, 5, 30, C.MotionLimits(max_translation_m=0.1, max_rotation_rad=0.6))
    rgb = np.zeros((18, 32, 3), np.uint8)
    common = dict(task=task, observation_id="o1", captured_at="2025-06-01T12:00:00Z",
                  pin=BodyPin("b1", "kn_1", "cfg_1", {}), images=(ImageInput.from_rgb(rgb, "o1", "wrist", "t"),),
                  direction_memory=[{"evidence_id": "e_dir", "note": "R-DERIVED-DIRECTION"}],
                  retrieved_evidence=[{"evidence_id": "e_rule", "note": "B-DERIVED-RULE"}])
    kb = compile_context(PlannerInputs(**common))
    nat = compile_context(PlannerInputs(**common, variant="native"))
    t_kb, t_nat = _text({"messages": kb.messages}), _text({"messages": nat.messages})
    assert "R-DERIVED-DIRECTION" in t_kb and "B-DERIVED-RULE" in t_kb and "image_direction" in t_kb
    assert "R-DERIVED-DIRECTION" not in t_nat and "B-DERIVED-RULE" not in t_nat
    assert "image_direction" not in t_nat and "measure_depth" in t_nat  # the native control contract
    assert "Put the duck into the box" in t_nat and _images({"messages": nat.messages}) == 1  # same task, images
    with pytest.raises(ValueError):
        PlannerInputs(**common, variant="naive")
    assert set(offered_tools("native")) == {"read_evidence", "measure_depth"}
    assert BODY_QUERIES & {t["function"]["name"] for t in tool_specs("knowbody")} >= BODY_QUERIES - {"visibility"}


def test_a_native_planner_refuses_a_body_query_it_was_not_offered():
    """A model that calls image_direction anyway gets an invalid result (no
    such tool in this call) and nothing reaches the tool box."""
    from knowbody_jax.harness.planners import DictToolBox

    task = C.TaskContract("duck_box_2", "Put the duck into the box", ("duck inside the box",), "grasp", None, None,
                          None, 5, 30, C.MotionLimits(max_translation_m=0.1, max_rotation_rad=0.6))
    ctx = compile_context(PlannerInputs(task=task, observation_id="o1", captured_at="t",
                                        pin=BodyPin("b1", "kn_1", "cfg_1", {}), variant="native"))
    script = [reply_tool_calls(tool_call("image_direction", {"direction_image": [1, 0]})),
              reply_content(_decision("give_up", "o1", "b1", blocker="x", why_unresolvable="y"))]
    box = DictToolBox(handlers={"image_direction": {"result": {"direction_base": [1, 0, 0]}}})
    with ScriptedServer(script, lifetime_s=60) as srv:
        pl = OpenAIPlanner("scripted-model", base_url=srv.base_url, api_key="k", variant="native",
                           sleep=lambda s: None)
        out = pl.decide(ctx, box)
        bodies = srv.bodies()
    assert out.ok and box.calls == []
    assert out.tool_calls[0].status == "invalid" and "no tool named 'image_direction'" in \
        out.tool_calls[0].result["limitations"][0]
    assert all(_tools(b) == {"read_evidence", "measure_depth"} for b in bodies)
    with pytest.raises(ValueError):
        OpenAIPlanner("m", base_url=srv.base_url, api_key="k", variant="naive")


def test_both_variants_run_paired_episodes_against_a_local_server(tmp_path):
    def planner(body):
        obs, bid = _binding(body)
        return reply_content(_decision("give_up", obs, bid, blocker="scripted end", why_unresolvable="test"))

    with ScriptedServer([], default=planner, lifetime_s=300) as srv:
        rc, s = _run(tmp_path, srv)  # default: both variants
        bodies = srv.bodies()
    assert rc == 0, s
    assert set(s["summary"]) == {"openai", "openai-native"}  # a row per variant
    eps = {e["episode_id"]: e for e in s["episodes"]}
    assert set(eps) == {"duck_box.openai.t00", "duck_box.openai-native.t00"}
    assert len({e["seed"] for e in s["episodes"]}) == 1  # paired layouts
    by_ep = {}
    for b in bodies:
        by_ep.setdefault(_binding(b)[0].rsplit(".o", 1)[0], []).append(b)
    kb, nat = by_ep["duck_box.openai.t00"], by_ep["duck_box.openai-native.t00"]
    assert kb and nat
    for b in nat:
        assert _tools(b) == {"read_evidence", "measure_depth"} and not BODY_QUERIES & _tools(b)
        assert "image_direction" not in _text(b) and "Functional-part names" not in _text(b)
        assert _images(b) == 3  # the same views
    for b in kb:
        assert {"image_direction", "active_part_relation", "motion_feasibility"} <= _tools(b)
        assert "image_direction" in _text(b) and "Functional-part names" in _text(b)
        assert _images(b) == 3


# ------------------------------------------------------------------ reviewer
def _review_payload(body) -> dict:
    user = body["messages"][1]["content"]
    head = user[0]["text"]
    assert head.startswith("REVIEW REQUEST\n")
    return json.loads(head.split("\n", 1)[1])


def test_reviewer_and_assistant_in_a_run_get_bounded_inputs_and_no_planner_narrative(tmp_path):
    """One episode: the planner asks the assistant about the observation
    record, then says done with a planted rationale; the VLM reviewer is
    asked for completion (it reads 7 records: 6 are served), and passes.
    The reviewer's requests never carry the rationale; every role stays
    within its bounds."""
    seen = {"planner": 0}

    def serve(body):
        role = _role(body)
        if role == "reviewer":
            p = _review_payload(body)
            q, o = p["scoped_question"]["scope_id"], p["scoped_question"]["observation_id"]
            if not any(m["role"] == "tool" for m in body["messages"]):
                rid = p["current_observation"]["evidence_id"]
                return reply_tool_calls(*[tool_call("read_evidence", {"evidence_id": rid}) for _ in range(7)])
            return reply_content({"s": "PASS", "o": o, "q": q, "I": [p["current_observation"]["evidence_id"]],
                                  "r": "the duck is inside the box in the current views", "m": [],
                                  "I_resolved": [], "objections": []})
        if role == "assistant":
            rid = re.search(r'"evidence_id":"([^"]+)"', body["messages"][1]["content"]).group(1)
            return reply_content({"answer": "the record is one observation", "facts": [
                {"text": "an observation was recorded", "source_ids": [rid]}], "hypotheses": [], "missing": [],
                "cited_ids": [rid]})
        seen["planner"] += 1
        obs, bid = _binding(body)
        if not any(m["role"] == "tool" for m in body["messages"]):
            rec = re.search(r'"observation_record":"([^"]+)"', _text(body)).group(1)
            return reply_tool_calls(tool_call("ask_assistant", {"question": "What does this record show?",
                                                                "evidence_ids": [rec]}))
        return reply_content(_decision("done", obs, bid, expected_observation="duck inside the box"))

    with ScriptedServer([], default=serve, lifetime_s=300) as srv:
        rc, s = _run(tmp_path, srv, "--variant", "knowbody", "--reviewer", "openai", "--assistant", "openai")
        bodies = srv.bodies()
    assert rc == 0
    roles = [_role(b) for b in bodies]
    assert roles.count("reviewer") == 2 and roles.count("assistant") == 1 and roles.count("planner") == 2
    ep = s["episodes"][0]
    assert ep["verifier_success"] is True and ep["reason"] == "verified complete"
    # the reported success is the judge's (simulator truth): the duck never moved, so the judge disagrees
    assert ep["success"] is False and ep["judge_disagrees"] is True
    assert [v[1:] for v in ep["verdicts"]] == [["completion", "PASS"]]
    with Store.open(tmp_path / "run" / "store") as st:  # the rationale is in E, where a reviewer could meet it
        assert any(PLANTED in json.dumps(r.content) for r in st.evidence.find(kind="decision"))
    for b in bodies:
        if _role(b) == "reviewer":
            assert PLANTED not in json.dumps(b)
            assert len(_text(b)) <= ReviewerBounds().max_chars and _images(b) <= ReviewerBounds().max_images
            assert not b.get("tools") or _tools(b) == {"read_evidence"}
    # reads: 7 asked, 6 served, the 7th refused
    rev2 = [b for b in bodies if _role(b) == "reviewer"][1]
    results = [json.loads(m["content"]) for m in rev2["messages"] if m["role"] == "tool"]
    assert [r["status"] for r in results] == ["supported"] * 6 + ["invalid"]
    assert "archive read limit 6" in results[-1]["reason"]
    # the assistant: text only, within 12k, the tool answer comes back as a model_assessed candidate
    a = next(b for b in bodies if _role(b) == "assistant")
    assert _images(a) == 0 and not a.get("tools") and len(_text(a)) <= AssistantBounds().max_chars
    p2 = [b for b in bodies if _role(b) == "planner"][1]
    assert "ask_assistant" in _tools(p2)
    ans = json.loads(next(m["content"] for m in p2["messages"] if m["role"] == "tool"))
    assert ans["status"] == "supported" and ans["result"]["assessment"] == "model_assessed"
    assert ans["executed"] is False


class _Obs:
    def __init__(self, store, episode, n_obs=12, n_exec=5):
        rng = np.random.default_rng(1)
        self.ids = []
        for k in range(n_obs):
            obs = {"q": np.zeros(7), "opening": 0.04, "R_t": np.eye(3), "p_t": np.zeros(3),
                   "rgb": rng.integers(0, 255, (18, 32, 3), dtype=np.uint8),
                   "depth": np.ones((18, 32), np.float32), "views": {}}
            rec = store.evidence.append("observation", {"label": f"r{k}", "padding": "x" * 6000},
                                        episode_id=episode, observation_id=f"{episode}.o{k:03d}",
                                        images={c: obs["rgb"] for c in ("wrist_rgb", "left_rgb", "right_rgb")})
            self.ids.append(rec.record_id)
        self.dec = store.evidence.append("decision", {"decision": {"rationale": PLANTED}}, episode_id=episode)
        for k in range(n_exec):
            store.evidence.append("execution", {"status": "executed", "reason": "ok", "moved": True,
                                                "requested": {"segments": [{"expected_effect": PLANTED}]},
                                                "achieved": [{"pos_error_to_plan_m": 0.001}], "pad": "y" * 9000},
                                  episode_id=episode, source_ids=[self.dec.record_id])


def _reviewer(srv, store, episode, criteria=("the duck is inside the box",)):
    return OpenAIReviewer("scripted-model", base_url=srv.base_url, api_key="k").bind(store.evidence, episode,
                                                                                     criteria=criteria)


def test_reviewer_bounds_and_malformed_output_are_reviews_not_crashes(tmp_path):
    with Store.open(tmp_path / "s", create=True) as st:
        ev = _Obs(st, "rv1")
        o = "rv1.o011"
        good = lambda q, **kw: {"s": "PASS", "o": o, "q": q, "I": [ev.ids[-1]], "r": "seen", "m": [],  # noqa: E731
                                "I_resolved": [], "objections": []} | kw
        script = [
            reply_tool_calls(tool_call("read_evidence", {"evidence_id": ev.dec.record_id})),
            reply_content(good("s-read")),
            reply_raw("not json at all"),
            reply_content("{\"s\": \"PASS\"}"),  # schema violation
            reply_content(good("scope-A", m=["the lid is closed"])),  # PASS with unmet requirements
            reply_content(good("scope-B", o="rv1.o003")),  # bound to an old observation
            reply_content(good("scope-C", I=["no_such_id"])),  # cites an id it was not shown
            reply_content(good("scope-D", s="NEEDS_WORK", m=["occluded"], objections=[
                {"id": "obj1", "text": "the duck may be behind the box", "source_ids": [ev.ids[-1]]}])),
            reply_content(good("completion-1")),  # PASS, but obj1 is still open
            reply_content(good("completion-2", I_resolved=["obj1"])),
        ]
        with ScriptedServer(script, lifetime_s=120) as srv:
            rv = _reviewer(srv, st, "rv1")
            first = rv.verify("grasp", scope="s-read")  # asks for the planner's decision record: refused
            out = [rv.verify("grasp", scope=q) for q in ("s0", "s1", "scope-A", "scope-B", "scope-C", "scope-D")]
            c1 = rv.verify("completion", scope="completion-1")
            c2 = rv.verify("completion", scope="completion-2")
            bodies = srv.bodies()
        assert first.s == "PASS"
        refused = json.loads(next(m["content"] for m in bodies[1]["messages"] if m["role"] == "tool"))
        assert refused["status"] == "invalid" and "planner records" in refused["reason"]
        assert [v.s for v in out[:5]] == ["BLOCKED"] * 5
        assert all("malformed" in v.r for v in out[:5]) and "m == []" in out[2].r and "rv1.o003" in out[3].r
        assert "no_such_id" in out[4].r
        assert out[5].s == "NEEDS_WORK" and rv.state_dict()["open_objections"] == []  # resolved by c2
        assert c1.s == "NEEDS_WORK" and c1.m == ("open objection obj1",)
        assert c2.s == "PASS" and c2.m == () and c2.verdict.value == "PASS"
        assert isinstance(c2, VerifierReview) and c2.assessment == "model_assessed" and c2.to_json()["I"] == [ev.ids[-1]]
        for b in bodies:
            assert PLANTED not in json.dumps(b)
            assert len(_text(b)) <= 48_000 and _images(b) <= 10
        # the bound was binding: 12 observations x 3 views and ~100k characters of records were available
        assert _images(bodies[0]) == 6 and "execution_receipts" in _text(bodies[0])
        # no endpoint: a BLOCKED review
        rv2 = OpenAIReviewer("m", base_url="http://127.0.0.1:9/v1", api_key="k", timeout_s=2).bind(st.evidence, "rv1")
        v = rv2.verify("completion")
        assert v.s == "BLOCKED" and "unavailable" in v.r


def test_assistant_bounds_and_strict_schema(tmp_path):
    recs = [{"evidence_id": f"e{k}", "record": {"text": "z" * 5000, "images": ["data:image/png;base64,AAAA"],
                                                 "note": "data:image/png;base64,BBBB"}} for k in range(6)]
    ok = {"answer": "two readings", "facts": [{"text": "a", "source_ids": ["e0"]}],
          "hypotheses": [{"text": "b", "source_ids": ["e1"]}], "missing": ["a side view"], "cited_ids": ["e0", "e1"]}
    script = [reply_content(ok), reply_content(ok | {"cited_ids": ["e9"]}), reply_content("```json\n{}\n```")]
    with ScriptedServer(script, lifetime_s=60) as srv:
        a = EvidenceAssistant("scripted-model", base_url=srv.base_url, api_key="k")
        r1 = a.ask("Which reading holds?", recs)
        r2 = a.ask("Which reading holds?", recs)
        r3 = a.ask("Which reading holds?", recs)
        too_many = a.ask("q", recs + [{"evidence_id": "e6", "record": {}}])
        bodies = srv.bodies()
    assert r1.status == "answered" and r1.to_json()["assessment"] == "model_assessed" and r1.value == ok
    assert r2.status == "invalid" and "e9" in r2.reason
    assert r3.status == "invalid" and "schema" in r3.reason
    assert too_many.status == "invalid" and len(bodies) == 3  # refused before any request
    for b in bodies:
        t = _text(b)
        assert len(t) <= 12_000 and "data:image" not in t and _images(b) == 0 and not b.get("tools")
        assert "record shortened" in t and all(f'"evidence_id":"e{k}"' in t for k in range(6))
