"""Render reuse (``sim.render.Renderer``): an image is rendered again only
when the scene it is drawn from changed; a reused image is bit-identical to
a fresh render. Also ``harness.robot.interp_knots`` (the joint-path
setpoint) against ``np.interp``, bit for bit."""

import copy

import mujoco
import numpy as np
import pytest

from knowbody_jax.harness.robot import MujocoRobot, interp_knots
from knowbody_jax.sim.hardware import sample_hardware
from knowbody_jax.sim.render import Renderer, scene_state
from knowbody_jax.sim.tasks import TASKS

CAMS = ("wrist", "left", "right")


def _fresh(model, data, camera, *, depth=False, decorate=None):
    """What a new mujoco.Renderer gives (the pre-reuse code path)."""
    r = mujoco.Renderer(model, height=180, width=320)
    try:
        if depth:
            r.enable_depth_rendering()
        r.update_scene(data, camera=camera)
        if decorate is not None:
            decorate(r.scene)
        return r.render().astype(np.float32) if depth else r.render().copy()
    finally:
        r.close()


def _perturb(value):
    if isinstance(value, str):
        return value + "x"
    if isinstance(value, np.ndarray):
        v = value.copy()
        v.flat[0] = v.flat[0] + 1 if v.dtype.kind in "iub" else v.flat[0] + 0.5
        return v
    if isinstance(value, bool):
        return not value
    return value + 1


def _fields(obj):
    return [a for a in dir(obj) if not a.startswith("_") and not callable(getattr(obj, a))]


def test_scene_state_sees_every_struct_field():
    """A change of any field of a scene geom, light or GL camera makes the
    scene state differ (so a changed scene is never served a stale image)."""
    model = TASKS["pour"].load_model()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    r = mujoco.Renderer(model, height=180, width=320)
    try:
        r.update_scene(data, camera="left")
        scene = r.scene
        base = scene_state(scene)
        assert base is not None and base == scene_state(scene)
        n = scene.ngeom
        for what, item in (("geom 0", scene.geoms[0]), ("geom 3", scene.geoms[3]), ("last geom", scene.geoms[n - 1]),
                           ("light", scene.lights[0]), ("camera", scene.camera[0])):
            names = _fields(item)
            assert len(names) >= 8, (what, names)
            for name in names:
                old = copy.copy(getattr(item, name))
                if isinstance(old, np.ndarray):
                    getattr(item, name)[...] = _perturb(old)
                else:
                    setattr(item, name, _perturb(old))
                assert scene_state(scene) != base, f"{what}.{name} change not seen"
                if isinstance(old, np.ndarray):
                    getattr(item, name)[...] = old
                else:
                    setattr(item, name, old)
                assert scene_state(scene) == base, f"{what}.{name} not restored"
        scene.flags[0] = 1 - scene.flags[0]
        assert scene_state(scene) != base
    finally:
        r.close()


@pytest.mark.parametrize("task", ["pour", "marker_write"])
def test_robot_observe_reuses_unchanged_views_bit_identically(task):
    robot = MujocoRobot(task, 3, hardware=sample_hardware("typical", 2))
    try:
        deco = None if robot.ink is None else (lambda s: robot.ink.draw(robot.model, robot.data, s))
        o1 = robot.observe()
        assert robot.renderer.reused == 0
        o2 = robot.observe()  # same simulator state: every view and depth reused
        assert robot.renderer.reused == 2 * len(CAMS)
        for c in CAMS:
            fresh_rgb = _fresh(robot.model, robot.data, c, decorate=deco)
            fresh_depth = _fresh(robot.model, robot.data, c, depth=True)
            for o in (o1, o2):
                assert o["views"][c].tobytes() == fresh_rgb.tobytes(), c
                assert o["depths"][c].tobytes() == fresh_depth.tobytes(), c
        assert o1["rgb"] is o1["views"]["wrist"]
        o2["views"]["left"][...] = 0  # a caller's edit does not reach the kept image
        assert robot.observe()["views"]["left"].tobytes() == o1["views"]["left"].tobytes()
        q = robot.telemetry()["q"]
        assert robot.follow_joint_path(np.stack([q, q + 0.05]), np.array([0.0, 0.4])).moved
        n = robot.renderer.reused
        o3 = robot.observe()  # the arm moved: everything rendered again
        assert robot.renderer.reused == n
        assert o3["rgb"].tobytes() != o1["rgb"].tobytes()
        assert o3["rgb"].tobytes() == _fresh(robot.model, robot.data, "wrist", decorate=deco).tobytes()
    finally:
        robot.close()


def test_renderer_decorate_changes_the_scene_state():
    """A decorated render (extra geoms) is not served the plain image."""
    model = TASKS["marker_write"].load_model()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with Renderer(model) as r:
        plain = r.rgb(data, "left")

        def deco(scene, transparent=0):
            g = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.05, 0, 0]),
                                np.array([0.5, 0.0, 0.8]), np.eye(3).ravel(), np.array([1, 0, 0, 1], np.float32))
            g.transparent = transparent  # mjv_initGeom leaves it as the slot had it
            scene.ngeom += 1

        marked = r.rgb(data, "left", decorate=deco)
        assert r.reused == 0 and marked.tobytes() != plain.tobytes()
        assert r.rgb(data, "left", decorate=deco).tobytes() == marked.tobytes() and r.reused == 1
        assert r.rgb(data, "left").tobytes() == plain.tobytes() and r.reused == 1  # last image was the decorated
        # a stale ``transparent`` in a reused geom slot is a different scene state (rendered again, not reused)
        # but not different pixels: mjr_render sets it from the geom's colour before drawing
        again = r.rgb(data, "left", decorate=lambda s: deco(s, transparent=1))
        assert r.reused == 1 and again.tobytes() == marked.tobytes()


def test_interp_knots_matches_np_interp_bitwise():
    rng = np.random.default_rng(7)
    n = 0
    for trial in range(300):
        m = int(rng.integers(2, 30))
        t = np.concatenate([[0.0], np.cumsum(rng.exponential(0.3, m - 1) + 1e-12)])
        q = rng.normal(0.0, 1.5, (m, 7))
        if trial % 4 == 0:
            q[1:] = q[:-1]  # flat segments
        xs = np.concatenate([np.minimum(np.arange(1, 200) * 0.002 * (1 + trial % 7), t[-1]), t, [-1.0, t[-1] + 1]])
        for x in xs:
            want = np.array([np.interp(float(x), t, q[:, j]) for j in range(7)])
            assert interp_knots(float(x), t, q).tobytes() == want.tobytes(), (trial, x)
            n += 1
    assert n > 50_000
