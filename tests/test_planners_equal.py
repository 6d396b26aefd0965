"""Planners on equal footing (issue 15): every body constant a skill or a
planner uses comes from the body it holds (``skills.base.SkillBody``);
native computes its own flange targets from the datasheet body and asks no
body query; knowbody asks ``image_direction`` for the wrist-guided duck
step; a 180-degree-rolled wrist camera misleads the datasheet conversion
and not a body that knows the mount."""

import knowbody_jax  # noqa: F401

import dataclasses
import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from knowbody_jax.harness import perception
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.harness.scripted import MODES, ScriptedPlanner
from knowbody_jax.harness.skills.base import Feedback, Round, SkillBody, Step, down_quat, quat_to_mat
from knowbody_jax.harness.skills.duck import DuckSkill, wrist_centring
from knowbody_jax.harness.skills.push import PushSkill

SKILLS_DIR = Path(__file__).resolve().parents[1] / "knowbody_jax" / "harness" / "skills"


def _longer(body: SkillBody, dz: float, axis=(0.0, 0.0, 1.0)) -> SkillBody:
    r = [tuple(np.asarray(x) + dz * np.asarray(axis)) for x in body.fingertip_r_flange_m]
    return dataclasses.replace(body, fingertip_r_flange_m=tuple(r), provenance="test: longer fingertip")


def _rotated_hand(body: SkillBody, angle: float) -> SkillBody:
    c, s = math.cos(angle), math.sin(angle)
    a = np.asarray(body.closing_axis_flange)
    return dataclasses.replace(body, closing_axis_flange=(c * a[0] - s * a[1], s * a[0] + c * a[1], a[2]))


def test_modes_are_knowbody_native_oracle():
    assert MODES == ("knowbody", "native", "oracle")
    with pytest.raises(ValueError, match="mode must be one of"):
        ScriptedPlanner(DuckSkill(), mode="naive")


def test_a_10mm_longer_fingertip_moves_the_native_flange_targets_by_10mm():
    ds = SkillBody.datasheet()
    long = _longer(ds, 0.010)
    R = quat_to_mat(down_quat(-0.25 * math.pi))
    rnd = Round("motion", (Step("approach", (0.5, 0.0, 0.2), None, ds.stroke_open_m),
                           Step("descend", (0.5, 0.0, 0.1), None, None),
                           Step("grasp", (0.5, 0.0, 0.1), None, ds.stroke_closed_m),
                           Step("lift", (0.5, 0.0, 0.2), None, None)))
    out = {}
    for name, body in (("datasheet", ds), ("long", long)):
        pl = ScriptedPlanner(DuckSkill(), mode="native")
        pl.set_body(body)
        pl.set_feedback(Feedback(sensed={"flange": {"R_base_flange": R.tolist(), "p_base_flange": [0.5, 0, 0.4],
                                                    "opening_m": ds.stroke_closed_m}}))
        targets, why = pl.flange_targets(rnd)
        assert targets is not None, why
        out[name] = np.stack(targets)
    # the flange stays 10 mm farther back along the tool axis (pointing down): 10 mm higher
    np.testing.assert_allclose(out["long"] - out["datasheet"], np.tile([0.0, 0.0, 0.010], (4, 1)), atol=1e-9)
    # the opening in effect: the open fingertip is 14 mm shorter (datasheet retraction) until the grasp closes
    assert out["datasheet"][1, 2] < out["datasheet"][3, 2] - 0.1 + 1e-9


def test_the_wrist_guided_step_uses_the_bodys_fingertip():
    """The skill's pixel below the fingertips (its wrist-guided step) is
    predicted from the body's fingertip: 10 mm longer along the tool axis
    keeps the pixel straight below (the tip is 10 mm lower); 10 mm sideways
    moves the pixel and the correction by 10 mm."""
    ds = SkillBody.datasheet()
    R = quat_to_mat(down_quat(-0.25 * math.pi))
    sensed = {"objects": {"duck": {"wrist": {"px": [150.0, 120.0], "depth_m": 0.3}}},
              "flange": {"R_base_flange": R.tolist(), "p_base_flange": [0.5, 0.0, 0.4], "opening_m": 0.0}}
    g0, d0 = wrist_centring(sensed, "duck", ds, max_step_m=1.0)
    g1, d1 = wrist_centring(sensed, "duck", _longer(ds, 0.010), max_step_m=1.0)
    assert g0.origin_m[2] - g1.origin_m[2] == pytest.approx(0.010, abs=1e-9)  # the tip is 10 mm lower
    np.testing.assert_allclose(d0, d1, atol=1e-9)
    g2, d2 = wrist_centring(sensed, "duck", _longer(ds, 0.010, (1.0, 0.0, 0.0)), max_step_m=1.0)
    assert g2.target_px != g0.target_px
    side = R @ np.array([0.010, 0.0, 0.0])
    # the flange moves 10 mm less that way (within 0.5 mm: both pixels are back-projected at the object depth)
    np.testing.assert_allclose(d2 - d0, -side, atol=5e-4)
    # a wrist image of another size than the body's intrinsics: a reason, not a correction in the wrong pixels
    W, H = ds.wrist_intrinsics[4:6]
    odd = {**sensed, "objects": {"duck": {"wrist": {"px": [150.0, 120.0], "depth_m": 0.3, "image_size": [2 * W, H]}}}}
    why = wrist_centring(odd, "duck", ds, max_step_m=1.0)
    assert isinstance(why, str) and f"{2 * W}x{H}" in why
    same = {**sensed, "objects": {"duck": {"wrist": {"px": [150.0, 120.0], "depth_m": 0.3, "image_size": [W, H]}}}}
    np.testing.assert_allclose(wrist_centring(same, "duck", ds, max_step_m=1.0)[1], d0, atol=0)


def test_skills_read_the_closing_axis_from_their_body():
    """A hand mounted 20 deg further round the flange z: the duck's grasp
    yaw turns by +20 deg (mod pi; with the tool axis down, the flange z points
    down, so the flange turns back the same way about the base z) and the
    push's pusher orientation changes."""
    ds = SkillBody.datasheet()
    turned = _rotated_hand(ds, math.radians(20.0))
    assert math.degrees(ds.hand_yaw) == pytest.approx(-45.0, abs=1e-6)
    assert math.degrees(turned.hand_yaw) == pytest.approx(-25.0, abs=1e-6)
    scene = {"objects": {"duck": {"body_centre": [0.5, 0.0, 0.03], "body_radius": 0.032,
                                  "head_centre": [0.52, 0.0, 0.08], "head_radius": 0.02, "yaw": 0.0},
                         "paper_box": {"inner": {"p": [0.5, 0.3, 0.04], "R": np.eye(3).tolist(),
                                                 "half_size": [0.07, 0.07, 0.035]}}}}
    yaws = {}
    for name, body in (("ds", ds), ("turned", turned)):
        sk = DuckSkill()
        sk.reset(scene, {}, body=body)
        rnd = sk.next_round(Feedback(sensed=scene))
        R = quat_to_mat(rnd.steps[0].quaternion_wxyz)
        closing = R @ np.asarray(body.closing_axis_flange)
        assert abs(closing[1]) == pytest.approx(1.0, abs=1e-6)  # across the body -> head axis (base x)
        yaws[name] = math.atan2(R[1, 0], R[0, 0])
    d = (yaws["turned"] - yaws["ds"] + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    assert math.degrees(d) == pytest.approx(20.0, abs=1e-6)
    push_scene = {"objects": {"apple": {"p": [0.5, 0.0, 0.04], "radius": 0.04},
                              "paper_region": {"p": [0.5, 0.2, 0.0], "R": np.eye(3).tolist(),
                                               "half_size": [0.075, 0.105, 0.0005]}}}
    qs = []
    for body in (ds, turned):
        sk = PushSkill()
        sk.reset(push_scene, {}, body=body)
        qs.append(quat_to_mat(sk.next_round(Feedback(sensed=push_scene)).steps[0].quaternion_wxyz))
    assert not np.allclose(qs[0], qs[1])


def test_no_skill_module_keeps_a_literal_body_constant():
    forbidden = [r"declared\.GRIPPER", r"_HAND_YAW", r"_CLOSING_AXIS_AT_YAW0", r"_READY_YAW", r"_READY_TIP_GUESS",
                 r"-0\.25 \* math\.pi", r"GRIPPER_(OPEN|CLOSED) ="]
    for f in ("duck.py", "push.py", "pour.py", "marker.py"):
        src = (SKILLS_DIR / f).read_text()
        for pat in forbidden:
            assert re.search(pat, src) is None, f"{f} keeps {pat}"


def _roll_wrist_camera(model, deg: float = 180.0) -> None:
    """The camera installed rolled about its optical axis (MuJoCo camera z)."""
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, model.cam_quat[cam].copy(), np.array([math.cos(math.radians(deg) / 2), 0.0, 0.0,
                                                                math.sin(math.radians(deg) / 2)]))
    model.cam_quat[cam] = q


def test_a_rolled_wrist_camera_misleads_the_datasheet_centring_not_the_true_mount():
    """Rendered scene: the fingertips hover 2 cm beside the duck; with the
    wrist camera rolled 180 deg, the datasheet-mount conversion (native)
    moves away from the duck, the true mount (what B estimates / the
    oracle holds) moves toward it."""
    from knowbody_jax.sim import control
    from knowbody_jax.sim.oracle import execute_round_oracle

    robot = MujocoRobot("duck_box", 2)
    try:
        m, d = robot.model, robot.data
        ds = SkillBody.datasheet()
        Rf0, pf0 = control.site_pose(m, d, "flange")
        duck = d.body("duck").xpos.copy()
        scene = perception.skill_scene("duck_box", perception.perceive(robot.observe(), "duck_box", "o0",
                                                                       wrist_mount=ds.wrist_mount()))
        top = max(scene["objects"]["duck"]["head_centre"][2] + 0.02, 0.09)
        hover = (duck[0] - 0.02, duck[1] + 0.01, top + 0.15)
        res = execute_round_oracle(m, d, robot.chain, Round("motion", (
            Step("approach", hover, down_quat(-0.25 * math.pi), 0.0),)))
        assert res.ok, res.reason
        _roll_wrist_camera(m)
        mujoco.mj_forward(m, d)
        # the truly mounted camera, from the rolled model (what a body that knows the mount holds)
        Rc, pc = control.site_pose(m, d, "flange")
        from knowbody_jax.sim.render import camera_pose

        Rcam, pcam = camera_pose(m, d, "wrist")
        true = dataclasses.replace(ds, R_flange_cam=Rc.T @ Rcam @ np.diag([1.0, -1.0, -1.0]),
                                   p_flange_cam=Rc.T @ (pcam - pc), provenance="test: true rolled mount")
        obs = robot.observe()
        tip = np.asarray(hover)
        to_duck = (duck - tip)[:2] / np.linalg.norm((duck - tip)[:2])
        moves = {}
        for name, body in (("native", ds), ("true", true)):
            sc = perception.skill_scene("duck_box", perception.perceive(obs, "duck_box", "o1",
                                                                        wrist_mount=body.wrist_mount()))
            got = wrist_centring(sc, "duck", body)
            assert not isinstance(got, str), (name, got)
            moves[name] = got[1][:2] / np.linalg.norm(got[1][:2])
        assert float(moves["true"] @ to_duck) > 0.7, moves
        assert float(moves["native"] @ to_duck) < 0.0, moves
    finally:
        robot.close()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from knowbody_jax.body.init import declared_body
    from knowbody_jax.store import Knowledge, Store

    s = Store.open(tmp_path_factory.mktemp("eq") / "store", create=True)
    s.registry.publish(declared_body(), Knowledge(), note="declared body (test)")
    yield s
    s.close()


def test_native_asks_no_body_query_and_knowbody_asks_image_direction(store):
    from knowbody_jax.harness.episode import run_episode
    from knowbody_jax.harness.planners import BODY_QUERY_TOOLS
    from knowbody_jax.harness.task_contracts import contract_for
    from knowbody_jax.harness.verifier import ScriptedVerifier

    names = {}
    for mode in ("native", "knowbody"):
        robot = MujocoRobot("duck_box", 3)
        ep = f"eq.{mode}"
        try:
            res = run_episode(store, robot, ScriptedPlanner(DuckSkill(), mode=mode), ScriptedVerifier(robot),
                              contract_for("duck_box"), episode_id=ep, with_images=False)
        finally:
            robot.close()
        assert res.success, (mode, res.reason)
        calls, frames = [], set()
        for rec in store.evidence.find(kind="decision", episode=ep):
            c = rec.content
            calls += [t["name"] for t in c["tool_calls"]]
            for sg in ((c.get("decision") or {}).get("plan") or {}).get("segments") or ():
                frames.add(sg["frame"])
        names[mode] = (calls, frames)
    nat_calls, nat_frames = names["native"]
    assert not set(nat_calls) & set(BODY_QUERY_TOOLS) and nat_frames == {"base"}
    kb_calls, kb_frames = names["knowbody"]
    assert "image_direction" in kb_calls and kb_frames == {"tip"}
