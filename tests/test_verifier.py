"""Scripted reviewer from sensed evidence: it sees only a sensing view of the
robot (telemetry + fresh RGB-D views through harness.perception) and answers
v = (s, o, q, I, r, m, I_resolved); a real grasp PASSes, closing on nothing
NEEDS_WORK, release, completion from the estimates, unclear -> NEEDS_WORK,
objections persist until resolved, state_dict round trip. The tests move
the simulator (and read its truth) to set scenes up; the reviewer never does."""

import inspect
import json

import numpy as np
import pytest

from knowbody_jax.harness.judge import judge
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.harness.skills.base import down_quat, quat_to_mat
from knowbody_jax.sim.oracle import true_part_offset_ee
from knowbody_jax.harness.verifier import Review, ScriptedVerifier, Verdict
from knowbody_jax.sim import control
from knowbody_jax.sim import tasks as T


@pytest.fixture(scope="module")
def robot():
    r = MujocoRobot("duck_box", 0)
    yield r
    r.close()


def _tip_to(r, p, R):
    """Scripted: put the true fingertip centre at ``p`` with the flange at ``R``."""
    off = true_part_offset_ee(r.model, r.data)
    res = control.move_tip_to(r.model, r.data, r.chain, np.asarray(p) - R @ off, R, tip_site="flange")
    assert res.ok, res.reason


def _settle(r, n=600):
    control.step_sim(r.model, r.data, n)


def _json(v: Review) -> dict:
    out = v.to_json()
    json.dumps(out, allow_nan=False)
    assert out["s"] == v.verdict.value and set(out) >= {"s", "o", "q", "I", "r", "m", "I_resolved", "objections"}
    assert out["details"]["privileged"] is False
    return out


def test_interface_and_review_contract():
    params = inspect.signature(ScriptedVerifier.verify).parameters
    assert list(params)[:3] == ["self", "event", "scope"]
    assert params["scope"].kind is inspect.Parameter.KEYWORD_ONLY
    assert {v.value for v in Verdict} == {"PASS", "NEEDS_WORK", "BLOCKED"}
    with pytest.raises(ValueError, match="unmet"):
        Review("PASS", "o1", "grasp", ("o1",), "looks fine", ("the duck seen",))
    with pytest.raises(ValueError):
        Review("MAYBE", "o1", "grasp", (), "", ())


def test_reviewer_gets_a_sensing_view_only(robot):
    v = ScriptedVerifier(robot)
    for name in ("privileged", "sensed", "success", "touching_pads", "held_object", "model", "data", "info"):
        with pytest.raises(AttributeError, match="not available from sensing"):
            getattr(v.robot, name)
    assert callable(v.robot.observe) and callable(v.robot.telemetry)


def test_real_grasp_lift_and_release(robot):
    r = robot
    v = ScriptedVerifier(r)
    duck = r.privileged()["objects"]["duck"]  # the test sets the scene up from truth
    c = np.array(duck["body_centre"])
    R = quat_to_mat(down_quat(duck["yaw"]))
    _tip_to(r, c + [0.0, 0.0, 0.10], R)
    _tip_to(r, c + [0.0, 0.0, -0.012], R)
    pre = v.verify("grasp")  # fingers still open around the duck: not a grasp
    assert pre.s == "NEEDS_WORK" and any("fingers stopped" in x for x in pre.m), pre
    assert pre.objections and pre.objections[0]["id"] in [o["id"] for o in v.open_objections]
    g = control.set_gripper(r.model, r.data, 0.0)
    assert g["blocked"]
    held = v.verify("grasp")
    assert held.s == "PASS" and held.m == () and pre.objections[0]["id"] in held.I_resolved, held
    assert held.o.startswith("review.o") and held.o in held.I
    lift = v.verify("milestone:lift")  # held, still on the table
    assert lift.s == "NEEDS_WORK" and any("lifted" in x for x in lift.m)
    _tip_to(r, c + [0.0, 0.0, 0.08], R)
    up = v.verify("milestone:lift")
    assert up.s == "PASS", up.r
    assert up.details["rise_m"] > 0.03
    assert v.verify("release").s == "NEEDS_WORK"  # still held
    _json(up)
    control.set_gripper(r.model, r.data, control.GRIPPER_OPEN)
    _settle(r)
    _tip_to(r, c + [0.0, 0.0, 0.2], R)
    rel = v.verify("release")
    assert rel.s == "PASS", rel.r
    assert v.open_objections == []  # the lift and release objections were resolved by their passes


def test_closing_on_nothing_and_unassessable_events():
    r = MujocoRobot("duck_box", 3)
    try:
        v = ScriptedVerifier(r)
        g = control.set_gripper(r.model, r.data, 0.0)
        assert not g["blocked"] and g["opening"] < 0.005
        out = v.verify("grasp")
        assert out.s == "NEEDS_WORK" and any("fingers stopped" in x for x in out.m)
        assert any("fingertips" in x for x in out.m)  # the duck is seen far from the fingertips
        nocheck = v.verify("milestone:no_such_check")
        assert nocheck.s == "BLOCKED" and nocheck.details["checked"] is False
    finally:
        r.close()


def test_completion_from_estimates_objections_and_state_round_trip():
    r = MujocoRobot("duck_box", 0)
    try:
        v = ScriptedVerifier(r)
        out = v.verify("completion")
        assert out.s == "NEEDS_WORK" and judge(r).success is False
        contact = v.verify("milestone:contact")  # nothing moved the duck: an objection is raised
        assert contact.s == "NEEDS_WORK" and contact.objections
        oid = contact.objections[0]["id"]
        inner = r.privileged()["objects"]["paper_box"]["inner"]
        floor = np.array(inner["p"]) - [0.0, 0.0, inner["half_size"][2]]
        T.set_free_pose(r.model, r.data, "duck", floor + [0.0, 0.0, 0.01], [1.0, 0.0, 0.0, 0.0])
        _settle(r)
        assert judge(r).success is True
        blocked_by = v.verify("completion")  # the scene is right, but the objection is still open
        assert blocked_by.s == "NEEDS_WORK" and any(oid in x for x in blocked_by.m), blocked_by.m
        sd = v.state_dict()
        json.dumps(sd)
        fresh = ScriptedVerifier(r)
        fresh.load_state_dict(sd)
        assert fresh.state_dict() == sd and oid in [o["id"] for o in fresh.open_objections]
        with pytest.raises(ValueError, match="does not fit"):
            fresh.load_state_dict(sd | {"task": "pour"})
        moved = fresh.verify("milestone:contact")  # the duck is seen moved since the last contact check
        assert moved.s == "PASS" and oid in moved.I_resolved
        done = fresh.verify("completion")
        assert done.s == "PASS" and done.m == (), done.r
        assert fresh.open_objections == []  # the earlier completion objection is resolved by this pass
        _json(done)
        st = fresh.verify("stagnation")
        assert st.s == "PASS" and st.details["improvement"] > 0.05
        assert fresh.verify("stagnation").s == "NEEDS_WORK"  # no further progress since
    finally:
        r.close()


def test_unseen_object_is_unclear_never_a_pass():
    r = MujocoRobot("duck_box", 0)
    try:
        v = ScriptedVerifier(r)
        T.set_free_pose(r.model, r.data, "duck", [1.6, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0])  # off the table: unseen
        _settle(r, 400)
        for event in ("grasp", "release", "completion"):
            out = v.verify(event)
            assert out.s != "PASS" and ("unclear" in out.r or "not seen" in out.r), (event, out.r)
    finally:
        r.close()


def test_task_milestones_pour_and_marker_from_images():
    p = MujocoRobot("pour", 0)
    try:
        vp = ScriptedVerifier(p)
        out = vp.verify("milestone:poured")
        assert out.s == "NEEDS_WORK" and out.details["water_in_target_sensed"] == 0
    finally:
        p.close()
    m = MujocoRobot("marker_write", 0)
    try:
        v = ScriptedVerifier(m, digit="1")
        assert v.verify("milestone:write").s == "NEEDS_WORK"  # no trace on the paper
        assert ScriptedVerifier(m).verify("milestone:write").s == "BLOCKED"  # no digit to read
    finally:
        m.close()


def test_stroke_ink_is_ink_not_seen_before_occlusion_is_not_removal(monkeypatch):
    """Regression (issue #15): after a write chunk the hand over the paper
    hides part of the trace from the wrist view; the stroke check compared
    pixel COUNTS (13 then 4: "seen -9") and said NEEDS_WORK while the judge
    read the digit. New ink is now ink points not seen before (base frame),
    so a partly hidden old trace plus a new stroke passes, and a view that
    only hides ink, or shows the same ink again, does not."""
    import dataclasses

    from knowbody_jax.harness import perception

    m = MujocoRobot("marker_write", 0)
    try:
        base = perception.perceive(m.observe(), "marker_write", "o0")
        v = ScriptedVerifier(m, digit="7")
        seq = iter(range(100))

        def seen(pts):
            P = np.asarray(pts, float).reshape(-1, 2)
            st = dict(base.state) | {"ink_px": len(P), "ink_points_base": P.tolist()}
            return dataclasses.replace(base, observation_id=f"o{next(seq) + 1}", state=st)

        dot = [[0.55 + 0.0007 * k, 0.0] for k in range(13)]  # the contact dot and the first mm of the stroke
        stroke = [[0.565, -0.001 * k] for k in range(1, 21)]  # 20 mm of new trace, clear of the dot
        for pts, event, want in ((dot, "milestone:contact", "PASS"),
                                 (dot[:4] + stroke[:6], "milestone:stroke", "PASS"),  # fewer px, 6 new
                                 (dot[:4], "milestone:stroke", "NEEDS_WORK"),  # only hidden: nothing new
                                 (stroke[:6], "milestone:stroke", "NEEDS_WORK")):  # the same ink seen again
            monkeypatch.setattr(v, "_observe", lambda pts=pts: seen(pts))
            out = v.verify(event)
            assert out.s == want, (event, out.r)
        sd = v.state_dict()
        json.dumps(sd)
        assert len(sd["ink_seen"]) == 13 + 6
    finally:
        m.close()
