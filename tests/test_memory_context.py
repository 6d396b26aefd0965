"""Memory and context: what a planner call sees of the episode so far
(``harness.memory``, ``harness.context``, ``store.state``; paper table
``tab:context_blocks``).

- a real scripted duck_box episode: the call after the grasp sees the
  previous rationale, the grasp verdict and the planner's accepted state
  updates; an update citing no evidence (or a nonexistent id) is refused
  with its reason, and that reason reaches the next call;
- a constructed mid-episode state: every block the paper fills from a
  source is non-empty when its source has content, within the bounds;
- the embodiment block's facts are the pinned body's (a 10 mm change of
  G's fingertip changes the block by 10 mm);
- M: source checks, epistemic status, staleness by a later motion, JSON.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from knowbody_jax.body import declared
from knowbody_jax.body.codec import decode_body
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness.clocks import Budget
from knowbody_jax.harness.context import BLOCK_NAMES, BodyPin, compile_context
from knowbody_jax.harness.contracts import StateUpdateProposal
from knowbody_jax.harness.memory import EpisodeMemory, build_planner_inputs, embodiment_facts
from knowbody_jax.harness.planners import ToolCallRecord
from knowbody_jax.harness.task_contracts import contract_for
from knowbody_jax.store import Knowledge, Store
from knowbody_jax.store.state import Counterevidence, WorkingState


@pytest.fixture
def store(tmp_path):
    s = Store.open(tmp_path / "store", create=True)
    s.registry.publish(declared_body(), Knowledge(), note="declared body (test)")
    yield s
    s.close()


def _obs_content(z=0.45, opening=0.085):
    R = np.diag([1.0, -1.0, -1.0])  # pointing down
    return {"q": list(declared.READY_POSE), "opening": opening, "R_t": R.tolist(), "p_t": [0.45, 0.0, z],
            "R_ee": R.tolist(), "p_ee": [0.45, 0.0, z - 0.15]}


def _lookup(E):
    return lambda i: E.get(i) if isinstance(i, str) and i in E else None


# ------------------------------------------------------------------ M
def test_state_updates_are_source_checked_and_staled_by_a_later_motion(store):
    from knowbody_jax.body.codec import observation_content

    E = store.evidence
    o0 = E.append("observation", observation_content(_obs_content()), episode_id="m1", observation_id="m1.o000")
    M = WorkingState.fresh("m1")
    ups = [StateUpdateProposal(("box",), "position_base_m", "[0.5, 0.1, 0.02]", "model_assessed", (o0.record_id,)),
           {"subject_refs": ["duck"], "relation": "inside", "value": "box", "epistemic_status": "model_assessed",
            "source_ids": []},
           {"subject_refs": ["duck"], "relation": "near", "value": "box", "epistemic_status": "hypothesis",
            "source_ids": ["nope-123"]},
           {"subject_refs": ["duck"], "relation": "colour", "value": "yellow", "epistemic_status": "observed",
            "source_ids": [o0.record_id]}]
    M, accepted, refused = M.propose(ups, lookup=_lookup(E), observation_id="m1.o000", decision_id="d0")
    assert accepted == ["planner:position_base_m:box"]
    c = M.claim(accepted[0])
    assert c.epistemic_status.value == "model_assessed" and c.origin == "planner" and c.source_ids == (o0.record_id,)
    assert [r.reason.split(":")[0] for r in refused] == ["cites no evidence", "cites 'nope-123', not evidence ids in E",
                                                        "epistemic_status 'observed'"]
    assert len(M.refused) == 3 and not M.is_stale(accepted[0])
    # a motion touches the box: the claim goes stale and says by what
    ex = E.append("execution", {"status": "executed"}, episode_id="m1", source_ids=[o0.record_id])
    M = M.touch("box", by=ex.record_id, seq=ex.seq)
    assert M.is_stale(accepted[0]) and ex.record_id in M.stale_reason(accepted[0])
    # a claim citing the observation before that motion is stale at birth; a newer one is current
    M, acc2, _ = M.propose([{"subject_refs": ["box"], "relation": "open_side", "value": "up",
                             "epistemic_status": "model_assessed", "source_ids": [o0.record_id]}],
                           lookup=_lookup(E), observation_id="m1.o001")
    assert M.is_stale(acc2[0]) and "older than" in M.stale_reason(acc2[0])
    o1 = E.append("observation", observation_content(_obs_content()), episode_id="m1", observation_id="m1.o001")
    M, acc3, _ = M.propose([{"subject_refs": ["box"], "relation": "position_base_m", "value": "[0.5, 0.1, 0.03]",
                             "epistemic_status": "model_assessed", "source_ids": [o1.record_id]}],
                           lookup=_lookup(E), observation_id="m1.o001")
    assert acc3 == accepted and not M.is_stale(acc3[0])  # superseded by the newer reading
    j = M.to_json()
    assert {c["claim_id"]: c["status"] for c in j["claims"]} == {acc3[0]: "current", acc2[0]: "stale"}
    assert WorkingState.from_json(json.loads(json.dumps(j))) == M


# ------------------------------------------------------------------ real episode
class _RecordingPlanner:
    """The scripted KnowBody planner, plus what a VLM planner would add: an
    ``image_direction`` call, a state update citing the current observation
    record and one citing nothing; it keeps every context it was given."""

    def __init__(self, inner):
        self.inner = inner
        self.skill = inner.skill
        self.contexts = []
        self.model = "recording"

    def set_feedback(self, fb):
        self.inner.set_feedback(fb)

    def state_dict(self):
        return self.inner.state_dict()

    def load_state_dict(self, d):
        self.inner.load_state_dict(d)

    def decide(self, context, tools, *, budget=None):
        self.contexts.append(context)
        out = self.inner.decide(context, tools, budget=budget)
        if out.decision is None:
            return out
        args = {"direction_image": [0.0, -1.0]}
        r = tools.image_direction({"observation_id": context.observation_id, "body_id": context.body_id, **args})
        call = ToolCallRecord(1, "dir", "image_direction", json.dumps(args), r)
        obs_rec = tools.latest_observation().record_id
        ups = (StateUpdateProposal(("duck",), "seen_in_wrist_view", f"round at {context.observation_id}",
                                   "model_assessed", (obs_rec,)),
               StateUpdateProposal(("box",), "reachable", "yes", "hypothesis", ()))
        d = dataclasses.replace(out.decision, state_updates=ups)
        return dataclasses.replace(out, decision=d, tool_calls=tuple(out.tool_calls) + (call,))


def test_after_a_grasp_the_planner_sees_its_rationale_the_verdict_and_its_accepted_updates(store):
    from knowbody_jax.harness.episode import run_episode
    from knowbody_jax.harness.robot import MujocoRobot
    from knowbody_jax.harness.scripted import ScriptedPlanner
    from knowbody_jax.harness.verifier import ScriptedVerifier
    from knowbody_jax.run import make_skill

    robot = MujocoRobot("duck_box", 1)
    try:
        planner = _RecordingPlanner(ScriptedPlanner(make_skill("duck_box"), mode="knowbody"))
        res = run_episode(store, robot, planner, ScriptedVerifier(robot), contract_for("duck_box"),
                          episode_id="mem1", with_images=False)
    finally:
        robot.close()
    grasp = [v for v in res.verdicts if v[1] == "grasp" and v[2] == "PASS"]
    assert grasp, res.verdicts
    decisions = store.evidence.find(kind="decision", episode="mem1")
    E = store.evidence
    prog = E.find(kind="progress", episode="mem1")[-1].content  # the memory travels in the checkpoint
    mem = EpisodeMemory.from_json(prog["checkpoint"]["loop"]["memory"])
    review = next(r for r in mem.reviews if r["event"] == "grasp" and r["s"] == "PASS")
    vpass = E.get(review["evidence_id"])
    grasp_decision = E.get(E.get(vpass.source_ids[0]).source_ids[0])  # verification <- execution <- decision
    k = [d.record_id for d in decisions].index(grasp_decision.record_id)
    after = planner.contexts[k + 1]  # the call after the grasp
    text = after.text()
    blocks = {b.name: b for b in after.blocks}
    prev = decisions[k].content["decision"]
    assert prev["rationale"][:120] in text  # its previous rationale
    mil = text.split("[8] GRASP ATTEMPT MILESTONES")[1].split("[9] TASK")[0]
    assert '"milestone":"grasp"' in mil and '"verdict":"PASS"' in mil
    causal = text.split("[13] RECENT CAUSAL MEMORY")[1].split("[14] CONTRADICTIONS")[0]
    assert "planner:seen_in_wrist_view:duck" in causal and '"epistemic":"model_assessed"' in causal
    assert "cites no evidence" in causal  # the refused update, with its reason
    assert decisions[k].record_id in after.evidence_ids
    assert "[2] WRIST DIRECTION MEMORY\n(none)" not in text and "direction_flange" in text
    for name in ("WRIST DIRECTION MEMORY", "RIG FACTS", "CONTROLLER FACTS", "SCALE FACTS", "COVERAGE",
                 "GRASP ATTEMPT MILESTONES", "RECENT CAUSAL MEMORY", "EFFICIENCY TARGET"):
        assert blocks[name].status != "empty", name
    assert after.n_chars <= after.config.hard_chars
    assert prog["working_state"]["refused"] and vpass.kind == "verification"


# ------------------------------------------------------------------ constructed state
def _mid_episode_inputs(store, *, view=None):
    from knowbody_jax.body.codec import observation_content
    from knowbody_jax.harness.planners import PlannerResult
    from knowbody_jax.harness.contracts import parse_decision

    E = store.evidence
    body_id = store.registry.head()[0]
    view = view or decode_body(store.registry.get_body(body_id))
    o0 = E.append("observation", observation_content(_obs_content()), episode_id="c1", observation_id="c1.o000")
    d = {"kind": "observe", "observation_id": "c1.o000", "body_id": body_id, "rationale": "look for the box first",
         "cited_evidence_ids": [], "previous_outcome": None, "state_updates": [], "release_assessment": None,
         "expected_observation": "the box in view", "wait_s": None,
         "evidence_request": {"question": "where is the box?", "alternatives": ["left", "right"],
                              "expected_observation": "box visible", "stopping_condition": "box seen"}}
    dec, errs = parse_decision(d)
    assert not errs
    call = ToolCallRecord(1, "c", "image_direction", '{"direction_image": [1.0, 0.0]}',
                          {"status": "supported", "result": {"direction_base": [0.0, 1.0, 0.0],
                                                             "direction_flange": [0.0, -1.0, 0.0],
                                                             "uncertainty_deg": 2.0},
                           "source_ids": [o0.record_id]})
    out = PlannerResult("valid", dec, None, (), (call,), 1, 1, 0, None, "m", "c1.o000", body_id, {})
    drec = E.append("decision", out.to_json(), episode_id="c1", observation_id="c1.o000")
    mem = EpisodeMemory("c1")
    mem.note_decision(out, round_index=1, observation_id="c1.o000", decision_id=drec.record_id)
    mem.note_outcome({"status": "observed"})
    mem.note_review({"s": "NEEDS_WORK", "o": "c1.o000", "q": "grasp", "I": [o0.record_id], "r": "one pad slips",
                     "m": ["both pads on the duck"], "I_resolved": [],
                     "objections": [{"id": "obj1", "text": "left pad off", "source_ids": [o0.record_id]}]},
                    event="grasp", observation_id="c1.o000", round_index=1)
    mem.note_notice("stagnation", "no verified progress for 5 interactions")
    M = WorkingState.fresh("c1").add_counterevidence(Counterevidence("ce1", "rule-1", "tip lower than predicted",
                                                                     (o0.record_id,)))
    M, _, _ = M.propose([{"subject_refs": ["box"], "relation": "at", "value": "left", "source_ids": [o0.record_id],
                          "epistemic_status": "model_assessed"}], lookup=_lookup(E))
    o1 = E.append("observation", observation_content(_obs_content(z=0.40, opening=0.04)), episode_id="c1",
                  observation_id="c1.o001", arrays={"wrist_depth": np.ones((4, 6), np.float32)})
    contract = contract_for("duck_box")
    budget = Budget.for_task(contract, "duck_box")
    knowledge = {"applicable": [{"rule_id": "rule-1", "statement": "descend 5 mm less when the opening < 0.05 m",
                                 "conditions": [{"feature": "opening_m", "interval": [0.0, 0.05], "value": 0.04,
                                                 "truth": "true", "acquire": None},
                                                {"feature": "object_height_m", "interval": [0.02, 0.06],
                                                 "value": None, "truth": "unknown",
                                                 "acquire": "measure_depth on the duck's top"}],
                                 "branch_probabilities": None, "source_ids": [o0.record_id]}],
                 "withheld": [{"rule_id": "rule-2", "reason": "suspended by counterevidence ce1"}]}

    class P:
        max_tool_calls, max_attempts, max_tool_rounds = 24, 3, 8

    inputs = build_planner_inputs(
        contract=contract, observation_id="c1.o001", captured_at="2026-01-01T00:00:00Z",
        pin=BodyPin(body_id, store.registry.head()[1]), view=view, obs_record=o1, M=M, memory=mem, budget=budget,
        planner=P(), retrieved=[{"evidence_id": o0.record_id, "kind": "experience", "value": {"x": 1}}],
        knowledge=knowledge, clocks=budget.clocks.to_json(),
        visibility=[{"point": "duck", "camera": "left", "visible": True, "reason": "in view", "p_base": None,
                     "source_ids": [o1.record_id]}],
        perception=[{"object": "duck", "p_base": [0.5, 0.0, 0.02], "error_m": 0.01, "status": "supported",
                     "camera": "left", "source_ids": [o1.record_id]}])
    return inputs, view


def test_every_sourced_block_is_filled_mid_episode_within_bounds(store):
    inputs, _ = _mid_episode_inputs(store)
    ctx = compile_context(inputs)
    empty = [b.name for b in ctx.blocks if b.status == "empty"]
    assert empty == [], empty
    assert [b.name for b in ctx.blocks] == list(BLOCK_NAMES)
    text = ctx.text()
    assert ctx.n_chars <= ctx.config.hard_chars
    # the K rule with a three-valued condition and what to acquire; the withheld rule in the method context
    assert '"truth":"unknown"' in text and "measure_depth on the duck's top" in text
    assert '"applies":"undetermined"' in text
    method = text.split("[18] AUTHORITATIVE TASK METHOD CONTEXT")[1]
    assert "rule-2" in method and "obj1" in method  # withheld rule, open objection as an active risk
    contra = text.split("[14] CONTRADICTIONS")[1].split("[15]")[0]
    assert "left pad off" in contra and "tip lower than predicted" in contra and "stagnation" in contra
    assert '"mode":"recovery"' in text  # after a NEEDS_WORK review
    limits = text.split("[6] RUNTIME LIMITS")[1].split("[7]")[0]
    assert '"tool_calls_per_planner_call":24' in limits and "rejected" in limits
    scene = text.split("[10] CURRENT SCENE")[1].split("[11]")[0]
    assert '"perception"' in scene and '"visibility"' in scene and '"depth_cameras":["wrist"]' in scene
    # a resolved objection is no longer open
    resolved = dataclasses.replace(inputs, reviews=(
        {"s": "PASS", "q": "grasp", "r": "ok", "m": [], "I": [], "I_resolved": ["obj1"], "objections": []},)
        + tuple(inputs.reviews))
    assert "left pad off" not in compile_context(resolved).text().split("[14] CONTRADICTIONS")[1].split("[15]")[0]


def test_embodiment_block_is_the_pinned_body(store):
    from knowbody_jax.store import BodyComponent
    from knowbody_jax.store.canonical import decode_array

    inputs, view = _mid_episode_inputs(store)
    rig = inputs.rig_facts
    R_ft = np.asarray(view.R_ee_tcp)
    np.testing.assert_allclose(rig["fingers"]["closing_axis_flange"],
                               R_ft @ np.asarray(declared.FINGER_CLOSING_AXIS_TCP), atol=1e-4)
    names = [p["name"] for p in rig["functional_parts"]]
    assert names == sorted(view.parts) and declared.FINGERTIP_PART in rig["part_names"]
    assert rig["cameras"]["wrist"]["K_px"][2] == pytest.approx(view.cameras["wrist"]["intrinsics"]["fx"], abs=0.1)
    p_left = view.cameras["left"]["p_base_cam"]
    p_left = decode_array(p_left) if isinstance(p_left, dict) else p_left
    np.testing.assert_allclose(rig["cameras"]["left"]["p_base_cam_m"], np.asarray(p_left, float), atol=1e-3)
    # the pinned body's fingertip 10 mm further along z: the block follows
    body = store.registry.get_body(store.registry.head()[0])
    G = json.loads(json.dumps(body.G.data, default=lambda o: o.tolist()))
    part = G["parts"][declared.FINGERTIP_PART]
    r = np.asarray(decode_array(part["r_ee"]) if isinstance(part["r_ee"], dict) else part["r_ee"], float)
    part["r_ee"] = (r + np.array([0.0, 0.0, 0.010])).tolist()
    for k in ("openings", "envelope", "valid", "n_sources"):
        v = part[k]
        part[k] = decode_array(v).tolist() if isinstance(v, dict) else v
    body2 = dataclasses.replace(body, G=BodyComponent("G", G, body.G.provenance))
    view2 = decode_body(body2)
    from knowbody_jax.body.codec import observation_content

    c = observation_content(_obs_content(z=0.40, opening=0.04))
    f1, f2 = embodiment_facts(view, c), embodiment_facts(view2, c)
    t1, t2 = f1["functional_parts"][0], f2["functional_parts"][0]
    np.testing.assert_allclose(np.subtract(t2["r_flange_tip_m_now"], t1["r_flange_tip_m_now"]), [0, 0, 0.010],
                               atol=1e-4)
    # the flange points down (R_base_flange = diag(1, -1, -1)): the tip moves 10 mm down in base
    np.testing.assert_allclose(np.subtract(t2["p_base_tip_m_now"], t1["p_base_tip_m_now"]), [0, 0, -0.010],
                               atol=1e-4)
    ft = f1["fingers"]["fingertip_vs_opening"][declared.FINGERTIP_PART]
    assert ft["moves_along_approach_m"] == pytest.approx(-declared.FINGERTIP_RETRACTION_M, abs=1e-4)
    assert inputs.body_state["opening_m"] == pytest.approx(0.04)  # CURRENT BODY STATE reads the record


def test_memory_is_saved_and_restored_with_the_checkpoint():
    from knowbody_jax.harness.checkpoint import LoopState, checkpoint_state, restore_checkpoint

    mem = EpisodeMemory("c1")
    mem.note_review({"s": "PASS", "q": "grasp", "r": "both pads on the duck", "m": [], "I": [], "I_resolved": [],
                     "objections": []}, event="grasp", observation_id="c1.o001", round_index=2)
    mem.note_notice("stagnation", "no progress")

    class Bare:  # a planner / verifier / robot without saved state
        def sensed(self):
            return {}

    ck = checkpoint_state(planner=Bare(), verifier=Bare(), rng=None, robot=Bare(), M=WorkingState.fresh("c1"),
                          loop=LoopState(memory=mem.to_json()))
    back = restore_checkpoint(json.loads(json.dumps({"episode_id": "c1", "checkpoint": ck})), planner=Bare(),
                              verifier=Bare(), rng=None)
    assert EpisodeMemory.from_json(back.memory) == mem
    assert EpisodeMemory.from_json(back.memory).last_verdict == "PASS"
    # an older checkpoint without memory restores an empty one
    ck.pop("loop")
    assert restore_checkpoint({"episode_id": "c1", "checkpoint": ck | {"loop": {}}}, planner=Bare(), verifier=Bare(),
                              rng=None).memory is None
