"""Issue #14 roles: the two senses of image_direction (checked on a rendered
MuJoCo scene), the native / knowbody planner variants, the VLM reviewer and
the evidence assistant over a local OpenAI-compatible server."""

import itertools

import numpy as np
import pytest

from knowbody_jax import queries as Q
from knowbody_jax.body.codec import record_observation
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness import contracts as C
from knowbody_jax.harness.executor import Executor
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.sim.render import Intrinsics, camera_pose, project
from knowbody_jax.sim.tasks import TASKS
from knowbody_jax.store import Knowledge, Store

W, H = 320, 180
_ids = itertools.count()


# ------------------------------------------------------------ image_direction
@pytest.fixture(scope="module")
def store(tmp_path_factory):
    s = Store.open(tmp_path_factory.mktemp("rolestore"), create=True)
    s.registry.publish(declared_body(TASKS["duck_box"].load_model(), W, H), Knowledge(), note="roles test body")
    yield s
    s.close()


class _Rig:
    def __init__(self, store):
        self.robot = MujocoRobot("duck_box", 0, width=W, height=H)
        self.store = store
        self.episode = f"roles{next(_ids)}"
        store.registry.begin_episode(self.episode)
        self.ctx = Q.QueryContext(store, self.episode, validate_output="jsonschema")
        self.n = 0
        self.K = Intrinsics.from_model(self.robot.model, "wrist", W, H)

    def observe(self) -> dict:
        obs = self.robot.observe(cameras=())
        record_observation(self.store.evidence, self.episode, obs, f"{self.episode}:o{self.n}", store_images=False)
        self.n += 1
        return obs

    def req(self, **kw) -> dict:
        return {"observation_id": self.ctx.latest_observation().observation_id, "body_id": self.ctx.body_id, **kw}

    def landmark(self, obs, uv) -> np.ndarray:
        """The world point seen at pixel uv (the rendered depth, back-projected)."""
        u, v = uv
        Z = float(obs["depth"][int(v), int(u)])
        x, y = (u - self.K.cx) / self.K.fx * Z, (v - self.K.cy) / self.K.fy * Z
        R, c = camera_pose(self.robot.model, self.robot.data, "wrist")
        return R @ np.array([x, -y, -Z]) + c  # MuJoCo camera axes: x right, y up, z back

    def pixel_of(self, X) -> tuple[np.ndarray, float]:
        R, c = camera_pose(self.robot.model, self.robot.data, "wrist")
        uv, Z = project(np.asarray(X)[None], R, c, self.K)
        return np.asarray(uv)[0], float(np.asarray(Z)[0])

    def move(self, d_base, dist=0.03):
        oid = self.ctx.latest_observation().observation_id
        seg = C.Segment("base", C.Displacement(tuple(float(x) * dist for x in d_base), None), None, "move",
                        "the camera moves", False)
        dec = C.MotionDecision(
            observation_id=oid, body_id=self.ctx.body_id, rationale="test", cited_evidence_ids=(),
            previous_outcome=None, state_updates=(), release_assessment=None, expected_observation="moved",
            plan=C.MotionPlan("plan", oid, "test", (seg,)), evidence_request=None, reobserve_condition="after")
        rec = Executor(self.robot, self.ctx, None).execute(dec)
        assert rec.status == "executed", rec.reason


@pytest.fixture
def rig(store):
    r = _Rig(store)
    yield r
    r.robot.close()
    store.registry.end_episode(r.episode)


def _angle_deg(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


@pytest.mark.parametrize("uv", [(0.78 * W, 0.32 * H), (0.25 * W, 0.7 * H)])
def test_image_direction_toward_brings_the_seen_point_to_the_image_centre(rig, uv):
    """Rendered scene: the point seen at uv (depth-back-projected landmark);
    sense toward; move the flange 3 cm along the answer through the executor;
    re-render: the landmark's pixel is nearer the image centre (and the
    re-rendered depth there is the landmark's depth: the same surface)."""
    obs = rig.observe()
    X = rig.landmark(obs, uv)
    p0, _ = rig.pixel_of(X)
    assert np.allclose(p0, uv, atol=1.0)  # back-projection and projection agree
    r = rig.ctx.image_direction(rig.req(sense="toward", point_image=list(uv)))
    assert r["status"] == "supported", r["limitations"]
    res = r["result"]
    assert res["sense"] == "toward" and "toward" in res["meaning"]
    centre = np.array([W / 2, H / 2])
    assert _angle_deg(res["direction_image_px"], centre - np.array(uv)) < 1e-3
    rig.move(res["direction_base"])
    obs1 = rig.observe()
    p1, Z1 = rig.pixel_of(X)
    d0, d1 = np.linalg.norm(p0 - centre), np.linalg.norm(p1 - centre)
    assert d1 < d0 - 5.0, (p0, p1)
    assert abs(float(obs1["depth"][int(p1[1]), int(p1[0])]) - Z1) < 0.02
    # the content moved toward the centre (not merely sideways)
    assert _angle_deg(p1 - p0, centre - p0) < 35.0


def test_image_direction_move_content_moves_the_content_along_s(rig):
    obs = rig.observe()
    uv = (0.5 * W + 30.0, 0.5 * H - 10.0)
    X = rig.landmark(obs, uv)
    s = np.array([1.0, 0.0])  # image right
    r = rig.ctx.image_direction(rig.req(direction_image=s.tolist(), point_image=list(uv)))
    assert r["status"] == "supported" and r["result"]["sense"] == "move_content"
    d_move = np.asarray(r["result"]["direction_base"])
    toward = rig.ctx.image_direction(rig.req(sense="toward", point_image=[0.5 * W + 60.0, 0.5 * H]))
    # "see what is right of the image" and "move the content right" are opposite motions
    assert _angle_deg(d_move, toward["result"]["direction_base"]) > 120.0
    p0, _ = rig.pixel_of(X)
    rig.move(d_move)
    rig.observe()
    p1, _ = rig.pixel_of(X)
    assert np.linalg.norm(p1 - p0) > 5.0 and _angle_deg(p1 - p0, s) < 25.0, (p0, p1)


def test_image_direction_sense_needs_its_own_fields(rig):
    rig.observe()
    bad = [dict(sense="toward", direction_image=[1.0, 0.0], point_image=[10.0, 10.0]),  # ambiguous
           dict(sense="toward"),  # no point
           dict(sense="toward", point_image=[W / 2, H / 2]),  # already at the centre
           dict(point_image=[10.0, 10.0]),  # move_content without a direction
           dict(sense="towards", point_image=[10.0, 10.0])]  # not a sense
    for kw in bad:
        r = rig.ctx.image_direction(rig.req(**kw))
        assert r["status"] == "invalid" and r["limitations"], kw
