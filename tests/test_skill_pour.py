"""Pouring skill (harness.skills.pour) run against the oracle executor in C
MuJoCo: full episodes with the true acting-part geometry, with a 3 mm
biased offset, with the naive flange-as-acting-part offset, and with the
pour parameters supplied as knowledge. The skill sees the perceived scene
(harness.perception on the rendered views); the water counts, ``held`` and
the tiny verifier below are the test's stand-in for the reviewer, computed
from the simulator state."""

import knowbody_jax  # noqa: F401

import dataclasses
import math
import time

import mujoco
import numpy as np
import pytest

from knowbody_jax.harness import perception
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.harness.skills.base import Done, Feedback, GiveUp, Round
from knowbody_jax.sim.oracle import execute_round_oracle, true_part_offset_ee
from knowbody_jax.harness.skills.pour import KNOWLEDGE_KEYS, MILESTONES, SENSED_KEYS, PourConfig, PourSkill
from knowbody_jax.sim import control
from knowbody_jax.sim.tasks import TASKS, body_pose, inside_site_box, touching
from knowbody_jax.sim.tasks import rot_z as tasks_rot_z

TASK = TASKS["pour"]
ROUND_LIMIT = 100  # the paper's reasoning-round limit for pouring


# ------------------------------------------------------------ sim-side helpers
def sensed_state(m, d) -> dict:
    """The skill's sensed keys, from the simulator state."""
    w = TASK.water_positions(m, d)
    src = int(inside_site_box(m, d, "src_inner", w).sum())
    tgt = int(inside_site_box(m, d, "dst_inner", w).sum())
    held = touching(m, d, "bottle_src", ("pad_left",)) and touching(m, d, "bottle_src", ("pad_right",))
    return {"held": bool(held), "water_in_source": src, "water_in_target": tgt, "water_spilled": len(w) - src - tgt}


def verify(milestone, m, d) -> str:
    """Tiny verifier: PASS / NEEDS_WORK / BLOCKED for the skill's milestones."""
    s = sensed_state(m, d)
    R, p = body_pose(m, d, "bottle_src")
    if milestone == "grasp":
        return "PASS" if s["held"] else "NEEDS_WORK"
    if milestone == "lift":
        return "PASS" if s["held"] and p[2] > 0.02 else "NEEDS_WORK"
    if milestone == "poured":
        if s["water_in_target"] >= TASK.success_fraction * TASK.n_water:
            return "PASS"
        return "NEEDS_WORK" if s["water_in_source"] > 0 else "BLOCKED"
    if milestone == "release":
        return "PASS" if not s["held"] and R[2, 2] > 0.95 and p[2] < 0.01 else "NEEDS_WORK"
    raise AssertionError(f"unexpected milestone {milestone!r}")


class _Recorder(dict):
    """A sensed mapping that records which keys the skill reads."""

    read: set = set()

    def __getitem__(self, k):
        _Recorder.read.add(k)
        return super().__getitem__(k)

    def get(self, k, default=None):
        _Recorder.read.add(k)
        return super().get(k, default)


def biased(bias_ee):
    bias_ee = np.asarray(bias_ee, float)

    def offset_fn(model, data, part):
        return true_part_offset_ee(model, data, part) + bias_ee

    return offset_fn


def zero_offset(model, data, part):
    return np.zeros(3)


def run_episode(m, chain, seed, knowledge=None, offset_fn=None, max_rounds=ROUND_LIMIT) -> dict:
    robot = MujocoRobot("pour", seed)
    m, d, chain, info = robot.model, robot.data, robot.chain, robot.info

    def scene():
        return perception.skill_scene("pour", perception.perceive(robot.observe(), "pour", "o"))

    skill = PourSkill()
    skill.reset(scene(), knowledge or {})
    fb = Feedback(sensed=scene() | _Recorder(sensed_state(m, d)))
    t0, sim0, log, out = time.perf_counter(), d.time, [], None
    for i in range(max_rounds):
        out = skill.next_round(fb)
        if not isinstance(out, Round):
            break
        res = execute_round_oracle(m, d, chain, out, offset_fn=offset_fn)
        verdict = verify(out.milestone, m, d) if out.milestone else None
        log.append({"kind": out.kind, "milestone": out.milestone, "steps": len(out.steps),
                    "phase": out.steps[0].phase if out.steps else "observe",
                    "execution": res.reason, "verdict": verdict, **sensed_state(m, d)})
        fb = Feedback(execution=res.reason if out.kind == "motion" else None,
                      verdict=verdict, sensed=_Recorder(scene() | sensed_state(m, d)), round_index=i + 1)
    ok, det = TASK.success(m, d, info)
    robot.close()
    R, p = body_pose(m, d, "bottle_src")
    return {"success": ok, "details": det, "final": out, "rounds": len(log) + (0 if isinstance(out, Round) else 1),
            "log": log, "learned": skill.learned(), "sim_s": d.time - sim0, "wall_s": time.perf_counter() - t0,
            "bottle_upright": float(R[2, 2]), "bottle_z": float(p[2]), "held_at_end": sensed_state(m, d)["held"]}


@pytest.fixture(scope="module")
def sim():
    m = TASK.load_model()
    return m, control.chain_for(m)


@pytest.fixture(scope="module")
def episodes(sim):
    """Lazily run and cache the episodes the tests share."""
    cache = {}

    def get(name):
        if name not in cache:
            m, chain = sim
            if name == "plain0":
                cache[name] = run_episode(m, chain, 0)
            elif name == "known1":  # continual protocol: what episode 0 learned, supplied to episode 1
                cache[name] = run_episode(m, chain, 1, knowledge=get("plain0")["learned"])
            elif name == "biased2":  # 3 mm off along the flange's (1, -1, 1) / sqrt 3, with episode 0's knowledge
                cache[name] = run_episode(m, chain, 2, knowledge=get("plain0")["learned"],
                                          offset_fn=biased(0.003 * np.array([1.0, -1.0, 1.0]) / 3 ** 0.5))
            elif name == "naive0":
                cache[name] = run_episode(m, chain, 0, offset_fn=zero_offset, max_rounds=30)
        return cache[name]

    return get


def _assert_clean_success(ep):
    assert ep["success"], (ep["details"], ep["final"], ep["log"][-6:])
    assert isinstance(ep["final"], Done), ep["final"]
    assert ep["rounds"] <= ROUND_LIMIT
    verdicts = {r["milestone"]: r["verdict"] for r in ep["log"] if r["milestone"]}
    assert set(verdicts) == set(MILESTONES) and all(v == "PASS" for v in verdicts.values()), verdicts
    # put back: upright, on the table, not held
    assert ep["bottle_upright"] > 0.95 and ep["bottle_z"] < 0.01 and not ep["held_at_end"]


# --------------------------------------------------------------------- tests
@pytest.mark.parametrize("name", ["plain0", "known1"])
def test_true_geometry_episodes_succeed(episodes, name):
    ep = episodes(name)
    _assert_clean_success(ep)
    assert ep["details"]["in_target"] >= 15
    assert _Recorder.read - {"objects"} <= set(SENSED_KEYS), _Recorder.read  # + the perceived scene


def test_probing_learns_the_flow_tilts(episodes):
    ep = episodes("plain0")
    lr = ep["learned"]
    assert set(lr) == set(KNOWLEDGE_KEYS), lr
    cfg = PourConfig()
    assert cfg.probe_start_rad < lr["pour.tilt_rad"] <= lr["pour.empty_tilt_rad"] <= cfg.max_tilt_rad
    # the learnt onset is where the source first lost water in the probe rounds
    tilt_rounds = [r for r in ep["log"] if r["phase"] == "tilt"]
    src = [r["water_in_source"] for r in tilt_rounds]
    assert src[0] == TASK.n_water and src[-1] == 0 and any(s < TASK.n_water for s in src)


def test_supplied_knowledge_needs_fewer_rounds(episodes):
    plain, known = episodes("plain0"), episodes("known1")
    assert known["success"] and plain["success"]
    assert known["rounds"] < plain["rounds"], (known["rounds"], plain["rounds"])
    assert known["learned"] == {}  # nothing had to be probed


@pytest.mark.slow  # a third pour episode (the marker and duck bias tests stay in the default set)
def test_biased_offset_3mm_is_tolerated(episodes):
    ep = episodes("biased2")
    _assert_clean_success(ep)


def test_naive_flange_as_acting_part_fails(episodes):
    ep = episodes("naive0")
    assert not ep["success"]
    assert isinstance(ep["final"], GiveUp), ep["final"]
    # the fingertips are ~0.14 m below where the naive planner believes: the descent runs into the table
    assert ep["log"][0]["execution"] == "tracking_error", ep["log"][0]
    assert not any(r["held"] for r in ep["log"])  # never got hold of the bottle


def test_tilt_steps_keep_the_spout_at_the_pour_point():
    """Geometry without physics: with a bottle held at some offset in the
    command frame, every tilt step's commanded pose puts the spout at the
    pour point, and the flange turns the bottle's up axis toward the target."""
    skill = PourSkill()
    c_t = np.array([0.5, 0.2, 0.048])
    objs = {"bottle_src": {"p": [0.45, -0.1, 0.0], "yaw": 0.2, "R": np.eye(3).tolist(),
                           "outer_half_size": [0.032, 0.032, 0.055]},
            "bottle_dst": {"p": [0.5, 0.2, 0.0], "inner": {"p": c_t.tolist(), "half_size": [0.035, 0.035, 0.042]}},
            "water": {"n": 30}}
    skill.reset({"objects": objs}, {})
    rnd = skill.next_round(Feedback(sensed={"objects": objs}))
    assert rnd.kind == "motion" and rnd.steps[-1].phase == "descend"
    # pretend the bottle is held 3 mm off centre and 2 deg turned in the command frame
    from knowbody_jax.harness.skills.pour import _rot
    R_cb = skill.last_R.T @ _rot(np.array([0.0, 0.0, 1.0]), math.radians(2.0))
    skill.T_cb = (R_cb, np.array([0.003, 0.0, 0.08]))
    skill.spout_b = np.array([0.0, -0.032, 0.11])
    d = skill._pour_direction(c_t)
    assert d[1] < 0  # target at y > 0: pour toward the centre line
    P = np.array([0.5, 0.2 + 0.017, 0.13])
    skill.pour_plan = {"P": P, "R0": skill.last_R.copy(), "axis": np.cross([0.0, 0.0, 1.0], d), "d": d, "yaw": 0.0}
    steps = skill._tilt_steps(0.9, 1.8, "tilt", 1)
    assert len(steps) == 1 + math.ceil(0.9 / PourConfig().substep_rad)
    from knowbody_jax.harness.skills.base import quat_to_mat
    for st in steps:
        R = quat_to_mat(st.quaternion_wxyz)
        spout = np.asarray(st.position_m) + R @ (skill.T_cb[1] + skill.T_cb[0] @ skill.spout_b)
        np.testing.assert_allclose(spout, P, atol=1e-9)
    R_last = quat_to_mat(steps[-1].quaternion_wxyz)
    up = R_last @ R_cb @ np.array([0.0, 0.0, 1.0])  # bottle up axis in the base frame
    assert math.degrees(math.atan2(np.linalg.norm(np.cross(up, [0, 0, 1.0])), up[2])) == pytest.approx(103.1, abs=1.0)
    assert up @ d > 0.9


def test_missing_poses_give_up():
    skill = PourSkill()
    skill.reset({"objects": {}}, {})
    out = skill.next_round(Feedback(sensed={"objects": {}}))
    assert isinstance(out, Round) and out.kind == "observe" and "bottle" in out.rationale  # re-observe


# ------------------------------------------------ the decision logic, no physics
def _fake_world(onset_deg, empty_deg, reach_deg=180.0, knowledge=None, mid=10, max_rounds=60, reject_deg=180.0,
                reject_first=False):
    """Drive the skill with synthetic feedback: a motion executes up to its
    first step that tilts past ``reach_deg`` ("ik_unreachable" there); the
    source holds 30 spheres below ``onset_deg``, ``mid`` up to ``empty_deg``
    and none beyond (the rest land in the target). The bottle pose stays
    fixed (any pose serves as the held pose). A preflight turns down (like
    the scripted planner's feasibility check: the skill is asked again with
    execution "rejected: ...") any plan tilting past ``reject_deg``, and the
    first plan of all if ``reject_first``."""
    from knowbody_jax.harness.skills.base import quat_to_mat

    objs = {"bottle_src": {"p": [0.45, -0.15, 0.0], "yaw": 0.0, "R": np.eye(3).tolist(),
                           "outer_half_size": [0.032, 0.032, 0.055]},
            "bottle_dst": {"p": [0.5, 0.15, 0.0], "inner": {"p": [0.5, 0.15, 0.048], "half_size": [0.035, 0.035, 0.042]}},
            "water": {"n": 30}}
    skill = PourSkill()
    skill.reset({"objects": objs}, knowledge or {})
    tilt, fb, kinds, rejections = 0.0, Feedback(sensed={"objects": objs}), [], 0
    for _ in range(max_rounds):
        out = skill.next_round(fb)
        if not isinstance(out, Round):
            return skill, out, kinds, rejections
        ex, tilts = "ok", []
        if out.kind == "motion" and skill.pour_plan is not None and skill.phase in ("tilt", "untilt"):
            R0 = skill.pour_plan["R0"]
            tilts = [math.degrees(math.atan2(np.linalg.norm(np.cross((quat_to_mat(s.quaternion_wxyz) @ R0.T)[:, 2],
                                                                    [0, 0, 1.0])),
                                             (quat_to_mat(s.quaternion_wxyz) @ R0.T)[2, 2])) for s in out.steps]
        if (reject_first and not kinds and not rejections) or any(t > reject_deg + 1e-6 for t in tilts):
            rejections += 1
            fb = dataclasses.replace(fb, execution="rejected: motion_feasibility: self_collision", verdict=None)
            continue
        kinds.append(out.kind)
        if tilts:
            n_ok = next((k for k, t in enumerate(tilts) if t > reach_deg + 1e-6), len(tilts))
            ex = "ok" if n_ok == len(tilts) else "ik_unreachable"
            tilt = tilts[n_ok - 1] if n_ok else tilt
        src = 30 if tilt < onset_deg - 1e-6 else (mid if tilt < empty_deg - 1e-6 else 0)
        verdict = {"grasp": "PASS", "lift": "PASS", "release": "PASS",
                   "poured": "PASS" if 30 - src >= 15 else "NEEDS_WORK"}.get(out.milestone)
        fb = Feedback(execution=ex if out.kind == "motion" else None, verdict=verdict,
                      sensed={"objects": objs, "held": True, "water_in_source": src, "water_in_target": 30 - src,
                              "water_spilled": 0})
    raise AssertionError("no Done/GiveUp within the round budget")


def test_probing_finds_the_first_tilt_with_flow_and_knowledge_skips_it():
    skill, out, kinds, _ = _fake_world(onset_deg=75.0, empty_deg=95.0)
    assert isinstance(out, Done), out
    lr = skill.learned()
    # probe stages 50, 60, 70, 80, 90, 100 deg: flow first seen after 80, empty after 100
    assert math.degrees(lr["pour.tilt_rad"]) == pytest.approx(80.0)
    assert math.degrees(lr["pour.empty_tilt_rad"]) == pytest.approx(100.0)
    assert kinds.count("motion") == len(kinds)
    skill_k, out_k, kinds_k, _ = _fake_world(75.0, 95.0, knowledge=lr)
    assert isinstance(out_k, Done) and skill_k.learned() == {}
    assert len(kinds_k) <= len(kinds) - 4, (len(kinds_k), len(kinds))


def test_wrong_knowledge_is_revised_and_reach_limits_the_tilt():
    # the known range ends too early: probing resumes and revises the emptying tilt
    wrong = {"pour.tilt_rad": math.radians(70.0), "pour.empty_tilt_rad": math.radians(75.0)}
    skill, out, _, _ = _fake_world(75.0, 105.0, knowledge=wrong)
    assert isinstance(out, Done), out
    assert set(skill.learned()) == {"pour.empty_tilt_rad"}
    assert math.degrees(skill.learned()["pour.empty_tilt_rad"]) >= 105.0 - 1e-6
    # the arm cannot tilt past 85 deg and only a third runs out before 95: pour what runs, then give up
    skill, out, _, _ = _fake_world(60.0, 95.0, reach_deg=85.0, mid=20)
    assert isinstance(out, GiveUp) and "10/30" in out.blocker, out
    assert skill.reach_rad == pytest.approx(math.radians(80.0))  # the last stage that executed


def test_rejected_plans_are_replanned_with_variants():
    # knowledge says tilt to 105 deg; the preflight refuses anything past 95: the known round is replanned one
    # stage lower, the probe past it is refused too, and 95 deg becomes the tilt limit (replans happen inside
    # a decision: no extra rounds)
    know = {"pour.tilt_rad": math.radians(80.0), "pour.empty_tilt_rad": math.radians(100.0)}
    skill, out, kinds, rejections = _fake_world(80.0, 100.0, knowledge=know, reject_deg=95.0)
    assert isinstance(out, Done), out
    assert rejections == 2 and skill.reach_rad == pytest.approx(math.radians(95.0))
    assert len(kinds) == len(_fake_world(80.0, 100.0, knowledge=know)[2])
    # a refused first approach is replanned across the other pair of walls, from the same state
    objs = {"bottle_src": {"p": [0.45, -0.15, 0.0], "yaw": 0.1, "R": tasks_rot_z(0.1).tolist(),
                           "outer_half_size": [0.032, 0.032, 0.055]},
            "bottle_dst": {"p": [0.5, 0.15, 0.0], "inner": {"p": [0.5, 0.15, 0.048], "half_size": [0.035, 0.035, 0.042]}}}
    skill = PourSkill()
    skill.reset({"objects": objs}, {})
    fb = Feedback(sensed={"objects": objs}, tip_p_base=(0.31, 0.0, 0.45))
    first = skill.next_round(fb)
    yaw0 = skill.grasp_yaw
    again = skill.next_round(dataclasses.replace(fb, execution="rejected: motion_feasibility: joint_limits"))
    assert first.steps[-1].phase == again.steps[-1].phase == "descend" and skill.phase == "grasp"
    assert yaw0 == pytest.approx(0.1) and abs(abs(skill.grasp_yaw - yaw0) - 0.5 * math.pi) < 1e-9
    assert first.steps[-1].position_m == again.steps[-1].position_m


def test_the_water_is_counted_from_above_the_target_and_a_rejected_completion_ends_the_episode():
    """Regression (issue #15): after the put-down the target was out of the
    wrist view (and hidden by the held source while pouring), so the water
    in it was never seen; the skill re-claimed Done after every NEEDS_WORK
    completion review until the 100-round budget. Now the last motion puts
    the wrist camera above the target's mouth, looking down, and a rejected
    completion ends the episode."""
    from knowbody_jax.harness.skills.base import SkillBody

    skill, out, kinds, _ = _fake_world(onset_deg=75.0, empty_deg=95.0)
    assert isinstance(out, Done), out
    assert skill.history[-3:] == ["look", "done", "done"]  # phases after retreat, look, Done
    body = SkillBody.datasheet()
    R = skill.last_R
    flange = body.flange_for(skill.last_p, R, body.stroke_open_m)
    cam = np.asarray(flange) + R @ np.asarray(body.p_flange_cam)
    np.testing.assert_allclose(cam[:2], [0.5, 0.15], atol=1e-6)  # above the target's inner centre
    assert cam[2] == pytest.approx(0.048 + 0.042 + skill.config.look_height_m)
    assert (R @ np.asarray(body.R_flange_cam))[:, 2] @ [0.0, 0.0, -1.0] > 0.95  # looking down into it
    objs = {"bottle_src": {"p": [0.45, -0.15, 0.0], "yaw": 0.0, "R": np.eye(3).tolist(),
                           "outer_half_size": [0.032, 0.032, 0.055]},
            "bottle_dst": {"p": [0.5, 0.15, 0.0],
                           "inner": {"p": [0.5, 0.15, 0.048], "half_size": [0.035, 0.035, 0.042]}},
            "water": {"n": 30}}
    end = skill.next_round(Feedback(execution=None, verdict="NEEDS_WORK",
                                    sensed={"objects": objs, "water_in_target": 9}))
    assert isinstance(end, GiveUp) and "9/30" in end.blocker
