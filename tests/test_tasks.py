"""Simulated task scenes, randomized resets, success from simulator state,
ink and digit scoring, Cartesian motion and the off-task trajectory."""

import knowbody_jax  # noqa: F401

import math

import mujoco
import numpy as np
import pytest

from knowbody_jax.kinematics import FR3_READY
from knowbody_jax.sim import control, tasks
from knowbody_jax.sim.assets import load_model
from knowbody_jax.sim.tasks import (
    DIGIT_THRESHOLD,
    TASKS,
    InkTracker,
    digit_score,
    paper_to_world,
    set_free_pose,
    template_points,
)

PRIMITIVE = {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
             int(mujoco.mjtGeom.mjGEOM_PLANE)}


@pytest.fixture(scope="module")
def models():
    return {name: t.load_model() for name, t in TASKS.items()}


def _colliding(model):
    return np.flatnonzero((model.geom_contype != 0) | (model.geom_conaffinity != 0))


@pytest.mark.parametrize("scene", [t.scene for t in TASKS.values()] + [tasks.PUSH_MJX_SCENE])
def test_scene_compiles_with_ready_keyframe_and_primitive_colliders(scene):
    m = load_model(scene)
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "ready")
    assert key >= 0 and m.opt.timestep == pytest.approx(0.002)
    # the keyframe covers every free joint (arm 7 + fingers 2 + 7 per free body)
    n_free = int(np.sum(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE))
    assert m.nq == 9 + 7 * n_free and m.key_qpos.shape[1] == m.nq
    np.testing.assert_allclose(m.key_qpos[key, :7], FR3_READY, atol=1e-8)
    bad = [m.geom(g).name for g in _colliding(m) if int(m.geom_type[g]) not in PRIMITIVE]
    assert not bad, f"non-primitive colliding geoms in {scene}: {bad}"


def test_push_mjx_scene_is_mjx_ready_with_few_contacts():
    from knowbody_jax.sim.mjx_util import put_data, put_model

    m = load_model(tasks.PUSH_MJX_SCENE)
    names = {m.geom(g).name for g in _colliding(m)}
    assert names == {"pad_left", "pad_right", "object", "table"}
    mx = put_model(m)
    assert mx.nq == m.nq
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    dx = put_data(m, d)
    contact = dx._impl.contact if hasattr(dx, "_impl") else dx.contact
    assert contact.dist.shape[0] <= 32  # pads-object, pads-table, object-table only
    # physically stable: the object rests where the keyframe puts it
    mujoco.mj_forward(m, d)
    p0 = d.body("object").xpos.copy()
    _settle(m, d, 200)
    assert np.linalg.norm(d.body("object").xpos - p0) < 1e-3
    assert np.linalg.norm(d.qvel) < 1e-3


@pytest.mark.parametrize("name", list(TASKS))
def test_reset_randomizes_within_region_settles_and_is_seeded(name, models):
    task, m = TASKS[name], models[name]
    d = mujoco.MjData(m)
    poses = []
    for seed in (0, 1, 0):
        info = task.reset(m, d, np.random.default_rng(seed))
        assert info["settled"], info["max_speed"]
        objs = info["initial_poses"]["objects"]
        assert info["initial_poses"]["privileged"] is True
        ps = {k: np.array(v["p"]) for k, v in objs.items() if "p" in v}
        for k, p in ps.items():
            assert task.region.contains(p, margin=0.01), (name, k, p)
            assert -0.005 < p[2] < 0.1, (name, k, p)
        poses.append(ps)
        ok, _ = task.success(m, d, info)
        assert not ok, f"{name} succeeds right after reset"
    for k in poses[0]:
        assert np.linalg.norm(poses[0][k][:2] - poses[1][k][:2]) > 0.01, (name, k)  # seeds differ
        np.testing.assert_allclose(poses[0][k], poses[2][k], atol=1e-9)  # same seed, same scene
    if name == "pour":  # the water starts (and stays) in the source
        assert objs["water"]["in_source"] == 30 and objs["water"]["in_target"] == 0


def _settle(m, d, n=150):
    mujoco.mj_forward(m, d)
    for _ in range(n):
        mujoco.mj_step(m, d)


def test_bread_in_basket_succeeds_only_inside(models):
    task, m = TASKS["bread_basket"], models["bread_basket"]
    d = mujoco.MjData(m)
    task.reset(m, d, 3)
    inner = task.privileged_poses(m, d)["objects"]["basket"]["inner"]
    c = np.array(inner["p"])
    floor = c[2] - inner["half_size"][2]
    yaw = task.privileged_poses(m, d)["objects"]["basket"]["yaw"]
    set_free_pose(m, d, "bread", [c[0], c[1], floor + 0.027], tasks.yaw_quat(yaw))
    _settle(m, d)
    ok, det = task.success(m, d)
    assert ok and det["inside"] and det["at_rest"] and not det["held"], det
    # on the table next to the basket: not a success
    R = np.array(inner["R"])
    out = c + R @ np.array([0.0, inner["half_size"][1] + 0.1, 0.0])
    set_free_pose(m, d, "bread", [out[0], out[1], 0.026], tasks.yaw_quat(yaw))
    _settle(m, d)
    assert not task.success(m, d)[0]


def test_duck_in_box_and_apple_on_paper_succeed(models):
    duck, m = TASKS["duck_box"], models["duck_box"]
    d = mujoco.MjData(m)
    duck.reset(m, d, 5)
    b = duck.privileged_poses(m, d)["objects"]["paper_box"]["inner"]
    set_free_pose(m, d, "duck", [b["p"][0], b["p"][1], 0.006], [1, 0, 0, 0])
    _settle(m, d)
    assert duck.success(m, d)[0]

    apple, m = TASKS["push_apple"], models["push_apple"]
    d = mujoco.MjData(m)
    apple.reset(m, d, 5)
    paper = apple.privileged_poses(m, d)["objects"]["paper_region"]
    R, half = np.array(paper["R"]), paper["half_size"]
    for (u, v), want in (((0.6, -0.6), True), ((1.3, 0.0), False)):
        p = np.array(paper["p"]) + R @ np.array([u * half[0], v * half[1], 0.0])
        set_free_pose(m, d, "apple", [p[0], p[1], 0.0402], [1, 0, 0, 0])
        _settle(m, d)
        ok, det = apple.success(m, d)
        assert ok == want, det
    # lifted above the paper: not a push success
    p = np.array(paper["p"])
    set_free_pose(m, d, "apple", [p[0], p[1], 0.2], [1, 0, 0, 0])
    mujoco.mj_forward(m, d)
    assert not apple.success(m, d)[0]


def test_pour_succeeds_with_half_the_water_in_the_target(models):
    task, m = TASKS["pour"], models["pour"]
    d = mujoco.MjData(m)
    task.reset(m, d, 2)
    inner = task.privileged_poses(m, d)["objects"]["bottle_dst"]["inner"]
    c, R = np.array(inner["p"]), np.array(inner["R"])
    floor = c[2] - inner["half_size"][2]
    grid = (np.arange(4) - 1.5) * 0.014

    def teleport(n):
        task.reset(m, d, 2, settle_steps=0)
        k = 0
        for z in (0.007, 0.02):
            for gx in grid:
                for gy in grid:
                    if k < n:
                        p = c + R @ np.array([gx, gy, 0.0])
                        set_free_pose(m, d, f"water{k:02d}", [p[0], p[1], floor + z], [1, 0, 0, 0])
                        k += 1
        _settle(m, d, 200)
        return task.success(m, d)

    ok, det = teleport(15)
    assert ok and det["in_target"] == 15 and det["fraction"] == pytest.approx(0.5), det
    ok, det = teleport(14)
    assert not ok and det["in_target"] == 14, det


def _write_by_teleport(m, d, ink, strokes, lift=0.0):
    """Move the upright marker so its tip follows ``strokes`` (paper frame),
    updating the tracker; between strokes the tip is lifted 2 cm."""
    tip_below = 0.065  # marker_tip is 0.065 m below the marker's centre
    for s in strokes:
        for w in paper_to_world(m, d, s):
            set_free_pose(m, d, "marker", w + np.array([0.0, 0.0, tip_below + lift]), [1, 0, 0, 0])
            mujoco.mj_forward(m, d)
            ink.update(m, d)
        set_free_pose(m, d, "marker", w + np.array([0.0, 0.0, tip_below + 0.02]), [1, 0, 0, 0])
        mujoco.mj_forward(m, d)
        ink.update(m, d)


def test_ink_only_where_the_tip_touches_the_paper(models):
    task, m = TASKS["marker_write"], models["marker_write"]
    d = mujoco.MjData(m)
    info = task.reset(m, d, 0)
    ink = info["ink"]
    assert len(ink.points) == 0 and not task.success(m, d, info)[0]
    line = [np.stack([np.zeros(20), np.linspace(-0.02, 0.02, 20)], axis=1)]
    _write_by_teleport(m, d, ink, line, lift=0.01)  # 1 cm above the paper: no ink
    assert len(ink.points) == 0
    _write_by_teleport(m, d, ink, line, lift=0.0015)  # within 2 mm: ink
    assert len(ink.points) == 20 and len(ink.strokes) == 1
    # touching the table beside the sheet leaves no ink
    half = task.privileged_poses(m, d)["objects"]["paper"]["half_size"]
    off = [np.array([[half[0] + 0.02, 0.0], [half[0] + 0.03, 0.0]])]
    # paper_to_world extrapolates the paper plane beyond its edge (table level)
    _write_by_teleport(m, d, ink, off, lift=0.0)
    assert len(ink.points) == 20
    _write_by_teleport(m, d, ink, line, lift=0.0)  # a second stroke
    assert len(ink.strokes) == 2


@pytest.mark.parametrize("digit", ["1", "7"])
def test_marker_success_needs_the_right_digit(models, digit):
    task, m = TASKS["marker_write"], models["marker_write"]
    d = mujoco.MjData(m)
    info = task.reset(m, d, 1)
    info["digit"] = digit
    other = "7" if digit == "1" else "1"
    _write_by_teleport(m, d, info["ink"], template_points(other, 0.05, (0.01, 0.0), 0.002))
    assert not task.success(m, d, info)[0]
    info["ink"].reset()
    _write_by_teleport(m, d, info["ink"], template_points(digit, 0.05, (0.01, 0.0), 0.002))
    ok, det = task.success(m, d, info)
    assert ok and det["score"] <= DIGIT_THRESHOLD, det


def test_digit_score_separates_digits_and_rejects_bad_traces():
    rng = np.random.default_rng(0)
    digits = ["0", "1", "2", "3", "4", "7"]
    for d in digits:
        h = rng.uniform(0.03, 0.08)
        strokes = [s + rng.normal(0, 0.015 * h, s.shape) for s in template_points(d, h, rng.uniform(-0.05, 0.05, 2))]
        for t in digits:
            res = digit_score(strokes, t)
            assert res.passed == (t == d), (d, t, res.score)
    seven = template_points("7", 0.05)[0]
    rot = seven @ np.array([[0.0, 1.0], [-1.0, 0.0]])  # turned 90 degrees on the paper
    assert not digit_score([rot], "7").passed
    assert digit_score(seven[:5], "7").reason == "too_few_points"
    assert digit_score(seven * 0.1, "7").reason == "too_small"
    assert digit_score(seven, "X").reason == "unknown_digit"
    assert digit_score(np.full((30, 2), np.nan), "7").reason == "too_few_points"
    assert not digit_score(InkTracker(), "7").passed


@pytest.fixture(scope="module")
def bread():
    m = TASKS["bread_basket"].load_model()
    return m, control.chain_for(m)


def test_move_tip_to_reaches_targets_within_5mm(bread):
    m, chain = bread
    d = mujoco.MjData(m)
    TASKS["bread_basket"].reset(m, d, 0)
    R_down = np.diag([1.0, -1.0, -1.0])
    targets = [([0.45, 0.12, 0.25], R_down), ([0.55, -0.1, 0.12], tasks.rot_z(0.5) @ R_down)]
    for p, R in targets:
        res = control.move_tip_to(m, d, chain, p, R)
        R_meas, p_meas = d.site("tcp").xmat.reshape(3, 3), d.site("tcp").xpos
        assert res.ok and res.reason == "ok"
        assert np.linalg.norm(p_meas - np.array(p)) < 0.005
        assert math.acos(np.clip((np.trace(R_meas.T @ R) - 1) / 2, -1, 1)) < 0.02
    # a held-tool tip: the point 0.05 m beyond the tcp along its z axis
    off = np.array([0.0, 0.0, 0.05])
    res = control.move_tip_to(m, d, chain, [0.5, 0.0, 0.08], None, tip_offset=off)
    tip = d.site("tcp").xpos + d.site("tcp").xmat.reshape(3, 3) @ off
    assert res.ok and np.linalg.norm(tip - np.array([0.5, 0.0, 0.08])) < 0.005
    # out of reach: rejected, nothing moves
    q0 = d.qpos.copy()
    res = control.move_tip_to(m, d, chain, [1.5, 0.0, 0.3], R_down)
    assert not res.ok and res.reason == "ik_unreachable" and res.steps == 0
    np.testing.assert_array_equal(d.qpos, q0)


def test_gripper_closes_on_bread_and_opens(bread):
    m, chain = bread
    d = mujoco.MjData(m)
    TASKS["bread_basket"].reset(m, d, 0)
    g = control.set_gripper(m, d, 0.0)
    assert g["opening"] < 0.003 and not g["blocked"]  # nothing between the fingers
    g = control.set_gripper(m, d, 0.085)
    assert g["opening"] == pytest.approx(0.085, abs=0.003)


def test_offtask_trajectory_excites_three_axes_and_places_the_bread(bread):
    from knowbody_jax.sim.render import Renderer

    m, chain = bread
    d = mujoco.MjData(m)
    with Renderer(m, 64, 36) as r:
        traj = control.record_offtask_trajectory(m, d, r, np.random.default_rng(7), chain=chain)
    moves = [t for t in traj if t.req["kind"] == "move"]
    assert 20 <= len(moves) <= 40 and len(traj) >= 20
    assert [t.req["phase"] for t in traj if t.req["kind"] == "gripper"] == ["grasp", "release"]
    grasp = next(t for t in traj if t.req["phase"] == "grasp")
    assert grasp.ach["holding"] and grasp.ach["blocked"]
    D = np.stack([t.ach["d_ee"] for t in traj])
    sv = np.linalg.svd(D, compute_uv=False)
    assert sv.shape == (3,) and sv.min() > 0.02, sv  # full 3-D excitation
    for a, b in zip(traj[:-1], traj[1:]):
        assert a.obs_after is b.obs_before
    for t in moves:
        o, o1 = t.obs_before, t.obs_after
        np.testing.assert_allclose(t.ach["d_ee"], o["R_t"].T @ (o1["p_t"] - o["p_t"]), atol=1e-12)
        assert o["rgb"].shape == (36, 64, 3) and np.all(np.isfinite(o["depth"]))
        assert t.ach["ok"], (t.req["phase"], t.ach["reason"], t.ach["tip_error"])
        if t.req["phase"] != "orient":  # small, mostly translational moves
            assert np.linalg.norm(t.ach["d_ee"]) < 0.08 and t.ach["rot_angle"] < 0.02
            # requested vs achieved: within 5 mm
            assert np.linalg.norm(t.req["d_base"] - t.ach["d_base"]) < 0.005
    assert TASKS["bread_basket"].success(m, d)[0]
    # deterministic per seed (no renderer: telemetry only)
    again = control.record_offtask_trajectory(m, d, None, np.random.default_rng(7), chain=chain)
    np.testing.assert_allclose(np.stack([t.ach["d_ee"] for t in again]), D, atol=1e-9)
