"""Simulated tasks: scenes, randomized resets, success from simulator state.

The paper evaluates four real-robot tasks (section "Real-Robot Evaluation":
duck placement, apple pushing, writing a digit, pouring) and initializes B0
from one off-task trajectory (bread into a basket). Each is a C MuJoCo scene
in ``sim_assets/`` and a ``Task`` here:

* ``scene``: the MJCF file (includes ``scene.xml``; keyframe ``ready``).
* ``reset(model, data, rng) -> info``: keyframe ``ready`` (arm at the ready
  pose, gripper open), objects placed at random inside ``task.region`` (a
  bounded table region in front of the robot, base frame) with random yaw,
  non-overlapping, then ``settle_steps`` physics steps. ``rng`` is a numpy
  ``Generator`` (or an int seed); the same seed gives the same scene.
* ``success(model, data, state) -> (bool, details)``: decided from the
  simulator state only; ``state`` is the ``info`` that ``reset`` returned
  (marker_write keeps its ``InkTracker`` and target digit there).
* ``privileged_poses(model, data) -> dict``: ground-truth object poses and
  sizes for the scripted planner, labelled ``"privileged": True``; anything
  that records them must say so.

Containers are mocap bodies (static in the dynamics, moved by ``reset``
through ``data.mocap_pos``/``mocap_quat``); their inner volumes are box
sites (``*_inner``, group 4). Frames: world = robot base, table top z = 0,
units m and rad, quaternions wxyz.

``InkTracker`` and ``digit_score`` implement the writing task's ink (tip
trace while within 2 mm of the paper) and its comparison with a template
digit stroke.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import numpy as np

from knowbody_jax.digits import DIGIT_TEMPLATES, sample_polyline, template_points  # noqa: F401 (re-exported)
from knowbody_jax.sim.assets import load_model
from knowbody_jax.sim.hardware import marker_lift_m

KEYFRAME = "ready"
PAD_GEOMS = ("pad_left", "pad_right")
REST_SPEED = 0.05  # m/s: an object faster than this is not "at rest"


# ------------------------------------------------------------------ helpers
@dataclasses.dataclass(frozen=True)
class Region:
    """Axis-aligned table region (base frame, m) holding the object centres."""

    x: tuple[float, float]
    y: tuple[float, float]

    def contains(self, p, margin: float = 0.0) -> bool:
        return bool(
            self.x[0] - margin <= p[0] <= self.x[1] + margin and self.y[0] - margin <= p[1] <= self.y[1] + margin
        )


def _rng(rng) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def yaw_quat(yaw: float) -> np.ndarray:
    """wxyz quaternion of a rotation by ``yaw`` about world z."""
    return np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _id(model, objtype, name: str) -> int:
    import mujoco

    i = mujoco.mj_name2id(model, objtype, name)
    if i < 0:
        raise KeyError(f"{objtype.name[6:].lower()} {name!r} not in model {model.names[:12]!r}...")
    return i


def body_pose(model, data, body: str) -> tuple[np.ndarray, np.ndarray]:
    """World rotation (3, 3) and position (3,) of a body (after mj_forward)."""
    import mujoco

    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    return data.xmat[b].reshape(3, 3).copy(), data.xpos[b].copy()


def set_free_pose(model, data, body: str, p, quat) -> None:
    """Teleport a body with a free joint: qpos = (p, quat), qvel = 0."""
    import mujoco

    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    j = model.body_jntadr[b]
    if model.body_jntnum[b] != 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {body!r} has no single free joint")
    a, v = model.jnt_qposadr[j], model.jnt_dofadr[j]
    data.qpos[a : a + 3] = p
    data.qpos[a + 3 : a + 7] = np.asarray(quat, float) / np.linalg.norm(quat)
    data.qvel[v : v + 6] = 0.0


def free_speed(model, data, body: str) -> float:
    """Linear speed (m/s) of a free body."""
    import mujoco

    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    v = model.jnt_dofadr[model.body_jntadr[b]]
    return float(np.linalg.norm(data.qvel[v : v + 3]))


def set_mocap_pose(model, data, body: str, p, quat) -> None:
    import mujoco

    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    m = model.body_mocapid[b]
    if m < 0:
        raise ValueError(f"body {body!r} is not a mocap body")
    data.mocap_pos[m] = p
    data.mocap_quat[m] = np.asarray(quat, float) / np.linalg.norm(quat)


def site_box_local(model, data, site: str, points) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in a box site's frame, and the site's half sizes (3,)."""
    import mujoco

    s = _id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    R = data.site_xmat[s].reshape(3, 3)
    local = (np.asarray(points, float).reshape(-1, 3) - data.site_xpos[s][None, :]) @ R
    return local, model.site_size[s].copy()


def inside_site_box(model, data, site: str, points) -> np.ndarray:
    """(N,) bool: point inside the oriented box of ``site``."""
    local, half = site_box_local(model, data, site, points)
    return np.all(np.abs(local) <= half[None, :], axis=1)


def geom_local(model, data, geom: str, points) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in a geom's frame, and the geom's size (3,)."""
    import mujoco

    g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
    R = data.geom_xmat[g].reshape(3, 3)
    local = (np.asarray(points, float).reshape(-1, 3) - data.geom_xpos[g][None, :]) @ R
    return local, model.geom_size[g].copy()


def touching(model, data, body: str, geoms: Sequence[str] = PAD_GEOMS) -> bool:
    """Whether any of ``geoms`` (default: the finger pads) is in contact with
    a geom of ``body``."""
    import mujoco

    b = _id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    gs = {_id(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms}
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if (g1 in gs and model.geom_bodyid[g2] == b) or (g2 in gs and model.geom_bodyid[g1] == b):
            return True
    return False


def _pose_record(model, data, body: str) -> dict:
    R, p = body_pose(model, data, body)
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.reshape(-1))
    return {
        "p": p.tolist(),
        "quat": quat.tolist(),
        "R": R.tolist(),
        "yaw": float(math.atan2(R[1, 0], R[0, 0])),
    }


def _site_record(model, data, site: str) -> dict:
    import mujoco

    s = _id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    return {
        "p": data.site_xpos[s].tolist(),
        "R": data.site_xmat[s].reshape(3, 3).tolist(),
        "half_size": model.site_size[s].tolist(),
    }


def _geom_size(model, geom: str) -> list[float]:
    import mujoco

    return model.geom_size[_id(model, mujoco.mjtObj.mjOBJ_GEOM, geom)].tolist()


def sample_layout(rng: np.random.Generator, region: Region, radii: Sequence[float], gap: float = 0.03,
                  tries: int = 2000) -> np.ndarray:
    """Centres (k, 2) uniform in ``region`` whose footprint circles of
    ``radii`` stay ``gap`` apart. Rejection sampling (the whole layout is
    redrawn on failure); raises ValueError when no layout is found."""
    k = len(radii)
    r = np.asarray(radii, float)
    for _ in range(tries):
        c = np.stack([rng.uniform(region.x[0], region.x[1], k), rng.uniform(region.y[0], region.y[1], k)], axis=1)
        dist = np.linalg.norm(c[:, None, :] - c[None, :, :], axis=2)
        need = r[:, None] + r[None, :] + gap
        if np.all((dist >= need) | np.eye(k, dtype=bool)):
            return c
    raise ValueError(f"cannot place footprints {tuple(radii)} in {region}")


# --------------------------------------------------------------------- task
class Task:
    """Base task: subclasses set the scene and implement ``_place``,
    ``success`` and ``_geometry``."""

    name: str = ""
    scene: str = ""
    description: str = ""
    region: Region = Region((0.36, 0.64), (-0.25, 0.25))
    objects: tuple[str, ...] = ()  # free bodies whose rest is checked after settling

    def load_model(self):
        """The task's compiled ``mujoco.MjModel``."""
        return load_model(self.scene)

    def reset(self, model, data, rng, settle_steps: int = 200) -> dict:
        """Keyframe ``ready``, random object placement, ``settle_steps`` steps.

        Returns ``info``: task name, object poses after settling
        (``privileged_poses``), the region, and ``max_speed`` (m/s, the
        fastest free object after settling) with ``settled`` (< 0.02 m/s).
        """
        import mujoco

        rng = _rng(rng)
        key = _id(model, mujoco.mjtObj.mjOBJ_KEY, KEYFRAME)
        mujoco.mj_resetDataKeyframe(model, data, key)
        extra = self._place(model, data, rng) or {}
        mujoco.mj_forward(model, data)
        for _ in range(settle_steps):
            mujoco.mj_step(model, data)
        speeds = [free_speed(model, data, b) for b in self.objects]
        max_speed = max(speeds) if speeds else 0.0
        info = {
            "task": self.name,
            "scene": self.scene,
            "region": {"x": list(self.region.x), "y": list(self.region.y)},
            "settle_steps": settle_steps,
            "max_speed": max_speed,
            "settled": bool(max_speed < 0.02),
            "initial_poses": self.privileged_poses(model, data),
        }
        info.update(extra)
        return info

    def privileged_poses(self, model, data) -> dict:
        """Ground-truth object poses and sizes (privileged: the scripted
        planner may read them and must say so; body relations it gets from
        the body queries only)."""
        return {
            "privileged": True,
            "source": "simulator ground truth (knowbody_jax.sim.tasks); not available to a real robot",
            "task": self.name,
            "objects": self._geometry(model, data),
        }

    def success(self, model, data, state=None) -> tuple[bool, dict]:
        raise NotImplementedError

    # subclass hooks
    def _place(self, model, data, rng: np.random.Generator) -> dict | None:
        raise NotImplementedError

    def _geometry(self, model, data) -> dict:
        raise NotImplementedError


def _in_container(model, data, body: str, site: str, point=None) -> tuple[bool, dict]:
    """Object (centre of ``body`` or ``point``) inside a container's inner box
    site, at rest and not held by the pads."""
    _, p = body_pose(model, data, body)
    if point is not None:
        p = np.asarray(point, float)
    local, half = site_box_local(model, data, site, p[None, :])
    inside = bool(np.all(np.abs(local[0]) <= half))
    speed = free_speed(model, data, body)
    held = touching(model, data, body)
    ok = inside and speed < REST_SPEED and not held
    return ok, {
        "inside": inside,
        "at_rest": bool(speed < REST_SPEED),
        "held": held,
        "speed": speed,
        "p_local": local[0].tolist(),
        "inner_half_size": half.tolist(),
    }


class BreadBasket(Task):
    """Off-task trajectory scene: put the bread into the basket (B0's seed)."""

    name = "bread_basket"
    scene = "task_bread_basket.xml"
    description = "Grasp the bread loaf and place it in the basket (off-task trajectory for B0)."
    region = Region((0.36, 0.64), (-0.28, 0.28))
    objects = ("bread",)

    def _place(self, model, data, rng):
        c = sample_layout(rng, self.region, (0.075, 0.14))
        by = float(rng.uniform(-0.6, 0.6))
        ky = float(rng.uniform(-0.3, 0.3))
        set_free_pose(model, data, "bread", [c[0, 0], c[0, 1], 0.0255], yaw_quat(by))
        set_mocap_pose(model, data, "basket", [c[1, 0], c[1, 1], 0.0], yaw_quat(ky))
        return {"bread_yaw": by, "basket_yaw": ky}

    def _geometry(self, model, data):
        return {
            "bread": {**_pose_record(model, data, "bread"), "half_size": _geom_size(model, "bread")},
            "basket": {**_pose_record(model, data, "basket"), "inner": _site_record(model, data, "basket_inner")},
        }

    def success(self, model, data, state=None):
        """Bread centre inside the basket's inner box, at rest, not held."""
        return _in_container(model, data, "bread", "basket_inner")


class DuckBox(Task):
    """Task (a): place the yellow duck into the open paper box."""

    name = "duck_box"
    scene = "task_duck_box.xml"
    description = "Place the yellow duck into the paper box."
    objects = ("duck",)

    def _place(self, model, data, rng):
        c = sample_layout(rng, self.region, (0.06, 0.11))
        dy = float(rng.uniform(-math.pi, math.pi))
        ky = float(rng.uniform(-0.3, 0.3))
        set_free_pose(model, data, "duck", [c[0, 0], c[0, 1], 0.0005], yaw_quat(dy))
        set_mocap_pose(model, data, "paper_box", [c[1, 0], c[1, 1], 0.0], yaw_quat(ky))
        return {"duck_yaw": dy, "box_yaw": ky}

    def _geometry(self, model, data):
        import mujoco

        g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "duck_body")
        h = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "duck_head")
        return {
            "duck": {
                **_pose_record(model, data, "duck"),
                "body_centre": data.geom_xpos[g].tolist(),
                "body_radius": float(model.geom_size[g][0]),
                "head_centre": data.geom_xpos[h].tolist(),
                "head_radius": float(model.geom_size[h][0]),
            },
            "paper_box": {**_pose_record(model, data, "paper_box"), "inner": _site_record(model, data, "box_inner")},
        }

    def success(self, model, data, state=None):
        """Centre of the duck's body sphere inside the box's inner volume,
        duck at rest and not held."""
        import mujoco

        g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "duck_body")
        return _in_container(model, data, "duck", "box_inner", point=data.geom_xpos[g])


class PushApple(Task):
    """Task (b): push the apple onto the white paper region."""

    name = "push_apple"
    scene = "task_push_apple.xml"
    description = "Push the apple onto the white paper region (do not lift it)."
    objects = ("apple",)

    def _place(self, model, data, rng):
        for _ in range(1000):  # apple off the paper, a push of 0.17-0.30 m away
            c = sample_layout(rng, self.region, (0.045, 0.13), gap=0.0)
            if np.linalg.norm(c[0] - c[1]) <= 0.30:
                break
        py = float(rng.uniform(-0.3, 0.3))
        set_free_pose(model, data, "apple", [c[0, 0], c[0, 1], 0.0402], [1, 0, 0, 0])
        set_mocap_pose(model, data, "paper_region", [c[1, 0], c[1, 1], 0.0], yaw_quat(py))
        return {"paper_yaw": py}

    def _geometry(self, model, data):
        import mujoco

        g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "paper_region")
        return {
            "apple": {**_pose_record(model, data, "apple"), "radius": _geom_size(model, "apple")[0]},
            "paper_region": {
                **_pose_record(model, data, "paper_region"),
                "half_size": model.geom_size[g].tolist(),
                "top_z": float(data.geom_xpos[g][2] + model.geom_size[g][2]),
            },
        }

    def success(self, model, data, state=None):
        """Apple centre over the paper rectangle, apple on the table (not
        lifted: centre below radius + 1 cm) and at rest."""
        _, p = body_pose(model, data, "apple")
        local, half = geom_local(model, data, "paper_region", p[None, :])
        r = _geom_size(model, "apple")[0]
        over = bool(abs(local[0, 0]) <= half[0] and abs(local[0, 1]) <= half[1])
        on_table = bool(p[2] < r + 0.01)
        speed = free_speed(model, data, "apple")
        ok = over and on_table and speed < REST_SPEED
        return ok, {"over_paper": over, "on_table": on_table, "at_rest": bool(speed < REST_SPEED),
                    "speed": speed, "p_paper": local[0, :2].tolist(), "paper_half_size": half[:2].tolist()}


class MarkerWrite(Task):
    """Task (c): grasp the marker from its holder and write a digit on the
    paper. ``info["ink"]`` is an ``InkTracker``: call its ``update`` after
    every physics step (``control.move_tip_to(on_step=...)``)."""

    name = "marker_write"
    scene = "task_marker_write.xml"
    description = "Grasp the marker and write the digit {digit} on the white paper."
    objects = ("marker",)

    def __init__(self, digits: Sequence[str] = ("1", "7")):
        self.digits = tuple(digits)

    def _place(self, model, data, rng):
        c = sample_layout(rng, self.region, (0.03, 0.13))
        hy = float(rng.uniform(-0.5, 0.5))
        # paper local x = digit right, local y = digit up; yaw -pi/2 puts "up"
        # along +x (away from the robot) and "right" along -y.
        py = float(-0.5 * math.pi + rng.uniform(-0.25, 0.25))
        set_mocap_pose(model, data, "marker_holder", [c[0, 0], c[0, 1], 0.0], yaw_quat(hy))
        spin = float(rng.uniform(-math.pi, math.pi))  # the marker's roll about its own axis
        # a sampled marker grasp depth (sim.hardware) makes it stand that much higher (0 nominal)
        lift = marker_lift_m(model)
        set_free_pose(model, data, "marker", [c[0, 0], c[0, 1], 0.0652 + lift], yaw_quat(spin))
        set_mocap_pose(model, data, "paper", [c[1, 0], c[1, 1], 0.0], yaw_quat(py))
        digit = str(self.digits[int(rng.integers(len(self.digits)))])
        return {"digit": digit, "ink": InkTracker(model), "paper_yaw": py,
                "description": self.description.format(digit=digit)}

    def _geometry(self, model, data):
        import mujoco

        g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "marker")
        pg = _id(model, mujoco.mjtObj.mjOBJ_GEOM, "paper")
        tip = _id(model, mujoco.mjtObj.mjOBJ_SITE, "marker_tip")
        top = _id(model, mujoco.mjtObj.mjOBJ_SITE, "marker_top")
        return {
            "marker": {
                **_pose_record(model, data, "marker"),
                "radius": float(model.geom_size[g][0]),
                "length": float(2 * (model.geom_size[g][1] + model.geom_size[g][0])),
                "tip": data.site_xpos[tip].tolist(),
                "top": data.site_xpos[top].tolist(),
            },
            "marker_holder": _pose_record(model, data, "marker_holder"),
            "paper": {
                **_pose_record(model, data, "paper"),
                "half_size": model.geom_size[pg].tolist(),
                "top_z": float(data.geom_xpos[pg][2] + model.geom_size[pg][2]),
                "digit_right": data.geom_xmat[pg].reshape(3, 3)[:, 0].tolist(),
                "digit_up": data.geom_xmat[pg].reshape(3, 3)[:, 1].tolist(),
            },
        }

    def success(self, model, data, state=None):
        """The ink trace matches the target digit (``digit_score``)."""
        if not state or "ink" not in state or "digit" not in state:
            return False, {"reason": "no ink tracker in state (pass reset's info)"}
        res = digit_score(state["ink"], state["digit"])
        return res.passed, dataclasses.asdict(res)


def water_layout(pitch: float = 0.0125, radius: float = 0.006, floor: float = 0.006) -> np.ndarray:
    """Sphere centres (30, 3) of the pour task's water in the source bottle's
    frame: layers of 4x4, 3x3, 2x2 and 1 spheres at ``pitch``, each resting
    in the hollows of the layer below (+0.3 mm clearance)."""
    rise = math.sqrt((2 * radius) ** 2 - 0.5 * pitch * pitch) + 0.0003
    out = []
    for layer, n in enumerate((4, 3, 2, 1)):
        g = (np.arange(n) - 0.5 * (n - 1)) * pitch
        z = floor + radius + 0.0005 + layer * rise
        out += [(x, y, z) for x in g for y in g]
    return np.array(out)


class Pour(Task):
    """Task (d): pour the water spheres from the source bottle into the
    target bottle."""

    name = "pour"
    scene = "task_pour.xml"
    description = "Pour the water from the full bottle into the empty bottle."
    region = Region((0.38, 0.62), (-0.25, 0.25))
    n_water = 30
    objects = ("bottle_src",) + tuple(f"water{i:02d}" for i in range(30))
    success_fraction = 0.5

    def water_bodies(self) -> tuple[str, ...]:
        return tuple(f"water{i:02d}" for i in range(self.n_water))

    def _place(self, model, data, rng):
        c = sample_layout(rng, self.region, (0.05, 0.065), gap=0.06)
        sy = float(rng.uniform(-0.3, 0.3))
        ty = float(rng.uniform(-0.3, 0.3))
        set_free_pose(model, data, "bottle_src", [c[0, 0], c[0, 1], 0.0], yaw_quat(sy))
        set_mocap_pose(model, data, "bottle_dst", [c[1, 0], c[1, 1], 0.0], yaw_quat(ty))
        # water: a square pyramid of 4x4 + 3x3 + 2x2 + 1 spheres inside the
        # source (each layer in the hollows of the one below), in its frame
        R = rot_z(sy)
        for k, off in enumerate(water_layout()[: self.n_water]):
            jitter = np.append(rng.uniform(-0.0003, 0.0003, 2), 0.0)
            p = np.array([c[0, 0], c[0, 1], 0.0]) + R @ (off + jitter)
            set_free_pose(model, data, f"water{k:02d}", p, [1, 0, 0, 0])
        return {"source_yaw": sy, "target_yaw": ty}

    def water_positions(self, model, data) -> np.ndarray:
        return np.stack([body_pose(model, data, b)[1] for b in self.water_bodies()])

    def _geometry(self, model, data):
        w = self.water_positions(model, data)
        return {
            "bottle_src": {**_pose_record(model, data, "bottle_src"), "inner": _site_record(model, data, "src_inner"),
                           "outer_half_size": _geom_size(model, "src_floor")[:2] + [0.055]},
            "bottle_dst": {**_pose_record(model, data, "bottle_dst"), "inner": _site_record(model, data, "dst_inner")},
            "water": {"n": self.n_water, "radius": _geom_size(model, "water00")[0],
                      "in_source": int(inside_site_box(model, data, "src_inner", w).sum()),
                      "in_target": int(inside_site_box(model, data, "dst_inner", w).sum())},
        }

    def success(self, model, data, state=None):
        """At least half of the sphere centres inside the target's inner
        volume."""
        w = self.water_positions(model, data)
        n_in = int(inside_site_box(model, data, "dst_inner", w).sum())
        n_src = int(inside_site_box(model, data, "src_inner", w).sum())
        frac = n_in / self.n_water
        return frac >= self.success_fraction, {"in_target": n_in, "in_source": n_src, "n": self.n_water,
                                               "fraction": frac, "required": self.success_fraction}


TASKS: dict[str, Task] = {t.name: t for t in (BreadBasket(), DuckBox(), PushApple(), MarkerWrite(), Pour())}
PUSH_MJX_SCENE = "push_mjx.xml"


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; tasks: {sorted(TASKS)}") from None


# ---------------------------------------------------------------------- ink
INK_TOLERANCE = 0.002  # m: the tip inks while within 2 mm of the paper's top face


class InkTracker:
    """Trace of the marker tip while it touches the paper.

    ``update(model, data)`` (call it after each physics step) appends the
    tip position, in the paper's frame (x = digit right, y = digit up, m),
    while the tip site is over the sheet and at most ``tol`` above its top
    face; a lift starts a new stroke. Points closer than ``min_spacing`` to
    the previous one are not repeated.
    """

    def __init__(self, model=None, paper_geom: str = "paper", tip_site: str = "marker_tip",
                 tol: float = INK_TOLERANCE, min_spacing: float = 0.0005):
        self.paper_geom, self.tip_site = paper_geom, tip_site
        self.tol, self.min_spacing = float(tol), float(min_spacing)
        self.strokes: list[list[np.ndarray]] = []
        self._down = False
        self.n_updates = 0

    def reset(self) -> None:
        self.strokes, self._down, self.n_updates = [], False, 0

    def tip_on_paper(self, model, data) -> tuple[bool, np.ndarray, float]:
        """(touching, tip xy in the paper frame (2,), height above the top face (m))."""
        import mujoco

        s = _id(model, mujoco.mjtObj.mjOBJ_SITE, self.tip_site)
        local, size = geom_local(model, data, self.paper_geom, data.site_xpos[s][None, :])
        x, y, z = local[0]
        height = float(z - size[2])
        over = abs(x) <= size[0] and abs(y) <= size[1]
        return bool(over and height <= self.tol), np.array([x, y]), height

    def update(self, model, data) -> bool:
        """Record the tip if it touches the paper; returns whether it does."""
        self.n_updates += 1
        touch, xy, _ = self.tip_on_paper(model, data)
        if not touch:
            self._down = False
            return False
        if not self._down:
            self.strokes.append([xy])
            self._down = True
        elif np.linalg.norm(xy - self.strokes[-1][-1]) >= self.min_spacing:
            self.strokes[-1].append(xy)
        return True

    @property
    def points(self) -> np.ndarray:
        """All ink points (N, 2), paper frame (m)."""
        pts = [p for s in self.strokes for p in s]
        return np.array(pts).reshape(-1, 2)

    def stroke_arrays(self) -> list[np.ndarray]:
        return [np.array(s).reshape(-1, 2) for s in self.strokes]

    def draw(self, model, data, scene, width: float = 0.0015, rgba=(0.1, 0.15, 0.6, 1.0)) -> int:
        """Add the ink as thin capsules to a ``mujoco.MjvScene`` (after
        ``update_scene``, before rendering) so images show it; returns the
        number of geoms added (stops when the scene is full)."""
        import mujoco

        n = 0
        for s in self.stroke_arrays():
            W = paper_to_world(model, data, s, self.paper_geom) + np.array([0.0, 0.0, 0.0002])
            for a, b in zip(W[:-1], W[1:]):
                if scene.ngeom >= scene.maxgeom:
                    return n
                g = scene.geoms[scene.ngeom]
                mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(),
                                    np.asarray(rgba, np.float32))
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, width, a, b)
                scene.ngeom += 1
                n += 1
        return n


# Pass threshold of ``digit_score`` in digit heights (documented): a trace
# passes when its score <= 0.06, i.e. its points lie on average within 6 %
# of the digit height of the template and 90 % of the template lies within
# 6 % of the trace. Measured on the templates themselves (5 cm tall, 0.8 mm
# noise): the right digit scores 0.015-0.035, every wrong one >= 0.09 (a
# "7" scored as "1": 0.094, a "1" as "7": 0.17).
DIGIT_THRESHOLD = 0.06
DIGIT_MIN_POINTS = 15
DIGIT_MIN_HEIGHT = 0.015  # m


@dataclasses.dataclass(frozen=True)
class DigitScore:
    """Result of ``digit_score``: score in digit heights (lower is better;
    inf when not scored), passed, reason ("ok", "too_few_points",
    "too_small", "unknown_digit"), and the two chamfer terms."""

    score: float
    passed: bool
    reason: str
    ink_to_template: float
    template_coverage: float
    n_points: int
    height_m: float
    digit: str
    threshold: float


def _segments(strokes) -> tuple[np.ndarray, np.ndarray]:
    a, b = [], []
    for s in strokes:
        s = np.asarray(s, float)
        if len(s) == 1:
            s = np.concatenate([s, s])
        a.append(s[:-1])
        b.append(s[1:])
    return np.concatenate(a), np.concatenate(b)


def _point_segment_distance(p, a, b) -> np.ndarray:
    """Distance (N,) from each point (N, 2) to the nearest segment [a, b] (M, 2)."""
    ab = b - a
    L = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    t = np.clip(np.einsum("nmk,mk->nm", p[:, None, :] - a[None, :, :], ab) / L[None, :], 0.0, 1.0)
    closest = a[None, :, :] + t[..., None] * ab[None, :, :]
    return np.min(np.linalg.norm(p[:, None, :] - closest, axis=2), axis=1)


def _normalize(points: np.ndarray, ref: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Centre on the bounding box and scale by its height (by the larger
    extent when the height is < half of it)."""
    ref = points if ref is None else ref
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    ext = hi - lo
    h = ext[1] if ext[1] >= 0.5 * ext[0] else ext[0]
    return (points - 0.5 * (lo + hi)) / max(h, 1e-12), float(h)


def digit_score(ink, digit: str, threshold: float = DIGIT_THRESHOLD,
                templates: Mapping[str, Sequence[Sequence[Sequence[float]]]] = DIGIT_TEMPLATES) -> DigitScore:
    """Compare an ink trace with a template digit stroke.

    ``ink``: an ``InkTracker``, a list of strokes (each (Ni, 2)) or points
    (N, 2), paper frame (x right, y up, m). Trace and template are each
    centred on their bounding box and scaled by its height, so position and
    size on the paper do not matter but orientation does. Terms (digit
    heights): ``ink_to_template`` = mean distance of ink points to the
    template polyline; ``template_coverage`` = 90th percentile distance of
    template samples (every 0.01) to the ink polyline. score = max of the
    two; passed when score <= ``threshold`` (default 0.06), the trace has
    >= 15 points and is >= 1.5 cm tall.
    """
    if isinstance(ink, InkTracker):
        strokes = ink.stroke_arrays()
    elif isinstance(ink, np.ndarray) and ink.ndim == 2:
        strokes = [ink]
    else:
        strokes = [np.asarray(s, float).reshape(-1, 2) for s in ink]
    strokes = [s for s in strokes if len(s)]
    pts = np.concatenate(strokes) if strokes else np.zeros((0, 2))
    n = int(len(pts))

    def result(score, reason, a=math.inf, c=math.inf, h=0.0):
        return DigitScore(float(score), reason == "ok" and score <= threshold, reason, float(a), float(c), n,
                          float(h), str(digit), float(threshold))

    if digit not in templates:
        return result(math.inf, "unknown_digit")
    if n < DIGIT_MIN_POINTS or not np.all(np.isfinite(pts)):
        return result(math.inf, "too_few_points")
    _, h_m = _normalize(pts)
    if h_m < DIGIT_MIN_HEIGHT:
        return result(math.inf, "too_small", h=h_m)
    ink_n = [_normalize(s, pts)[0] for s in strokes]
    tmpl = [np.asarray(s, float) for s in templates[digit]]
    tmpl_all = np.concatenate(tmpl)
    tmpl_n = [_normalize(s, tmpl_all)[0] for s in tmpl]
    ta, tb = _segments(tmpl_n)
    ia, ib = _segments(ink_n)
    d_it = _point_segment_distance(np.concatenate(ink_n), ta, tb)
    samples = np.concatenate([sample_polyline(s, 0.01) for s in tmpl_n])
    d_ti = _point_segment_distance(samples, ia, ib)
    a, c = float(np.mean(d_it)), float(np.quantile(d_ti, 0.9))
    return result(max(a, c), "ok", a, c, h_m)


def paper_to_world(model, data, xy, paper_geom: str = "paper") -> np.ndarray:
    """Paper-frame points (N, 2) -> world points (N, 3) on the paper's top face."""
    import mujoco

    g = _id(model, mujoco.mjtObj.mjOBJ_GEOM, paper_geom)
    R = data.geom_xmat[g].reshape(3, 3)
    xy = np.asarray(xy, float).reshape(-1, 2)
    local = np.concatenate([xy, np.full((len(xy), 1), model.geom_size[g][2])], axis=1)
    return data.geom_xpos[g][None, :] + local @ R.T


