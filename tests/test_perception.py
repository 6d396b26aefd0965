"""Perception from sensing (harness.perception) and the judge's monopoly on
privileged state: estimates lie within their stated error of the true poses
on rendered scenes of every task (the test reads the truth), unseen objects
are unknown, grasp evidence needs the object to move with the flange; the
scripted planner and the reviewer solve duck_box and push_apple with every
privileged accessor poisoned for everyone but the judge; a judge / reviewer
disagreement is counted in the run summary."""

import knowbody_jax  # noqa: F401

import math

import mujoco
import numpy as np
import pytest

from knowbody_jax.harness import perception
from knowbody_jax.harness.robot import MujocoRobot

#: the truth each estimate is compared with (Task.privileged_poses fields)
TRUTH = {"duck": "body_centre", "paper_box": "p", "apple": "p", "paper_region": "p", "marker": "p", "paper": "p",
         "bottle_src": "p", "bottle_dst": "p"}


@pytest.mark.parametrize("task", ["duck_box", "push_apple", "marker_write", "pour"])
def test_estimates_lie_within_their_stated_error(task):
    for seed in (0, 1, 2):
        with MujocoRobot(task, seed) as r:
            obs = r.observe()
            pc = perception.perceive(obs, task, f"o{seed}")
            truth = r.privileged()["objects"]
        assert set(pc.estimates) == {k for k in TRUTH if k in truth}
        for name, e in pc.estimates.items():
            assert e.status == "supported" and e.known, (task, seed, name, e.reason)
            err = float(np.linalg.norm(e.p_base - np.asarray(truth[name][TRUTH[name]], float)))
            assert err <= e.error_m, (task, seed, name, err, e.error_m)
            assert e.error_m < 0.08  # informative, not a blanket bound
            assert e.source_ids == (f"o{seed}",) and e.camera
        items = pc.items()
        assert all(set(i) >= {"object", "p_base", "error_m", "status", "camera", "source_ids"} for i in items)


def test_unseen_objects_are_unknown_with_a_reason():
    with MujocoRobot("push_apple", 0) as r:
        obs = r.observe()
    blank = dict(obs) | {"views": {c: np.full_like(v, 128) for c, v in obs["views"].items()}}
    pc = perception.perceive(blank, "push_apple", "o1")
    for e in pc.estimates.values():
        assert e.status == "unknown" and e.p_base is None and e.error_m is None and "not seen" in e.reason
    scene = perception.skill_scene("push_apple", pc)
    assert scene["objects"] == {} and sorted(scene["unknown"]) == ["apple", "paper_region"]
    nodepth = dict(obs) | {"depths": {}, "depth": None}
    assert all(not e.known for e in perception.perceive(nodepth, "push_apple", "o2").estimates.values())


def _est(p, err=0.005):
    return perception.ObjectEstimate("duck", np.asarray(p, float), err, "supported", "wrist", ("o",))


def _percept(p_obj, p_flange, state=None, opening=0.04):
    return perception.Percept("o0", {"duck": _est(p_obj)}, state or {},
                              {"p_base_flange": list(p_flange), "opening_m": opening})


def test_grasp_evidence_needs_the_object_to_move_with_the_flange():
    prev = _percept([0.5, 0.0, 0.04], [0.5, 0.0, 0.25])
    moved = {"p_t": [0.5, 0.0, 0.35], "opening": 0.04}
    held = perception.grasp_evidence("duck", _est([0.5, 0.0, 0.14]), prev, moved)
    assert held["held"] is True and "moved with the flange" in held["held_reason"]
    left = perception.grasp_evidence("duck", _est([0.5, 0.0, 0.04]), prev, moved)
    assert left["held"] is False and "did not follow" in left["held_reason"]
    # a finger opening alone proves nothing: no earlier estimate -> unknown
    assert perception.grasp_evidence("duck", _est([0.5, 0.0, 0.14]), None, moved)["held"] is None
    closed = perception.grasp_evidence("duck", _est([0.5, 0.0, 0.14]), prev, moved | {"opening": 0.0})
    assert closed["held"] is False
    # fingers open at the earlier view (before the grasp): the approach moved the flange, not the object
    before_grasp = _percept([0.5, 0.0, 0.04], [0.5, 0.0, 0.25], opening=0.085)
    assert perception.grasp_evidence("duck", _est([0.5, 0.0, 0.04]), before_grasp, moved)["held"] is None
    unseen = perception.ObjectEstimate("duck", None, None, "unknown", "wrist")
    assert perception.grasp_evidence("duck", unseen, prev, moved)["held"] is None


def test_sensing_robot_hides_privileged_accessors():
    with MujocoRobot("duck_box", 0) as r:
        s = perception.SensingRobot(r)
        assert s.telemetry()["opening"] > 0 and "views" in s.observe()
        for name in ("privileged", "sensed", "success", "snapshot", "part_offset_ee", "model", "data"):
            with pytest.raises(AttributeError):
                getattr(s, name)


# ------------------------------------------------------- poisoned privileged state
@pytest.fixture
def poisoned(monkeypatch):
    """Every privileged accessor raises unless the judge is judging (the
    checkpoint's simulator bookkeeping for resume - it snapshots and restores
    the simulator itself - is counted apart, and never reaches a planner,
    skill or reviewer)."""
    import sys
    from knowbody_jax.harness import episode, judge
    from knowbody_jax.sim import tasks as T

    judging = {"on": False, "calls": 0, "checkpoint": 0}
    robot_cls = MujocoRobot

    def poison(owner, name):
        orig = getattr(owner, name)

        def wrapped(*a, **k):
            caller = sys._getframe(1).f_globals.get("__name__", "")
            if caller == "knowbody_jax.harness.robot" and name == "part_offset_ee" and not judging["on"]:
                return orig(*a, **k)  # inside measure_part_offset: the simulated tip-measurement sensor
            if caller == "knowbody_jax.harness.checkpoint" and not judging["on"]:
                judging["checkpoint"] += 1
                judging["on"] = "checkpoint"  # its nested reads (sensed -> held_object ...) too
                try:
                    return orig(*a, **k)
                finally:
                    judging["on"] = False
            if not judging["on"]:
                raise AssertionError(f"privileged {owner.__name__}.{name} read outside the judge")
            return orig(*a, **k)

        monkeypatch.setattr(owner, name, wrapped)

    for name in ("privileged", "sensed", "success", "touching_pads", "held_object", "object_contacts",
                 "part_offset_ee"):
        poison(robot_cls, name)
    for name in ("privileged_poses", "success"):
        for cls in {type(t) for t in T.TASKS.values()}:
            if name in vars(cls) or cls is T.Task:
                poison(cls, name)
    orig_judge = judge.judge

    def the_judge(robot):
        judging["on"] = True
        judging["calls"] += 1
        try:
            return orig_judge(robot)
        finally:
            judging["on"] = False

    monkeypatch.setattr(episode, "_judge", the_judge)
    return judging


@pytest.mark.parametrize("task,seed", [("duck_box", 1), ("push_apple", 1)])
def test_scripted_planner_and_reviewer_solve_with_privileged_state_poisoned(tmp_path, poisoned, task, seed):
    from knowbody_jax.body.init import declared_body
    from knowbody_jax.harness.episode import run_episode
    from knowbody_jax.harness.scripted import ScriptedPlanner
    from knowbody_jax.harness.task_contracts import contract_for
    from knowbody_jax.harness.verifier import ScriptedVerifier
    from knowbody_jax.run import make_skill
    from knowbody_jax.store import Knowledge, Store

    store = Store.open(tmp_path / "store", create=True)
    store.registry.publish(declared_body(), Knowledge(), note="declared body (test)")
    robot = MujocoRobot(task, seed)
    try:
        with pytest.raises(AssertionError, match="outside the judge"):
            robot.privileged()
        c = contract_for(task)
        res = run_episode(store, robot, ScriptedPlanner(make_skill(task)), ScriptedVerifier(robot, contract=c), c,
                          episode_id=f"{task}-poisoned", with_images=False)
    finally:
        robot.close()
    assert poisoned["calls"] == 1  # the judge alone read the simulator, once
    assert res.success and res.verifier_success and not res.judge_disagrees, (res.reason, res.verdicts)
    assert res.rounds <= 12
    j = store.evidence.find(kind="judgement", episode=f"{task}-poisoned")
    assert len(j) == 1 and j[0].content["success"] is True and j[0].content["privileged"] is True
    reviews = store.evidence.find(kind="verification", episode=f"{task}-poisoned")
    assert reviews and all(r.content["details"]["privileged"] is False for r in reviews)
    assert reviews[-1].content["s"] == "PASS" and reviews[-1].content["m"] == []
    assert store.evidence.find(kind="perception", episode=f"{task}-poisoned")
    store.close()


def test_judge_reviewer_disagreement_is_counted_in_the_summary(tmp_path):
    from knowbody_jax.body.init import declared_body
    from knowbody_jax.harness.episode import run_episode
    from knowbody_jax.harness.scripted import ScriptedPlanner
    from knowbody_jax.harness.skills.base import Done
    from knowbody_jax.harness.task_contracts import contract_for
    from knowbody_jax.harness.verifier import Review
    from knowbody_jax.run import judge_verifier_agreement
    from knowbody_jax.store import Knowledge, Store

    class SaysDone:  # a skill that claims completion at once
        task = "duck_box"

        def reset(self, scene, knowledge):
            self.scene = scene

        def next_round(self, fb):
            return Done("claimed")

        def learned(self):
            return {}

        def state_dict(self):
            return {}

        def load_state_dict(self, d):
            pass

    class Gullible:  # a reviewer that passes everything
        def verify(self, event, *, scope=None):
            return Review("PASS", "o", str(scope or event), ("o",), "looks done", ())

        def state_dict(self):
            return {}

        def load_state_dict(self, d):
            pass

    store = Store.open(tmp_path / "store", create=True)
    store.registry.publish(declared_body(), Knowledge(), note="declared body (test)")
    with MujocoRobot("duck_box", 0) as robot:
        res = run_episode(store, robot, ScriptedPlanner(SaysDone()), Gullible(), contract_for("duck_box"),
                          episode_id="gullible", with_images=False)
    assert res.verifier_success is True and res.success is False and res.judge_disagrees
    j = store.evidence.find(kind="judgement", episode="gullible")[0].content
    assert j["disagrees_with_verifier"] is True and j["verifier_success"] is True
    store.close()
    rows = [res.to_json(), {"episode_id": "ok1", "success": True, "verifier_success": True},
            {"episode_id": "miss", "success": True, "verifier_success": False}]
    agg = judge_verifier_agreement(rows)
    assert agg["disagreements"] == 2 and agg["disagreement_episode_ids"] == ["gullible", "miss"]
    assert agg["verifier_pass_judge_fail"] == ["gullible"] and agg["judge_pass_verifier_not"] == ["miss"]
    assert agg["episodes_judged"] == 3 and math.isfinite(len(rows))


def _camera_above(m, d, target, R_flange, iters=1000):
    """Arm joints (in place) putting the wrist camera at ``target`` with the
    flange at ``R_flange`` (damped least squares on the C model)."""
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"joint{k}") for k in range(1, 8)]
    dof, qa = [m.jnt_dofadr[j] for j in joints], [m.jnt_qposadr[j] for j in joints]
    for _ in range(iters):
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        Re = R_flange @ d.site_xmat[sid].reshape(3, 3).T
        e = np.concatenate([target - d.cam_xpos[cid], 0.5 * np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0],
                                                                      Re[1, 0] - Re[0, 1]])])
        if np.linalg.norm(e) < 1e-6:
            break
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, None, d.cam_xpos[cid], m.cam_bodyid[cid])
        mujoco.mj_jacSite(m, d, None, jr, sid)
        J = np.vstack([jp[:, dof], jr[:, dof]])
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), e)
        dq *= min(1.0, 0.1 / max(float(np.linalg.norm(dq)), 1e-9))
        d.qpos[qa] += dq
    return qa, d.qpos[qa].copy(), float(np.linalg.norm(e))


@pytest.mark.parametrize("n_in", [0, 20, 30])
def test_water_in_the_target_is_counted_from_the_wrist_view_above_it(n_in):
    """Regression (issue #15): the count of sphere-equivalent AREAS in an
    unrotated box read 10 of 20 spheres (0 from where the skill looked), so
    the verifier never saw a pour complete. Now: the volume under the seen
    water surface in the target's (yaw-turned) inner box, from the wrist
    view above its mouth (where the pour skill looks), is within 20 % (and
    at most 3 above) of the true count, and an empty target reads ~0."""
    from knowbody_jax.harness.skills.base import SkillBody
    from knowbody_jax.sim.tasks import set_free_pose

    with MujocoRobot("pour", 0) as r:
        m, d = r.model, r.data
        dst = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bottle_dst")].copy()
        rng = np.random.default_rng(0)
        for i in range(n_in):  # dropped in one by one: they settle on the floor and on each other
            set_free_pose(m, d, f"water{i:02d}", dst + np.r_[rng.uniform(-0.02, 0.02, 2), 0.1 + 0.014 * i],
                          [1, 0, 0, 0])
        qa, q, err = _camera_above(m, d, dst + np.array([0.0, 0.0, 0.31]), SkillBody.datasheet().grip_R(0.0))
        assert err < 1e-4
        for _ in range(1500):  # the arm held still while the water settles
            d.qpos[qa], d.qvel[[m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"joint{k}")]
                                for k in range(1, 8)]] = q, 0.0
            mujoco.mj_step(m, d)
        d.qpos[qa] = q
        mujoco.mj_forward(m, d)
        truth = r.privileged()["objects"]["water"]["in_target"]
        state = perception.perceive(r.observe(), "pour", "o").state
    assert truth >= n_in - 2
    n = state["water_in_target"]
    if n_in == 0:
        assert n <= 1
    else:
        assert 0.8 * truth <= n <= truth + 3, (n, truth)
