"""Scripted verifier: a real grasp PASSes, closing on nothing NEEDS_WORK,
release, completion agrees with Task.success, BLOCKED off the table / out of
reach, stagnation; the API takes the event and scope only."""

import inspect
import json

import numpy as np
import pytest

from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.harness.skills.base import down_quat, quat_to_mat, true_part_offset_ee
from knowbody_jax.harness.verifier import ScriptedVerifier, Verdict, Verification
from knowbody_jax.sim import control
from knowbody_jax.sim import tasks as T


@pytest.fixture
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


def _json(v: Verification) -> dict:
    out = v.to_json()
    json.dumps(out, allow_nan=False)
    assert out["verdict"] == v.verdict.value
    return out


def test_verify_takes_event_and_scope_only():
    params = inspect.signature(ScriptedVerifier.verify).parameters
    assert list(params) == ["self", "event", "scope"]
    assert params["scope"].kind is inspect.Parameter.KEYWORD_ONLY
    assert Verdict.PASS == "PASS" and {v.value for v in Verdict} == {"PASS", "NEEDS_WORK", "BLOCKED"}


def test_real_grasp_passes_and_release_after_rest(robot):
    r = robot
    v = ScriptedVerifier(r)
    duck = r.privileged()["objects"]["duck"]
    c = np.array(duck["body_centre"])
    R = quat_to_mat(down_quat(duck["yaw"]))  # close across the body, beside the head
    _tip_to(r, c + [0.0, 0.0, 0.10], R)
    _tip_to(r, c + [0.0, 0.0, -0.012], R)
    pre = v.verify("grasp")
    assert pre.verdict == Verdict.NEEDS_WORK and "nothing" in pre.reason
    g = control.set_gripper(r.model, r.data, 0.0)
    assert g["blocked"]  # the fingers stopped on the duck
    # held between the pads but still on the table: a grasp, not yet a lift
    on_table = v.verify("grasp")
    assert on_table.verdict == Verdict.PASS and on_table.details["lifted"] is False
    assert "table" in on_table.details["support_contacts"] and "not lifted" in on_table.reason
    strict = ScriptedVerifier(r, grasp_requires_lift=True).verify("grasp")
    assert strict.verdict == Verdict.NEEDS_WORK and "not lifted" in strict.reason
    assert v.verify("milestone:lift").verdict == Verdict.NEEDS_WORK
    _tip_to(r, c + [0.0, 0.0, 0.08], R)
    ok = v.verify("grasp")
    assert ok.verdict == Verdict.PASS, ok.reason
    assert ok.details["left_pad_touches"] and ok.details["right_pad_touches"] and ok.details["between_pads"]
    assert ok.details["height_gain_m"] > 0.05 and ok.details["support_contacts"] == []
    assert v.verify("milestone:grasp").verdict == Verdict.PASS
    assert v.verify("milestone:lift").verdict == Verdict.PASS
    assert ScriptedVerifier(r, grasp_requires_lift=True).verify("grasp").verdict == Verdict.PASS
    assert r.sensed()["held"] is True and r.sensed()["held_object"] == "duck"
    assert _json(ok)["details"]["privileged"] is True
    assert v.verify("release").verdict == Verdict.NEEDS_WORK  # still held
    control.set_gripper(r.model, r.data, control.GRIPPER_OPEN)
    _settle(r)
    rel = v.verify("release")
    assert rel.verdict == Verdict.PASS, rel.reason
    assert r.sensed()["held"] is False and v.verify("grasp").verdict == Verdict.NEEDS_WORK


def test_closing_on_nothing_needs_work(robot):
    r = robot
    v = ScriptedVerifier(r)
    g = control.set_gripper(r.model, r.data, 0.0)
    assert not g["blocked"] and g["opening"] < 0.005
    for event in ("grasp", "milestone:grasp"):
        out = v.verify(event)
        assert out.verdict == Verdict.NEEDS_WORK and "closed on nothing" in out.reason
        assert not out.details["left_pad_touches"] and not out.details["right_pad_touches"]
    assert v.verify("milestone:no_such_check").details["checked"] is False
    assert v.verify("teleport").verdict == Verdict.NEEDS_WORK


def test_completion_agrees_with_task_success_and_stagnation(robot):
    r = robot
    v = ScriptedVerifier(r)
    ok, _ = r.task.success(r.model, r.data, r.info)
    out = v.verify("completion")
    assert ok is False and out.verdict == Verdict.NEEDS_WORK and out.details["success"] is False
    assert v.verify("stagnation").verdict == Verdict.NEEDS_WORK  # nothing moved
    inner = r.privileged()["objects"]["paper_box"]["inner"]
    box_floor = np.array(inner["p"]) - [0.0, 0.0, inner["half_size"][2]]
    T.set_free_pose(r.model, r.data, "duck", box_floor + [0.0, 0.0, 0.01], [1.0, 0.0, 0.0, 0.0])
    _settle(r)
    ok, details = r.task.success(r.model, r.data, r.info)
    out = v.verify("completion")
    assert ok is True and out.verdict == Verdict.PASS and out.details["task_details"] == details
    assert v.verify("milestone:success").verdict == Verdict.PASS
    st = v.verify("stagnation")
    assert st.verdict == Verdict.PASS and st.details["improvement"] > 0.05
    assert v.verify("stagnation").verdict == Verdict.NEEDS_WORK  # no further progress since
    _json(st)


def test_blocked_when_off_the_table_or_out_of_reach(robot):
    r = robot
    v = ScriptedVerifier(r)
    assert v.verify("grasp").verdict == Verdict.NEEDS_WORK
    T.set_free_pose(r.model, r.data, "duck", [1.0, 0.0, 0.001], [1.0, 0.0, 0.0, 0.0])  # on the table, far
    _settle(r, 200)
    far = v.verify("grasp")
    assert far.verdict == Verdict.BLOCKED and "out of reach" in far.reason
    T.set_free_pose(r.model, r.data, "duck", [1.3, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0])  # beyond the table edge
    _settle(r, 400)
    for event in ("grasp", "release", "completion", "stagnation"):
        out = v.verify(event)
        assert out.verdict == Verdict.BLOCKED and "off the table" in out.reason, (event, out.reason)
    assert v.verify("grasp", scope="duck").scope == "duck"


def test_task_milestones_marker_ink_and_pour():
    m = MujocoRobot("marker_write", 0)
    v = ScriptedVerifier(m)
    assert m.sensed()["ink_points"] == 0 and m.sensed()["held"] is False
    assert m.privileged()["digit"] == m.info["digit"] and m.info["digit"] in m.privileged()["description"]
    assert v.verify("milestone:contact").verdict == Verdict.NEEDS_WORK  # no ink yet
    # ink along a short line (as the tracker records it while the tip touches the paper)
    m.ink.strokes.append([np.array([0.0, 0.001 * k]) for k in range(12)])
    c = v.verify("milestone:contact")
    assert c.verdict == Verdict.PASS and c.details["new_ink_points"] == 12
    assert v.verify("milestone:stroke").verdict == Verdict.NEEDS_WORK  # nothing new since
    m.ink.strokes[-1].append(np.array([0.0, 0.02]))
    assert v.verify("milestone:contact").verdict == Verdict.PASS  # one new point: a dot
    m.ink.strokes[-1].append(np.array([0.0, 0.021]))
    assert v.verify("milestone:stroke").verdict == Verdict.NEEDS_WORK  # a stroke needs more
    w = v.verify("milestone:write")
    assert w.verdict == Verdict.NEEDS_WORK and w.details["ink_digit_passed"] is False
    assert m.sensed()["ink_points"] == 14 and len(m.sensed()["ink_trace_paper_m"]) == 14
    snap = m.snapshot()
    json.dumps(snap, allow_nan=False)
    m.ink.reset()
    m.restore(snap)
    assert m.sensed()["ink_points"] == 14 and np.array_equal(m.data.qpos, np.asarray(snap["qpos"]))
    m.close()
    p = MujocoRobot("pour", 0)
    s = p.sensed()
    assert s["water_in_source"] + s["water_in_target"] + s["water_spilled"] == s["water_n"] == 30
    assert s["water_in_target"] == 0
    vp = ScriptedVerifier(p)
    assert vp.verify("milestone:poured").verdict == Verdict.NEEDS_WORK
    # the water the bottle carries is not its support: only the table is
    c = p.object_contacts("bottle_src")
    assert c["contents"] and all(g.startswith("water") for g in c["contents"]) and c["other"] == ["table"]
    p.close()


def test_push_contact_means_the_apple_moved_or_is_touched():
    import mujoco

    r = MujocoRobot("push_apple", 2)
    try:
        v = ScriptedVerifier(r)
        assert v.verify("milestone:contact").verdict == Verdict.NEEDS_WORK  # untouched, unmoved
        _, p = T.body_pose(r.model, r.data, "apple")
        quat = r.data.xquat[mujoco.mj_name2id(r.model, mujoco.mjtObj.mjOBJ_BODY, "apple")].copy()
        T.set_free_pose(r.model, r.data, "apple", p + np.array([0.02, 0.0, 0.0]), quat)
        mujoco.mj_forward(r.model, r.data)
        c = v.verify("milestone:contact")
        assert c.verdict == Verdict.PASS and abs(c.details["moved_since_last_check_m"] - 0.02) < 2e-3
        assert v.verify("milestone:contact").verdict == Verdict.NEEDS_WORK  # no further move since
    finally:
        r.close()
