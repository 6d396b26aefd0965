"""Observation: ``observe`` with ``wait_s`` lets simulated time pass with the
pose held; ``observe_after`` stops a plan after its segment; ``measure_depth``
for the wrist and both table cameras against the simulator's landmarks; the
``visibility`` query (image bounds, behind the camera, finger occlusion,
unknown without the body component) and visibility-aware observation."""

import dataclasses
import itertools
import math

import mujoco
import numpy as np
import pytest

from knowbody_jax import queries as Q
from knowbody_jax.body import cameras as cams
from knowbody_jax.body import declared
from knowbody_jax.body.codec import observation_content
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness import contracts as C
from knowbody_jax.harness import visibility as VIS
from knowbody_jax.harness.executor import Executor
from knowbody_jax.harness.robot import MAX_WAIT_S, MujocoRobot
from knowbody_jax.sim.render import camera_pose
from knowbody_jax.sim.tasks import TASKS, set_free_pose
from knowbody_jax.store import Knowledge, Store

W, H = 320, 180
_ids = itertools.count()
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    s = Store.open(tmp_path_factory.mktemp("obsstore"), create=True)
    s.registry.publish(declared_body(TASKS["duck_box"].load_model(), W, H), Knowledge(), note="observation test")
    yield s
    s.close()


class Rig:
    """A duck_box robot, its episode, and observations with every camera's depth."""

    def __init__(self, store):
        self.robot = MujocoRobot("duck_box", 0, width=W, height=H)
        self.store = store
        self.episode = f"obs{next(_ids)}"
        store.registry.begin_episode(self.episode)
        self.ctx = Q.QueryContext(store, self.episode)
        self.n = 0

    def observe(self, cameras=("wrist", "left", "right")) -> str:
        oid = f"{self.episode}:o{self.n}"
        self.n += 1
        obs = self.robot.observe(cameras=cameras)
        depths = obs.pop("depths")
        tel = {k: v for k, v in obs.items() if k not in ("views", "rgb", "depth")}
        self.store.evidence.append("observation", observation_content(tel), episode_id=self.episode,
                                   observation_id=oid,
                                   arrays={f"{c}_depth": np.asarray(d, np.float32) for c, d in depths.items()})
        self.last = obs | {"depths": depths}
        return oid

    def call(self, name, **args):
        return self.ctx.call(name, args, observation_id=self.ctx.latest_observation().observation_id,
                             body_id=self.ctx.body_id)

    def close(self):
        self.robot.close()
        self.store.registry.end_episode(self.episode)


@pytest.fixture
def rig(store):
    r = Rig(store)
    yield r
    r.close()


def _shared(oid, body):
    return dict(observation_id=oid, body_id=body, rationale="test", cited_evidence_ids=(), previous_outcome=None,
                state_updates=(), release_assessment=None, expected_observation="a stationary view")


def _observe_decision(rig, wait_s):
    return C.ObserveDecision(**_shared(rig.ctx.latest_observation().observation_id, rig.ctx.body_id),
                             evidence_request=C.EvidenceRequest("did it settle?", ("yes", "no"), "the duck at rest",
                                                                "one stationary observation"), wait_s=wait_s)


# ------------------------------------------------------------------ wait_s
def test_observe_with_wait_advances_time_while_the_arm_holds(rig):
    r = rig.robot
    m, d = r.model, r.data
    rig.observe(cameras=())
    duck = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "duck")
    p0 = d.xpos[duck].copy()
    set_free_pose(m, d, "duck", p0 + [0.0, 0.0, 0.12], [1.0, 0.0, 0.0, 0.0])  # privileged: drop it from 12 cm
    mujoco.mj_forward(m, d)
    z_lifted = float(d.xpos[duck][2])
    q0, t0 = r.telemetry()["q"], float(d.time)
    ex = Executor(r, rig.ctx, None)
    rec = ex.observe(_observe_decision(rig, 0.6))
    assert rec.status == "executed", rec.reason
    w = rec.achieved[0]["wait"]
    assert w["ok"] and w["duration_s"] == pytest.approx(0.6, abs=float(m.opt.timestep))
    assert float(d.time) - t0 == pytest.approx(0.6, abs=float(m.opt.timestep))
    assert rec.telemetry_after["time_s"] - rec.telemetry_before["time_s"] == pytest.approx(0.6, abs=0.003)
    assert float(d.xpos[duck][2]) < z_lifted - 0.08  # the object kept moving: it fell
    assert float(np.max(np.abs(r.telemetry()["q"] - q0))) < 1e-3 and w["max_joint_drift_rad"] < 1e-3
    rec.to_json()
    # no wait, and a wait beyond the bound: nothing steps
    t1 = float(d.time)
    assert ex.observe(_observe_decision(rig, None)).status == "executed" and float(d.time) == t1
    bad = ex.observe(_observe_decision(rig, MAX_WAIT_S + 2.0))
    assert bad.status == "rejected" and bad.stage == "wait" and "invalid wait_s" in bad.reason
    assert float(d.time) == t1 and not bad.achieved
    assert not r.wait(-1.0).ok and not r.wait(math.nan).ok and float(d.time) == t1
    # the decision contract states the same bound, so such a decision is refused at parse already
    wait_schema = C.decision_schema()["$defs"]["observe_decision"]["properties"]["wait_s"]["oneOf"][0]
    assert wait_schema["maximum"] == MAX_WAIT_S


# ------------------------------------------------------------ observe_after
def test_observe_after_on_a_middle_segment_stops_there(rig):
    r = rig.robot
    rig.observe(cameras=())
    oid = rig.ctx.latest_observation().observation_id

    def seg(t, observe_after):
        return C.Segment("base", C.Displacement(tuple(t), None), None, "move", "moves", observe_after)

    segs = (seg([0.0, 0.0, -0.03], False), seg([0.0, 0.03, 0.0], True), seg([0.03, 0.0, 0.0], False))
    dec = C.MotionDecision(**_shared(oid, rig.ctx.body_id), plan=C.MotionPlan("p", oid, "test", segs),
                           evidence_request=None, reobserve_condition="after segment 1")
    p_start = r.telemetry()["p_t"].copy()
    rec = Executor(r, rig.ctx, None).execute(dec)
    assert rec.status == "executed" and rec.stopped_after == 1, rec.reason
    assert [s["status"] for s in rec.segments] == ["executed", "executed", "not_executed"]
    assert rec.segments[2]["reason"] == "observe_after" and len(rec.achieved) == 2
    assert rec.summary().startswith("stopped: observe_after at segment 1")
    cp = rec.planned["certified_path"]
    q_cert, owner = np.array(cp["q"]), np.array(cp["segment"])
    q_end1, q_end2 = q_cert[owner == 1][-1], q_cert[owner == 2][-1]
    q_now = r.telemetry()["q"]
    assert float(np.max(np.abs(q_now - q_end1))) < 0.01  # at segment 1's end ...
    assert float(np.max(np.abs(q_now - q_end2))) > 0.02  # ... not segment 2's
    np.testing.assert_allclose(r.telemetry()["p_t"] - p_start, [0.0, 0.03, -0.03], atol=0.005)
    assert rec.to_json()["segments"][2]["status"] == "not_executed"


# ------------------------------------------------------------ measure_depth
def _landmark_truth(m, d, cam, uv, name="landmark04"):
    """The true 3-D point on the landmark's top face along the pixel's ray
    (simulator camera pose, privileged) and whether it is on the landmark."""
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    top = float(d.geom_xpos[g][2] + m.geom_size[g][2])
    Rm, pc = camera_pose(m, d, cam)
    Rcv = Rm @ MJ_TO_CV
    f = 0.5 * H / math.tan(math.radians(float(m.cam_fovy[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)])) / 2)
    ray = Rcv @ np.array([(uv[0] - W / 2) / f, (uv[1] - H / 2) / f, 1.0])
    x = pc + ray * (top - pc[2]) / ray[2]
    local = d.geom_xmat[g].reshape(3, 3).T @ (x - d.geom_xpos[g])
    return x, bool(np.all(np.abs(local[:2]) <= m.geom_size[g][:2]))


def test_declared_table_cameras_match_the_scene():
    m = TASKS["duck_box"].load_model()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for c in ("left", "right"):
        R, p = declared.table_camera_extrinsics(c)
        Rm, pm = camera_pose(m, d, c)
        np.testing.assert_allclose(R, Rm @ MJ_TO_CV, atol=1e-6)
        np.testing.assert_allclose(p, pm, atol=1e-9)
        assert m.cam_fovy[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c)] == declared.CAMERA_FOVY_DEG[c]


def test_measure_depth_for_every_camera_is_within_its_stated_error(rig):
    r = rig.robot
    m, d = r.model, r.data
    rig.observe()
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "landmark04")
    for cam in ("wrist", "left", "right"):
        Rm, pc = camera_pose(m, d, cam)
        xc = (Rm @ MJ_TO_CV).T @ (d.geom_xpos[g] - pc)
        f = 0.5 * H / math.tan(math.radians(declared.CAMERA_FOVY_DEG[cam]) / 2)
        uv = np.floor([f * xc[0] / xc[2] + W / 2, f * xc[1] / xc[2] + H / 2]) + 0.5  # a pixel centre
        truth, on_landmark = _landmark_truth(m, d, cam, uv)
        assert on_landmark, cam
        resp = rig.call("measure_depth", camera_role=cam, pixel_uv=uv.tolist())
        assert resp["status"] == "supported", (cam, resp["limitations"])
        res, err = resp["result"], resp["error"]
        assert res["camera_role"] == cam and err["radius_m"] > 0
        e = float(np.linalg.norm(np.array(res["point_base_m"]) - truth))
        assert e <= err["radius_m"], (cam, e, err)
        assert e < 0.01 and err["radius_m"] < 0.05, (cam, e, err)  # and the error estimate is informative
        if cam != "wrist":
            assert "declared" in res["extrinsics"]
    # unknown: outside the image, a camera without depth, no depth at the pixel
    assert rig.call("measure_depth", camera_role="left", pixel_uv=[W + 5.0, 10.0])["status"] == "unknown"
    assert rig.call("measure_depth", camera_role="top", pixel_uv=[10.0, 10.0])["status"] == "unknown"
    rig.observe(cameras=("wrist",))
    r2 = rig.call("measure_depth", camera_role="right", pixel_uv=[10.0, 10.0])
    assert r2["status"] == "unknown" and "no depth image" in r2["limitations"][0]


# ---------------------------------------------------------------- visibility
def test_visibility_query_bounds_behind_fingers_and_unknown(rig):
    r = rig.robot
    m, d = r.model, r.data
    rig.observe()
    v = rig.ctx.view
    tel = r.telemetry()
    R_f, p_f = tel["R_t"], tel["p_t"]
    cam, _ = cams.camera_view(v, "wrist", R_f, p_f, W, H)
    Rm, pc = camera_pose(m, d, "wrist")
    np.testing.assert_allclose(cam.c, pc, atol=1e-6)  # C's mounting + telemetry = the simulator's camera
    np.testing.assert_allclose(cam.R, Rm @ MJ_TO_CV, atol=1e-6)

    def vis(point, **kw):
        resp = rig.call("visibility", point_base_m=list(map(float, point)), **kw)
        assert Q.validate_response(resp) == [], resp
        return resp

    front = cam.c + cam.R @ np.array([0.0, 0.0, 0.4])  # on the optical axis, 0.4 m ahead
    a = vis(front)
    assert a["status"] == "supported" and a["result"]["visible"] is True, a
    b = vis(cam.c - cam.R @ np.array([0.0, 0.0, 0.4]))
    assert b["status"] == "supported" and b["result"]["visible"] is False and "behind" in b["result"]["reason"]
    c = vis(cam.c + cam.R @ np.array([0.6, 0.0, 0.4]))  # 56 deg off-axis: outside the ~45 deg half-width
    assert c["status"] == "supported" and c["result"]["visible"] is False and "outside" in c["result"]["reason"]
    # a point behind a finger: on the line of sight through a finger's axis (a part of it in the image),
    # three times as far
    fingers, _ = cams.gripper_occluders(v, float(tel["opening"]))
    on_finger = [(n, p_f + R_f @ (fa + s * (fb - fa))) for n, fa, fb, _ in fingers for s in np.linspace(0, 1, 11)]
    name, x_f = next((n, x) for n, x in on_finger if cam.in_image(cam.project(x)[0]))
    behind = cam.c + 3.0 * (x_f - cam.c)
    o = vis(behind)
    assert o["status"] == "supported" and o["result"]["visible"] is False, o["result"]
    assert o["result"]["occluder"] == name, o["result"]["reason"]
    # the simulator agrees: the wrist depth at that pixel is the finger, far nearer than the point
    uv = o["result"]["pixel_uv"]
    depth = rig.last["depths"]["wrist"]
    assert float(depth[int(uv[1]), int(uv[0])]) < 0.5 * o["result"]["depth_m"]
    # at a proposed pose: moved 2 m up the point is beyond the depth range / out of view, still supported
    up = vis(front, p_base_flange=(p_f + [0.0, 0.0, 0.3]).tolist())
    assert up["status"] == "supported" and up["result"]["p_base_flange"][2] == pytest.approx(p_f[2] + 0.3)
    # unknown without the body component: no wrist mounting; an opening outside the gripper's stroke
    no_wrist = v.replace(meta=dataclasses.replace(v.meta, cameras={k: c_ for k, c_ in v.cameras.items()
                                                                   if k != "wrist"}))
    u = cams.wrist_visibility(no_wrist, front, R_f, p_f, 0.04)
    assert u["status"] == "unknown" and u["visible"] is None and "wrist" in u["reason"]
    u2 = vis(front, gripper_opening_m=0.3)
    assert u2["status"] == "unknown" and "stroke" in u2["limitations"][0]


def test_observation_visibility_items_and_effect_observable(rig):
    r = rig.robot
    m, d = r.model, r.data
    rig.observe()
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "landmark04")
    top = d.geom_xpos[g] + [0.0, 0.0, m.geom_size[g][2]]
    under_table = np.array([0.45, 0.0, -0.08])  # inside the table: every camera sees the table top first
    points, srcs = VIS.task_points(rig.ctx)
    points |= {"landmark": top.tolist(), "under_table": under_table.tolist(), "lost": None}
    items = VIS.observation_visibility(rig.ctx, points, source_ids=srcs)
    by = {(i["point"], i["camera"]): i for i in items}
    assert set(by) == {(p, c) for p in points for c in ("wrist", "left", "right")}
    for c in ("wrist", "left", "right"):
        assert by[("landmark", c)]["visible"] is True, by[("landmark", c)]
        assert by[("under_table", c)]["visible"] is False and "occluded" in by[("under_table", c)]["reason"]
        assert by[("lost", c)]["visible"] is None and by[("lost", c)]["p_base"] is None
    assert by[(VIS.TIP_POINT, "wrist")]["p_base"] is not None
    for it in items:
        assert set(it) == {"point", "camera", "visible", "reason", "p_base", "source_ids"}
        assert it["source_ids"][0] == rig.ctx.latest_observation().record_id
    # an occluded effect is unknown, never "no effect"
    hidden = VIS.effect_observable(items, "under_table")
    assert hidden["observable"] is False and hidden["status"] == "unknown"
    assert VIS.judge_effect(False, hidden) == "unknown"
    seen = VIS.effect_observable(items, "landmark")
    assert seen["observable"] and VIS.judge_effect(False, seen) == "no_effect" and VIS.judge_effect(True, seen) == "effect"
    assert VIS.effect_observable(items, "lost")["status"] == "unknown"
