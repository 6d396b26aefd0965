"""Writing skill (harness.skills.marker): full marker_write episodes in C
MuJoCo through the oracle executor, with a verifier and sensed state read
from the simulator; biased and naive acting-part offsets; knowledge."""

import knowbody_jax  # noqa: F401

import mujoco
import numpy as np
import pytest

from knowbody_jax.harness.skills.base import Done, Feedback, GiveUp, Round, execute_round_oracle, true_part_offset_ee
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


def run_episode(seed, knowledge=None, offset_fn=None, round_limit=ROUND_LIMIT, digit=None):
    """One episode: returns dict(success, rounds (decisions incl. the final
    Done/GiveUp), end ("done"/"give_up"/"budget"), learned, score, skill,
    milestones [(name, verdict)])."""
    m, chain = _model()
    d = mujoco.MjData(m)
    info = TASK.reset(m, d, np.random.default_rng(seed))
    if digit is not None:
        info["digit"] = digit
    ink = info["ink"]

    def priv():
        return {**TASK.privileged_poses(m, d), "digit": info["digit"], "description": info["description"]}

    skill = MarkerSkill()
    skill.reset(priv(), knowledge or {})
    fb = Feedback(privileged=priv(), sensed=sensed(m, d, ink))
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
        fb = Feedback(privileged=priv(), execution="ok" if res.ok else res.reason, verdict=verdict,
                      sensed=sensed(m, d, ink), round_index=rounds,
                      tip_p_base=None if res.final_part_p_base is None else tuple(res.final_part_p_base))
    ok, det = TASK.success(m, d, info)
    return {"success": bool(ok), "rounds": rounds, "end": end, "learned": skill.learned(), "score": det.get("score"),
            "skill": skill, "milestones": log, "digit": info["digit"], "ink": len(ink.points)}


# ------------------------------------------------------------------ tests
def test_true_geometry_episodes_write_the_digit_and_learn_a_press_depth():
    runs = [run_episode(seed) for seed in (0, 1)]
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
    r = run_episode(2, offset_fn=biased_offset([0.0, 0.0, bias]))
    assert r["success"], r
    ref = run_episode(2)["learned"][PRESS_DEPTH_KEY]
    # the learnt depth follows the bias (one to one, within one probe step)
    assert abs((r["learned"][PRESS_DEPTH_KEY] - ref) - bias) <= 0.0021, (r["learned"], ref)


def test_naive_flange_as_acting_part_fails():
    r = run_episode(0, offset_fn=zero_offset)
    assert not r["success"] and r["end"] != "done", r
    assert ("grasp", "PASS") not in r["milestones"]


def test_knowledge_saves_rounds_and_a_wrong_value_is_revised():
    first = run_episode(3)
    k = first["learned"]
    assert first["success"] and PRESS_DEPTH_KEY in k
    again = run_episode(4, knowledge=k)
    base = run_episode(4)
    assert again["success"] and base["success"]
    assert again["rounds"] < base["rounds"], (again["rounds"], base["rounds"])
    assert again["skill"].stats["probes"] == 1
    # a stale value (tip estimate now 3 mm too long): first descent inks nothing, probing resumes
    stale = run_episode(4, knowledge=k, offset_fn=biased_offset([0.0, 0.0, 0.006]))
    assert stale["success"], stale
    assert stale["skill"].stats["probes"] > 1 and stale["learned"][PRESS_DEPTH_KEY] > k[PRESS_DEPTH_KEY]


def test_sensed_keys_and_unknown_digit_gives_up():
    assert set(SENSED_KEYS) == {"held", "ink_points"}
    r = run_episode(5, digit="9")
    assert r["end"] == "give_up" and r["rounds"] == 1 and not r["success"]
