"""Assets, MJX batch stepping and CPU rendering."""

import knowbody_jax  # noqa: F401

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from knowbody_jax.sim.assets import AssetError, load_model
from knowbody_jax.sim.mjx_util import put_data, put_model, rollout
from knowbody_jax.sim.render import Renderer, camera_pose, project


@pytest.fixture(scope="module")
def model():
    return load_model()


def test_scene_has_the_named_parts(model):
    for j in [f"joint{i}" for i in range(1, 8)]:
        assert model.joint(j).type == mujoco.mjtJoint.mjJNT_HINGE
    for s in ("flange", "tcp", "left_tip", "right_tip"):
        model.site(s)
    for c in ("wrist", "left", "right"):
        model.camera(c)
    assert model.actuator("gripper").trntype == mujoco.mjtTrn.mjTRN_TENDON
    # only primitive collision geoms (MJX): no meshes, cylinders or ellipsoids that collide
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    bad = {mujoco.mjtGeom.mjGEOM_MESH, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_ELLIPSOID}
    assert not any(int(t) in {int(b) for b in bad} for t in model.geom_type[colliding])


def test_tcp_about_015_m_and_fingertip_depends_on_opening(model):
    d = mujoco.MjData(model)
    tips = []
    for opening in (0.0, 0.085):
        mujoco.mj_resetDataKeyframe(model, d, 0)
        d.ctrl[7] = opening
        for _ in range(600):
            mujoco.mj_step(model, d)
        f = d.site("flange")
        R = f.xmat.reshape(3, 3)
        tcp = R.T @ (d.site("tcp").xpos - f.xpos)
        tip = R.T @ (0.5 * (d.site("left_tip").xpos + d.site("right_tip").xpos) - f.xpos)
        gap = np.linalg.norm(d.site("left_tip").xpos - d.site("right_tip").xpos)
        tips.append((tcp, tip, gap))
    assert tips[0][0][2] == pytest.approx(0.15, abs=1e-6)
    assert tips[0][2] == pytest.approx(0.0, abs=2e-3) and tips[1][2] == pytest.approx(0.085, abs=2e-3)
    # the 2F-85 pads swing back by ~14 mm when fully open
    assert tips[0][1][2] - tips[1][1][2] == pytest.approx(0.014, abs=1e-3)


@pytest.mark.slow  # an MJX batch compile (tests/test_response_sim.py runs MJX in the default set)
def test_mjx_batch_of_8_holds_ready_pose(model):
    mx = put_model(model)
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    dx = put_data(model, d)
    B = 8
    # perturb the start of each world slightly; the position actuators must pull back
    noise = 0.02 * jax.random.normal(jax.random.key(0), (B, 7))
    qpos = jnp.broadcast_to(dx.qpos, (B, model.nq)).at[:, :7].add(noise)
    batch = jax.vmap(lambda q: dx.replace(qpos=q))(qpos)

    out = jax.jit(jax.vmap(lambda x: rollout(mx, x, 250)))(batch)
    q_ready = model.key_qpos[0, :7]
    err = np.abs(np.asarray(out.qpos[:, :7]) - q_ready[None, :])
    assert out.qpos.shape == (B, model.nq)
    assert np.all(np.isfinite(np.asarray(out.qpos)))
    assert err.max() < 2e-3, err.max()
    assert float(np.asarray(out.time)[0]) == pytest.approx(250 * model.opt.timestep)


def test_rendered_depth_matches_ray_cast(model):
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    with Renderer(model, 160, 90) as r:
        for cam in ("wrist", "left"):
            depth = r.depth(d, cam)
            rgb = r.rgb(d, cam)
            assert rgb.shape == (90, 160, 3) and rgb.dtype == np.uint8 and rgb.std() > 5
            K = r.intrinsics(cam)
            R, p = camera_pose(model, d, cam)
            hits = 0
            for (u, v) in [(80, 45), (30, 70), (120, 80), (140, 20)]:
                ray_cam = np.array([(u + 0.5 - K.cx) / K.fx, -(v + 0.5 - K.cy) / K.fy, -1.0])
                ray = R @ ray_cam
                geomid = np.zeros(1, np.int32)
                dist = mujoco.mj_ray(model, d, p, ray / np.linalg.norm(ray), None, 1, -1, geomid)
                if dist < 0:  # the ray leaves the scene (sky): nothing to compare
                    continue
                hits += 1
                z_ray = dist / np.linalg.norm(ray)  # optical depth along -z
                assert depth[v, u] == pytest.approx(z_ray, rel=2e-3, abs=1e-3), (cam, u, v)
            assert hits >= 3, cam


def test_projection_lands_on_the_landmark_colour(model):
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    with Renderer(model, 320, 180) as r:
        rgb = r.rgb(d, "wrist")
        K = r.intrinsics("wrist")
        R, p = camera_pose(model, d, "wrist")
        hits = 0
        for g in range(model.ngeom):
            name = model.geom(g).name
            if not name.startswith("landmark"):
                continue
            uv, Z = project(d.geom_xpos[g][None, :], R, p, K)
            u, v = np.round(uv[0] - 0.5).astype(int)
            if not (0 <= u < 320 and 0 <= v < 180) or Z[0] <= 0:
                continue
            want = model.geom_rgba[g][:3]
            got = rgb[v, u] / 255.0
            # shading changes brightness, not hue: compare normalized colour
            hits += np.allclose(got / (got.sum() + 1e-6), want / want.sum(), atol=0.08)
        assert hits >= 5


def test_missing_or_malformed_mjcf_names_the_file(tmp_path):
    missing = tmp_path / "nope.xml"
    with pytest.raises(AssetError, match="nope.xml"):
        load_model(missing)
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody><body name='x'><geom type='sphere'/></worldbody></mujoco>")
    with pytest.raises(AssetError, match="broken.xml"):
        load_model(bad)
