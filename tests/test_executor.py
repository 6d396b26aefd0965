"""Executor: gates S against fresh telemetry (a rejection moves nothing,
bit for bit), declared limits named, retiming within the FR3 velocity
limits, execution along the planned flange waypoints, the JSON record."""

import dataclasses
import itertools
import json
import math

import mujoco
import numpy as np
import pytest

from knowbody_jax import queries as Q
from knowbody_jax.body.codec import record_observation
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness import contracts as C
from knowbody_jax.harness.executor import ExecutionRecord, Executor, RetimingConfig
from knowbody_jax.harness.robot import MujocoRobot, Robot, fr3_velocity_limits, mat_to_quat_wxyz as mat_to_quat, quat_wxyz_to_mat
from knowbody_jax.sim.tasks import TASKS
from knowbody_jax.store import Knowledge, Store

W, H = 320, 180
DOWN = (0.0, 1.0, 0.0, 0.0)  # flange z down
_ids = itertools.count()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    s = Store.open(tmp_path_factory.mktemp("exstore"), create=True)
    model = TASKS["duck_box"].load_model()
    s.registry.publish(declared_body(model, W, H), Knowledge(), note="executor test body")
    yield s
    s.close()


class Rig:
    """A fresh duck_box robot (ready pose) and its own episode in the store."""

    def __init__(self, store, seed: int = 0):
        self.robot = MujocoRobot("duck_box", seed, width=W, height=H)
        self.store = store
        self.episode = f"ex{next(_ids)}"
        store.registry.begin_episode(self.episode)
        self.ctx = Q.QueryContext(store, self.episode)
        self.n = 0
        self.observe()

    def observe(self) -> str:
        oid = f"{self.episode}:o{self.n}"
        self.n += 1
        obs = self.robot.observe(cameras=())
        record_observation(self.store.evidence, self.episode, obs, oid, store_images=False)
        return oid

    @property
    def oid(self) -> str:
        return self.ctx.latest_observation().observation_id

    def decision(self, segments, oid=None, body_id=None) -> C.MotionDecision:
        oid = self.oid if oid is None else oid
        return C.MotionDecision(
            observation_id=oid, body_id=self.ctx.body_id if body_id is None else body_id, rationale="test",
            cited_evidence_ids=(), previous_outcome=None, state_updates=(), release_assessment=None,
            expected_observation="the flange at the target", plan=C.MotionPlan("plan", oid, "test", tuple(segments)),
            evidence_request=None, reobserve_condition="after the motion")

    def snapshot(self):
        d = self.robot.data
        return d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), float(d.time)

    def unchanged(self, snap) -> bool:
        q, v, c, t = snap
        d = self.robot.data
        return (np.array_equal(q, d.qpos) and np.array_equal(v, d.qvel) and np.array_equal(c, d.ctrl)
                and t == float(d.time))


def seg(frame, target, gripper=None, phase="move"):
    return C.Segment(frame, target, None if gripper is None else C.GripperCommand(gripper), phase, "moves", False)


def pose(p, q=None):
    return C.PoseTarget(tuple(p), None if q is None else C.Orientation(quaternion_wxyz=tuple(q)))


def disp(t, rotvec=None):
    return C.Displacement(tuple(t), None if rotvec is None else C.Orientation(rotation_vector_rad=tuple(rotvec)))


def _json_ok(rec: ExecutionRecord) -> dict:
    out = rec.to_json()
    json.dumps(out, allow_nan=False)
    return out


@pytest.fixture
def rig(store):
    r = Rig(store)
    yield r
    r.robot.close()
    store.registry.end_episode(r.episode)


def test_mujoco_robot_is_a_robot_and_reproducible():
    a, b, c = MujocoRobot("duck_box", 5), MujocoRobot("duck_box", 5), MujocoRobot("duck_box", 6)
    assert isinstance(a, Robot)
    assert np.array_equal(a.data.qpos, b.data.qpos) and not np.array_equal(a.data.qpos, c.data.qpos)
    tel = a.telemetry()
    assert tel["q"].shape == (7,) and tel["R_t"].shape == (3, 3) and tel["p_t"].shape == (3,)
    assert np.allclose(tel["R_t"].T @ tel["R_t"], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(fr3_velocity_limits(a.model), [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
    assert a.privileged()["privileged"] is True and a.sensed()["privileged"] is True
    assert a.sensed()["held"] is False and a.sensed()["held_object"] is None
    # bad input to the backend moves nothing
    snap = a.data.qpos.copy(), float(a.data.time)
    q = tel["q"]
    bad = [(np.array([q, q + np.nan]), [0.0, 1.0]),             # non-finite knot
           (np.array([q, q + 0.1]), [0.0, 0.0]),                 # times not increasing
           (np.array([q + 0.1, q + 0.2]), [0.0, 1.0]),           # does not start at the joints now
           (np.array([q, q + [0, 0, 0, 10.0, 0, 0, 0]]), [0.0, 1.0]),  # outside the joint limits
           (np.array([q]), [0.0])]                               # a single knot
    for qp, t in bad:
        r = a.follow_joint_path(qp, t)
        assert r.ok is False and r.reason == "invalid_input" and r.moved is False
    assert np.array_equal(snap[0], a.data.qpos) and snap[1] == a.data.time


def test_out_of_reach_is_rejected_by_gates_s_and_nothing_moves(rig):
    snap = rig.snapshot()
    rec = Executor(rig.robot, rig.ctx, None).execute(rig.decision([seg("base", pose([0.99, 0.0, 1.25]))]))
    assert rec.status == "rejected" and rec.stage == "feasibility" and rec.moved is False
    stage = rec.planned["gates"]["feasibility"]["result"]["first_failed_stage"]
    assert stage in ("ik", "discontinuity") and stage in rec.reason and rec.failed_segment == 0
    assert rec.achieved == [] and rec.telemetry_after is None
    assert rig.unchanged(snap)
    out = _json_ok(rec)
    assert out["requested"]["segments"][0]["target"]["position_m"] == [0.99, 0.0, 1.25]
    # beyond the declared workspace box: invalid before any work
    rec = Executor(rig.robot, rig.ctx, None).execute(rig.decision([seg("base", pose([1.2, 0.0, 0.15]))]))
    assert rec.status == "rejected" and rec.stage == "feasibility" and "gates S invalid" in rec.reason
    assert "declared workspace" in rec.reason and rig.unchanged(snap)


def test_stale_observation_and_telemetry_are_rejected(rig):
    old = rig.oid
    new = rig.observe()
    ex = Executor(rig.robot, rig.ctx, None)
    ok_seg = [seg("base", disp([0.0, 0.0, -0.02]))]
    snap = rig.snapshot()
    rec = ex.execute(rig.decision(ok_seg, oid=old))
    assert rec.status == "rejected" and rec.stage == "binding" and "stale observation" in rec.reason
    assert old in rec.reason and new in rec.reason
    rec = ex.execute(rig.decision(ok_seg, body_id="body_notthepin"))
    assert rec.status == "rejected" and "body pin" in rec.reason
    assert rig.unchanged(snap)
    # the joints moved after the observation was recorded: stale telemetry
    d = rig.robot.data
    d.qpos[rig.robot.io.qpos_adr[3]] += 0.01
    mujoco.mj_forward(rig.robot.model, d)
    snap = rig.snapshot()
    rec = ex.execute(rig.decision(ok_seg))
    assert rec.status == "rejected" and rec.stage == "telemetry" and "stale telemetry" in rec.reason
    assert rec.planned["gates"]["telemetry"]["max_joint_change_rad"] == pytest.approx(0.01, abs=1e-9)
    assert rig.unchanged(snap)
    # a motion within the tolerance is not stale
    tol = Executor(rig.robot, rig.ctx, None, telemetry_tol_rad=0.02)
    rec = tol.execute(rig.decision([seg("base", disp([0.0, 0.0, 0.0]))] * 2, oid=new))
    assert rec.stage != "telemetry"
    _json_ok(rec)


def test_over_limit_motions_are_rejected_naming_the_limit(rig):
    lim = C.MotionLimits(max_translation_m=0.05, max_rotation_rad=0.3, max_segments=2,
                         gripper_opening_m=(0.0, 0.08), workspace_base_m=((0.2, 0.7), (-0.3, 0.3), (0.05, 0.6)))
    ex = Executor(rig.robot, rig.ctx, lim)
    p0 = rig.robot.telemetry()["p_t"]
    snap = rig.snapshot()
    cases = [
        ([seg("base", disp([0.0, 0.0, -0.08]))], "max_translation_m"),
        ([seg("flange", disp([0.0, 0.0, 0.0], [0.0, 0.0, 0.5]))], "max_rotation_rad"),
        ([seg("base", disp([0.0, 0.0, -0.01]))] * 3, "max_segments"),
        ([seg("base", disp([0.0, 0.0, -0.01]), gripper=0.09)], "gripper_opening_m"),
        ([seg("base", pose([p0[0], p0[1], 0.01]))], "workspace_base_m"),
    ]
    for segs, name in cases:
        rec = ex.execute(rig.decision(segs))
        assert rec.status == "rejected" and rec.stage == "limits" and f"limit {name}" in rec.reason, (name, rec.reason)
        assert rec.summary().startswith("rejected: limit")
        assert not rec.moved
    # within every limit, the same kind of request passes the limits gate
    rec = Executor(rig.robot, rig.ctx, lim, retiming=RetimingConfig(max_duration_s=1e-3)).execute(
        rig.decision([seg("base", disp([0.0, 0.0, -0.03]))] * 2))
    assert rec.stage == "retiming" and rec.planned["gates"]["limits"]["passed"] is True
    # a tip-frame pose: its move is the tip's (offset recovered from the planned waypoint)
    tip_p = rig.robot.telemetry()["p_t"] + quat_wxyz_to_mat(DOWN) @ np.array([0.0, 0.0, 0.136])
    rec = ex.execute(rig.decision([seg("tip", pose(tip_p + [0.0, 0.0, -0.04])),
                                   seg("tip", pose(tip_p + [0.0, 0.0, -0.12]))]))
    assert rec.status == "rejected" and rec.stage == "limits" and "max_translation_m" in rec.reason
    assert rec.failed_segment == 1 and "0.08" in rec.reason
    assert rig.unchanged(snap)
    _json_ok(rec)


class _FailingRobot:
    """Delegates to a MujocoRobot but reports a tracking failure on the first move."""

    def __init__(self, robot):
        self._r, self.name, self.calls = robot, "failing", 0

    def telemetry(self):
        return self._r.telemetry()

    def observe(self, cameras=()):
        return self._r.observe(cameras)

    def follow_joint_path(self, q_path, t):
        self.calls += 1
        out = self._r.follow_joint_path(q_path, t)
        return dataclasses.replace(out, ok=False, reason="tracking_error")

    def set_gripper(self, g):
        return self._r.set_gripper(g)


def test_feasible_tip_and_base_motion_executes_on_plan(rig):
    r = rig.robot
    tel0 = r.telemetry()
    target_tip = np.array([0.45, 0.05, 0.18])
    segs = [seg("tip", pose(target_tip, DOWN), phase="approach"),
            seg("base", disp([0.0, -0.05, -0.03]), gripper=0.04, phase="descend")]
    # retiming that cannot fit the velocity limits is rejected before anything moves
    snap = rig.snapshot()
    rec = Executor(r, rig.ctx, None, retiming=RetimingConfig(max_duration_s=0.5)).execute(rig.decision(segs))
    assert rec.status == "rejected" and rec.stage == "retiming" and rig.unchanged(snap)
    # a tracking failure stops at the first segment (the gripper is never commanded)
    fr = _FailingRobot(r)
    rec = Executor(fr, rig.ctx, None).execute(rig.decision(segs))
    assert rec.status == "failed" and rec.failed_segment == 0 and fr.calls == 1 and rec.moved
    assert rec.summary() == "tracking_error"
    assert len(rec.achieved) == 1 and "gripper" not in rec.achieved[0]
    _json_ok(rec)
    # back to a fresh observation and execute for real
    rig.observe()
    ex = Executor(r, rig.ctx, C.MotionLimits(max_translation_m=0.3, gripper_opening_m=(0.0, 0.085)))
    rec = ex.execute(rig.decision(segs))
    assert rec.status == "executed" and rec.moved and rec.reason == "ok", rec.reason
    assert rec.summary() == "ok"
    P = np.array([w["position_m"] for w in rec.planned["waypoints_flange_base"]])
    Qw = np.array([w["quaternion_wxyz"] for w in rec.planned["waypoints_flange_base"]])
    # the plan: the tip (declared fingertip, flange z down) at the target; then a base displacement
    assert np.allclose(np.abs(Qw[0]), DOWN, atol=1e-6)
    assert abs(P[0][2] - target_tip[2] - 0.136) < 0.02 and np.allclose(P[0][:2], target_tip[:2], atol=1e-6)
    np.testing.assert_allclose(P[1] - P[0], [0.0, -0.05, -0.03], atol=1e-6)
    assert len(rec.achieved) == 2
    for k, a in enumerate(rec.achieved):
        assert a["pos_error_to_plan_m"] < 0.005 and a["rot_error_to_plan_rad"] < 0.05
        np.testing.assert_allclose(a["p_flange_base"], P[k], atol=0.005)
    tel = r.telemetry()
    assert np.linalg.norm(tel["p_t"] - P[-1]) < 0.005 and np.linalg.norm(tel0["p_t"] - P[-1]) > 0.1
    # the gripper command ran at the end of segment 1
    g = rec.achieved[1]["gripper"]
    assert g["opening_cmd"] == pytest.approx(0.04) and abs(tel["opening"] - 0.04) < 0.003
    assert "gripper" not in rec.achieved[0]
    # retiming kept the joints within the FR3 velocity limits
    dur = rec.planned["durations_s"]
    assert len(dur) == 2 and all(t >= 0.15 for t in dur)
    assert max(a["move"]["max_joint_speed_ratio"] for a in rec.achieved) < 1.0
    out = _json_ok(rec)
    assert out["status"] == "executed" and out["telemetry_after"] is not None
    # the next decision must be bound to a new observation: the joints moved
    rec2 = ex.execute(rig.decision(segs))
    assert rec2.status == "rejected" and "stale telemetry" in rec2.reason


def test_bad_input_never_raises(rig):
    ex = Executor(rig.robot, rig.ctx, C.MotionLimits(max_translation_m=0.1))
    snap = rig.snapshot()
    nan_seg = dataclasses.replace(seg("base", disp([0.0, 0.0, 0.0])),
                                  target=C.Displacement((math.nan, 0.0, 0.0), None))
    done = C.DoneDecision(observation_id=rig.oid, body_id=rig.ctx.body_id, rationale="x", cited_evidence_ids=(),
                          previous_outcome=None, state_updates=(), release_assessment=None, expected_observation=None)
    for d in (None, "move please", done, rig.decision([nan_seg])):
        rec = ex.execute(d)
        assert rec.status == "rejected" and rec.reason and not rec.moved
        _json_ok(rec)
    assert rig.unchanged(snap)


# ------------------------------------------------ the certified path is what runs
class _Recorder:
    """Delegates to a MujocoRobot, recording every tracked joint path."""

    def __init__(self, robot):
        self._r, self.name, self.moves = robot, "recorder", []

    def telemetry(self):
        return self._r.telemetry()

    def observe(self, cameras=()):
        return self._r.observe(cameras)

    def follow_joint_path(self, q_path, t):
        out = self._r.follow_joint_path(q_path, t, record=True)
        self.moves.append((np.asarray(q_path), np.asarray(t), out))
        return out

    def set_gripper(self, g):
        return self._r.set_gripper(g)


def _polyline_distance(q, knots) -> float:
    """Largest distance (rad, 2-norm) of the rows of q to the joint-space
    polyline through ``knots``."""
    a, b = knots[:-1], knots[1:]
    d = b - a
    worst = 0.0
    for x in q:
        t = np.clip(np.einsum("ij,ij->i", x[None] - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-18), 0, 1)
        worst = max(worst, float(np.min(np.linalg.norm(a + t[:, None] * d - x[None], axis=1))))
    return worst


#: stated tolerance of the executed joints to the certified path (rad)
TRACK_TOL_RAD = 0.02


def test_executed_joints_stay_on_the_certified_path(rig):
    target_tip = np.array([0.45, 0.05, 0.18])
    motions = [[seg("tip", pose(target_tip, DOWN), phase="approach")],
               [seg("base", disp([0.0, -0.05, -0.03])), seg("flange", disp([0.0, 0.0, 0.0], [0.0, 0.0, 0.4]))]]
    for segs in motions:
        rig.observe()
        rec_robot = _Recorder(rig.robot)
        rec = Executor(rec_robot, rig.ctx, None).execute(rig.decision(segs))
        assert rec.status == "executed", rec.reason
        cp = rec.planned["certified_path"]
        q_cert, owner = np.asarray(cp["q"]), np.asarray(cp["segment"])
        assert q_cert.shape[0] == cp["n_samples"] >= len(segs)
        assert len(rec_robot.moves) == len(segs)
        q_start = np.asarray(cp["q_start"])
        for k, (knots, t, out) in enumerate(rec_robot.moves):
            # the robot was handed exactly the certified samples of segment k
            np.testing.assert_array_equal(knots[1:], q_cert[owner == k])
            prev = q_start if k == 0 else q_cert[owner == k - 1][-1]
            assert np.max(np.abs(knots[0] - prev)) < 0.01
            # and the joints recorded at every physics step stayed on that path
            assert out.q_trace.shape[0] > 10
            dev = _polyline_distance(out.q_trace, knots)
            assert dev < TRACK_TOL_RAD, (k, dev)
            assert np.max(np.abs(out.q - knots[-1])) < 0.01
            assert out.max_joint_speed_ratio < 1.0


def test_the_certified_branch_runs_not_the_dls_one(rig):
    """The FR3 is redundant: DLS (sim.control.solve_tip_ik) seeded on another
    elbow swivel converges to another joint solution of the same flange pose.
    The executor runs the certified (LM, seeded at the measured joints) one."""
    from knowbody_jax.sim import control

    r = rig.robot
    tel = r.telemetry()
    p_goal = tel["p_t"] + np.array([0.05, 0.04, -0.06])
    R_goal = tel["R_t"]
    swivel = np.array([0.7, 0.0, -0.8, 0.0, 0.3, 0.0, 0.0])
    q_dls, ep, er = control.solve_tip_ik(r.chain, tel["q"] + swivel, R_goal, p_goal, "flange")
    assert ep < 1e-3 and er < 1e-2
    rec_robot = _Recorder(r)
    rec = Executor(rec_robot, rig.ctx, None).execute(
        rig.decision([seg("base", pose(p_goal, mat_to_quat(R_goal)))]))
    assert rec.status == "executed", rec.reason
    q_cert_end = np.asarray(rec.planned["certified_path"]["q"])[-1]
    q_exec = r.telemetry()["q"]
    assert np.max(np.abs(q_cert_end - q_dls)) > 0.2  # a different branch of the same pose
    assert np.max(np.abs(q_exec - q_cert_end)) < 0.01
    assert np.max(np.abs(q_exec - q_dls)) > 0.2
    knots, _, out = rec_robot.moves[0]
    assert _polyline_distance(out.q_trace, knots) < TRACK_TOL_RAD


def test_table_contact_is_rejected_by_gates_s_and_nothing_moves(rig):
    ex = Executor(rig.robot, rig.ctx, None)
    snap = rig.snapshot()
    for s in (seg("tip", pose([0.45, 0.0, -0.04], DOWN)),      # fingertips 4 cm into the table
              seg("base", pose([0.45, 0.0, -0.02], DOWN))):    # the flange below the table top
        rec = ex.execute(rig.decision([s]))
        res = rec.planned["gates"]["feasibility"]["result"]
        assert rec.status == "rejected" and rec.stage == "feasibility", rec.reason
        assert res["first_failed_stage"] == "scene contact" and "scene contact" in rec.reason
        assert res["path_feasible"] is False and rec.moved is False and rec.achieved == []
        assert rig.unchanged(snap)
    # a feasible motion is reported clear of the declared table
    resp = rig.ctx.motion_feasibility({"observation_id": rig.oid, "body_id": rig.ctx.body_id,
                                       "segments": [seg("tip", pose([0.45, 0.0, 0.05], DOWN)).to_json()]})
    assert resp["status"] == "supported" and resp["result"]["path_feasible"], resp["limitations"]
    assert resp["result"]["declared_scene_clearance"] == "supported"
    assert resp["result"]["scene_clearance"] == "unknown"  # undeclared objects stay unknown
    assert len(resp["result"]["q_end"]) == 7 and resp["result"]["n_samples"] >= 1 and "q_path" not in resp["result"]


def test_request_bounds_are_checked_before_any_work(store, rig):
    import time

    from knowbody_jax import feasibility as feas

    req = lambda ctx, segs: {"observation_id": rig.oid, "body_id": ctx.body_id,  # noqa: E731
                             "segments": [s.to_json() for s in segs]}
    import tracemalloc

    tracemalloc.start()
    t0 = time.perf_counter()
    resp = rig.ctx.motion_feasibility(req(rig.ctx, [seg("base", pose([1e6, 0.0, 0.3]))]))
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert resp["status"] == "invalid" and "declared workspace" in resp["limitations"][0]
    assert dt < 1.0, dt  # main: 32 s and 1.45 GB subdividing 1.6 million pieces
    assert peak < 20e6, peak  # bytes allocated at the peak (NumPy arrays included)
    # a segment inside the workspace but over the piece limit: rejected by count,
    # before any compile of this (new) config
    cfg = feas.FeasibilityConfig(max_samples=2, max_translation=0.005)
    ctx = Q.QueryContext(store, rig.episode, feasibility_config=cfg)
    t0 = time.perf_counter()
    resp = ctx.motion_feasibility(req(ctx, [seg("base", disp([0.4, 0.4, -0.4]))]))
    dt = time.perf_counter() - t0
    assert resp["status"] == "invalid" and "pieces" in resp["limitations"][0], resp["limitations"]
    assert dt < 1.0, dt
