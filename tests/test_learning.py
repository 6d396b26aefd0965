"""The four clocks across a run and K / B learning in the loop
(``harness.clocks``, ``harness.learning``, ``knowbody run``; paper table
``tab:clocks`` and algorithm ``alg:revision``).

- clocks: a ``knowbody run`` of 2 tasks x 2 episodes (an OpenAI-compatible
  planner served by a local scripted server: observe, done, give up) stamps
  every record with (i, t, e, tau): e advances per episode, tau per task
  contract, i counts planner and verifier calls per role, t per observation
  and dispatched action; the task's budget spans its episodes (rounds and
  diagnostic actions keep counting in the second episode);
- K: rule events (synthetic, appended to a real store and pinned under a
  real episode) are discovered into a frozen candidate with a registered
  block, validated on later independent episodes (group bootstrap),
  published at a boundary and selected into a later episode's context
  ``knowledge`` block; after a G change the rule is withheld, refitted and
  revalidated through ``body.revision``;
- B: fingertip measurements under the published G yield a G candidate that
  passes held-out validation and is published at a boundary; the next
  episode pins it, and the rule depending on G is withheld.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from knowbody_jax.body import revision as rev
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness import learning
from knowbody_jax.harness.clocks import Budget, Clocks, StampedEvidence
from knowbody_jax.harness.testing_server import ScriptedServer, reply_content
from knowbody_jax.store import Knowledge, RuleStatus, Store
from knowbody_jax.store.canonical import decode_array

R_DOWN = np.diag([1.0, -1.0, -1.0])  # tool axis down
N_DOWN = np.array([0.0, 0.0, -1.0])


def _shared(kind, obs, body, **over):
    d = {"kind": kind, "observation_id": obs, "body_id": body, "rationale": "test", "cited_evidence_ids": [],
         "previous_outcome": None, "state_updates": [], "release_assessment": None, "expected_observation": None}
    d.update(over)
    return d


def _observe(obs, body):
    return _shared("observe", obs, body, expected_observation="the same scene",
                   evidence_request={"question": "is the duck visible?", "alternatives": ["yes", "no"],
                                     "expected_observation": "the duck in the wrist view",
                                     "stopping_condition": "one look"}, wait_s=None)


def test_stamped_evidence_and_budget_accounting(tmp_path):
    c = Clocks().new_task()
    b = Budget(max_reasoning_rounds=3, clocks=c, task_id="t")
    with Store.open(tmp_path / "s", create=True) as st:
        E = StampedEvidence(st.evidence, lambda: b.clocks)
        b.charge("reasoning_round")
        b.charge("model_call", role="verifier")
        b.charge("interaction")
        r = E.append("note", {"x": 1})
        assert r.content["clocks"] == {"i": 2, "t": 1, "e": 1, "tau": 1, "calls": {"planner": 1, "verifier": 1}}
        assert r.record_id in E and E.find(kind="note")[0].record_id == r.record_id
        b.new_episode()  # same task: accounting and i carry over, t restarts
        assert (b.clocks.e, b.clocks.tau, b.clocks.t, b.clocks.i) == (2, 1, 0, 2)
        b.charge("reasoning_round", 2)
        assert b.exhausted[0] and "reasoning-round limit 3" in b.exhausted[1]
        nxt = b.next_task(b_contract())
        assert (nxt.clocks.e, nxt.clocks.tau, nxt.clocks.i) == (3, 2, 0) and not any(nxt.used.values())


def b_contract():
    from knowbody_jax.harness.task_contracts import contract_for

    return contract_for("duck_box")


def test_run_clocks_across_two_tasks_of_two_episodes(tmp_path, monkeypatch):
    from knowbody_jax.run import main

    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("KNOWBODY_API_KEY", raising=False)
    body = declared_body().body_id
    script = []
    for task in ("duck_box", "push_apple"):
        e0, e1 = f"{task}.openai.t00", f"{task}.openai.t00.e1"
        script += [reply_content(_observe(f"{e0}.o000", body)),  # a diagnostic action
                   reply_content(_shared("done", f"{e0}.o001", body)),  # a verifier call (not complete)
                   reply_content(_shared("give_up", f"{e0}.o002", body, blocker="scripted: first episode",
                                         why_unresolvable="test")),
                   reply_content(_shared("give_up", f"{e1}.o000", body, blocker="scripted: second episode",
                                         why_unresolvable="test"))]
    out = tmp_path / "o"
    with ScriptedServer(script) as srv:
        rc = main(["--planner", "openai", "--variant", "knowbody", "--base-url", srv.base_url, "--model", "scripted-model", "--tasks",
                   "duck_box", "push_apple", "--trials", "1", "--episodes-per-task", "2", "--body", "declared",
                   "--out", str(out), "--quiet", "--no-images", "--no-strips", "--json", str(tmp_path / "s.json"),
                   "--warmup", "off"])
        assert srv.served == len(script)
    assert rc == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert [r["episode_ids"] for r in s["episodes"]] == [["duck_box.openai.t00", "duck_box.openai.t00.e1"],
                                                         ["push_apple.openai.t00", "push_apple.openai.t00.e1"]]
    assert all(r["rounds"] == 4 for r in s["episodes"])  # the trial's rounds: both episodes
    with Store.open(out / "store") as st:
        E = st.evidence
        clocks = {}
        for task, tau, e0 in (("duck_box", 1, 1), ("push_apple", 2, 3)):
            for j, eid in enumerate((f"{task}.openai.t00", f"{task}.openai.t00.e1")):
                recs = [r for r in E.find(episode=eid) if isinstance(r.content, dict) and r.kind != "learning"]
                assert recs and all("clocks" in r.content for r in recs), eid  # every record carries the clocks
                assert {(r.content["clocks"]["e"], r.content["clocks"]["tau"]) for r in recs} == {(e0 + j, tau)}
                clocks[eid] = recs[-1].content["clocks"]
                obs_t = [r.content["clocks"]["t"] for r in recs if r.kind == "observation"]
                assert obs_t == list(range(1, len(obs_t) + 1))  # t advances per observation, restarts per episode
            first, second = clocks[f"{task}.openai.t00"], clocks[f"{task}.openai.t00.e1"]
            # i per role: 3 planner rounds + 1 verifier call in episode 1; the task's count continues in episode 2
            assert first["calls"] == {"planner": 3, "verifier": 1} and first["i"] == 4
            assert second["calls"] == {"planner": 4, "verifier": 1} and second["i"] == 5
            ver = [r for r in E.find(kind="verification", episode=f"{task}.openai.t00")]
            assert len(ver) == 1 and ver[0].content["clocks"]["calls"]["verifier"] == 1
            last = E.find(kind="progress", episode=f"{task}.openai.t00.e1")[-1].content["budget"]
            assert last["used"]["reasoning_round"] == 4 and last["used"]["diagnostic_action"] == 1
            assert last["used"]["model_call"] == 5  # a task budget spans its episodes
        assert clocks["push_apple.openai.t00"]["tau"] == 2 and clocks["push_apple.openai.t00"]["i"] == 4


# ------------------------------------------------------------------ K and B
def _precise_body(envelope=0.0005):
    """The declared body with the fingertip-centre envelope a precise probe
    would give (the declared ~1 cm envelope leaves mm-scale gap rules
    undetermined)."""
    return learning.corrected_fingertip_body(declared_body(), [0.0, 0.0, 0.0], envelope=envelope,
                                             note="fingertip probed to 0.5 mm (test)")


def _r_tip(body, opening=0.085):
    from knowbody_jax.body import declared

    part = body.G.data["parts"][declared.FINGERTIP_PART]
    o = decode_array(part["openings"])
    r = decode_array(part["r_ee"])
    return np.array([np.interp(opening, o, r[:, k]) for k in range(3)])


def _press_events(store, episode, group, r_true, rng, n=1):
    """press_ink rule events: ink iff the true fingertip height above the
    paper is below 3 mm."""
    ids = []
    for k in range(n):
        p = np.array([0.5, 0.0, 0.3]) + rng.normal(0, 0.02, 3)
        h_true = rng.uniform(-0.004, 0.003) if group % 2 == 0 else rng.uniform(0.003, 0.012)  # probes both sides
        x_j = p + R_DOWN @ r_true
        x_o = x_j + N_DOWN * h_true
        c = rev.approach_event(p, R_DOWN, x_o, N_DOWN, 0.085, bool(h_true < 0.003), group, h_meas_err=0.0005,
                               context=learning.EVENTS["press_ink"]["context"], t=float(k), part=learning.PART)
        c |= {"rule_event": "press_ink", "task": "marker_write", "feature": "gap", "body_dependencies": {
            k: store.registry.pin(episode).component_versions[k] for k in ("C", "G")}}
        ids.append(store.evidence.append(learning.RULE_EVENT_KIND, c, episode_id=episode).record_id)
    return ids


def _episode(store, eid, group, r_true, rng, *, fingertip=None, plan=None):
    """One pinned episode that records a press event (and optionally a
    fingertip measurement), then the boundary step."""
    reg = store.registry
    pin = reg.begin_episode(eid)
    _press_events(store, eid, group, r_true, rng)
    if fingertip is not None:
        r = fingertip + rng.normal(0, learning.FINGERTIP_NOISE_M, 3)
        store.evidence.append(learning.FINGERTIP_KIND, {"part": learning.PART, "r_ee_m": r.tolist(),
                                                        "opening_m": 0.085, "frame": "flange",
                                                        "under_G": pin.component_versions["G"]}, episode_id=eid)
    reg.end_episode(eid)
    cfg = learning.LearningConfig(block=plan or rev.BlockPlan(), learn_body=fingertip is not None)
    return pin, learning.after_episode(store, eid, config=cfg)


def test_rule_discovered_validated_published_selected_then_withheld_and_revalidated_after_a_body_change(tmp_path):
    body = _precise_body()
    delta = np.array([0.0, 0.0, -0.006])  # the true fingertip is 6 mm shorter than G says
    r_true = _r_tip(body) + delta
    rng = np.random.default_rng(0)
    with Store.open(tmp_path / "k", create=True) as store:
        reg = store.registry
        reg.publish(body, Knowledge(), note="precise body (test)")
        # 1. episodes with one press event each; after each the boundary step; discovery needs >= 2 groups a side
        reps = [_episode(store, f"h{g:02d}", g, r_true, rng)[1] for g in range(20)]
        assert all(not r["registered"] and not r["discovered"] for r in reps[:7])  # < 8 groups: not tried yet
        n_reg = next(k for k, r in enumerate(reps) if r["registered"])
        assert reps[n_reg]["registered"][0]["rule_id"] == "rule.press_ink"
        thr0 = reps[n_reg]["registered"][0]["threshold"]
        # under G the fingertip reads 6 mm low, so heights read 6 mm short: the ink split (3 mm) sits near -3 mm
        assert -0.006 < thr0 < 0.0, thr0
        # 2. frozen and registered: validated on the next 8 independent episodes, then published at that boundary
        n_val = [k for k, r in enumerate(reps) if r["validated"]]
        assert n_val == [n_reg + 8], (n_reg, n_val)
        assert all("rule.press_ink" not in r["head"]["knowledge_id"] for r in reps)  # (ids are content hashes)
        v = reps[n_val[0]]
        assert v["validated"][0]["passed"], v
        assert v["published"] and v["head"]["knowledge_id"] == v["published_knowledge_id"]
        assert all(reg.get_knowledge(r["head"]["knowledge_id"]).rules == () for r in reps[:n_val[0]])
        rule = reg.published_knowledge().get("rule.press_ink")
        assert rule.status is RuleStatus.ELIGIBLE and rule.validation_report_id
        report = store.evidence.get(rule.validation_report_id).content["report"]
        assert report["n_groups_scored"] == 8 and min(report["n_groups_branch"]) >= 2 and report["bound"] > 0
        thr = rule.payload["threshold"]
        # 3. a later episode pins K and sees the rule in its context's knowledge block
        pin = reg.begin_episode("use1")
        assert pin.knowledge_id == reg.head()[1]
        kb = learning.knowledge_for_context(store, pin, None)
        assert [r["rule_id"] for r in kb["applicable"]] == ["rule.press_ink"] and kb["withheld"] == []
        a = kb["applicable"][0]
        assert a["conditions"][0]["truth"] == "unknown" and a["conditions"][0]["acquire"]
        assert a["branch_probabilities"]["below"] > a["branch_probabilities"]["above"]  # ink below the threshold
        assert learning.task_params_from_knowledge(kb) == {"rule.press_ink.gap_threshold_m": pytest.approx(thr)}
        kb_in = learning.knowledge_for_context(store, pin, None, features={"gap": (thr - 1e-4, thr + 1e-4)})
        assert kb_in["applicable"][0]["conditions"][0]["truth"] == "true"
        reg.end_episode("use1")
        # 4. B learns from fingertip measurements on 4 episodes (2 fit, 2 held out)
        outs = [_episode(store, f"b{g}", 200 + g, r_true, rng, fingertip=r_true) for g in range(4)]
        assert all("candidate_body_id" not in o["body"] for _, o in outs[:3])
        body_rep = outs[-1][1]["body"]
        assert body_rep["published"] and body_rep["changed_components"] == ["G"], body_rep
        assert body_rep["new_domain_improvement"] and body_rep["old_domain_retention"]
        assert np.allclose(body_rep["delta_m"], delta, atol=0.002)
        assert body_rep["refitted"] == ["rule.press_ink"]
        new_body = reg.published_body()
        assert new_body.body_id == body_rep["candidate_body_id"] and new_body.G.version != body.G.version
        assert np.allclose(_r_tip(new_body), r_true, atol=0.002)
        withheld = reg.published_knowledge().get("rule.press_ink")
        assert withheld.status is RuleStatus.WITHHELD and withheld.version == 2
        assert withheld.body_dependencies["G"] == new_body.G.version
        # the refit moved the threshold by eq:gap_revision: -n^T R delta = +6 mm (to the true 3 mm split)
        assert withheld.payload["threshold"] == pytest.approx(thr - float(N_DOWN @ R_DOWN @ delta), abs=0.002)
        # 5. the next episode pins the new B; the rule is withheld in its context
        pin2, rep2 = _episode(store, "w00", 300, r_true, rng)
        assert pin2.body_id == new_body.body_id
        kb2 = learning.knowledge_for_context(store, pin2, None)
        assert kb2["applicable"] == [] and [w["rule_id"] for w in kb2["withheld"]] == ["rule.press_ink"]
        assert "withheld" in kb2["withheld"][0]["reason"]
        # 6. 8 new groups under the new body revalidate the refit; it is published again at a boundary
        more = [rep2] + [_episode(store, f"w{g:02d}", 300 + g, r_true, rng)[1] for g in range(1, 8)]
        rv = [k for k, r in enumerate(more) if r["revalidated"]]
        assert rv == [7] and more[7]["revalidated"][0]["passed"] and more[7]["published"], more[7]
        back = reg.published_knowledge().get("rule.press_ink")
        assert back.status is RuleStatus.ELIGIBLE and back.version == 2
        pin3 = reg.begin_episode("use2")
        kb3 = learning.knowledge_for_context(store, pin3, None)
        assert [r["rule_id"] for r in kb3["applicable"]] == ["rule.press_ink"] and kb3["applicable"][0]["version"] == 2
        reg.end_episode("use2")
        assert len(store.evidence.find(kind="learning")) == 20 + 4 + 8


def test_no_body_candidate_without_a_significant_correction(tmp_path):
    body = _precise_body(envelope=0.01)
    r0 = _r_tip(body)
    rng = np.random.default_rng(1)
    with Store.open(tmp_path / "b", create=True) as store:
        store.registry.publish(body, Knowledge())
        outs = [_episode(store, f"n{g}", g, r0, rng, fingertip=r0)[1] for g in range(5)]
        assert store.registry.published_body().body_id == body.body_id
        assert all("candidate_body_id" not in o["body"] for o in outs)
        assert "no significant correction" in outs[-1]["body"]["reason"]
        # the boundary step refuses an open episode
        store.registry.begin_episode("open")
        with pytest.raises(rev.RevisionError):
            learning.after_episode(store, "n4")


def test_continual_run_summary_names_the_b_and_k_of_every_episode(tmp_path, monkeypatch):
    from knowbody_jax.run import main

    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("KNOWBODY_API_KEY", raising=False)
    body = declared_body().body_id
    script = [reply_content(_shared("give_up", f"duck_box.openai.c{k:02d}.o000", body, blocker="scripted",
                                    why_unresolvable="test")) for k in range(2)]
    out = tmp_path / "o"
    with ScriptedServer(script) as srv:
        rc = main(["--planner", "openai", "--variant", "knowbody", "--base-url", srv.base_url, "--tasks", "duck_box", "--protocol",
                   "continual", "--max-attempts", "2", "--body", "declared", "--out", str(out), "--quiet",
                   "--no-images", "--no-strips", "--json", str(tmp_path / "s.json"), "--warmup", "off"])
    assert rc == 0
    s = json.loads((tmp_path / "s.json").read_text())
    with Store.open(out / "store") as st:
        pins = {p.episode_id: p for p in st.registry.episodes()}
        learned = {r.episode_id for r in st.evidence.find(kind="learning")}
    assert [v["episode_id"] for v in s["versions"]] == ["duck_box.openai.c00", "duck_box.openai.c01"]
    for v in s["versions"]:  # the B and K each episode pinned
        assert (v["body_id"], v["knowledge_id"]) == (pins[v["episode_id"]].body_id, pins[v["episode_id"]].knowledge_id)
    assert learned == set(pins) and [x["episode_id"] for x in s["learning"]] == list(pins)
    assert [e["clocks"]["tau"] for e in s["episodes"]] == [1, 2] and [e["clocks"]["e"] for e in s["episodes"]] == [1, 2]


def test_stagnation_review_puts_the_next_context_in_recovery_and_diagnostics_are_charged(tmp_path):
    import dataclasses

    from knowbody_jax.harness.episode import run_episode
    from knowbody_jax.harness.planners import OpenAIPlanner
    from knowbody_jax.harness.robot import MujocoRobot
    from knowbody_jax.harness.task_contracts import contract_for
    from knowbody_jax.harness.verifier import ScriptedVerifier

    ep = "stag"
    body = declared_body().body_id
    contract = dataclasses.replace(contract_for("duck_box"), stagnation_window=2, max_diagnostic_actions=2)
    script = [reply_content(_observe(f"{ep}.o{k:03d}", body)) for k in range(3)] + [
        reply_content(_shared("give_up", f"{ep}.o003", body, blocker="scripted", why_unresolvable="test"))]
    with Store.open(tmp_path / "s", create=True) as store:
        store.registry.publish(declared_body(), Knowledge())
        robot = MujocoRobot("duck_box", 2)
        try:
            with ScriptedServer(script) as srv:
                planner = OpenAIPlanner("scripted-model", base_url=srv.base_url, api_key="test-key", timeout_s=20,
                                        max_attempts=1, sleep=lambda s: None)
                res = run_episode(store, robot, planner, ScriptedVerifier(robot), contract, episode_id=ep,
                                  with_images=False)
                bodies = srv.bodies()
        finally:
            robot.close()
        E = store.evidence
        ver = E.find(kind="verification", episode=ep)
        # a stagnation review after each 2-interaction window without progress, charged to the verifier role
        assert [v.content["clocks"]["t"] for v in ver] == [2, 4]
        assert [v.content["clocks"]["calls"]["verifier"] for v in ver] == [1, 2]
        texts = [json.dumps(b["messages"]) for b in bodies]
        assert ["stagnation review" in x for x in texts] == [False, False, True, False]  # next context: recovery
        last = E.find(kind="progress", episode=ep)[-1].content["budget"]
        # 2 observe decisions charged as diagnostic actions; the third is refused (limit 2) and moves nothing
        assert last["used"]["diagnostic_action"] == 2 and res.reason.startswith("gave up")
        assert res.clocks["calls"] == {"planner": 4, "verifier": 2}


def test_episodes_per_task_is_checked_before_any_work(tmp_path):
    from knowbody_jax.run import MAX_EPISODES_PER_TASK, main

    for bad in (0, MAX_EPISODES_PER_TASK + 1):
        assert main(["--episodes-per-task", str(bad), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert not (tmp_path / "o").exists()


class _FakeRobot:
    object = "duck"

    def __init__(self, p, opening=0.06):
        self.p = np.asarray(p, float)
        self.opening = opening

    def telemetry(self):
        return {"p_t": self.p, "R_t": R_DOWN, "opening": self.opening, "time_s": 1.5}

    def privileged(self):
        return {"objects": {"duck": {"p": [0.5, 0.1, 0.03], "top": [0.5, 0.1, 0.06]},
                            "paper": {"top_z": 0.002}}}


def test_rule_events_from_reviews_carry_the_feature_its_dependencies_and_the_review_outcome(tmp_path):
    from types import SimpleNamespace

    from knowbody_jax.harness.verifier import Verdict

    body = declared_body()
    with Store.open(tmp_path / "s", create=True) as store:
        store.registry.publish(body, Knowledge())
        pin = store.registry.begin_episode("ev")
        E = store.evidence
        robot = _FakeRobot([0.5, 0.1, 0.2])
        new = SimpleNamespace(s="PASS", m=[], objections=[])  # a wave-2 Review
        old = SimpleNamespace(verdict=Verdict.NEEDS_WORK)  # a Verification
        a = learning.record_rule_event(E, robot, sensed=robot.privileged(), task="duck_box", episode_id="ev", milestone="grasp", review=new,
                                       group=3, component_versions=pin.component_versions)
        b = learning.record_rule_event(E, robot, sensed=robot.privileged(), task="marker_write", episode_id="ev", milestone="milestone:contact",
                                       review=old, group=3, component_versions=pin.component_versions)
        assert learning.record_rule_event(E, robot, sensed=robot.privileged(), task="push_apple", episode_id="ev", milestone="placed",
                                          review=new, group=3) is None  # not a rule event of this task
        assert learning.record_rule_event(E, robot, sensed=robot.privileged(), task="duck_box", episode_id="ev", milestone="grasp",
                                          review=SimpleNamespace(), group=3).content["outcome"] is None
        assert (a.content["rule_event"], a.content["outcome"], a.content["review"]) == ("grasp_hold", True, "PASS")
        assert (b.content["rule_event"], b.content["outcome"]) == ("press_ink", False)
        assert a.content["body_dependencies"] == {"C": body.C.version, "G": body.G.version}
        assert a.content["group"] == 3 and a.content["context"] != b.content["context"]
        # the feature is the gap of eq:relations under the pinned body: fingertip height above the target
        recs, *_ = rev.load_events(E, [a.record_id, b.record_id])
        x, _, ok = rev.feature_values(body, recs, "gap", learning.PART)
        tip_z = 0.2 + (R_DOWN @ _r_tip(body, 0.06))[2]
        assert ok[:2].all() and np.allclose(x[:2], [tip_z - 0.06, tip_z - 0.002], atol=1e-6)
        assert [r.record_id for r in learning.rule_events(E, "ev", "press_ink")] == [b.record_id]
        store.registry.end_episode("ev")


def _execution(segments, p_before=(0.3, 0.0, 0.4)):
    """An ``execution`` record's content with ``segments`` = [(phase, flange p, flange R)] commanded."""
    from knowbody_jax.harness.skills.base import mat_to_quat

    return {"status": "executed", "requested": {"segments": [{"phase": ph} for ph, _, _ in segments]},
            "planned": {"waypoints_flange_base": [{"position_m": list(map(float, p)),
                                                   "quaternion_wxyz": list(map(float, mat_to_quat(np.asarray(R))))}
                                                  for _, p, R in segments]},
            "telemetry_before": {"p_t": list(p_before)}}


def _tilted(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ R_DOWN


def test_four_event_types_record_their_feature_and_the_review_outcome(tmp_path):
    """grasp_hold, press_ink (gap to the target), push_contact (overshoot of
    the commanded pusher tip beyond the apple's near face before the push,
    under G) and pour_flow (commanded flange tilt, no body component), each
    from a constructed execution + review."""
    from types import SimpleNamespace

    body = declared_body()
    pas, nw = SimpleNamespace(s="PASS"), SimpleNamespace(s="NEEDS_WORK")
    with Store.open(tmp_path / "s", create=True) as store:
        store.registry.publish(body, Knowledge())
        pin = store.registry.begin_episode("four")
        E = store.evidence
        cv = pin.component_versions
        robot = _FakeRobot([0.5, 0.1, 0.2], opening=0.0)
        kw = dict(episode_id="four", group=5, component_versions=cv, sensed=robot.privileged())
        grasp = learning.record_rule_event(E, robot, task="pour", milestone="grasp", review=pas, **kw)
        press = learning.record_rule_event(E, robot, task="marker_write", milestone="contact", review=nw, **kw)
        # push along +x: the flange from x=0.40 to x=0.47; the apple (r 35 mm) centred at x=0.50 before the push
        z = 0.05
        push_ex = _execution([("descend", (0.40, 0.0, z), R_DOWN), ("push", (0.47, 0.0, z), R_DOWN),
                              ("back_off", (0.44, 0.0, z), R_DOWN)])
        before = {"objects": {"apple": {"p": [0.50, 0.0, 0.035], "radius": 0.035}}}
        push = learning.record_rule_event(E, robot, task="push_apple", milestone="contact", review=pas,
                                          execution=push_ex, before=before, **kw)
        assert learning.record_rule_event(E, robot, task="push_apple", milestone="contact", review=pas,
                                          execution=push_ex, **kw) is None  # the apple before the push unknown
        # the pour hold at a commanded 65 deg tilt, found from the execution among source_ids
        pour_ex = E.append("execution", _execution([("pour_hold", (0.4, 0.1, 0.3), _tilted(np.radians(65.0)))]),
                           episode_id="four")
        pour = learning.record_rule_event(E, robot, task="pour", milestone="milestone:poured", review=nw,
                                          source_ids=[pour_ex.record_id], **kw)
        no_flow = learning.record_rule_event(E, robot, task="pour", milestone="poured", review=pas, **kw)
        got = {r.content["rule_event"]: r.content for r in (grasp, press, push, pour)}
        assert list(got) == ["grasp_hold", "press_ink", "push_contact", "pour_flow"]
        assert [got[k]["outcome"] for k in got] == [True, False, True, False]
        assert [got[k]["feature"] for k in got] == ["gap", "gap", "gap", "tilt"]
        assert len({got[k]["context"] for k in got}) == 4
        for k in ("grasp_hold", "press_ink", "push_contact"):  # gaps depend on C and G
            assert got[k]["body_dependencies"] == {"C": body.C.version, "G": body.G.version}
        assert got["pour_flow"]["body_dependencies"] == {}  # the tilt does not depend on B
        assert got["pour_flow"]["tilt_rad"] == pytest.approx(np.radians(65.0))
        assert list(pour.source_ids) == [pour_ex.record_id]
        assert no_flow.content["tilt_rad"] == pytest.approx(0.0, abs=1e-9)  # no execution: the telemetry's tilt
        recs, *_ = rev.load_events(E, [grasp.record_id, press.record_id, push.record_id])
        x, _, ok = rev.feature_values(body, recs, "gap", learning.PART)
        tip = np.array([0.5, 0.1, 0.2]) + R_DOWN @ _r_tip(body, 0.0)
        push_tip = np.array([0.47, 0.0, z]) + R_DOWN @ _r_tip(body, 0.0)
        overshoot = push_tip[0] - (0.50 - 0.035)  # beyond the near face along the push (+x)
        assert ok[:3].all()
        assert np.allclose(x[:3], [tip[2] - 0.06, tip[2] - 0.002, overshoot], atol=1e-6), (x[:3], overshoot)
        # the push feature depends on G: a fingertip 5 mm further along the flange x (= the push here) overshoots 5 mm more
        longer = learning.corrected_fingertip_body(body, [0.005, 0.0, 0.0])
        x2, _, _ = rev.feature_values(longer, recs, "gap", learning.PART)
        assert x2[2] == pytest.approx(overshoot + 0.005, abs=1e-6)
        rt, *_ = rev.load_events(E, [pour.record_id, no_flow.record_id])
        xt, _, okt = rev.feature_values(body, rt, "tilt", learning.PART)
        assert okt[:2].all() and np.allclose(xt[:2], [np.radians(65.0), 0.0], atol=1e-6)
        store.registry.end_episode("four")


def test_task_params_follow_the_effects_branch():
    def rule(event, lo, hi, thr):
        return {"rule_id": f"rule.{event}", "branch_probabilities": {"below": lo, "above": hi, "threshold_m": thr}}

    kb = {"applicable": [rule("press_ink", 0.9, 0.1, 0.07), rule("pour_flow", 0.05, 0.95, 1.1),
                         rule("push_contact", 0.2, 0.9, -0.004), rule("grasp_hold", 0.3, 0.6, 0.01)]}
    assert learning.task_params_from_knowledge(kb) == {
        "rule.press_ink.gap_threshold_m": 0.07, "rule.pour_flow.tilt_threshold_rad": 1.1,
        "rule.push_contact.overshoot_threshold_m": -0.004}  # grasp_hold: held is likelier above, no parameter


def test_a_published_press_rule_sets_the_marker_skills_press_depth():
    from knowbody_jax.harness.skills.base import Feedback
    from knowbody_jax.harness.skills.marker import PRESS_DEPTH_KEY, PRESS_RULE_KEY, MarkerSkill

    priv = {"digit": "1", "objects": {
        "marker": {"p": [0.45, -0.2, 0.066], "top": [0.45, -0.2, 0.131], "length": 0.13},
        "paper": {"p": [0.5, 0.1, 0.001], "top_z": 0.002, "digit_right": [1.0, 0.0, 0.0],
                  "digit_up": [0.0, 1.0, 0.0], "half_size": [0.1, 0.1, 0.001]}}}

    def first_contact_z(params):
        sk = MarkerSkill()
        scene = priv | {"held": True, "ink_points": 0}  # a perceived scene, as the skills get it
        sk.reset(scene, params)
        fb = Feedback(execution="ok", verdict="PASS", sensed=scene)
        for _ in range(4):  # approach, grasp, lift, transfer
            sk.next_round(fb)
        rnd = sk.next_round(fb)
        assert rnd.milestone == "contact"
        return rnd.steps[-1].position_m[2], sk.stats["used_knowledge"]

    c = MarkerSkill().config
    z0, used0 = first_contact_z({})
    assert not used0 and z0 == pytest.approx(0.002 + c.probe_start_m - c.probe_step_m)  # probing
    # the rule: ink below a fingertip-centre height of 72 mm; the tip is 130 - 55 = 75 mm below it
    z1, used1 = first_contact_z(learning.task_params_from_knowledge(
        {"applicable": [{"rule_id": "rule.press_ink",
                         "branch_probabilities": {"below": 0.9, "above": 0.1, "threshold_m": 0.072}}]}))
    assert used1 and z1 == pytest.approx(0.002 - (0.13 - c.grasp_below_top_m - 0.072 + c.press_margin_m))
    z2, _ = first_contact_z({PRESS_RULE_KEY: 0.074})  # a higher threshold: a shallower press
    assert z2 == pytest.approx(z1 + 0.002)
    z3, _ = first_contact_z({PRESS_RULE_KEY: 0.072, PRESS_DEPTH_KEY: 0.004})  # a learned press depth wins
    assert z3 == pytest.approx(0.002 - 0.004)


def test_a_pour_flow_rule_over_the_tilt_is_discovered_validated_and_published(tmp_path):
    """pour_flow events (flow iff the commanded tilt exceeds 60 deg) through
    the boundary step: discovered on the tilt feature (no body dependency),
    validated on later episodes and published; its task parameter is the
    tilt threshold."""
    from types import SimpleNamespace

    rng = np.random.default_rng(3)
    robot = _FakeRobot([0.5, 0.1, 0.2])
    with Store.open(tmp_path / "p", create=True) as store:
        reg = store.registry
        reg.publish(declared_body(), Knowledge())
        reps = []
        for g in range(24):
            eid = f"p{g:02d}"
            pin = reg.begin_episode(eid)
            tilt = rng.uniform(0.6, 1.0) if g % 2 == 0 else rng.uniform(1.1, 1.6)
            ex = _execution([("pour_hold", (0.4, 0.1, 0.3), _tilted(tilt))])
            learning.record_rule_event(store.evidence, robot, task="pour", episode_id=eid, milestone="poured",
                                       review=SimpleNamespace(s="PASS" if tilt > np.radians(60.0) else "NEEDS_WORK"),
                                       group=g, execution=ex, component_versions=pin.component_versions)
            reg.end_episode(eid)
            reps.append(learning.after_episode(store, eid, config=learning.LearningConfig(learn_body=False)))
            if reps[-1]["published"]:
                break
        reg_at = next(k for k, r in enumerate(reps) if r["registered"])
        assert reps[reg_at]["registered"][0]["rule_id"] == "rule.pour_flow"
        regrec = [r for r in store.evidence.find(kind="validation")
                  if r.content.get("what") == "rule candidate registration"][0]
        assert regrec.content["feature"] == "tilt"
        assert reps[-1]["validated"][0]["passed"] and reps[-1]["published"], reps[-1]
        rule = reg.published_knowledge().get("rule.pour_flow")
        assert rule.feature == "tilt" and not rule.body_dependencies
        assert 1.0 <= rule.payload["threshold"] <= 1.1
        pin = reg.begin_episode("use")
        kb = learning.knowledge_for_context(store, pin, None)
        assert [a["rule_id"] for a in kb["applicable"]] == ["rule.pour_flow"] and "deg" in kb["applicable"][0]["statement"]
        assert learning.task_params_from_knowledge(kb) == {
            "rule.pour_flow.tilt_threshold_rad": pytest.approx(rule.payload["threshold"])}
        reg.end_episode("use")
