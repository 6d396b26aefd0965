"""Declared hardware H of the installation: every datasheet fact in one place.

Paper: section "Body Representation and Initialization" (B0 = C(tau_0, H):
"declared hardware" is one of the provenance kinds a component may derive
from). These are the numbers a manufacturer publishes, not measurements:
the Franka FR3 Craig DH table, ready pose and joint limits, the Robotiq
2F-85 stroke and datasheet fingertip geometry, the declared TCP and the
camera models. Sources: /work/shared/FACTS.md (Franka's robot
specifications, franka_description URDF, Robotiq 2F-85 specification, ZED
Mini / ZED 2i fields of view). ``sim_assets/fr3.xml`` and ``scene.xml`` are
written from the same facts; ``tests/test_body_declared.py`` checks every
value here against the loaded MjModel.

Frames: the end-effector frame is the flange (``EE_FRAME``); the gripper
(tcp) frame's z is the approach axis. Units: m, rad, rad/s.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "INSTALLATION_ID",
    "ROBOT",
    "GRIPPER_MODEL",
    "EE_FRAME",
    "FINGERTIP_PART",
    "DH_CRAIG",
    "FLANGE_D_M",
    "JOINT_NAMES",
    "READY_POSE",
    "JOINT_POSITION_MIN",
    "JOINT_POSITION_MAX",
    "JOINT_VELOCITY_MAX",
    "GRIPPER_CLOSED_M",
    "GRIPPER_STROKE_M",
    "GRIPPER_OPENINGS_M",
    "COUPLING_PLATE_M",
    "FINGERTIP_CLOSED_FROM_BASE_M",
    "FINGERTIP_OPEN_FROM_BASE_M",
    "FINGERTIP_RETRACTION_M",
    "FINGER_SLIDE_COS",
    "TCP_FROM_FLANGE_M",
    "CAMERA_FOVY_DEG",
    "WRIST_MODE",
    "SURVEY_MODE",
    "pinhole_intrinsics",
    "fingertip_from_tcp",
    "TABLE_CAMERAS",
]

INSTALLATION_ID = "sim-fr3-2f85like-wristcam-v1"
ROBOT = "franka_fr3 (DH from Franka's specifications)"
GRIPPER_MODEL = "robotiq_2f85_like"
EE_FRAME = "flange"
FINGERTIP_PART = "fingertip_center"

# ------------------------------------------------------------ Franka FR3
#: Craig (modified) DH rows (a_{i-1}, d_i, alpha_{i-1}), theta_i = q_i:
#: T_i = RotX(alpha) TransX(a) RotZ(q_i) TransZ(d) (FACTS.md, Franka's specifications).
DH_CRAIG = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D_M = 0.107  # flange (panda_link8) along link7 z
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
#: Franka's "ready" configuration (rad).
READY_POSE = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
#: Position limits, franka_description URDF (rad).
JOINT_POSITION_MIN = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)
JOINT_POSITION_MAX = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)
#: Velocity limits (rad/s).
JOINT_VELOCITY_MAX = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)

# ------------------------------------------------------- Robotiq 2F-85
GRIPPER_CLOSED_M = 0.0
GRIPPER_STROKE_M = 0.085  # stroke 0-85 mm: the fully open opening
GRIPPER_OPENINGS_M = (GRIPPER_CLOSED_M, GRIPPER_STROKE_M / 2, GRIPPER_STROKE_M)  # closed, half, open
COUPLING_PLATE_M = 0.006
FINGERTIP_CLOSED_FROM_BASE_M = 0.144  # gripper base -> fingertip centre, closed
FINGERTIP_OPEN_FROM_BASE_M = 0.130  # ... fully open (the four-bar swings the pads back)
FINGERTIP_RETRACTION_M = FINGERTIP_CLOSED_FROM_BASE_M - FINGERTIP_OPEN_FROM_BASE_M  # 14 mm
#: Each pad moves half the opening out and (half stroke : retraction) back: the
#: opening per unit of pad travel is cos(atan(retraction / half stroke)).
FINGER_SLIDE_COS = (GRIPPER_STROKE_M / 2) / math.hypot(GRIPPER_STROKE_M / 2, FINGERTIP_RETRACTION_M)
#: Declared TCP: the closed fingertip centre, on the flange z axis.
TCP_FROM_FLANGE_M = COUPLING_PLATE_M + FINGERTIP_CLOSED_FROM_BASE_M  # 0.15 m nominal

# --------------------------------------------------------------- cameras
#: Vertical field of view per camera (deg): wrist ZED Mini-like 16:9 (about
#: 90 x 60), third-person ZED 2i-like (about 110 x 70).
CAMERA_FOVY_DEG = {"wrist": 60.0, "left": 70.0, "right": 70.0}
WRIST_MODE = (320, 180)  # wrist RGB-D mode (W, H) px
SURVEY_MODE = (1280, 720)  # third-person survey renders (W, H) px


def pinhole_intrinsics(camera: str, width: int, height: int) -> dict:
    """The declared pinhole model of ``camera`` at ``width x height``: square
    pixels, principal point at the image centre, fy = (H / 2) / tan(fovy / 2);
    pixel centres at index + 0.5."""
    if camera not in CAMERA_FOVY_DEG:
        raise ValueError(f"no declared camera {camera!r}; declared: {sorted(CAMERA_FOVY_DEG)}")
    f = 0.5 * height / math.tan(math.radians(CAMERA_FOVY_DEG[camera]) / 2)
    return {"width": int(width), "height": int(height), "fx": f, "fy": f, "cx": width / 2, "cy": height / 2,
            "model": "pinhole", "pixel_centre": "index + 0.5"}


def fingertip_from_tcp(R_ee_tcp, p_ee_tcp, opening: float) -> np.ndarray:
    """Datasheet fingertip centre in the flange frame at ``opening`` (m): the
    declared tcp when closed, ``FINGERTIP_RETRACTION_M`` back along the tcp z
    fully open, linear in the opening (clipped to the stroke)."""
    R = np.asarray(R_ee_tcp, float).reshape(3, 3)
    p = np.asarray(p_ee_tcp, float).reshape(3)
    back = FINGERTIP_RETRACTION_M * float(np.clip(opening, GRIPPER_CLOSED_M, GRIPPER_STROKE_M)) / GRIPPER_STROKE_M
    return p + R @ np.array([0.0, 0.0, -back])


# ------------------------------------------------ table cameras (extrinsics)
#: Declared mounting of the two third-person cameras in the base frame
#: (sim_assets/scene.xml ``<camera name="left"/"right">``): ``p_base_cam``
#: (m) and the camera axes as the columns of ``R_base_cam`` (x right, y up,
#: z backward: MuJoCo's camera convention; OpenCV's is (x, -y, -z)).
TABLE_CAMERAS = {
    "left": {"p_base_cam": (1.05, 0.75, 0.7),
             "xyaxes": ((-0.755689, 0.654931, 0.0), (-0.317457, -0.366296, 0.874671))},
    "right": {"p_base_cam": (1.05, -0.75, 0.7),
              "xyaxes": ((0.755689, 0.654931, 0.0), (-0.317457, 0.366296, 0.874671))},
}
