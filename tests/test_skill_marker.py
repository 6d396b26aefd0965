"""Writing skill (harness.skills.marker): full marker_write episodes in C
MuJoCo through the oracle executor, with a verifier and sensed state read
from the simulator; biased and naive acting-part offsets; knowledge."""

import knowbody_jax  # noqa: F401

import mujoco
import numpy as np
import pytest

from knowbody_jax.harness import perception
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.harness.skills.base import Done, Feedback, GiveUp, Round
from knowbody_jax.sim.oracle import execute_round_oracle, true_part_offset_ee
from knowbody_jax.harness.skills.marker import MILESTONES, PRESS_DEPTH_KEY, SENSED_KEYS, MarkerSkill
from knowbody_jax.sim import control, tasks

ROUND_LIMIT = 80  # the paper's reasoning-round limit for writing
TASK = tasks.TASKS["marker_write"]
HOLDER_TOP = 0.045  # m: holder walls' height (task_marker_write.xml)


def sensed(m, d, ink) -> dict:
    held = tasks.touching(m, d, "marker", ("pad_left",)) and tasks.touching(m, d, "marker", ("pad_right",))
    return {"held": bool(held), "ink_points": int(len(ink.points))}


def verify(milestone, m, d, info, ink_before) -> str:
    """Tiny verifier from simulator state (the harness's verifier stands in
    for it in real episodes)."""
    s = sensed(m, d, info["ink"])
    if milestone == "grasp":
        ok = s["held"]
    elif milestone == "lift":
        ok = s["held"] and d.site("marker_tip").xpos[2] > HOLDER_TOP + 0.005
    elif milestone in ("contact", "stroke"):
        ok = s["ink_points"] > ink_before
    elif milestone == "write":
        ok = TASK.success(m, d, info)[0]
    else:
        raise AssertionError(f"unknown milestone {milestone!r}")
    return "PASS" if ok else "NEEDS_WORK"


def biased_offset(bias_ee):
    """True acting-part offsets, with a constant flange-frame bias on the
    marker tip (the harness's tip estimate error)."""
    bias_ee = np.asarray(bias_ee, float)

    def fn(m, d, part):
        r = true_part_offset_ee(m, d, part)
        return r + bias_ee if part == "marker_tip" else r

    return fn


def zero_offset(m, d, part):
    return np.zeros(3)  # naive: the flange is the acting part


_MODEL = {}


def _model():
    if "m" not in _MODEL:
        m = TASK.load_model()
        _MODEL["m"], _MODEL["chain"] = m, control.chain_for(m)
    return _MODEL["m"], _MODEL["chain"]


_CACHE = {}


def cached_episode(seed, bias=None):
    """``run_episode`` memoised per (seed, tip bias along the marker axis)."""
    if (seed, bias) not in _CACHE:
        _CACHE[seed, bias] = run_episode(seed, offset_fn=None if bias is None else biased_offset([0.0, 0.0, bias]))
    return _CACHE[seed, bias]


def run_episode(seed, knowledge=None, offset_fn=None, round_limit=ROUND_LIMIT, digit=None):
    """One episode: returns dict(success, rounds (decisions incl. the final
    Done/GiveUp), end ("done"/"give_up"/"budget"), learned, score, skill,
    milestones [(name, verdict)])."""
    robot = MujocoRobot("marker_write", seed)  # the skill sees the perceived scene of its views
    m, d, chain, info = robot.model, robot.data, robot.chain, robot.info
    if digit is not None:
        info["digit"] = digit
    ink = info["ink"]

    def priv():
        scene = perception.skill_scene("marker_write", perception.perceive(robot.observe(), "marker_write", "o"))
        return scene | {"digit": info["digit"], "description": info["description"]}

    skill = MarkerSkill()
    skill.reset(priv(), knowledge or {})
    fb = Feedback(sensed=priv() | sensed(m, d, ink))
    end, rounds, log = "budget", 0, []
    while rounds < round_limit:
        out = skill.next_round(fb)
        rounds += 1
        if isinstance(out, (Done, GiveUp)):
            end = "done" if isinstance(out, Done) else "give_up"
            break
        assert isinstance(out, Round)
        before = len(ink.points)
        res = execute_round_oracle(m, d, chain, out, on_step=ink.update, offset_fn=offset_fn)
        verdict = None
        if out.milestone is not None:
            assert out.milestone in MILESTONES
            verdict = verify(out.milestone, m, d, info, before)
            log.append((out.milestone, verdict))
        fb = Feedback(execution="ok" if res.ok else res.reason, verdict=verdict,
                      sensed=priv() | sensed(m, d, ink), round_index=rounds,
                      tip_p_base=None if res.final_part_p_base is None else tuple(res.final_part_p_base))
    ok, det = TASK.success(m, d, info)
    robot.close()
    return {"success": bool(ok), "rounds": rounds, "end": end, "learned": skill.learned(), "score": det.get("score"),
            "skill": skill, "milestones": log, "digit": info["digit"], "ink": len(ink.points)}


# ------------------------------------------------------------------ tests
def test_true_geometry_episodes_write_the_digit_and_learn_a_press_depth():
    runs = [cached_episode(seed) for seed in (0, 1)]
    for r in runs:
        assert r["success"] and r["end"] == "done", r
        assert r["rounds"] <= 30, r["rounds"]
        assert ("grasp", "PASS") in r["milestones"] and ("write", "PASS") in r["milestones"]
        assert r["skill"].stats["probes"] >= 2  # no knowledge: contact found by probing
        press = r["learned"][PRESS_DEPTH_KEY]
        assert -0.002 < press < 0.008, press  # true tip: little press beyond the 2 mm ink band
    assert {r["digit"] for r in runs} <= {"1", "7"}


@pytest.mark.parametrize("bias", [0.003, -0.003])
def test_biased_tip_offset_is_absorbed_by_probing(bias):
    """A tip estimate 3 mm too long (+, the tip is believed further from the
    flange than it is) or too short along the marker axis (flange z)."""
    r = cached_episode(1, bias)
    assert r["success"] and r["end"] == "done", r
    ref = cached_episode(1)["learned"][PRESS_DEPTH_KEY]
    # the learnt depth follows the bias (one to one, within one probe step)
    assert abs((r["learned"][PRESS_DEPTH_KEY] - ref) - bias) <= 0.0021, (r["learned"], ref)


def test_naive_flange_as_acting_part_fails():
    r = run_episode(0, offset_fn=zero_offset)
    assert not r["success"] and r["end"] != "done", r
    assert ("grasp", "PASS") not in r["milestones"]


def test_knowledge_saves_rounds_and_a_wrong_value_is_revised():
    first = cached_episode(0)
    k = first["learned"]
    assert first["success"] and PRESS_DEPTH_KEY in k
    again = run_episode(1, knowledge=k)
    base = cached_episode(1)
    assert again["success"] and base["success"] and again["learned"] == k
    assert again["rounds"] < base["rounds"], (again["rounds"], base["rounds"])
    assert again["skill"].stats["probes"] == 1
    # a stale value (tip estimate now 3 mm too long): first descent inks nothing, probing resumes
    stale = run_episode(1, knowledge=k, offset_fn=biased_offset([0.0, 0.0, 0.006]))
    assert stale["success"], stale
    assert stale["skill"].stats["probes"] > 1 and stale["learned"][PRESS_DEPTH_KEY] > k[PRESS_DEPTH_KEY]


def test_sensed_keys_and_unknown_digit_gives_up():
    assert set(SENSED_KEYS) == {"held", "ink_points"}
    r = run_episode(5, digit="9")
    assert r["end"] == "give_up" and r["rounds"] == 1 and not r["success"]


# ------------------------------------------- skill logic on a fake world (no physics)
def _fake_scene(digit):
    return {"digit": digit, "objects": {
        "marker": {"p": [0.45, 0.15, 0.065], "top": [0.45, 0.15, 0.13]},
        "paper": {"p": [0.55, -0.1, 0.0], "top_z": 0.001, "digit_right": [0.0, -1.0, 0.0], "digit_up": [1.0, 0.0, 0.0],
                  "half_size": [0.075, 0.105, 0.0005]}}}


def run_fake(digit, ink_below, knowledge=None, skip_every=0, sense_ink=True):
    """Drive the skill with a world that inks wherever the commanded tip is
    at most ``ink_below`` (m, base z) - 0.5 mm per ink point along the path;
    ``skip_every``: the first write chunk leaves no ink (a lost contact).
    Returns (end, rounds, skill, write_points [(x, y, z)])."""
    skill = MarkerSkill()
    skill.reset(_fake_scene(digit), knowledge or {})
    ink, verdict, rounds, pts = 0, None, 0, []
    last = np.zeros(3)
    while rounds < ROUND_LIMIT:
        out = skill.next_round(Feedback("ok" if rounds else None, verdict,
                                        _fake_scene(digit) | ({"held": True, "ink_points": ink} if sense_ink
                                                              else {"held": True}),
                                        round_index=rounds))
        rounds += 1
        if isinstance(out, (Done, GiveUp)):
            return out, rounds, skill, pts
        before = ink
        assert 1 <= len(out.steps) <= 16
        for st in out.steps:
            p = np.asarray(st.position_m)
            lost = skip_every and out.milestone == "stroke"
            if st.functional_part == "marker_tip" and p[2] <= ink_below and not lost:
                ink += max(1, int(np.linalg.norm(p[:2] - last[:2]) / 0.0005))
            if st.phase == "write":
                pts.append(p)
            last = p
        if out.milestone == "stroke":
            skip_every = max(0, skip_every - 1)
        passed = ink > before or out.milestone in ("grasp", "lift", "write")
        verdict = None if out.milestone is None else ("PASS" if passed else "NEEDS_WORK")
    return None, rounds, skill, pts


@pytest.mark.parametrize("digit", ["0", "1", "2", "3", "4", "7"])
def test_write_rounds_trace_the_template_in_order(digit):
    top, thr = 0.001, 0.0025
    end, rounds, skill, pts = run_fake(digit, top + thr - 0.003)  # inks from 0.5 mm below the top face
    assert isinstance(end, Done), end
    press = skill.learned()[PRESS_DEPTH_KEY]
    P = np.array(pts)
    assert np.allclose(P[:, 2], top - press)  # every write step at the learnt depth
    want = np.concatenate(tasks.template_points(digit, skill.config.digit_height_m, (0.0, 0.0), skill.config.segment_m))
    want = want[1:]  # the first point is the contact probe's
    paper_xy = np.stack([-(P[:, 1] - (-0.1)), P[:, 0] - 0.55], axis=1)  # base -> paper frame of the fake sheet
    assert len(paper_xy) == len(want)
    np.testing.assert_allclose(paper_xy, want, atol=1e-9)


def test_probing_learns_the_inking_depth_and_knowledge_skips_it():
    top, c = 0.001, MarkerSkill().config
    for ink_below in (top - 0.002, top + 0.001, top - 0.006):
        end, rounds, skill, _ = run_fake("7", ink_below)
        assert isinstance(end, Done)
        press = skill.learned()[PRESS_DEPTH_KEY]
        # the first inking probe is within one probe step below the inking height
        z_first = top - (press - c.press_margin_m)
        assert ink_below - c.probe_step_m < z_first <= ink_below + 1e-12, (ink_below, z_first)
        end_k, rounds_k, skill_k, _ = run_fake("7", ink_below, knowledge=skill.learned())
        assert isinstance(end_k, Done) and skill_k.stats["probes"] == 1 and rounds_k < rounds
        assert skill_k.learned() == skill.learned()
    # stale knowledge (inks 4 mm deeper now): probing resumes and the value deepens
    end, rounds, skill, _ = run_fake("7", top - 0.006, knowledge={PRESS_DEPTH_KEY: 0.001})
    assert isinstance(end, Done) and skill.stats["probes"] > 1 and skill.learned()[PRESS_DEPTH_KEY] > 0.005


def test_no_ink_gives_up_within_budget_and_lost_contact_restrokes_deeper():
    end, rounds, skill, _ = run_fake("1", -1.0)  # never inks
    assert isinstance(end, GiveUp) and "no ink" in end.blocker and rounds < 30
    assert skill.learned() == {}
    end, rounds, skill, _ = run_fake("1", 0.0, skip_every=1)
    assert isinstance(end, Done) and skill.stats["restrokes"] == 1
    end, rounds, skill, _ = run_fake("1", 0.0, skip_every=5)  # contact never comes back
    assert isinstance(end, GiveUp) and "too little ink" in end.blocker
    # no sensed ink: the verifier's verdicts alone find contact and catch the lost stroke
    end, _, skill, _ = run_fake("1", 0.0, skip_every=1, sense_ink=False)
    assert isinstance(end, Done) and skill.stats["restrokes"] == 1
    assert skill.learned() == run_fake("1", 0.0, skip_every=1)[2].learned()


def test_rejected_plan_is_replanned_with_another_wrist_yaw():
    from knowbody_jax.harness.skills.base import quat_to_mat

    priv = _fake_scene("1")
    skill = MarkerSkill()
    skill.reset(priv, {})
    first = skill.next_round(Feedback(sensed=priv))
    again = skill.next_round(Feedback(sensed=priv, execution="rejected: motion_feasibility: path at segment 0"))
    assert again.steps[0].phase == first.steps[0].phase == "approach"
    assert again.steps[0].position_m == first.steps[0].position_m
    Ra, Rb = quat_to_mat(first.steps[0].quaternion_wxyz), quat_to_mat(again.steps[0].quaternion_wxyz)
    np.testing.assert_allclose(Ra[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # tool axis down in both
    np.testing.assert_allclose(Rb[:, 2], [0.0, 0.0, -1.0], atol=1e-9)
    assert abs(Ra[:, 0] @ Rb[:, 0]) < 1e-9  # fingers turned a quarter turn
    grasp = skill.next_round(Feedback(sensed=priv, execution="ok"))  # accepted: the new yaw is kept
    assert grasp.milestone == "grasp" and grasp.steps[0].quaternion_wxyz == again.steps[0].quaternion_wxyz
    assert sum(skill.stats["rounds"].values()) == 2  # the rejected plan is not counted
    skill.reset(priv, {})
    skill.next_round(Feedback(sensed=priv))
    outs = [skill.next_round(Feedback(sensed=priv, execution="rejected: ik")) for _ in range(3)]
    assert isinstance(outs[-1], GiveUp) and all(isinstance(o, Round) for o in outs[:-1])


def test_marker_hidden_by_the_closed_gripper_is_lifted_to_check_not_given_up():
    """Regression (issue #15): on a robot whose marker stands 6 mm lower
    (hardware ``marker_grasp_depth_m`` -6.3 mm, typical seed 0) the closed
    gripper hides the marker from every view after the grasp; the verifier
    says "unclear: not seen" and the skill used to read the unseen marker as
    fallen and give up. Pads stopped on something: lift and re-check the
    grasp milestone (the marker then hangs below the pads, in view; a PASS
    records its tip in M); pads closed on nothing: still a failed grasp."""
    scene = _fake_scene("7")
    unseen = {"objects": {"paper": scene["objects"]["paper"]}, "unknown": ["marker"], "held": None}
    for opening, lifts in ((0.0123, True), (0.0, False)):
        skill = MarkerSkill()
        skill.reset(scene, {})
        assert skill.next_round(Feedback(sensed=scene)).steps[0].phase == "approach"
        assert skill.next_round(Feedback("ok", None, scene)).milestone == "grasp"
        out = skill.next_round(Feedback("ok", "NEEDS_WORK", unseen | {"flange": {"opening_m": opening}}))
        if lifts:
            assert isinstance(out, Round) and out.milestone == "grasp" and out.steps[0].phase == "lift"
            assert out.steps[0].position_m[2] > scene["objects"]["marker"]["top"][2]  # straight up, clear
            # the grasp re-checked with the marker lifted decides: not at the fingertips -> not held
            end = skill.next_round(Feedback("ok", "NEEDS_WORK", unseen | {"flange": {"opening_m": opening}}))
            assert isinstance(end, GiveUp) and "lift failed" in end.blocker
        else:
            assert isinstance(out, GiveUp) and "grasp failed" in out.blocker


def test_a_missed_grasp_is_retried_when_the_marker_estimates_differ_less_than_their_errors():
    """Regression (issue #15, native planner, typical seed 0): the first
    estimate of the marker (error bound 0.30 m: the wrist view disagreed)
    put its top 10 mm higher than the next one (error 22 mm); the skill read
    the 10 mm as "fallen" and gave up instead of grasping where the marker
    is now seen. A drop is a drop only beyond the tolerance plus both error
    bounds; a marker seen lying on the table is still not retried."""
    scene = _fake_scene("7")
    first = {**scene, "objects": {**scene["objects"], "marker": {"p": [0.29, -0.22, 0.062], "top": [0.29, -0.22, 0.127],
                                                                 "tip": [0.29, -0.22, -0.003], "error_m": 0.30}}}
    for top_z, err, retried in ((0.117, 0.022, True), (0.112, 0.0, False), (0.016, 0.004, False)):
        now = {"objects": {"paper": scene["objects"]["paper"],
                           "marker": {"p": [0.52, -0.24, top_z - 0.065], "top": [0.52, -0.24, top_z], "error_m": err}},
               "held": False, "flange": {"opening_m": 0.0}}
        skill = MarkerSkill()
        skill.reset(first if err else {**first, "objects": {**first["objects"], "marker": {
            **first["objects"]["marker"], "error_m": 0.0}}}, {})
        skill.next_round(Feedback(sensed=first))
        skill.next_round(Feedback("ok", None, first))
        out = skill.next_round(Feedback("ok", "NEEDS_WORK", now))
        if retried:
            assert isinstance(out, Round) and out.steps[0].phase == "approach"
            np.testing.assert_allclose(out.steps[0].position_m[:2], [0.52, -0.24])  # where it is seen now
        else:
            assert isinstance(out, GiveUp) and "no longer upright" in out.why_unresolvable
