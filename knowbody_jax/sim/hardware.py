"""Robots that differ from their datasheet: seeded hardware samples.

Paper: section "Body Representation and Initialization" (the body B is
estimated from one off-task trajectory because the declared hardware C is
not the robot that runs), section "Real-Robot Evaluation". Issue #15: a
seeded hardware sample per robot instance is applied to the simulated
assets while the declared hardware (``body.declared``, the nominal MJCF)
stays the datasheet. Simulator side only: imported by ``harness/robot.py``,
``run``/studies and tests, never by the queries or the rest of the harness.

A sample (``HardwareSample``) holds, per robot instance:

* ``wrist_cam_rotvec_rad`` (3,): an extra rotation of the wrist camera's
  mount, a rotation vector in the camera's own (OpenCV: x right, y down,
  z forward) frame, applied after the roll;
* ``wrist_cam_roll_deg``: 0, 90, 180 or 270: the camera installed rolled by
  that angle about its optical axis (+z OpenCV, right-handed);
* ``wrist_cam_offset_m`` (3,): an extra offset of the camera's origin in the
  ``gripper`` body frame (the camera housing moves with it);
* ``fingertip_extension_m`` (left, right): custom fingertip extensions: the
  pads (``pad_left`` / ``pad_right``), their finger capsules
  (``sc_finger_*``) and the tip sites (``left_tip`` / ``right_tip``) reach
  this much further along the finger's approach axis (gripper +z);
* ``hand_yaw_offset_rad``: added to the datasheet's -45 deg mount of the
  ``gripper`` body about the flange z (the tcp, the fingers and the wrist
  camera, all on the gripper, turn with it);
* ``marker_grasp_depth_m`` (marker task only): the marker stands this much
  higher (+) / lower (-) in its holder because its writing end reaches that
  much further (+) / less far (-) below its top (the capsule's lower end and
  the ``marker_tip`` site move; its top and cap stay): a grasp the same
  distance below the marker's top (what a skill that grasps the top does)
  holds it that much deeper, so the tip's offset from the fingertips after
  the grasp differs from the nominal one by the same amount;
* ``joint_offsets_rad`` (7,): encoder calibration errors: the measured
  joints are the true ones plus these (``harness.robot.MujocoRobot``
  reports and commands measured joints).

Ranges per level (``RANGES``; every draw independent and uniform unless
said otherwise; "+-a" = uniform on [-a, a]):

=======================  ======  ================================  ==================================
quantity                 none    typical                           large
=======================  ======  ================================  ==================================
camera rotation          0       +-5 deg about each axis           +-15 deg about each axis
camera roll              0       0 (p 0.85), 90/180/270 (0.05 ea)  0 (p 0.4), 90/180/270 (0.2 each)
camera offset            0       +-5 mm per axis                   +-15 mm per axis
fingertip extension      0       base U(0, 15) mm, each side       base U(0, 30) mm, each side
                                 base +-2 mm, clipped [0, 30] mm   base +-5 mm, clipped [0, 30] mm
hand mount yaw offset    0       +-5 deg                           +-15 deg
marker grasp depth       0       +-8 mm                            +-15 mm
joint offsets            0       +-0.002 rad per joint             +-0.005 rad per joint
=======================  ======  ================================  ==================================

``sample_hardware(level, seed)`` draws from ``numpy.random.default_rng``
seeded with ``SeedSequence([seed, level index])`` (the same (level, seed)
always gives the same sample); ``"none"`` is all zero for every seed
(``nominal_hardware()``). ``apply_hardware(model, hw)`` edits a loaded task
``MjModel`` in place; a zero field leaves its arrays untouched, so the
nominal sample leaves the model bit-identical. ``true_body_facts`` is the
sampled robot's ground truth (the oracle planner's body and the tests').
Frames: flange = ``panda_link8`` (site ``flange``); units m and rad.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping

import numpy as np

from knowbody_jax._host import mat_to_quat, quat_to_mat

__all__ = ["LEVELS", "RANGES", "ROLLS_DEG", "SURVEY_OPENINGS_M", "HardwareSample", "sample_hardware",
           "nominal_hardware", "apply_hardware", "true_body_facts", "marker_lift_m"]

LEVELS = ("none", "typical", "large")
ROLLS_DEG = (0.0, 90.0, 180.0, 270.0)
#: Openings (m) at which ``true_body_facts`` tabulates the fingertip (the survey's).
SURVEY_OPENINGS_M = (0.0, 0.0425, 0.085)
N_JOINTS = 7
MAX_FINGERTIP_EXTENSION_M = 0.03
R_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (x right, y up, z back) <-> OpenCV
FINGER_SLIDE_COS = 0.949781  # the opening tendon's coefficient (sim_assets/fr3.xml): opening = cos * (qL + qR)
MARKER_TIP_Z = -0.065  # nominal marker_tip site z in the marker body (sim_assets/task_marker_write.xml)

#: The documented ranges per level (module docstring). Lengths in m, angles
#: in deg where the key says so; ``*_max`` = half-width of a uniform draw.
RANGES: dict[str, dict] = {
    "none": {"wrist_cam_rot_deg_max": 0.0, "wrist_cam_roll_probs": {0.0: 1.0, 90.0: 0.0, 180.0: 0.0, 270.0: 0.0},
             "wrist_cam_offset_m_max": 0.0, "fingertip_base_m": (0.0, 0.0), "fingertip_asymmetry_m_max": 0.0,
             "hand_yaw_offset_deg_max": 0.0, "marker_grasp_depth_m_max": 0.0, "joint_offset_rad_max": 0.0},
    "typical": {"wrist_cam_rot_deg_max": 5.0,
                "wrist_cam_roll_probs": {0.0: 0.85, 90.0: 0.05, 180.0: 0.05, 270.0: 0.05},
                "wrist_cam_offset_m_max": 0.005, "fingertip_base_m": (0.0, 0.015),
                "fingertip_asymmetry_m_max": 0.002, "hand_yaw_offset_deg_max": 5.0,
                "marker_grasp_depth_m_max": 0.008, "joint_offset_rad_max": 0.002},
    "large": {"wrist_cam_rot_deg_max": 15.0,
              "wrist_cam_roll_probs": {0.0: 0.4, 90.0: 0.2, 180.0: 0.2, 270.0: 0.2},
              "wrist_cam_offset_m_max": 0.015, "fingertip_base_m": (0.0, 0.03),
              "fingertip_asymmetry_m_max": 0.005, "hand_yaw_offset_deg_max": 15.0,
              "marker_grasp_depth_m_max": 0.015, "joint_offset_rad_max": 0.005},
}


def _floats(x, n: int, name: str) -> tuple[float, ...]:
    try:
        a = np.asarray(x, float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ValueError(f"invalid hardware sample: {name} is not numeric ({x!r})") from e
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"invalid hardware sample: {name} must be {n} finite numbers, got {x!r}")
    return tuple(float(v) for v in a)


@dataclasses.dataclass(frozen=True)
class HardwareSample:
    """One robot instance's deviations from the datasheet (module docstring)."""

    level: str
    seed: int
    wrist_cam_rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wrist_cam_roll_deg: float = 0.0
    wrist_cam_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fingertip_extension_m: tuple[float, float] = (0.0, 0.0)
    hand_yaw_offset_rad: float = 0.0
    marker_grasp_depth_m: float = 0.0
    joint_offsets_rad: tuple[float, ...] = (0.0,) * N_JOINTS

    def __post_init__(self):
        if self.level not in LEVELS:
            raise ValueError(f"invalid hardware sample: level {self.level!r} is not one of {LEVELS}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"invalid hardware sample: seed must be an int, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "wrist_cam_rotvec_rad", _floats(self.wrist_cam_rotvec_rad, 3, "wrist_cam_rotvec_rad"))
        object.__setattr__(self, "wrist_cam_offset_m", _floats(self.wrist_cam_offset_m, 3, "wrist_cam_offset_m"))
        ext = _floats(self.fingertip_extension_m, 2, "fingertip_extension_m")
        if min(ext) < 0.0 or max(ext) > MAX_FINGERTIP_EXTENSION_M:
            raise ValueError(f"invalid hardware sample: fingertip_extension_m {ext} outside "
                             f"[0, {MAX_FINGERTIP_EXTENSION_M}] m")
        object.__setattr__(self, "fingertip_extension_m", ext)
        object.__setattr__(self, "joint_offsets_rad", _floats(self.joint_offsets_rad, N_JOINTS, "joint_offsets_rad"))
        roll = _floats(self.wrist_cam_roll_deg, 1, "wrist_cam_roll_deg")[0]
        if roll not in ROLLS_DEG:
            raise ValueError(f"invalid hardware sample: wrist_cam_roll_deg {roll} is not one of {ROLLS_DEG}")
        object.__setattr__(self, "wrist_cam_roll_deg", roll)
        for f in ("hand_yaw_offset_rad", "marker_grasp_depth_m"):
            object.__setattr__(self, f, _floats(getattr(self, f), 1, f)[0])

    # -- queries -------------------------------------------------------------
    @property
    def is_nominal(self) -> bool:
        """Every deviation is zero (the datasheet robot)."""
        return (not any(self.wrist_cam_rotvec_rad) and self.wrist_cam_roll_deg == 0.0
                and not any(self.wrist_cam_offset_m) and not any(self.fingertip_extension_m)
                and self.hand_yaw_offset_rad == 0.0 and self.marker_grasp_depth_m == 0.0
                and not any(self.joint_offsets_rad))

    def to_json(self) -> dict:
        """JSON-able dict (lists for the tuples); ``from_json`` inverts it."""
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f in dataclasses.fields(self) for v in (getattr(self, f.name),)}

    @classmethod
    def from_json(cls, d: Mapping) -> "HardwareSample":
        """Inverse of ``to_json``; missing or unknown keys are a ``ValueError``."""
        if not isinstance(d, Mapping):
            raise ValueError(f"invalid hardware sample: expected a mapping, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        missing, extra = names - set(d), set(d) - names
        if missing or extra:
            raise ValueError(f"invalid hardware sample: missing keys {sorted(missing)}, unknown keys {sorted(extra)}")
        return cls(**{k: d[k] for k in names})

    def digest(self) -> str:
        """sha256 hex of the canonical JSON (sorted keys, no spaces)."""
        s = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(s.encode()).hexdigest()


def nominal_hardware() -> HardwareSample:
    """The datasheet robot: level ``"none"``, seed 0, every deviation zero."""
    return HardwareSample("none", 0)


def sample_hardware(level: str, seed: int) -> HardwareSample:
    """A deterministic draw for (``level``, ``seed``) from ``RANGES[level]``
    (module docstring); ``"none"`` gives all zeros for every seed."""
    if level not in LEVELS:
        raise ValueError(f"unknown deviation level {level!r}: expected one of {LEVELS}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ValueError(f"invalid hardware seed {seed!r}: expected an int >= 0")
    if level == "none":
        return HardwareSample("none", int(seed))
    r = RANGES[level]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), LEVELS.index(level)]))
    rot = np.deg2rad(r["wrist_cam_rot_deg_max"]) * rng.uniform(-1.0, 1.0, 3)
    rolls, probs = zip(*sorted(r["wrist_cam_roll_probs"].items()))
    roll = float(rolls[int(rng.choice(len(rolls), p=np.asarray(probs) / np.sum(probs)))])
    off = r["wrist_cam_offset_m_max"] * rng.uniform(-1.0, 1.0, 3)
    base = rng.uniform(*r["fingertip_base_m"])
    ext = np.clip(base + r["fingertip_asymmetry_m_max"] * rng.uniform(-1.0, 1.0, 2), 0.0, MAX_FINGERTIP_EXTENSION_M)
    yaw = math.radians(r["hand_yaw_offset_deg_max"]) * float(rng.uniform(-1.0, 1.0))
    depth = r["marker_grasp_depth_m_max"] * float(rng.uniform(-1.0, 1.0))
    joints = r["joint_offset_rad_max"] * rng.uniform(-1.0, 1.0, N_JOINTS)
    return HardwareSample(level, int(seed), tuple(rot), roll, tuple(off), tuple(ext), yaw, depth, tuple(joints))


# ------------------------------------------------------------------- apply
def _rotvec_mat(v) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(v, float)).as_matrix()


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _id(model, kind: str, name: str) -> int:
    import mujoco

    return mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name)


def _need(model, kind: str, name: str) -> int:
    i = _id(model, kind, name)
    if i < 0:
        raise KeyError(f"model lacks the {kind} {name!r} that the hardware sample changes")
    return i


def _extend_along_z(model, geom: int, e: float) -> None:
    """Lengthen a z-aligned box or capsule geom by ``e`` at its +z end."""
    import mujoco

    t = int(model.geom_type[geom])
    k = 2 if t == mujoco.mjtGeom.mjGEOM_BOX else 1  # box half z / capsule half-length
    if t not in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE):
        raise ValueError(f"geom {geom} is neither a box nor a capsule")
    model.geom_size[geom, k] += 0.5 * e
    model.geom_pos[geom, 2] += 0.5 * e
    model.geom_sameframe[geom] = 0  # mjSAMEFRAME_NONE: geom_pos is no longer the body's (inertial) origin
    s = model.geom_size[geom]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        model.geom_rbound[geom] = float(np.linalg.norm(s))
        model.geom_aabb[geom, 3:] = s
    else:
        model.geom_rbound[geom] = float(s[0] + s[1])
        model.geom_aabb[geom, 3:] = (s[0], s[0], s[0] + s[1])


def _refresh_bvh(model, body: int) -> None:
    """Recompute ``body``'s static bounding-volume hierarchy (``bvh_aabb``,
    in the body's inertial frame) from its geoms' current ``geom_pos`` /
    ``geom_quat`` / ``geom_aabb``, leaves first (children have larger
    indices than their parent), so collision midphase sees resized geoms."""
    a, n = int(model.body_bvhadr[body]), int(model.body_bvhnum[body])
    if a < 0 or n == 0:
        return
    R_bi = quat_to_mat(model.body_iquat[body])
    for i in range(a + n - 1, a - 1, -1):
        g = int(model.bvh_nodeid[i])
        if g >= 0:
            R = R_bi.T @ quat_to_mat(model.geom_quat[g])
            c = R_bi.T @ (model.geom_pos[g] - model.body_ipos[body]) + R @ model.geom_aabb[g, :3]
            h = np.abs(R) @ model.geom_aabb[g, 3:]
        else:
            kids = [a + int(k) for k in model.bvh_child[i] if k >= 0]
            lo = np.min([model.bvh_aabb[k, :3] - model.bvh_aabb[k, 3:] for k in kids], axis=0)
            hi = np.max([model.bvh_aabb[k, :3] + model.bvh_aabb[k, 3:] for k in kids], axis=0)
            c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
        model.bvh_aabb[i] = np.concatenate([c, h])


def apply_hardware(model, hw: HardwareSample) -> None:
    """Apply ``hw`` to a loaded task ``MjModel`` in place (module docstring).

    Wrist camera ``wrist`` (on body ``gripper``): ``cam_quat`` becomes the
    datasheet mount x roll about the optical axis x Exp(rotvec) (OpenCV
    camera frame), ``cam_pos`` (and the housing ``wrist_cam_body``) moves by
    the offset. Fingertips: ``pad_*`` and ``sc_finger_*`` lengthen at their
    tip end, ``*_tip`` sites move, by the side's extension along the
    finger's z (the approach axis). Hand yaw: ``gripper``'s ``body_quat``
    is turned about its z (= the flange z). Marker (models with a
    ``marker`` geom): the capsule's lower end and ``marker_tip`` move down
    by the depth (``sim.tasks.MarkerWrite`` then stands the marker that
    much higher). Joint offsets live in the robot's encoders
    (``harness.robot.MujocoRobot``), not in the model. Zero fields change
    nothing. Call once per freshly loaded model, before ``Task.reset``."""
    if not isinstance(hw, HardwareSample):
        raise TypeError(f"apply_hardware needs a HardwareSample, got {type(hw).__name__}")
    if any(hw.wrist_cam_rotvec_rad) or hw.wrist_cam_roll_deg != 0.0:
        c = _need(model, "camera", "wrist")
        R_cv = quat_to_mat(model.cam_quat[c]) @ R_CV_FROM_MJ
        R_cv = R_cv @ _rot_z(math.radians(hw.wrist_cam_roll_deg)) @ _rotvec_mat(hw.wrist_cam_rotvec_rad)
        model.cam_quat[c] = mat_to_quat(R_cv @ R_CV_FROM_MJ)
    if any(hw.wrist_cam_offset_m):
        c = _need(model, "camera", "wrist")
        model.cam_pos[c] += np.asarray(hw.wrist_cam_offset_m)
        g = _id(model, "geom", "wrist_cam_body")
        if g >= 0:
            model.geom_pos[g] += np.asarray(hw.wrist_cam_offset_m)
    for side, e in zip(("left", "right"), hw.fingertip_extension_m):
        if e == 0.0:
            continue
        for geom in (f"pad_{side}", f"sc_finger_{side}"):
            _extend_along_z(model, _need(model, "geom", geom), e)
        model.site_pos[_need(model, "site", f"{side}_tip"), 2] += e
        _refresh_bvh(model, int(model.geom_bodyid[_need(model, "geom", f"pad_{side}")]))
    if hw.hand_yaw_offset_rad != 0.0:
        b = _need(model, "body", "gripper")
        R = quat_to_mat(model.body_quat[b]) @ _rot_z(hw.hand_yaw_offset_rad)
        model.body_quat[b] = mat_to_quat(R)
    if hw.marker_grasp_depth_m != 0.0 and _id(model, "geom", "marker") >= 0:
        d = hw.marker_grasp_depth_m
        g, tip = _need(model, "geom", "marker"), _need(model, "site", "marker_tip")
        # lengthen (d > 0) / shorten (d < 0) the capsule at its lower (-z) end
        model.geom_size[g, 1] += 0.5 * d
        model.geom_pos[g, 2] -= 0.5 * d
        model.geom_sameframe[g] = 0  # mjSAMEFRAME_NONE: the capsule's centre left the body origin
        s = model.geom_size[g]
        model.geom_rbound[g] = float(s[0] + s[1])  # about the geom's (moved) centre
        model.geom_aabb[g, 3:] = (s[0], s[0], s[0] + s[1])
        model.site_pos[tip, 2] = MARKER_TIP_Z - d
        _refresh_bvh(model, int(model.geom_bodyid[g]))


def marker_lift_m(model) -> float:
    """How much higher than nominal the marker stands in its holder (m): the
    depth ``apply_hardware`` gave its writing end (0.0 exactly for the
    nominal model). ``sim.tasks.MarkerWrite`` places the marker with it."""
    tip = _need(model, "site", "marker_tip")
    return -(float(model.site_pos[tip, 2]) - MARKER_TIP_Z)


# -------------------------------------------------------------- the truth
def _set_opening(model, data, opening_m: float) -> None:
    q = float(opening_m) / (2.0 * FINGER_SLIDE_COS)
    for j in ("finger_left", "finger_right"):
        data.qpos[model.jnt_qposadr[_need(model, "joint", j)]] = q


def true_body_facts(model, hw: HardwareSample) -> dict:
    """Ground truth of the sampled robot (``model`` with ``hw`` applied):

    ``fingertip``: ``openings_m`` (``SURVEY_OPENINGS_M``) and
    ``r_flange_tip_m`` (the pads' tip midpoint in the flange frame at each,
    ``sim.survey.true_fingertip_ee``); ``closing_axis_flange``: unit
    direction in which the left pad moves away from the right one as the
    gripper opens (the change of left-minus-right tip between the closed and
    the fully open survey openings; free of an asymmetric extension's
    offset along the approach axis); ``R_flange_tcp`` (3, 3): the ``tcp``
    site's frame (true hand mount); ``wrist_camera``: ``R_flange_cam``
    (OpenCV axes) and ``p_flange_cam_m``; ``marker_grasp_depth_m`` and
    ``joint_offsets_rad`` from ``hw``; ``hardware_digest``. Computed with
    ``mj_kinematics`` at the ``ready`` keyframe (a flange-frame truth does
    not depend on the arm's pose)."""
    import mujoco

    from knowbody_jax.sim import control
    from knowbody_jax.sim.render import camera_pose
    from knowbody_jax.sim.survey import true_fingertip_ee

    data = mujoco.MjData(model)
    key = _id(model, "key", "ready")
    if key >= 0:
        mujoco.mj_resetDataKeyframe(model, data, key)
    tips, diffs = [], []
    for o in SURVEY_OPENINGS_M:
        _set_opening(model, data, o)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        tips.append(true_fingertip_ee(model, data).tolist())
        Rf, pf = control.site_pose(model, data, "flange")
        _, pl = control.site_pose(model, data, "left_tip")
        _, pr = control.site_pose(model, data, "right_tip")
        diffs.append(Rf.T @ (pl - pr))
    axis = diffs[-1] - diffs[0]
    axis = axis / np.linalg.norm(axis)
    Rf, pf = control.site_pose(model, data, "flange")
    Rt, _ = control.site_pose(model, data, "tcp")
    Rc, pc = camera_pose(model, data, "wrist")
    return {
        "fingertip": {"openings_m": [float(o) for o in SURVEY_OPENINGS_M], "r_flange_tip_m": tips},
        "closing_axis_flange": axis.tolist(),
        "R_flange_tcp": (Rf.T @ Rt).tolist(),
        "wrist_camera": {"R_flange_cam": (Rf.T @ Rc @ R_CV_FROM_MJ).tolist(), "p_flange_cam_m": (Rf.T @ (pc - pf)).tolist()},
        "marker_grasp_depth_m": float(hw.marker_grasp_depth_m),
        "joint_offsets_rad": [float(v) for v in hw.joint_offsets_rad],
        "hardware_digest": hw.digest(),
    }
