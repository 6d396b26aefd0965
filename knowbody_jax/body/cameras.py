"""Camera geometry from the body: every camera with known extrinsics, the
depth error model, and the gripper's occluders (plain NumPy, no simulator).

Paper: section "Body Representation and Initialization" (C holds the camera
models and the wrist mounting), eq:functional_point (the fingertip r_j(g)
of G), section "Body-Conditioned Interaction" (what the model may measure
from the current observation).

``camera_view(view, camera, R_t, p_t, width, height)`` is the camera's pose
in the base frame and its pinhole intrinsics at the image size:

- ``wrist``: mounted on the flange; pose = flange pose (telemetry at the
  observation) composed with C's wrist mounting (``R_ee_cam``,
  ``p_ee_cam``);
- ``left`` / ``right``: fixed in the base frame; C's ``R_base_cam`` /
  ``p_base_cam`` when the body has them, else the declared calibration
  (``declared.TABLE_CAMERAS``).

Intrinsics are C's (or ``declared.pinhole_intrinsics``) scaled to the image
size. Axes are OpenCV (x right, y down, z forward); a base point p maps to
the camera point ``R.T (p - c)``.

``point_error`` is the error model of a back-projected depth point: depth
noise along the ray (``declared.DEPTH_SIGMA``: sigma_Z = a + b Z^2, scaled
by |ray| / Z), half a pixel of lateral quantisation, and the extrinsic
uncertainty (``declared.CAMERA_EXTRINSIC_SIGMA``: position + rotation x
range); ``radius_m`` is a 3-sigma bound of the combined error.

``gripper_occluders(view, opening)`` models the two fingers as capsules in
the flange frame at the opening (declared finger shape placed on C's tcp
frame); ``segment_capsule_distance`` is the distance between two segments
(a line of sight and an occluder).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from knowbody_jax.body import declared
from knowbody_jax.body.codec import decode_value

__all__ = ["CameraView", "camera_view", "point_error", "gripper_occluders", "segment_capsule_distance",
           "flange_pose_of", "FLANGE_KEYS", "wrist_visibility",
           "CAMERAS"]

CAMERAS = ("wrist", "left", "right")


@dataclasses.dataclass(frozen=True)
class CameraView:
    """One camera at one observation: base-frame pose (OpenCV axes),
    pinhole intrinsics in pixels of a ``width`` x ``height`` image, the
    1-sigma extrinsic uncertainty and where the pose came from."""

    name: str
    R: np.ndarray
    c: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    sigma_p_m: float
    sigma_rot_rad: float
    source: str

    def to_camera(self, p_base) -> np.ndarray:
        return self.R.T @ (np.asarray(p_base, float) - self.c)

    def project(self, p_base) -> tuple[np.ndarray, float]:
        """Pixel [u, v] (continuous; centres at index + 0.5) and depth Z (m)
        of a base point; Z <= 0 is behind the camera (pixel NaN)."""
        x = self.to_camera(p_base)
        Z = float(x[2])
        if Z <= 1e-9:
            return np.full(2, np.nan), Z
        return np.array([self.fx * x[0] / Z + self.cx, self.fy * x[1] / Z + self.cy]), Z

    def in_image(self, uv) -> bool:
        u, v = float(uv[0]), float(uv[1])
        return math.isfinite(u) and math.isfinite(v) and 0.0 <= u < self.width and 0.0 <= v < self.height

    def back_project(self, uv, Z: float) -> tuple[np.ndarray, np.ndarray]:
        """(camera point, base point) at depth Z along the pixel's ray."""
        p_cam = np.array([(float(uv[0]) - self.cx) / self.fx * Z, (float(uv[1]) - self.cy) / self.fy * Z, Z])
        return p_cam, self.c + self.R @ p_cam


def _intrinsics(cam: Mapping | None, camera: str, width: int, height: int) -> dict:
    intr = dict(cam["intrinsics"]) if cam and "intrinsics" in cam else declared.pinhole_intrinsics(camera, width,
                                                                                                   height)
    sx, sy = width / float(intr["width"]), height / float(intr["height"])
    return {"fx": float(intr["fx"]) * sx, "fy": float(intr["fy"]) * sy, "cx": float(intr["cx"]) * sx,
            "cy": float(intr["cy"]) * sy}


def camera_view(view, camera: str, R_t, p_t, width: int, height: int) -> tuple[CameraView | None, str | None]:
    """The camera's ``CameraView`` at an observation (module docstring), or
    (None, reason) when the body has no model of it."""
    cams = getattr(view, "cameras", None) or {}
    sp, sr = declared.CAMERA_EXTRINSIC_SIGMA.get(camera, (math.nan, math.nan))
    if camera == "wrist":
        if "wrist" not in cams:
            return None, "the pinned body declares no wrist camera mounting (C)"
        if R_t is None or p_t is None:
            return None, "the observation carries no measured flange pose: the wrist camera pose is unknown"
        R_t, p_t = np.asarray(R_t, float).reshape(3, 3), np.asarray(p_t, float).reshape(3)
        R = R_t @ np.asarray(view.R_ee_cam, float)
        c = p_t + R_t @ np.asarray(view.p_ee_cam, float)
        src = "C wrist mounting + measured flange pose"
    elif camera in declared.TABLE_CAMERAS:
        cam = cams.get(camera) or {}
        if "R_base_cam" in cam and "p_base_cam" in cam:
            R = np.asarray(decode_value(cam["R_base_cam"]), float)
            c = np.asarray(decode_value(cam["p_base_cam"]), float)
            src = f"C declared {camera} extrinsics"
        else:
            R, c = declared.table_camera_extrinsics(camera)
            src = f"declared calibration of the {camera} camera (declared.TABLE_CAMERAS)"
    else:
        return None, f"no camera {camera!r} with known extrinsics; cameras: {', '.join(CAMERAS)}"
    k = _intrinsics(cams.get(camera), camera, int(width), int(height))
    return CameraView(camera, R, c, k["fx"], k["fy"], k["cx"], k["cy"], int(width), int(height), float(sp),
                      float(sr), src), None


def point_error(cam: CameraView, p_cam) -> dict:
    """Error model of a back-projected depth point (module docstring), m."""
    p_cam = np.asarray(p_cam, float)
    Z = float(p_cam[2])
    rng = float(np.linalg.norm(p_cam))
    s_z = declared.DEPTH_SIGMA["a_m"] + declared.DEPTH_SIGMA["b_per_m"] * Z * Z
    s_depth = s_z * rng / max(Z, 1e-9)
    s_pix = 0.5 * math.sqrt(2.0) * Z / min(cam.fx, cam.fy)
    s_ext = math.hypot(cam.sigma_p_m, cam.sigma_rot_rad * rng)
    total = math.sqrt(s_depth ** 2 + s_pix ** 2 + s_ext ** 2)
    return {"depth_sigma_m": s_depth, "pixel_sigma_m": s_pix, "extrinsic_sigma_m": s_ext, "sigma_m": total,
            "radius_m": 3.0 * total, "model": "sigma_Z = a + b Z^2 along the ray, half-pixel quantisation, "
                                              "extrinsic position + rotation x range; radius = 3 sigma"}


def gripper_occluders(view, opening: float) -> tuple[list[tuple[str, np.ndarray, np.ndarray, float]] | None,
                                                        str | None]:
    """The two fingers as capsules (name, a, b, radius) in the flange frame
    at ``opening`` (m), or (None, reason) when the body lacks the tcp frame
    or the opening is outside the gripper's declared stroke."""
    R_et = getattr(view, "R_ee_tcp", None)
    C = getattr(getattr(view, "body", None), "C", None)
    tcp = (getattr(C, "data", None) or {}).get("tcp") if C is not None else None
    if R_et is None or not tcp or "p_ee_tcp" not in tcp:
        return None, "the pinned body declares no tcp frame (C): the finger geometry is unknown"
    g = float(opening)
    if not (math.isfinite(g) and declared.GRIPPER_CLOSED_M - 1e-3 <= g <= declared.GRIPPER_STROKE_M + 1e-3):
        return None, f"opening {g} m is outside the declared stroke: the finger geometry is unknown"
    R_et = np.asarray(R_et, float).reshape(3, 3)
    p_et = np.asarray(decode_value(tcp["p_ee_tcp"]), float).reshape(3)
    back = declared.FINGERTIP_RETRACTION_M * float(np.clip(g, 0.0, declared.GRIPPER_STROKE_M)) / declared.GRIPPER_STROKE_M
    out = []
    for name, s in (("finger_left", 1.0), ("finger_right", -1.0)):
        a, b = (np.array([x, s * (y + 0.5 * g), z - back]) for x, y, z in declared.FINGER_CAPSULE_TCP_M)
        out.append((name, p_et + R_et @ a, p_et + R_et @ b, declared.FINGER_RADIUS_M))
    return out, None


def segment_capsule_distance(p0, p1, q0, q1) -> tuple[float, float]:
    """(distance between segments p0-p1 and q0-q1, the parameter s in [0, 1]
    of the closest point on p0-p1)."""
    p0, p1, q0, q1 = (np.asarray(x, float) for x in (p0, p1, q0, q1))
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-18 and e <= 1e-18:
        return float(np.linalg.norm(r)), 0.0
    if a <= 1e-18:
        s, t = 0.0, float(np.clip(f / e, 0.0, 1.0))
    else:
        c = float(d1 @ r)
        if e <= 1e-18:
            s, t = float(np.clip(-c / a, 0.0, 1.0)), 0.0
        else:
            b = float(d1 @ d2)
            den = a * e - b * b
            s = float(np.clip((b * f - c * e) / den, 0.0, 1.0)) if den > 1e-18 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = float(np.clip(-c / a, 0.0, 1.0)), 0.0
            elif t > 1.0:
                s, t = float(np.clip((b - c) / a, 0.0, 1.0)), 1.0
    return float(np.linalg.norm((p0 + d1 * s) - (q0 + d2 * t))), s


#: Observation-record keys of the flange pose: the frame-pair names first,
#: then the older ``R_t`` / ``p_t`` (records written before the rename).
FLANGE_KEYS = {"R": ("R_base_flange", "R_t"), "p": ("p_base_flange", "p_t")}


def flange_pose_of(content: Mapping | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(R_base_flange (3, 3), p_base_flange (3,)) from an observation
    record's content under either key vocabulary, or (None, None) when
    missing, malformed or non-finite."""
    if not isinstance(content, Mapping):
        return None, None
    out = []
    for k, shape in (("R", (3, 3)), ("p", (3,))):
        v = next((content[n] for n in FLANGE_KEYS[k] if content.get(n) is not None), None)
        try:
            a = None if v is None else np.asarray(v, float)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != shape or not np.all(np.isfinite(a)):
            return None, None
        out.append(a)
    return out[0], out[1]


def wrist_visibility(view, point_base, R_base_flange, p_base_flange, opening: float,
                     held: tuple[np.ndarray, np.ndarray] | None = None, *, width: int | None = None,
                     height: int | None = None) -> dict:
    """Whether ``point_base`` is visible from the wrist camera with the
    flange at (``R_base_flange``, ``p_base_flange``) and the fingers at
    ``opening``: in front of the camera, inside the image, within the depth
    range (``declared.DEPTH_RANGE_M``) and with its line of sight clear of
    the finger capsules (``gripper_occluders``) and of the held tool
    (``held``: grip and tip points in the flange frame, a capsule of
    ``declared.HELD_TOOL_RADIUS_M``).

    Returns ``{"status": "supported" | "unknown", "visible": bool | None,
    "reason", "occluder", "pixel_uv", "depth_m", "components"}``;
    "unknown" (visible None) when the body lacks the wrist mounting, the
    tcp frame or the finger geometry at this opening."""
    out = {"status": "unknown", "visible": None, "occluder": None, "pixel_uv": None, "depth_m": None,
           "components": []}
    cam_model = (getattr(view, "cameras", None) or {}).get("wrist")
    if not cam_model or "intrinsics" not in cam_model:
        return out | {"reason": "the pinned body declares no wrist camera mounting and intrinsics (C)"}
    W = int(width if width is not None else cam_model["intrinsics"]["width"])
    H = int(height if height is not None else cam_model["intrinsics"]["height"])
    cam, why = camera_view(view, "wrist", R_base_flange, p_base_flange, W, H)
    if cam is None:
        return out | {"reason": why}
    fingers, why = gripper_occluders(view, opening)
    if fingers is None:
        return out | {"reason": why}
    out["components"] = ["C"]
    X = np.asarray(point_base, float)
    uv, Z = cam.project(X)
    out["depth_m"] = Z
    if Z <= 0.0:
        return out | {"status": "supported", "visible": False, "reason": f"behind the wrist camera (Z = {Z:.3f} m)"}
    out["pixel_uv"] = [float(uv[0]), float(uv[1])]
    if not cam.in_image(uv):
        return out | {"status": "supported", "visible": False,
                      "reason": f"outside the {W}x{H} wrist image (pixel [{uv[0]:.1f}, {uv[1]:.1f}])"}
    lo, hi = declared.DEPTH_RANGE_M["wrist"]
    if not lo <= Z <= hi:
        return out | {"status": "supported", "visible": False,
                      "reason": f"depth {Z:.3f} m outside the wrist depth range [{lo:g}, {hi:g}] m"}
    R_f, p_f = np.asarray(R_base_flange, float).reshape(3, 3), np.asarray(p_base_flange, float).reshape(3)
    occ = [(n, a, b, r) for n, a, b, r in fingers]
    if held is not None:
        occ.append(("held_tool", np.asarray(held[0], float), np.asarray(held[1], float),
                    declared.HELD_TOOL_RADIUS_M))
    L = float(np.linalg.norm(X - cam.c))
    for name, a, b, r in occ:
        d, s = segment_capsule_distance(cam.c, X, p_f + R_f @ a, p_f + R_f @ b)
        # an occluder between the camera and the point (not the point's own surroundings)
        if d < r and s * L < L - r:
            return out | {"status": "supported", "visible": False, "occluder": name,
                          "reason": f"occluded by the {name.replace('_', ' ')} ({d * 1e3:.1f} mm from the line of "
                                    f"sight, radius {r * 1e3:.0f} mm, {s * L:.3f} m from the camera)"}
    return out | {"status": "supported", "visible": True,
                  "reason": f"in the wrist image at [{uv[0]:.1f}, {uv[1]:.1f}], depth {Z:.3f} m, line of sight "
                            "clear of the fingers" + (" and the held tool" if held is not None else "")}
