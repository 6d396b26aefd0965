"""Perception from sensing: object estimates from the robot's RGB-D views.

Paper: section "Body-Conditioned Interaction" (the harness acts on sensed
state; privileged simulator state is for evaluation only) and the
context table's CURRENT SCENE block (object estimates with their error and
source observation). Nothing here reads the simulator: the inputs are one
observation (``Robot.observe``: ``views`` {camera: RGB}, ``depths``
{camera: metric Z}, the wrist camera's pose ``R_cam``/``p_cam`` and ``K``
from telemetry), the declared table cameras (``body.declared.TABLE_CAMERAS``
and ``pinhole_intrinsics``) and the task's declared object appearance
(``task_contracts.OBJECT_APPEARANCE``).

Per object and camera: OpenCV HSV colour segmentation (the object's
declared ranges), connected regions, depth back-projection of every region
pixel through the camera's intrinsics and extrinsics (``_host.back_project``,
OpenCV axes; MuJoCo camera axes are (x, -y, -z) of OpenCV's), a region kept
when its 3-D extent fits the declared size (``min_top_z_m`` rejects the flat
landmarks of the same colour), and a shape model: a sphere's centre lies
2/3 of its radius behind the mean visible surface point along the view ray
(projected-area-weighted hemisphere), an upright body's axis 2/3 of its
radius behind horizontally with the reported point ``ref_below_top_m``
under its highest point, a footprint's centre at the middle of the region's
minimum-area rectangle (yaw from the rectangle).

Fusion: inverse-variance weighting of the cameras' estimates; each camera's
variance = (spread of its points)^2 / n + depth noise^2 + model bias^2
(the shape correction's uncertainty, a footprint's missing extent).
``error_m`` = 3 x the fused standard deviation + the largest distance of a
camera's estimate from the fused one (cameras that disagree widen it), at
least ``MIN_ERROR_M``. Not seen in any view (occluded, out of view, too
few pixels) -> ``status "unknown"`` with the reason, never a guess.

Sensed task state (``sense_task_state``), from images + telemetry only:
``held`` (grasp evidence: the object's estimate moved with the flange
between two observations and the fingers are not fully closed; finger
opening alone never proves a grasp), ``ink_px`` / ``ink_extent_m``
(marker: dark pixels on the paper region in the wrist view, their change
vs the previous observation), ``water_in_target`` (pour: blue water pixels
inside the target bottle's inner box, as sphere equivalents of the volume
under the seen water surface, ``water_count``; the best view counts).

``skill_scene(task, estimates)`` turns estimates into the object fields the
task skills read (the same names the task skills always used:
``objects.duck.body_centre`` ...), from estimated positions plus the
declared sizes; an unknown estimate leaves its object out (the skill then
observes again).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from knowbody_jax._host import back_project
from knowbody_jax.body import declared
from knowbody_jax.harness.task_contracts import OBJECT_APPEARANCE, TASK_STATE_APPEARANCE

__all__ = ["CameraView", "ObjectEstimate", "Percept", "views_from_observation", "segment", "estimate_object",
           "wrist_pixel", "WRIST_TARGETS", "water_count",
           "perceive", "skill_scene", "sense_task_state", "grasp_evidence", "DEPTH_NOISE_M", "MIN_ERROR_M",
           "SensingRobot"]

_MJ_TO_CV = np.array([1.0, -1.0, -1.0])
#: Declared depth noise (1 sigma, m) of the RGB-D cameras: 1 mm + 0.5 % of Z.
DEPTH_NOISE_M = (0.001, 0.005)
MIN_ERROR_M = 0.004
MIN_PIXELS = 8  # fewer region pixels in a view: not seen there
WORKSPACE = ((-0.1, 1.1), (-0.7, 0.7), (-0.02, 0.6))  # back-projected points kept (base frame, m)


@dataclasses.dataclass(frozen=True)
class CameraView:
    """One RGB-D view: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) metric Z,
    pinhole ``f`` (fx, fy) / ``c`` (cx, cy) px, pose ``R_base_cam`` (columns:
    MuJoCo camera axes x right, y up, z back) and ``p_base_cam`` (m)."""

    name: str
    rgb: np.ndarray
    depth: np.ndarray
    f: tuple[float, float]
    c: tuple[float, float]
    R_base_cam: np.ndarray
    p_base_cam: np.ndarray

    def points(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Base-frame points of pixels (rows, cols) with a valid depth, and the
        mask of the valid ones."""
        z = self.depth[rows, cols].astype(float)
        ok = np.isfinite(z) & (z > 0.02) & (z < 5.0)
        px = np.stack([cols[ok] + 0.5, rows[ok] + 0.5], axis=-1)
        pc = back_project(px, z[ok], self.f, self.c) * _MJ_TO_CV
        return pc @ self.R_base_cam.T + self.p_base_cam, ok


@dataclasses.dataclass(frozen=True)
class ObjectEstimate:
    """A sensed object estimate (WAVE2 ``perception`` item): ``p_base`` (3,)
    or None, ``error_m`` (bound on the position error, m) or None,
    ``status`` "supported" | "unknown", ``camera`` (the views that saw it,
    "+"-joined), ``source_ids`` (the observation id), ``reason``, plus
    ``yaw`` (rad, footprints and elongated regions; None if not estimated),
    ``top_z`` (highest visible point, m), ``n_px`` per camera, and
    ``extras`` (shape fields the skill adapters use)."""

    object: str
    p_base: np.ndarray | None
    error_m: float | None
    status: str
    camera: str
    source_ids: tuple[str, ...] = ()
    reason: str = ""
    yaw: float | None = None
    top_z: float | None = None
    n_px: Mapping[str, int] = dataclasses.field(default_factory=dict)
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def known(self) -> bool:
        return self.status == "supported" and self.p_base is not None

    def to_json(self) -> dict:
        return {"object": self.object, "p_base": None if self.p_base is None else [float(x) for x in self.p_base],
                "error_m": None if self.error_m is None else float(self.error_m), "status": self.status,
                "camera": self.camera, "source_ids": list(self.source_ids), "reason": self.reason,
                "yaw": self.yaw, "top_z": self.top_z, "n_px": dict(self.n_px)}


@dataclasses.dataclass(frozen=True)
class Percept:
    """What one observation shows: ``estimates`` {object: ObjectEstimate},
    ``state`` (sensed task state), ``observation_id``, ``telemetry`` (flange
    ``p_base_flange``, ``opening_m``, ``time_s``)."""

    observation_id: str
    estimates: Mapping[str, ObjectEstimate]
    state: Mapping[str, Any]
    telemetry: Mapping[str, Any]

    def items(self) -> list[dict]:
        """The WAVE2 ``perception`` items (JSON)."""
        return [e.to_json() for e in self.estimates.values()]

    @classmethod
    def from_record(cls, content: Mapping[str, Any], observation_id: str) -> "Percept":
        """Rebuild a percept from a ``perception`` evidence record's content
        (the previous observation a resumed episode compares with)."""
        est = {}
        for it in content.get("items") or ():
            p = it.get("p_base")
            est[it["object"]] = ObjectEstimate(it["object"], None if p is None else np.asarray(p, float),
                                               it.get("error_m"), it.get("status", "unknown"), it.get("camera", ""),
                                               tuple(it.get("source_ids") or ()), it.get("reason", ""), it.get("yaw"),
                                               it.get("top_z"), dict(it.get("n_px") or {}))
        state = dict(content.get("state") or {})
        return cls(observation_id, est, state, dict(content.get("telemetry") or {}))


# ----------------------------------------------------------------- views
def views_from_observation(obs: Mapping[str, Any], wrist_mount=None) -> dict[str, CameraView]:
    """The observation's RGB-D views with their camera models; a view
    without depth is left out.

    ``wrist_mount``: ``(R_flange_cam, p_flange_cam)`` (OpenCV axes, flange
    frame) of the body the planner holds (knowbody / oracle: B's estimate or
    the truth; native: the datasheet mount): the wrist camera's pose is the
    measured flange pose (telemetry ``R_t`` / ``p_t``) composed with it.
    None: the observation's own ``R_cam`` / ``p_cam`` (what the robot's
    driver reports: its datasheet belief). Table cameras: the declared
    calibration."""
    views, depths = obs.get("views") or {}, dict(obs.get("depths") or {})
    if "wrist" not in depths and obs.get("depth") is not None:
        depths["wrist"] = obs["depth"]
    out = {}
    for cam, rgb in views.items():
        d = depths.get(cam)
        if rgb is None or d is None:
            continue
        h, w = np.shape(d)[:2]
        if cam == "wrist":
            K = np.asarray(obs["K"], float) if obs.get("K") is not None else None
            if K is None:
                k = declared.pinhole_intrinsics("wrist", w, h)
                f, c = (k["fx"], k["fy"]), (k["cx"], k["cy"])
            else:
                f, c = (K[0, 0], K[1, 1]), (K[0, 2], K[1, 2])
            if wrist_mount is not None:
                if obs.get("R_t") is None or obs.get("p_t") is None:
                    continue
                R_t, p_t = np.asarray(obs["R_t"], float), np.asarray(obs["p_t"], float)
                R_fc, p_fc = (np.asarray(x, float) for x in wrist_mount)
                R = R_t @ R_fc @ np.diag(_MJ_TO_CV)  # MuJoCo camera axes (x right, y up, z backward)
                p = p_t + R_t @ p_fc.reshape(3)
            else:
                if obs.get("R_cam") is None or obs.get("p_cam") is None:
                    continue
                R, p = np.asarray(obs["R_cam"], float), np.asarray(obs["p_cam"], float)
        elif cam in declared.TABLE_CAMERAS:
            R_cv, p = declared.table_camera_extrinsics(cam)
            R = R_cv @ np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (x right, y up, z backward), as for the wrist
            k = declared.pinhole_intrinsics(cam, w, h)
            f, c = (k["fx"], k["fy"]), (k["cx"], k["cy"])
        else:
            continue
        out[cam] = CameraView(cam, np.asarray(rgb), np.asarray(d, float), f, c, R, p)
    return out


def wrist_pixel(view: CameraView, app: Mapping, far_split_m: float | None = None) -> dict | None:
    """Where an object is in the wrist IMAGE (pixels and depth): the largest
    connected region of the object's colour that stands above the declared
    ``min_top_z_m`` (heights with the view's mount: flat landmarks of the
    same colour are dropped), and
    of it (``far_split_m``) the pixels at least that much deeper than its
    nearest 2 % (e.g. the duck's body under its head); ``px`` the region's
    pixel centroid [u, v] (centres at index + 0.5), ``depth_m`` its median
    depth, ``n_px``; None when fewer than ``MIN_PIXELS`` pixels are seen."""
    import cv2

    mask = segment(view.rgb, app["hsv"])
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    best = None
    for k in np.argsort(-stats[1:, cv2.CC_STAT_AREA])[:4] + 1:  # the largest regions that stand up
        rows, cols = np.nonzero(lab == k)
        z = view.depth[rows, cols].astype(float)
        ok = np.isfinite(z) & (z > 0.02) & (z < 5.0)
        rows, cols, z = rows[ok], cols[ok], z[ok]
        if len(z) < MIN_PIXELS:
            break
        P, _ = view.points(rows, cols)  # heights only, to drop flat landmarks of the same colour
        if len(P) and float(np.percentile(P[:, 2], 98)) >= app["min_top_z_m"]:
            best = rows, cols, z
            break
    if best is None:
        return None
    rows, cols, z = best
    if far_split_m is not None:
        far = z >= float(np.percentile(z, 2)) + float(far_split_m)
        if int(far.sum()) >= MIN_PIXELS:
            rows, cols, z = rows[far], cols[far], z[far]
    return {"px": [float(np.mean(cols)) + 0.5, float(np.mean(rows)) + 0.5], "depth_m": float(np.median(z)),
            "n_px": int(len(z)), "camera": "wrist", "image_size": [int(view.depth.shape[1]), int(view.depth.shape[0])]}


#: Objects whose wrist-image pixel the skills read (``skill_scene``'s
#: ``objects.<name>.wrist``), with the depth split that selects the part the
#: skill aims at (the duck's body below its head; None: the whole region).
WRIST_TARGETS = {"duck_box": {"duck": lambda g: 0.5 * (g["top_to_body_centre"] - g["body_radius"])},
                 "push_apple": {"apple": lambda g: None}}


def segment(rgb: np.ndarray, hsv_ranges: Sequence) -> np.ndarray:
    """(H, W) bool: pixels inside any of the OpenCV HSV ranges."""
    import cv2

    hsv = cv2.cvtColor(np.ascontiguousarray(rgb, np.uint8), cv2.COLOR_RGB2HSV)
    mask = np.zeros(hsv.shape[:2], np.uint8)
    for lo, hi in hsv_ranges:
        mask |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    return mask > 0


def _in_workspace(P: np.ndarray) -> np.ndarray:
    (x0, x1), (y0, y1), (z0, z1) = WORKSPACE
    return (P[:, 0] >= x0) & (P[:, 0] <= x1) & (P[:, 1] >= y0) & (P[:, 1] <= y1) & (P[:, 2] >= z0) & (P[:, 2] <= z1)


def _regions(view: CameraView, mask: np.ndarray, app: Mapping) -> list[np.ndarray]:
    """Back-projected point sets of the mask's connected regions that fit the
    declared size; the largest first, regions near it merged into it."""
    import cv2

    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    # every region's pixels in one pass: the labelled pixels in row-major order, stably grouped by label
    # (each region's rows / cols as np.nonzero(lab == k) gives them)
    r_all, c_all = np.nonzero(lab)
    order = np.argsort(lab[r_all, c_all], kind="stable")
    ends = np.cumsum(np.bincount(lab[r_all, c_all], minlength=n)[1:])
    cands = []
    for k in range(1, n):
        sel = order[(ends[k - 2] if k > 1 else 0):ends[k - 1]]
        rows, cols = r_all[sel], c_all[sel]
        if rows.size < 3:
            continue
        P, _ = view.points(rows, cols)
        P = P[_in_workspace(P)] if len(P) else P
        if "max_point_z_m" in app and len(P):  # flat / low objects: points above it belong to something else
            P = P[P[:, 2] <= app["max_point_z_m"]]
        if len(P) < 3:
            continue
        # mixed pixels at depth edges back-project between the object and what is behind it: drop points
        # farther from the region's median than the object's declared size
        P = P[np.linalg.norm(P - np.median(P, axis=0), axis=1) <= 0.75 * app["max_extent_m"]]
        if len(P) < 3:
            continue
        top = float(np.percentile(P[:, 2], 98))
        ext = float(np.max(np.percentile(P[:, :2], 98, axis=0) - np.percentile(P[:, :2], 2, axis=0)))
        if top < app["min_top_z_m"] or ext > app["max_extent_m"]:
            continue
        cands.append(P)
    if not cands:
        return []
    cands.sort(key=len, reverse=True)
    main = cands[0]
    c0 = np.median(main[:, :2], axis=0)
    merged = [main] + [P for P in cands[1:] if np.linalg.norm(np.median(P[:, :2], axis=0) - c0)
                       <= 0.5 * app["max_extent_m"]]
    return [np.concatenate(merged)]


def _depth_sigma(z: float) -> float:
    a, b = DEPTH_NOISE_M
    return a + b * z


def _camera_estimate(view: CameraView, P: np.ndarray, app: Mapping) -> dict:
    """One camera's estimate of the object from its points P (N, 3)."""
    shape = app["shape"]
    n = len(P)
    cen = P.mean(axis=0)
    z_cam = float(np.linalg.norm(cen - view.p_base_cam))
    top = float(np.percentile(P[:, 2], 98))
    yaw = None
    extras: dict[str, Any] = {}
    if shape == "sphere":
        r = float(app["radius_m"])
        ray = (cen - view.p_base_cam) / max(z_cam, 1e-9)
        p = cen + (2.0 / 3.0) * r * ray
        bias = r / 4.0
        spread = float(np.sqrt(np.mean(np.sum((P - cen) ** 2, axis=1))))
    elif shape == "upright":
        r = float(app["radius_m"])
        h = cen[:2] - view.p_base_cam[:2]
        h = h / max(float(np.linalg.norm(h)), 1e-9)
        xy = cen[:2] + (2.0 / 3.0) * r * h
        p = np.array([xy[0], xy[1], top - float(app["ref_below_top_m"])])
        bias = r / 4.0 + 0.003
        spread = float(np.sqrt(np.mean(np.sum((P[:, :2] - cen[:2]) ** 2, axis=1))))
        extras["points"] = P
        if len(P) >= 5:  # the horizontal outline's orientation (mod 90 deg for a square body)
            import cv2

            top_pts = P[P[:, 2] >= top - 0.03][:, :2]
            if len(top_pts) >= 5:
                yaw = math.radians(cv2.minAreaRect(top_pts.astype(np.float32))[2])
    else:  # footprint
        import cv2

        rect = cv2.minAreaRect(P[:, :2].astype(np.float32))
        (_, _), (w, hgt), ang = rect
        half = np.asarray(app["half_size_m"], float)
        yaw = math.radians(ang)
        if (w >= hgt) != (half[0] >= half[1]):  # the rectangle's first side along the declared x half-size
            yaw += 0.5 * math.pi
        # centre and size from robust (2 %, 98 %) extents along the rectangle's axes
        cz, sz = math.cos(yaw), math.sin(yaw)
        loc = P[:, :2] @ np.array([[cz, -sz], [sz, cz]])
        lo, hi = np.percentile(loc, 2, axis=0), np.percentile(loc, 98, axis=0)
        mid = 0.5 * (lo + hi)
        cx, cy = np.array([[cz, -sz], [sz, cz]]) @ mid
        w, hgt = (hi - lo)
        off = np.abs(2.0 * half - np.array([w, hgt]))  # missing (occluded) or extra (stray pixels) extent
        p = np.array([cx, cy, float(app["ref_z_m"])])
        bias = float(np.linalg.norm(off)) / 2.0 + 0.002
        spread = float(np.sqrt(np.mean(np.sum((P[:, :2] - [cx, cy]) ** 2, axis=1))))
        extras.update(rect_size_m=(float(w), float(hgt)))
        extras["points"] = P
    var = spread ** 2 / n + _depth_sigma(z_cam) ** 2 + bias ** 2
    return {"p": p, "var": var, "n": n, "top": top, "yaw": yaw, "extras": extras}


def estimate_object(views: Mapping[str, CameraView], name: str, app: Mapping, observation_id: str) -> ObjectEstimate:
    """Fuse the views' estimates of object ``name`` (module docstring)."""
    per: dict[str, dict] = {}
    npx: dict[str, int] = {}
    for cam, v in views.items():
        mask = segment(v.rgb, app["hsv"])
        regs = _regions(v, mask, app)
        npx[cam] = int(len(regs[0])) if regs else 0
        if regs and len(regs[0]) >= MIN_PIXELS:
            per[cam] = _camera_estimate(v, regs[0], app)
    src = (observation_id,) if observation_id else ()
    if not per:
        return ObjectEstimate(name, None, None, "unknown", "+".join(sorted(views)) or "none", src,
                              reason=f"the {name} is not seen in any view (occluded, out of view or fewer than "
                                     f"{MIN_PIXELS} matching pixels)", n_px=npx)
    w = {c: 1.0 / e["var"] for c, e in per.items()}
    W = sum(w.values())
    p = sum(w[c] * per[c]["p"] for c in per) / W
    sigma = math.sqrt(1.0 / W)
    disagree = max(float(np.linalg.norm(per[c]["p"] - p)) for c in per)
    err = max(3.0 * sigma + disagree, MIN_ERROR_M)
    best = max(per, key=lambda c: w[c])
    yaws = [per[c]["yaw"] for c in per if per[c]["yaw"] is not None]
    top = max(per[c]["top"] for c in per)
    extras = dict(per[best]["extras"])
    pts = [per[c]["extras"].get("points") for c in per if per[c]["extras"].get("points") is not None]
    if pts:
        extras["points"] = np.concatenate(pts)
    extras["per_camera"] = {c: {"p_base": per[c]["p"].tolist(), "sigma_m": math.sqrt(per[c]["var"])} for c in per}
    return ObjectEstimate(name, p, err, "supported", "+".join(sorted(per)), src,
                          reason=f"seen in {len(per)} view(s); error = 3 sigma + camera disagreement",
                          yaw=per[best]["yaw"] if per[best]["yaw"] is not None else (yaws[0] if yaws else None),
                          top_z=top, n_px=npx, extras=extras)


# ------------------------------------------------------------ task state
def _flange(obs: Mapping[str, Any]) -> np.ndarray | None:
    p = obs.get("p_base_flange", obs.get("p_t"))
    return None if p is None else np.asarray(p, float)


def grasp_evidence(obj: str, now: ObjectEstimate | None, prev: Percept | None, obs: Mapping) -> dict:
    """Held iff the object's estimate moved with the flange between the
    previous and this observation (the fingers were already closed on
    something then, the flange moved >= 2 cm, the object's displacement
    matches it within both estimates' errors + 1 cm) and the fingers are
    not fully closed; unknown when either estimate is unknown
    or the flange did not move (then only proximity is reported)."""
    opening = float(obs.get("opening", math.nan))
    pf = _flange(obs)
    out: dict[str, Any] = {"held": None, "held_reason": "", "opening_m": opening}
    if now is None or not now.known:
        out["held_reason"] = f"the {obj} is not seen: grasp unknown"
        return out
    if pf is not None:
        out["object_to_flange_m"] = float(np.linalg.norm(now.p_base - pf))
    if not (math.isfinite(opening) and opening > 0.004):
        out.update(held=False, held_reason="the fingers are closed (nothing between them)")
        return out
    before = None if prev is None else prev.estimates.get(obj)
    pf0 = None if prev is None else _flange(prev.telemetry)
    if before is None or not before.known or pf0 is None or pf is None:
        out["held_reason"] = "no earlier estimate to compare: grasp unknown"
        return out
    open0 = float(prev.telemetry.get("opening_m", math.nan))
    if not (math.isfinite(open0) and 0.004 < open0 < declared.GRIPPER_STROKE_M - 0.01):
        out["held_reason"] = ("the fingers were open (or closed on nothing) at the earlier observation: nothing "
                              "to follow yet, grasp unknown")
        return out
    d_f = pf - pf0
    d_o = now.p_base - before.p_base
    if float(np.linalg.norm(d_f)) < 0.02:
        out["held"] = prev.state.get("held") if prev is not None else None
        out["held_reason"] = "the flange did not move since the last observation: grasp evidence carried over"
        return out
    tol = float(now.error_m) + float(before.error_m) + 0.01
    gap = float(np.linalg.norm(d_o - d_f))
    out["moved_with_flange_m"] = gap
    # between tol and 3 tol (a turned object's reference point moves too): unknown, not "dropped"
    out["held"] = True if gap <= tol else (False if gap > 3.0 * tol else None)
    out["held_reason"] = (f"the {obj} moved with the flange (|d_obj - d_flange| {gap * 1e3:.0f} mm <= "
                          f"{tol * 1e3:.0f} mm)" if out["held"] else
                          f"the {obj} did not follow the flange ({gap * 1e3:.0f} mm > {tol * 1e3:.0f} mm)"
                          + ("" if out["held"] is False else ": unclear"))
    return out


def _region_pixels(view: CameraView, hsv, box_c, box_R, box_half) -> tuple[np.ndarray, np.ndarray]:
    """Points of pixels of ``hsv`` colour whose back-projection lies in the
    box (centre, rotation, half sizes) and their depths."""
    mask = segment(view.rgb, hsv)
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return np.zeros((0, 3)), np.zeros(0)
    P, ok = view.points(rows, cols)
    z = view.depth[rows, cols][ok]
    local = (P - box_c) @ box_R
    inside = np.all(np.abs(local) <= box_half, axis=1)
    return P[inside], z[inside]


def sense_task_state(task: str, views: Mapping[str, CameraView], est: Mapping[str, ObjectEstimate],
                     obs: Mapping[str, Any], prev: Percept | None) -> dict:
    """Sensed task state from images + telemetry (module docstring)."""
    from knowbody_jax.harness.robot import MANIPULATED_OBJECT

    obj = MANIPULATED_OBJECT.get(task)
    out: dict[str, Any] = {"source": "perception (RGB-D views + telemetry)", "task": task}
    if obj is not None:
        out.update(grasp_evidence(obj, est.get(obj), prev, obs))
        out["held_object"] = obj if out.get("held") else None
    if task == "marker_write":
        out.update(_ink(views, est.get("paper"), prev))
    if task == "pour":
        out.update(_water(views, est.get("bottle_dst"), est.get("bottle_src")))
    return out


def _ink(views, paper: ObjectEstimate | None, prev: Percept | None) -> dict:
    app = TASK_STATE_APPEARANCE["marker_write"]["ink"]
    wrist = views.get("wrist")
    if wrist is None or paper is None or not paper.known or paper.yaw is None:
        return {"ink_px": None, "ink_reason": "the paper is not seen in the wrist (top) view: ink unknown"}
    half = np.asarray(OBJECT_APPEARANCE["marker_write"]["paper"]["half_size_m"], float)
    c, s = math.cos(paper.yaw), math.sin(paper.yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.array([paper.p_base[0], paper.p_base[1], 0.5 * app["max_height_m"]])
    P, _ = _region_pixels(wrist, app["hsv"], centre, R, np.array([half[0], half[1], 0.5 * app["max_height_m"]]))
    n = int(len(P))
    prev_n = None if prev is None else prev.state.get("ink_px")
    ext = None
    if n >= 3:
        loc = (P - centre) @ R
        ext = [float(np.ptp(loc[:, 0])), float(np.ptp(loc[:, 1]))]
    return {"ink_px": n, "ink_px_new": None if prev_n is None else n - int(prev_n), "ink_extent_m": ext,
            "ink_points_base": P[:, :2].tolist() if n else [],
            "ink_reason": "dark pixels on the paper region in the wrist view"}


def water_count(view: CameraView, hsv, box_c, box_R, box_half, radius_m: float, floor_z: float) -> float:
    """Water spheres (sphere equivalents) in a bottle's inner box from one
    RGB-D view: the volume under the seen water surface, sum over the water
    pixels in the box of (height above the inner floor) x (pixel footprint
    (z/fx)(z/fy)), ``floor_z`` the inner floor's height (base z, m), over
    the volume a sphere puts under its seen surface
    (pi r^2 x 5/3 r: a disc whose mean seen height is r + 2/3 r above the
    floor; a column of k stacked spheres gives (2k - 1/3) pi r^3, within
    10 % of k times it). Spheres hidden under others are counted by the
    height of those above them, which a count of seen areas misses (a pile
    seen from above shows its top layer only)."""
    P, z = _region_pixels(view, hsv, box_c, box_R, box_half)
    if not len(z):
        return 0.0
    h = np.clip(P[:, 2] - float(floor_z), 0.0, None)
    z = np.asarray(z, float)
    area = (z / view.f[0]) * (z / view.f[1])
    return float(np.sum(h * area) / (math.pi * radius_m ** 3 * 5.0 / 3.0))


def _water(views, dst: ObjectEstimate | None, src: ObjectEstimate | None) -> dict:
    app = TASK_STATE_APPEARANCE["pour"]["water"]
    r = float(app["radius_m"])
    out: dict[str, Any] = {"water_n": int(app["n"])}
    for key, e, geo_name in (("water_in_target", dst, "bottle_dst"), ("water_in_source", src, "bottle_src")):
        if e is None or not e.known:
            out[key] = None
            continue
        geo = OBJECT_APPEARANCE["pour"][geo_name]["geometry"]
        half = np.asarray(geo["inner_half_size"], float) + np.array([0.004, 0.004, 0.004])
        # the inner box's floor sits inner_centre_z - inner_half_z above the bottle's base (the footprint's
        # reference is the table, the upright's p its base); the box turns with the bottle's sensed yaw
        base_z = 0.0 if geo_name == "bottle_dst" else float(e.p_base[2])
        c = np.array([e.p_base[0], e.p_base[1], base_z + float(geo["inner_centre_z"])])
        R = _rz(e.yaw or 0.0)
        best = 0.0
        if geo_name == "bottle_dst":
            floor = float(c[2]) - float(geo["inner_half_size"][2])
            best = max((water_count(v, app["hsv"], c, R, half, r, floor) for v in views.values()), default=0.0)
        else:  # the source's own blue walls share the water's hue: a volume under them would count the walls
            for v in views.values():
                _, z = _region_pixels(v, app["hsv"], c, np.eye(3), half)
                if len(z):
                    area_px = math.pi * (v.f[0] * r / np.asarray(z, float)) ** 2
                    best = max(best, float(np.sum(1.0 / area_px)))
        out[key] = int(min(round(best), int(app["n"])))
    return out


# ------------------------------------------------------------- pipeline
def perceive(obs: Mapping[str, Any], task: str, observation_id: str, prev: Percept | None = None, *,
             wrist_mount=None) -> Percept:
    """Estimates of every declared object of ``task`` and the sensed task
    state, from one observation (module docstring); ``wrist_mount``: the
    planner's body's wrist mount (``views_from_observation``)."""
    apps = OBJECT_APPEARANCE.get(task, {})
    views = views_from_observation(obs, wrist_mount=wrist_mount)
    est = {name: estimate_object(views, name, app, observation_id) for name, app in apps.items()}
    wrist = views.get("wrist")
    for name, split in WRIST_TARGETS.get(task, {}).items():
        e = est.get(name)
        if wrist is not None and e is not None and e.known:
            w = wrist_pixel(wrist, apps[name], split(apps[name]["geometry"]))
            if w is not None:
                est[name] = dataclasses.replace(e, extras=dict(e.extras) | {"wrist": w})
    R_t = obs.get("R_t", obs.get("R_base_flange"))
    tel = {"p_base_flange": None if _flange(obs) is None else _flange(obs).tolist(),
           "R_base_flange": None if R_t is None else np.asarray(R_t, float).tolist(),
           "opening_m": float(obs.get("opening", math.nan)), "time_s": obs.get("time_s")}
    state = sense_task_state(task, views, est, obs, prev)
    return Percept(observation_id, est, state, tel)


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def skill_scene(task: str, percept: Percept) -> dict:
    """The object fields the task skills read, from the estimates plus the
    declared geometry; objects with an unknown estimate are left out and
    listed in ``unknown``."""
    objs: dict[str, Any] = {}
    unknown = []
    geo = {k: v["geometry"] for k, v in OBJECT_APPEARANCE.get(task, {}).items()}
    for name, e in percept.estimates.items():
        if not e.known:
            unknown.append(name)
            continue
        g, p = geo[name], np.asarray(e.p_base, float)
        rec: dict[str, Any] = {"p": p.tolist(), "error_m": e.error_m, "source_ids": list(e.source_ids)}
        if e.extras.get("wrist") is not None:  # the object's wrist-image pixel and depth (no extrinsics)
            rec["wrist"] = dict(e.extras["wrist"])
        if name == "duck":
            top = float(e.top_z)
            pts = e.extras.get("points")
            head = body = p[:2]
            if pts is not None and len(pts) >= 10:
                hi, lo = pts[pts[:, 2] > top - 0.025], pts[pts[:, 2] < top - 0.045]
                if len(hi) >= 3 and len(lo) >= 3:
                    head, body = np.median(hi[:, :2], axis=0), np.median(lo[:, :2], axis=0)
            v = np.asarray(head) - np.asarray(body)
            yaw = math.atan2(v[1], v[0]) if np.linalg.norm(v) > 0.008 else 0.0
            rec.update(body_centre=[float(p[0]), float(p[1]), top - g["top_to_body_centre"]],
                       body_radius=g["body_radius"], head_radius=g["head_radius"], yaw=yaw,
                       head_centre=[float(p[0] + 0.02 * math.cos(yaw)), float(p[1] + 0.02 * math.sin(yaw)),
                                    top - g["top_to_head_centre"]])
        elif name in ("paper_box", "bottle_dst"):
            R = _rz(e.yaw or 0.0)
            half = list(g["inner_half_size"])
            rec.update(R=R.tolist(), inner={"p": [float(p[0]), float(p[1]), float(p[2]) + g["inner_centre_z"]],
                                            "R": R.tolist(), "half_size": half})
        elif name == "apple":
            rec.update(radius=g["radius"])
        elif name in ("paper_region", "paper"):
            yaw = e.yaw or 0.0
            R = _rz(yaw)
            rec.update(R=R.tolist(), half_size=list(g["half_size"]), top_z=g["top_z"])
            if name == "paper":  # digit "up" along the long side, pointing away from the robot
                long_axis = R[:, 0] if g["half_size"][0] >= g["half_size"][1] else R[:, 1]
                up = long_axis if long_axis[0] >= 0 else -long_axis
                right = np.array([up[1], -up[0], 0.0])
                rec.update(digit_up=up.tolist(), digit_right=right.tolist())
        elif name == "marker":
            rec.update(radius=g["radius"], top=[float(p[0]), float(p[1]), float(p[2]) + g["centre_to_top_site"]],
                       tip=[float(p[0]), float(p[1]), float(p[2]) - g["centre_to_tip"]])
        elif name == "bottle_src":
            origin = p
            Rb = _rz(e.yaw or 0.0)  # upright, yaw from the outline (mod 90 deg: a square body)
            rec.update(p=origin.tolist(), R=Rb.tolist(), yaw=e.yaw, orientation_sensed=False,
                       outer_half_size=list(g["outer_half_size"]),
                       inner={"p": [float(origin[0]), float(origin[1]), float(origin[2]) + g["inner_centre_z"]],
                              "R": Rb.tolist(), "half_size": list(g["inner_half_size"])})
        objs[name] = rec
    if task == "pour":
        w = TASK_STATE_APPEARANCE["pour"]["water"]
        objs["water"] = {"n": int(w["n"]), "radius": float(w["radius_m"])}
    return {"task": task, "objects": objs, "unknown": unknown, "observation_id": percept.observation_id,
            "flange": dict(percept.telemetry),
            "source": "perception (RGB-D views, declared appearance and sizes)"}


# ------------------------------------------------------ sensing-only view
class SensingRobot:
    """A sensing-only view of a robot for planners, skills and the reviewer:
    ``telemetry()``, ``observe()``, ``name`` and the declared scene; the
    simulator's privileged accessors (``privileged``, ``sensed``,
    ``success``, ``touching_pads`` ...) are not reachable through it."""

    _ALLOWED = ("telemetry", "observe", "name", "declared_scene")

    def __init__(self, robot):
        object.__setattr__(self, "_robot", robot)

    def __getattr__(self, name: str):
        if name in self._ALLOWED:
            return getattr(self._robot, name)
        raise AttributeError(f"{name!r} is not available from sensing (privileged simulator state is the "
                             "judge's only)")
