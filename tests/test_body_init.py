"""B0 = C(tau_0, H) (``body.init``: record -> fit -> publish) from the recorded off-task trajectory: evidence, per-
component provenance, accuracy against the simulator (response, fingertip,
held-out image directions), pinning through the registry, and the revision
pipeline (alg:revision) over these stores."""

import dataclasses
import json
import math

import mujoco
import numpy as np
import pytest

from knowbody_jax import queries as Q
from knowbody_jax.body import codec, declared
from knowbody_jax.body import init as body_init
from knowbody_jax.body import revision as rev
from knowbody_jax.body.revision import applicable
from knowbody_jax.estimators import response as rsp
from knowbody_jax.sim import control
from knowbody_jax.sim.correspondences import TrackConfig, track
from knowbody_jax.sim.render import Renderer
from knowbody_jax.sim.tasks import TASKS, rot_z
from knowbody_jax.sim.survey import true_fingertip_ee
from knowbody_jax.store import BodyComponent, EpisodeOpen, Knowledge, Provenance, RuleStatus, Store, verify_store
from knowbody_jax.store.canonical import decode_array


@pytest.fixture(scope="module")
def b0(tmp_path_factory):
    """B0 through the CLI entry point (``knowbody body init --store DIR``)."""
    root = tmp_path_factory.mktemp("b0store")
    summary = root.parent / "b0.json"
    assert body_init.main(["--store", str(root), "--seed", "0", "--json", str(summary)]) == 0
    store = Store.open(root)
    body = store.registry.published_body()
    fit = store.evidence.get(body.R.provenance.source_ids[0])
    res = {"body_id": body.body_id, "transition_record_ids": fit.source_ids,
           "summary": json.loads(summary.read_text())}
    yield {"store": store, "res": res, "root": root}
    store.close()


def test_cli_init_refuses_a_store_that_has_a_body(b0, capsys):
    assert body_init.main(["--store", str(b0["root"])]) == 1
    assert "already has a published body" in " ".join(capsys.readouterr().out.split())
    s = b0["res"]["summary"]
    assert s["body_id"] == b0["res"]["body_id"]
    assert {k: v["kind"] for k, v in s["provenance"].items()} == {
        "C": "declared_hardware", "G": "independent_measurement", "R": "seed_trajectory", "D": "seed_trajectory",
        "V": "seed_trajectory"}


def test_correspondences_recover_a_known_image_shift():
    """LK tracks on rendered pixels: a known 3 px / -2 px image shift comes
    back within 0.05 px, coordinates are (px / W, py / H) with pixel centres
    at index + 0.5, near (gripper) pixels are never tracked, padding is N."""
    model = TASKS["bread_basket"].load_model()
    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 2)
    with Renderer(model, 320, 180) as rend:
        o = control.observe(model, data, rend)
    rgb, depth = o["rgb"], o["depth"]
    shifted = np.roll(np.roll(rgb, 3, axis=1), -2, axis=0)
    dshift = np.roll(np.roll(depth, 3, axis=1), -2, axis=0)
    cfg = TrackConfig(n_max=64)
    c = track(rgb, shifted, dshift, depth, cfg)
    assert c.xi.shape == (64, 2) and c.valid.shape == (64,) and 20 <= c.valid.sum() <= 64
    k = c.valid
    np.testing.assert_allclose(c.px_next[k] - c.px[k], np.tile([3.0, -2.0], (k.sum(), 1)), atol=0.05)
    np.testing.assert_allclose(c.xi[k], c.px[k] / [320, 180])
    assert np.all(c.xi[~k] == 0) and np.all(c.fb_error_px[k] <= cfg.fb_max_px)
    r, col = np.floor(c.px[k][:, 1]).astype(int), np.floor(c.px[k][:, 0]).astype(int)
    assert np.all(depth[r, col] >= cfg.min_depth_m)  # nothing on the gripper or the held object
    np.testing.assert_allclose(c.depth_next[k], dshift[np.floor(c.px_next[k][:, 1] + 1e-9).astype(int),
                                                      np.floor(c.px_next[k][:, 0] + 1e-9).astype(int)], rtol=0.03)
    blank = np.zeros_like(rgb)
    e = track(blank, blank, depth, depth, cfg)
    assert e.n_detected == 0 and not e.valid.any()


def test_b0_evidence_and_provenance(b0):
    store, res = b0["store"], b0["res"]
    body = store.registry.published_body()
    assert body.body_id == res["body_id"]
    kinds = {n: body.provenance[n].kind for n in "CGRD"}
    assert kinds == {"C": "declared_hardware", "G": "independent_measurement", "R": "seed_trajectory",
                     "D": "seed_trajectory"}
    for n in "CGRDV":
        assert body.provenance[n].source_ids and all(s in store.evidence for s in body.provenance[n].source_ids)
    ev = store.evidence
    tau = [r for r in ev.find(episode="tau0")]
    n_req = sum(r.kind == "request" for r in tau)
    assert n_req == sum(r.kind == "achieved_motion" for r in tau) >= 20
    obs = [r for r in tau if r.kind == "observation" and r.observation_id.startswith("tau0:o")]
    assert len(obs) == n_req + 1
    assert {"wrist_rgb", "wrist_depth"} <= set(obs[3].blobs)
    img = ev.load_blob(obs[3], "wrist_rgb")
    assert img.shape == (180, 320, 3) and img.dtype == np.uint8
    # every correspondence record cites its before/after observations and the achieved motion
    assert len(res["transition_record_ids"]) >= 20
    for rid in res["transition_record_ids"][:5]:
        r = ev.get(rid)
        kinds = [ev.get(s).kind for s in r.source_ids]
        assert kinds == ["observation", "observation", "achieved_motion"]
    # G pooled from >= 3 independent sources per opening, each recorded
    per = body.G.provenance.details["per_opening"]
    assert len(per) == 3
    for p in per:
        assert p["n_sources"] >= 3 and sum(s.startswith("rgbd:") for s in p["sources"]) >= 2
    assert verify_store(b0["root"]).ok


def test_fit_is_pure_in_the_evidence_and_is_what_was_published(b0):
    """fit reads E only: refitting B0's recorded evidence twice gives the same
    R and G, equal to the published components (so publish used the fit)."""
    store = b0["store"]
    body = store.registry.published_body()
    rec = body_init.recorded_of(store.evidence, body)
    assert len(rec.correspondence_record_ids) >= 20 and len(rec.reconstruction_record_ids) == 12
    head = store.evidence.head()
    f1 = body_init.fit(store.evidence, rec)
    f2 = body_init.fit(store.evidence, rec)
    assert store.evidence.head() == head  # nothing written
    for k in codec.RESPONSE_LEAVES:
        np.testing.assert_array_equal(np.asarray(getattr(f1.response, k)), np.asarray(getattr(f2.response, k)))
        np.testing.assert_array_equal(np.asarray(getattr(f1.response, k)), decode_array(body.R.data[k]))
    assert f1.stats == f2.stats == body.R.data["stats"]
    part = body.G.data["parts"][declared.FINGERTIP_PART]
    for k, v in f1.geometry.items():
        np.testing.assert_array_equal(v, f2.geometry[k])
        np.testing.assert_array_equal(v, decode_array(part[k]))
    # the fit depends on the evidence: dropping half the transitions changes R
    half = dataclasses.replace(rec, correspondence_record_ids=rec.correspondence_record_ids[::2])
    f3 = body_init.fit(store.evidence, half)
    assert not np.array_equal(np.asarray(f3.response.a), np.asarray(f1.response.a))


def test_b0_response_matches_the_wrist_camera(b0):
    body = b0["store"].registry.published_body()
    R = body.R.data
    assert int(decode_array(R["status"])) == 0 and int(decode_array(R["rank"])) == 3
    cam = body.C.data["cameras"]["wrist"]
    intr = cam["intrinsics"]
    Kn = np.asarray(rsp.normalized_intrinsics(intr["fx"], intr["fy"], intr["cx"], intr["cy"], 320, 180))
    truth = Kn @ decode_array(cam["R_ee_cam"]).T
    fit = np.stack([decode_array(R[k]) for k in "abc"])
    assert np.linalg.norm(fit - truth) / np.linalg.norm(truth) < 0.03
    assert R["stats"]["holdout_direction_error_deg"] < 3.0
    assert R["stats"]["n_transitions_used"] >= 20


def test_b0_fingertip_geometry_covers_the_simulator(b0):
    body = b0["store"].registry.published_body()
    part = body.G.data["parts"][declared.FINGERTIP_PART]
    o, r, e = (decode_array(part[k]) for k in ("openings", "r_ee", "envelope"))
    model = TASKS["bread_basket"].load_model()
    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 1)
    for g, rr, ee in zip(o, r, e):
        control.set_gripper(model, data, g)
        control.step_sim(model, data, 30)
        truth = true_fingertip_ee(model, data)
        err = np.abs(rr - truth)
        assert np.all(err <= ee), (g, rr, truth, ee)
        assert np.linalg.norm(rr - truth) < 0.003


def _heldout_errors(store, body_id, n_moves=8, seed=3):
    """Query image_direction at a tracked corner, execute a 2 cm translation
    along the answer, track the corner in the after image; return the angle
    (deg) between the measured pixel motion and the requested direction s.

    The corner is taken in the upper image (v < 0.45 H), away from the
    gripper, whose silhouette would occlude points below it after a move;
    moves whose corner fails the forward-backward check are not scored."""
    model = TASKS["bread_basket"].load_model()
    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, seed)
    chain = control.chain_for(model)
    reg = store.registry
    ep = f"heldout-dir-{seed}"
    reg.begin_episode(ep)
    ctx = Q.QueryContext(store, ep)
    assert ctx.body_id == body_id
    rng = np.random.default_rng(seed)
    R_down = rot_z(0.3) @ np.diag([1.0, -1.0, -1.0])
    control.move_tip_to(model, data, chain, [0.45, 0.05, 0.22], R_down)
    errs = []
    cfg = TrackConfig()
    with Renderer(model, 320, 180) as rend:
        for k in range(n_moves):
            o = control.observe(model, data, rend)
            oid = f"{ep}:o{k}"
            codec.record_observation(store.evidence, ep, o, oid)
            c = track(o["rgb"], o["rgb"], o["depth"], o["depth"], cfg)  # corners with valid depth
            px = c.px[c.valid & (c.px[:, 1] < 0.45 * 180)]
            pt = px[np.argmin(np.linalg.norm(px - np.array([160.0, 55.0]), axis=1))]
            ang = rng.uniform(0, 2 * math.pi)
            s = np.array([math.cos(ang), math.sin(ang)])
            r = ctx.image_direction({"observation_id": oid, "body_id": body_id, "direction_image": s.tolist(),
                                     "point_image": pt.tolist()})
            assert r["status"] == "supported", r["limitations"]
            d = np.array(r["result"]["direction_base"])
            res = control.move_tip_to(model, data, chain, o["p_ee"] + 0.02 * d, o["R_ee"])
            assert res.ok
            o1 = control.observe(model, data, rend)
            tr = track(o["rgb"], o1["rgb"], o1["depth"], None, dataclasses.replace(cfg, depth_edge_rel=1.0),
                       points_px=pt[None])
            if not tr.valid[0]:
                continue
            flow = tr.px_next[0] - tr.px[0]
            errs.append(math.degrees(math.atan2(abs(flow[0] * s[1] - flow[1] * s[0]), float(flow @ s))))
    reg.end_episode(ep)
    return np.array(errs)


def test_b0_answers_heldout_image_directions_within_3_degrees(b0):
    errs = _heldout_errors(b0["store"], b0["res"]["body_id"], n_moves=10)
    assert errs.size >= 7, errs  # scored moves (the landmark tracked forward-backward)
    assert np.median(errs) < 3.0, errs
    assert np.max(errs) < 8.0, errs


def _corrected_body(body, delta, envelope=None):
    """A candidate with G corrected by delta (flange frame, m), optionally
    with a stated envelope (m) for every opening."""
    G = body.G.data
    part = dict(G["parts"][declared.FINGERTIP_PART])
    part["r_ee"] = decode_array(part["r_ee"]) + np.asarray(delta)[None, :]
    if envelope is not None:
        part["envelope"] = np.full_like(part["r_ee"], envelope)
    newG = BodyComponent("G", {**G, "parts": {declared.FINGERTIP_PART: part}},
                         Provenance("independent_measurement", body.G.provenance.source_ids,
                                    "corrected fingertip offset (test)"))
    return body.replace(newG)


def test_pinning_through_the_registry(b0, tmp_path):
    body = b0["store"].registry.published_body()
    with Store.open(tmp_path / "pin", create=True) as store:
        reg = store.registry
        reg.publish(body, Knowledge())
        pin1 = reg.begin_episode("p1")
        obs = {"q": control.kin.FR3_READY, "opening": 0.085, "R_t": np.eye(3), "p_t": np.array([0.4, 0, 0.4])}
        codec.record_observation(store.evidence, "p1", obs, "p1:o0")
        ctx = Q.QueryContext(store, "p1")
        cand = _corrected_body(body, [0.0, 0.0, -0.004])
        assert cand.body_id != body.body_id and cand.changed_components(body) == ("G",)
        with pytest.raises(EpisodeOpen):
            reg.publish(cand)
        reg.submit_body_candidate(cand, {"passed": True})
        assert reg.pin("p1").body_id == body.body_id == reg.head()[0]  # not seen by this episode
        ctx2 = Q.QueryContext(store, "p1")
        assert ctx2.body_id == body.body_id
        r = ctx2.active_part_relation({"observation_id": "p1:o0", "body_id": cand.body_id,
                                       "functional_part": "fingertip_center"})
        assert r["status"] == "invalid" and "not the pin" in r["limitations"][0]
        r = ctx.active_part_relation({"observation_id": "p1:o0", "body_id": pin1.body_id,
                                      "functional_part": "fingertip_center"})
        assert r["status"] == "supported" and r["component_versions"]["G"] == body.G.version
        rep = reg.end_episode("p1")
        assert rep.published_body_id == cand.body_id and rep.changed_components == ("G",)
        pin2 = reg.begin_episode("p2")
        assert pin2.body_id == cand.body_id
        codec.record_observation(store.evidence, "p2", obs, "p2:o0")
        r = Q.QueryContext(store, "p2").active_part_relation({"observation_id": "p2:o0", "body_id": cand.body_id,
                                                              "functional_part": "fingertip_center"})
        assert r["status"] == "supported" and r["component_versions"]["G"] == cand.G.version
        dz = r["result"]["offset_flange"][2] - body_offset_z(body)
        assert dz == pytest.approx(-0.004, abs=1e-5)


def body_offset_z(body):
    part = body.G.data["parts"][declared.FINGERTIP_PART]
    return float(decode_array(part["r_ee"])[-1][2])  # at the widest opening (the measured one above)


def _approach_events(store, episode, n_groups, r_true, rng, *, t0=0):
    """Approach events: the target is 'not translated' iff the true tip-target
    gap exceeds 4 mm (the finger stopped short); R_t tool-down, n = -z."""
    ids = []
    R = np.diag([1.0, -1.0, -1.0])
    n = np.array([0.0, 0.0, -1.0])
    for g in range(n_groups):
        p = np.array([0.5, 0.0, 0.3]) + rng.normal(0, 0.02, 3)
        h_true = rng.uniform(-0.004, 0.014)
        x_j = p + R @ r_true
        x_o = x_j + n * h_true + rng.normal(0, 0.003, 3) * np.array([1, 1, 0])
        c = rev.approach_event(p, R, x_o, n, 0.085, bool(h_true > 0.004), group=t0 + g, t=float(t0 + g),
                               h_meas_err=0.0005)
        ids.append(rev.record_approach_event(store.evidence, episode, c).record_id)
    return ids


def _opening_events(store, episode, n_groups, rng):
    ids = []
    for g in range(n_groups):
        o = rng.uniform(0.0, 0.085)
        c = rev.approach_event([0.5, 0, 0.3], np.eye(3), [0.5, 0, 0.1], [0, 0, -1.0], o, bool(o < 0.04),
                               group=100 + g, context=1, t=float(g))
        ids.append(rev.record_approach_event(store.evidence, episode, c).record_id)
    return ids


def test_revision_withholds_the_dependent_rule_and_keeps_the_independent_one(b0, tmp_path):
    # B0's survey envelope (~1 cm) would leave every 4 mm gap condition undetermined; the rule history
    # here assumes a fingertip measured to 0.5 mm (e.g. a probe), then corrected by 6 mm
    body = _corrected_body(b0["store"].registry.published_body(), [0.0, 0.0, 0.0], envelope=0.0005)
    delta = np.array([0.0, 0.0, -0.006])  # the corrected fingertip is 6 mm shorter
    r_b0 = decode_array(body.G.data["parts"][declared.FINGERTIP_PART]["r_ee"])[-1]
    rng = np.random.default_rng(0)
    with Store.open(tmp_path / "rev", create=True) as store:
        reg = store.registry
        reg.publish(body, Knowledge())
        gap_ids = _approach_events(store, "hist", 16, r_b0 + delta, rng)
        open_ids = _opening_events(store, "hist", 12, rng)
        gap_rule, gap_c = rev.discover_rule(store, gap_ids, body, rule_id="gap-no-translation",
                                            effect="target not translated")
        open_rule, _ = rev.discover_rule(store, open_ids, body, rule_id="opening-detach", feature="gripper_opening",
                                         context_id=1, effect="detachment after holding")
        assert gap_rule is not None and open_rule is not None
        assert set(gap_rule.body_dependencies) == {"C", "G"} and open_rule.body_dependencies == {}
        tau0 = gap_rule.payload["threshold"]
        # under B0 the tip is placed 6 mm too low, so every gap reads 6 mm short: the split sits near 4 - 6 mm
        assert -0.008 < tau0 < 0.0
        reg.publish(body, Knowledge.of([gap_rule, open_rule]))
        reg.begin_episode("e1")
        K1 = reg.episode_knowledge("e1")
        assert all(applicable(r, body.config_id, body.component_versions, None).eligible for r in K1.rules)
        cand = _corrected_body(body, delta, envelope=0.0005)
        with pytest.raises(rev.RevisionError):
            rev.revise_between_episodes(store, "e1", cand, {"passed": True})
        reg.end_episode("e1")
        before = {i: store.evidence.get(i).content for i in gap_ids}
        head0 = reg.head()
        rep0 = rev.revise_between_episodes(store, "e1", cand, {"passed": False})  # a failed candidate changes nothing
        assert not rep0.body_published and rep0.changed_components == () and reg.head() == head0
        assert set(rep0.retained) == {"gap-no-translation", "opening-detach"} and rep0.notes
        rep = rev.revise_between_episodes(store, "e1", cand, {"passed": True, "note": "independent G check"})
        assert rep.body_published and rep.changed_components == ("G",) and rep.body_id == cand.body_id
        assert rep.retained == ("opening-detach",)
        assert [r["rule_id"] for r in rep.refitted] == ["gap-no-translation"]
        refit = rep.refitted[0]
        n, R = np.array([0.0, 0.0, -1.0]), np.diag([1.0, -1.0, -1.0])
        dh = -n @ R @ delta  # eq:gap_revision: +6 mm
        assert refit["new_threshold"] == pytest.approx(tau0 + dh, abs=0.002)
        assert 0.002 < refit["new_threshold"] < 0.007 and refit["moved_events"] == []
        K2 = reg.published_knowledge()
        g2, o2 = K2.get("gap-no-translation"), K2.get("opening-detach")
        assert g2.status is RuleStatus.WITHHELD and refit["validation_block_record_id"] in g2.status_reason
        assert g2.version == 2 and g2.parent_rule_version == 1 and g2.body_dependencies["G"] == cand.G.version
        assert o2 == open_rule and o2.status is RuleStatus.ELIGIBLE
        a_gap = applicable(g2, cand.config_id, cand.component_versions, None)
        a_open = applicable(o2, cand.config_id, cand.component_versions, None)
        assert not a_gap.eligible and "withheld" in a_gap.reason and a_open.eligible
        # recorded events unchanged; the reinterpretation cites them
        assert all(store.evidence.get(i).content == c for i, c in before.items())
        interp = [store.evidence.get(i) for i in rep.record_ids if store.evidence.get(i).kind == "interpretation"]
        assert interp and set(interp[0].source_ids) == set(gap_ids)
        # the next episode pins (B1, K2)
        pin = reg.begin_episode("e2")
        assert pin.body_id == cand.body_id and pin.knowledge_id == K2.knowledge_id
        # a newly registered block of 8 independent groups validates the refit; it publishes at the boundary
        blk = _approach_events(store, "e2", 8, r_b0 + delta, np.random.default_rng(7), t0=500)
        v = rev.validate_withheld_rule(store, "gap-no-translation", [[i] for i in blk])
        reg.end_episode("e2")
        g3 = reg.published_knowledge().get("gap-no-translation")
        assert v["passed"] and v["report"]["n_groups_scored"] == 8 and min(v["report"]["n_groups_branch"]) >= 2
        assert g3.status is RuleStatus.ELIGIBLE and g3.validation_report_id == v["report_record_id"]
        assert g3.version == 2 and applicable(g3, cand.config_id, cand.component_versions, None).eligible
        assert store.evidence.get(v["report_record_id"]).kind == "validation"
