"""Initialization B0 = C(tau_0, H): record -> fit -> publish.

Paper: section "Body Representation and Initialization" ("Initialize from
one off-task trajectory": d_m^eef = R_m^T (p_{m+1} - p_m) paired with the
actual before/after observations; "Each component records whether it derives
from the seed trajectory, declared hardware, an independent measurement, or
a later interaction"), eq:method_projection, appendix "Body Estimation".

The workflow is three steps; only ``record`` touches the robot.

1. ``record(store, config, recorder)`` -> ``Recorded`` (evidence ids): the
   declared-hardware record (C's data from H), tau_0 with wrist RGB-D
   (every observation as telemetry content + PNG / ``.npy`` blobs, request
   and achieved motion, each move's tracked corners as a ``measurement``
   citing both observations and the achieved motion) and the fingertip
   survey (third-person RGB-D reconstructions at ``survey_openings`` x
   ``survey_poses``, one ``measurement`` per camera view). The recorder is
   the simulated robot by default (``sim.survey.SimRecorder``).
2. ``fit(evidence, recorded, config)`` -> ``Fitted``: pure in the evidence
   (reads only the records ``recorded`` names; same records -> same R and
   G). R: ``estimators.response.fit_response_with_masks`` on the move
   transitions (gripper actions and the orientation move carry no
   translation pair). G: per surveyed opening, the declared 2F-85 datasheet
   fingertip (``body.declared``, half-width ``declared_error_m``) and every
   visible reconstruction, pooled by ``estimators.offsets.pool_offsets``
   (componentwise median and envelope); the fingers' closing axis from the
   separate pad reconstructions (``estimate_closing_axis``); the wrist
   camera mount: rotation from R (hand-eye from translations), lever arm in
   the plane of tau_0's wrist rotation from the rotating moves' tracked
   depth, the rest from the datasheet with a wide error
   (``estimate_wrist_mount``).

   On a robot that deviates from its datasheet (``sim.hardware``) the
   recorder runs tau_0 and the survey on the sampled robot and reports
   what its driver would (encoder joints, declared-FK flange poses,
   datasheet mounts; ``sim.survey``), while C is the datasheet's: B0's
   estimates are what tells the two apart. ``oracle_body`` swaps G's
   estimates for ground truth (the oracle planner's body).
3. ``publish(store, recorded, fitted, config)`` -> ``InitResult``: the fit
   and pooling ``measurement`` records, C (declared hardware), G, R, D
   (image box, motion range, excitation rank, measured openings), V
   (sources, the seed fit's whole-transition holdouts), each with its
   provenance, published into the registry as B0.

``initialize_body`` runs the three. ``declared_body`` is a body from H
alone (no trajectory), for tests and benchmarks.

Frames: base = world; the end-effector frame is the flange (``R_t``, ``p_t``
of ``sim.control.observe``). Camera frames in C are OpenCV's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import knowbody_jax  # noqa: F401  (XLA flags before jax)
from knowbody_jax.body import declared
from knowbody_jax.body.codec import (decode_value, encode_response, json_number, record_observation,
                                     response_config_for)

__all__ = [
    "InitConfig",
    "Recorded",
    "Fitted",
    "InitResult",
    "record",
    "recorded_of",
    "fit",
    "publish",
    "initialize_body",
    "declared_fingertip",
    "declared_body",
    "build_transitions",
    "declared_closing_axis",
    "estimate_closing_axis",
    "estimate_wrist_mount",
    "oracle_body",
    "WRIST_OFFSET_TOLERANCE_M",
    "CLOSING_AXIS_MIN_BASELINE_M",
    "MOUNT_MIN_ROTATION_DEG",
    "lever_arm_from_rotations",
    "main",
]


@dataclasses.dataclass(frozen=True)
class InitConfig:
    """Settings of the B0 workflow (all hashable)."""

    seed: int = 0
    episode_id: str = "tau0"
    width: int = declared.WRIST_MODE[0]  # wrist camera mode (px)
    height: int = declared.WRIST_MODE[1]
    survey_width: int = declared.SURVEY_MODE[0]  # third-person survey renders (px)
    survey_height: int = declared.SURVEY_MODE[1]
    survey_openings: tuple[float, ...] = declared.GRIPPER_OPENINGS_M
    survey_poses: tuple[tuple[float, float, float, float], ...] = ((0.50, 0.02, 0.30, 1.5708),
                                                                 (0.56, -0.04, 0.26, 1.25))
    survey_cameras: tuple[str, ...] = ("left", "right")
    depth_noise_m: float = 0.0005
    extrinsic_noise_m: float = 0.001
    extrinsic_noise_rad: float = 0.001
    declared_error_m: float = 0.002
    min_pad_pixels: int = 20
    max_transitions: int = 64  # padding T of the response fit
    store_images: bool = True
    allow_existing: bool = False  # publish even if the registry already has a body


@dataclasses.dataclass(frozen=True)
class Recorded:
    """What ``record`` wrote to E: the ids ``fit`` reads, and C's data."""

    episode_id: str
    C_data: Mapping[str, Any]
    declared_record_id: str
    observation_ids: tuple[str, ...]
    correspondence_record_ids: tuple[str, ...]  # one per move transition
    reconstruction_record_ids: tuple[str, ...]  # one per survey view
    counts: Mapping[str, int]


@dataclasses.dataclass(frozen=True)
class Fitted:
    """What ``fit`` computed from the evidence (numpy / JSON only).

    response: the ResponseModel (numpy leaves); response_config; stats (JSON);
    used: per correspondence record, used by the fit; geometry: G's
    fingertip table (openings, r_ee, envelope, valid, n_sources);
    per_opening: the pooled sources per opening (JSON); closing_axis /
    wrist_mount: G's closing axis and wrist-camera mount estimates (JSON-
    able, with their diagnostics), or None when the evidence has none."""

    response: Any
    response_config: Any
    stats: Mapping[str, Any]
    used: tuple[bool, ...]
    geometry: Mapping[str, np.ndarray]
    per_opening: tuple[Mapping[str, Any], ...]
    closing_axis: Mapping[str, Any] | None = None  # G["closing_axis"] (estimate_closing_axis), None: no source
    wrist_mount: Mapping[str, Any] | None = None  # G["cameras"]["wrist"] (estimate_wrist_mount), None: no fit


@dataclasses.dataclass(frozen=True)
class InitResult:
    """What ``initialize_body`` produced."""

    body_id: str
    knowledge_id: str
    body: Any  # store.Body
    provenance: dict
    response_stats: dict
    fingertip: dict  # opening -> pooled r_ee, envelope, n_sources
    record_counts: dict
    observation_ids: tuple[str, ...]
    transition_record_ids: tuple[str, ...]  # correspondence records, one per transition

    def summary(self) -> dict:
        return {"body_id": self.body_id, "knowledge_id": self.knowledge_id,
                "config_id": self.body.config_id, "component_versions": self.body.component_versions,
                "provenance": {k: v.to_json() | {"source_ids": f"{len(v.source_ids)} ids"}
                               for k, v in self.provenance.items()},
                "response": self.response_stats, "fingertip": self.fingertip, "records": self.record_counts}


def _status_word(code) -> str:
    from knowbody_jax.status import Status

    return Status(int(np.asarray(code))).word


def declared_fingertip(C_data: Mapping, opening: float) -> np.ndarray:
    """Datasheet fingertip centre (flange frame) at ``opening`` (m) under C's
    declared tcp (``declared.fingertip_from_tcp``)."""
    return declared.fingertip_from_tcp(decode_value(C_data["tcp"]["R_ee_tcp"]),
                                       decode_value(C_data["tcp"]["p_ee_tcp"]), opening)


def build_transitions(corrs: Sequence, d_ee: Sequence, rotvec_ee: Sequence, groups: Sequence[int],
                      t_max: int, dtype=None):
    """Padded ``estimators.response.Transitions`` (T = t_max) from per-move
    correspondences (objects with ``xi``, ``xi_next``, ``depth_next``, ``valid``)."""
    import jax.numpy as jnp

    from knowbody_jax.body.snapshot import float_dtype
    from knowbody_jax.estimators.response import Transitions

    n = len(corrs)
    if n > t_max:
        raise ValueError(f"{n} transitions exceed the padding t_max={t_max}")
    N = corrs[0].xi.shape[0] if n else 1
    xi = np.full((t_max, N, 2), 0.5)
    xin = np.full((t_max, N, 2), 0.5)
    Z = np.ones((t_max, N))
    cv = np.zeros((t_max, N), bool)
    d = np.zeros((t_max, 3))
    rv = np.zeros((t_max, 3))
    g = np.zeros(t_max, np.int32)
    valid = np.zeros(t_max, bool)
    for t, c in enumerate(corrs):
        xi[t], xin[t], cv[t] = c.xi, c.xi_next, c.valid
        Z[t] = np.where(c.valid, c.depth_next, 1.0)
        d[t], rv[t], g[t], valid[t] = d_ee[t], rotvec_ee[t], groups[t], True
    dt = float_dtype() if dtype is None else dtype
    f = lambda a: jnp.asarray(a, dt)  # noqa: E731
    return Transitions(xi=f(xi), xi_next=f(xin), depth_next=f(Z), corr_valid=jnp.asarray(cv), d_ee=f(d),
                       rotvec_ee=f(rv), group=jnp.asarray(g), valid=jnp.asarray(valid))


# ---------------------------------------------- closing axis, wrist mount
#: Stated error (m, half-width per flange axis) of a wrist-camera offset that
#: tau_0 cannot estimate: the installation tolerance of a re-mounted camera
#: (issue #15 names about 1.5 cm per axis in the gripper frame; the hand's
#: -45 deg mount spreads that over two flange axes), rounded up.
WRIST_OFFSET_TOLERANCE_M = 0.025
#: Pad-centre baselines (m) shorter than this carry no closing-axis evidence
#: (the closed pads touch: 8 mm apart, a mm of noise is 7 degrees).
CLOSING_AXIS_MIN_BASELINE_M = 0.03
#: tau_0 moves that turn the wrist at least this much (deg) carry lever-arm
#: evidence for the wrist-camera offset (estimate_wrist_mount).
MOUNT_MIN_ROTATION_DEG = 5.0


def _rot_about(n, theta: float) -> np.ndarray:
    """Rotation by ``theta`` (rad) about the unit axis ``n`` (Rodrigues)."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def declared_closing_axis(C_data: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """(closing axis, approach axis) in the flange frame under C's declared
    tcp: ``R_ee_tcp @ FINGER_CLOSING_AXIS_TCP`` and ``R_ee_tcp[:, 2]``."""
    R = np.asarray(decode_value(C_data["tcp"]["R_ee_tcp"]), float)
    return R @ np.asarray(declared.FINGER_CLOSING_AXIS_TCP, float), R[:, 2]


def estimate_closing_axis(reconstructions: Sequence[tuple[str, Mapping]], C_data: Mapping,
                          config: "InitConfig | None" = None) -> dict | None:
    """The fingers' closing axis in the flange frame (G["closing_axis"]) from
    the survey's separate pad reconstructions, or None without evidence.

    Per visible view: d(g) = left pad centre - right pad centre (flange
    frame) at opening g. A single view's d is biased by what that camera
    sees of each pad (a few degrees, opposite for the two table cameras),
    but the bias barely changes with the opening, so the estimate uses the
    change of d between two openings g_i < g_j of the same camera and
    survey pose (views whose pads are closer than the baseline below are
    not used: closed pads touch and the finger capsules hide most of them):
    Delta = d(g_j) - d(g_i), projected onto the plane normal to
    the declared approach axis n (the 2F-85's finger slides move both pads
    back by the same amount, so the true Delta is lateral; asymmetric pad
    extensions cancel in it). Pairs with a baseline |Delta| below
    ``CLOSING_AXIS_MIN_BASELINE_M`` are not used. Each pair gives the angle
    theta_k of Delta about n from the declared closing axis, with a stated
    half-width e_k = atan((pixel footprint + depth noise) / |Delta|) +
    extrinsic angle noise (the calibration's position error cancels within
    one camera). Pooled as ``estimators.offsets`` pools points: theta =
    median theta_k, envelope = max |theta_k - theta| + e_k (deg). Returns
    the axis (cos theta a0 + sin theta (n x a0)), the yaw theta about n, the
    envelope, the record ids used and per-pair details; also the median
    out-of-plane tilt of the open views' d (a diagnostic of asymmetric
    pads)."""
    a0, n = declared_closing_axis(C_data)
    b0 = np.cross(n, a0)
    dn = 0.0 if config is None else float(config.depth_noise_m)
    er = 0.0 if config is None else float(config.extrinsic_noise_rad)
    groups: dict[tuple, list] = {}
    tilts: list[float] = []
    excluded: list[dict] = []
    for rid, c in reconstructions:
        if not c.get("visible") or "pad_left_center_ee" not in c:
            continue
        d = np.asarray(c["pad_left_center_ee"], float) - np.asarray(c["pad_right_center_ee"], float)
        base = float(np.linalg.norm(d - (d @ n) * n))
        if not base >= CLOSING_AXIS_MIN_BASELINE_M:  # closed pads: touching, mostly hidden by the fingers
            excluded.append({"record_ids": [rid], "source": c.get("source", ""),
                             "openings_m": [float(c["opening_m"])], "baseline_m": base,
                             "reason": f"pads {base:.4f} m apart < {CLOSING_AXIS_MIN_BASELINE_M} m: closed pads "
                                       "are mostly hidden by the finger capsules"})
            continue
        tilts.append(float(np.degrees(np.arctan2(d @ n, base))))
        groups.setdefault((c.get("camera"), c.get("survey_pose")), []).append(
            (float(c["opening_m"]), d, rid, c.get("source", ""), float(c.get("pixel_footprint_m", 0.0))))
    used: list[dict] = []
    for key in sorted(groups, key=str):
        views = sorted(groups[key], key=lambda v: v[0])
        for i in range(len(views)):
            for j in range(i + 1, len(views)):
                (gi, di, ri, src, fi), (gj, dj, rj, _, fj) = views[i], views[j]
                D = dj - di
                Dp = D - (D @ n) * n
                base = float(np.linalg.norm(Dp))
                item = {"record_ids": [ri, rj], "source": src, "openings_m": [gi, gj], "baseline_m": base}
                if not base >= CLOSING_AXIS_MIN_BASELINE_M:
                    excluded.append(item | {"reason": f"baseline {base:.4f} m < {CLOSING_AXIS_MIN_BASELINE_M} m"})
                    continue
                item.update(angle_deg=float(np.degrees(np.arctan2(Dp @ b0, Dp @ a0))),
                            err_deg=float(np.degrees(np.arctan2(max(fi, fj) + dn, base) + er)))
                used.append(item)
    if not used:
        return None
    ang = np.array([u["angle_deg"] for u in used])
    theta = float(np.median(ang))
    env = float(np.max(np.abs(ang - theta) + np.array([u["err_deg"] for u in used])))
    axis = _rot_about(n, np.radians(theta)) @ a0
    ids = sorted({r for u in used for r in u["record_ids"]})
    return {"closing_axis_flange": axis.tolist(), "envelope_deg": env, "yaw_from_declared_deg": theta,
            "approach_axis_flange": n.tolist(), "declared_closing_axis_flange": a0.tolist(),
            "n_sources": len(used), "source_ids": ids,
            "tilt_deg_median": float(np.median(tilts)) if tilts else None,
            "estimator": "median angle about the approach axis of the pad-centre difference's change between "
                         "two openings (same camera and pose), envelope max(|theta_k - theta| + e_k)",
            "sources": used, "excluded": excluded}


def _polar_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _angle_deg(R_a, R_b) -> float:
    M = np.asarray(R_a).T @ np.asarray(R_b)
    c = 0.5 * (np.trace(M) - 1.0)
    s = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return float(np.degrees(np.arctan2(s, c)))


def lever_arm_from_rotations(moves: Sequence[Mapping], R_flange_cam, intrinsics: Mapping, image_size) -> dict | None:
    """The wrist camera's lever arm p (flange frame) in the plane of tau_0's
    wrist rotations, from tracked static points with depth (hand-eye,
    AX = XB with X's rotation known).

    A static point seen at P_b (camera, before) and P_a (after) satisfies
    P_b = R_fc^T R_rel R_fc P_a + R_fc^T ((R_rel - I) p + d), so each
    tracked point gives y = R_fc P_b - R_rel R_fc P_a - d = (R_rel - I) p
    (R_rel, d: the flange motion from telemetry, flange frame). Per move
    the componentwise median of y is solved by the pseudo-inverse of
    (R_rel - I) (rank 2: the component along the rotation axis stays
    unknown); moves are pooled by least squares. P from the declared
    intrinsics, normalized coordinates ``xi`` (px / W) and the tracked
    depths. Returns p_perp (3,), the rotation axis (unit, of the largest
    move), the per-move estimates, the spread (MAD-based sigma of y / the
    smallest in-plane gain 2 sin(theta/2)), the median point range and the
    number of points; None without a move with >= 8 valid points."""
    from scipy.spatial.transform import Rotation

    R_fc = np.asarray(R_flange_cam, float)
    W, H = float(image_size[0]), float(image_size[1])
    fx, fy, cx, cy = (float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy"))
    A_rows, b_rows, per, ranges, n_pts, sig = [], [], [], [], 0, []
    axis, best = None, 0.0
    for m in moves:
        v = (np.asarray(m["valid"], bool) & np.all(np.isfinite(m["xi"]), -1) & np.all(np.isfinite(m["xi_next"]), -1)
             & (np.asarray(m["depth_before"], float) > 0) & (np.asarray(m["depth_next"], float) > 0))
        if int(v.sum()) < 8:
            continue

        def P(xi, Z):
            u, w = xi[:, 0] * W, xi[:, 1] * H
            return np.stack([(u - cx) / fx * Z, (w - cy) / fy * Z, Z], 1)

        Pb = P(np.asarray(m["xi"], float)[v], np.asarray(m["depth_before"], float)[v])
        Pa = P(np.asarray(m["xi_next"], float)[v], np.asarray(m["depth_next"], float)[v])
        R_rel = Rotation.from_rotvec(np.asarray(m["rotvec_ee"], float)).as_matrix()
        y = Pb @ R_fc.T - (Pa @ R_fc.T) @ R_rel.T - np.asarray(m["d_ee"], float)[None, :]
        ym = np.median(y, axis=0)
        s = 1.4826 * np.median(np.abs(y - ym[None, :]), axis=0) / np.sqrt(len(y))
        M = R_rel - np.eye(3)
        th = float(np.linalg.norm(m["rotvec_ee"]))
        gain = 2.0 * np.sin(0.5 * th)
        A_rows.append(M)
        b_rows.append(ym)
        sig.append(float(np.max(s)) / max(gain, 1e-9))
        ranges.append(float(np.median(np.linalg.norm(Pb, axis=1))))
        n_pts += int(len(y))
        per.append({"record_id": m["record_id"], "rotation_deg": float(np.degrees(th)), "n_points": int(len(y)),
                    "p_perp": (np.linalg.pinv(M, rcond=1e-6) @ ym).tolist()})
        if th > best:
            best, axis = th, np.asarray(m["rotvec_ee"], float) / th
    if not A_rows:
        return None
    A, b = np.concatenate(A_rows, 0), np.concatenate(b_rows, 0)
    p_perp = np.linalg.pinv(A, rcond=1e-3) @ b
    p_perp = p_perp - (p_perp @ axis) * axis
    return {"p_perp": p_perp, "axis": axis, "moves": per, "sigma_m": float(max(sig)),
            "median_range_m": float(np.median(ranges)), "n_points": n_pts,
            "min_rotation_deg": float(min(u["rotation_deg"] for u in per))}


def estimate_wrist_mount(response, C_data: Mapping, closing_axis: Mapping | None, rotvecs_flange: Sequence,
                         config: "InitConfig | None" = None, *, rotating_moves: Sequence[Mapping] = ()) -> dict:
    """The wrist camera's mount on the flange (G["cameras"]["wrist"]) from
    the fitted response R (hand-eye from translations: eq:response_
    parameterization, [a; b; c] = K_n R_cam_ee).

    Rotation: ``estimators.calibration.rotation_from_response`` (rows of
    [a; b; c] about the declared principal point, normalized, nearest
    rotation; needs no focal length and no prior: a camera installed rolled
    by 90 or 180 degrees comes out as such). R_ee_cam = R_cam_ee^T (OpenCV
    axes). Its error: the 97.5th percentile angle over 400 draws of
    (a, b, c) from R's covariance ``cov_abc`` (seeded by ``config.seed``),
    plus half the worst non-orthogonality of the normalized rows (model
    error the covariance does not see), and never less than R's holdout
    direction error. The implied normalized focal lengths are reported
    next to the declared ones.

    Offset: tau_0 is (by design) near-pure translation; its wrist rotations
    span one axis at most (``calibration.rotation_excitation`` of the chained
    move rotations, reported), so the full lever arm is not identifiable
    from it (the hand-eye condition: the component along the rotation axis
    is unobservable). The start: the datasheet offset turned about the
    approach axis by the hand yaw estimated from the closing axis (the
    camera is mounted on the gripper), with a stated error (half-width per
    flange axis) of ``WRIST_OFFSET_TOLERANCE_M`` plus the yaw envelope
    times the lever arm. Where tau_0 has moves that turn the wrist by at
    least ``MOUNT_MIN_ROTATION_DEG`` with tracked points and depth
    (``rotating_moves``), the components perpendicular to that rotation axis
    are estimated (``lever_arm_from_rotations``) with a stated half-width
    3 sigma + rotation error x median point range + 2 mm (telemetry); the
    component along the axis stays the datasheet's. ``offset_error_axes_m``
    gives the half-width per flange axis, ``offset_error_m`` their maximum.

    Returns a dict with "status" ("supported" or "unknown" with "reason");
    when supported, "R_ee_cam", "p_ee_cam", "rotation_error_deg",
    "offset_error_m" and diagnostics (JSON-able)."""
    import jax.numpy as jnp
    from scipy.spatial.transform import Rotation

    from knowbody_jax.estimators import calibration as cal

    cam = C_data["cameras"]["wrist"]
    R_decl = np.asarray(decode_value(cam["R_ee_cam"]), float)
    p_decl = np.asarray(decode_value(cam["p_ee_cam"]), float)
    intr = cam["intrinsics"]
    seed = 0 if config is None else int(config.seed)
    out: dict[str, Any] = {"mount": declared.EE_FRAME, "axes": "opencv", "camera": "wrist"}
    status, rank = int(np.asarray(response.status)), int(np.asarray(response.rank))
    if status != 0 or rank != 3:
        return out | {"status": "unknown", "reason": f"the response fit is not a rank-3 supported fit "
                                                    f"(status {_status_word(status)}, rank {rank}): the "
                                                    "rotation is not identifiable"}
    pn = (float(intr["cx"]) / float(intr["width"]), float(intr["cy"]) / float(intr["height"]))
    abc = np.stack([np.asarray(response.a, float), np.asarray(response.b, float), np.asarray(response.c, float)])
    R_ce, fn_ = cal.rotation_from_response(*(jnp.asarray(v) for v in abc), pn)
    R_ce = np.asarray(R_ce, float)
    R_ec = R_ce.T
    cov = np.asarray(response.cov_abc, float)
    cov = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(cov)
    L = V * np.sqrt(np.clip(w, 0.0, None))[None, :]
    z = np.random.default_rng(seed).standard_normal((400, 9))
    P = np.asarray(pn)
    angs = []
    for k in range(z.shape[0]):
        a, b, c = (abc.reshape(-1) + L @ z[k]).reshape(3, 3)
        rows = np.stack([a - P[0] * c, b - P[1] * c, c])
        rows = rows / np.linalg.norm(rows, axis=1, keepdims=True)
        angs.append(_angle_deg(_polar_rotation(rows), R_ce))
    rot_err = float(np.percentile(angs, 97.5))
    # orthogonality of the normalized rows: a non-rotation residual is model error, counted in the error
    rows = np.stack([abc[0] - pn[0] * abc[2], abc[1] - pn[1] * abc[2], abc[2]])
    rows = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    ortho_deg = float(np.degrees(np.max(np.abs(np.arcsin(np.clip(
        [rows[0] @ rows[1], rows[0] @ rows[2], rows[1] @ rows[2]], -1.0, 1.0))))))
    rot_err = rot_err + 0.5 * ortho_deg
    # never below what R's own whole-transition holdouts measured (image-direction error, deg)
    hold = float(np.asarray(response.stats.holdout_direction_error_deg))
    rot_err = max(rot_err, hold) if np.isfinite(hold) else rot_err
    # rotation excitation of tau_0 (chained move rotations): the hand-eye condition for the offset
    Rs = [np.eye(3)]
    for rv in rotvecs_flange:
        Rs.append(Rs[-1] @ Rotation.from_rotvec(np.asarray(rv, float)).as_matrix())
    exc = np.asarray(cal.rotation_excitation(jnp.asarray(np.stack(Rs))), float)
    exc_deg = np.degrees(exc).tolist()
    n_axes = int(np.sum(np.degrees(exc) >= cal.MountConfig().min_rotation_deg))
    yaw_deg, yaw_env = 0.0, 0.0
    n = declared_closing_axis(C_data)[1]
    if closing_axis is not None:
        yaw_deg, yaw_env = float(closing_axis["yaw_from_declared_deg"]), float(closing_axis["envelope_deg"])
    p_est = _rot_about(n, np.radians(yaw_deg)) @ p_decl
    lever = float(np.linalg.norm(p_decl - (p_decl @ n) * n))
    off_err = WRIST_OFFSET_TOLERANCE_M + lever * float(np.radians(yaw_env))
    err_axes = np.full(3, off_err)
    lev = lever_arm_from_rotations(rotating_moves, R_ec, intr, (intr["width"], intr["height"])) \
        if rotating_moves else None
    offset_status = "datasheet"
    if lev is not None:
        ax = lev["axis"]
        p_est = lev["p_perp"] + (p_est @ ax) * ax
        e_plane = 3.0 * lev["sigma_m"] + np.radians(rot_err) * lev["median_range_m"] + 0.002
        err_axes = np.sqrt(e_plane ** 2 * (1.0 - ax ** 2) + off_err ** 2 * ax ** 2)
        offset_status = "in_plane"
    f_decl = (float(intr["fx"]) / float(intr["width"]), float(intr["fy"]) / float(intr["height"]))
    return out | {
        "status": "supported", "R_ee_cam": R_ec.tolist(), "p_ee_cam": p_est.tolist(),
        "rotation_error_deg": rot_err, "offset_error_m": float(np.max(err_axes)),
        "offset_error_axes_m": err_axes.tolist(), "offset_status": offset_status,
        "lever_arm": None if lev is None else {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                                               for k, v in lev.items()},
        "rotation_method": "calibration.rotation_from_response on R's [a; b; c] (hand-eye from translations)",
        "rotation_from_declared_deg": _angle_deg(R_decl, R_ec),
        "rows_orthogonality_deg": ortho_deg,
        "implied_focal_normalized": np.asarray(fn_, float).tolist(), "declared_focal_normalized": list(f_decl),
        "offset_estimated": False,
        "offset_reason": (f"tau_0's wrist rotations span {n_axes} axis(es) above "
                          f"{cal.MountConfig().min_rotation_deg} deg (rotation excitation {np.round(exc_deg, 2).tolist()}"
                          " deg): the whole lever arm needs two (calibration.calibrate_mount's hand-eye condition); "
                          + ("the components perpendicular to the rotation axis are estimated from the rotating "
                             "moves' tracked points with depth, the one along it is the datasheet's (turned by the "
                             "estimated hand yaw) with a wide error" if lev is not None else
                             "no rotating move with tracked depth: the datasheet offset turned by the estimated hand "
                             "yaw is kept with a wide error")),
        "offset_source": ("rotating tau_0 moves (in-plane) + datasheet offset turned by the hand yaw (along the axis)"
                          if lev is not None else
                          "datasheet offset, turned about the approach axis by the closing axis' hand yaw"),
        "hand_yaw_from_declared_deg": yaw_deg, "rotation_excitation_deg": exc_deg,
    }


# ------------------------------------------------------------------ record
def record(store, config: InitConfig = InitConfig(), recorder=None, *, progress=None) -> Recorded:
    """Step 1: record H, tau_0 and the fingertip survey into E (module
    docstring). ``recorder``: ``declared_configuration(config)``,
    ``trajectory(put, put_obs, config, rng, say)`` and ``survey(put, config,
    C_data, rng, say)`` (default ``sim.survey.SimRecorder()``). Raises
    ``RuntimeError`` on a registry that already has a body (unless
    ``allow_existing``) or an open episode."""
    reg = store.registry
    if reg.head() is not None and not config.allow_existing:
        raise RuntimeError(f"the registry in {store.root} already has a published body {reg.head()[0]}; "
                           "B0 initializes an empty registry (pass allow_existing to publish anyway)")
    if reg.open_episode() is not None:
        raise RuntimeError(f"episode {reg.open_episode().episode_id} is open: B0 is published between episodes")
    if recorder is None:
        from knowbody_jax.sim.survey import SimRecorder

        recorder = SimRecorder()
    say = progress or (lambda stage, k, n: None)
    ev, ep = store.evidence, config.episode_id
    rng = np.random.default_rng(config.seed)
    counts: dict[str, int] = {}
    obs_ids: list[str] = []

    def put(kind, content, **kw):
        counts[kind] = counts.get(kind, 0) + 1
        return ev.append(kind, content, episode_id=ep, **kw)

    def put_obs(o: dict, label: str):
        oid = f"{ep}:o{len(obs_ids):03d}"
        counts["observation"] = counts.get("observation", 0) + 1
        rec = record_observation(ev, ep, o, oid, label=label, store_images=config.store_images)
        obs_ids.append(oid)
        return rec, oid

    C_data = recorder.declared_configuration(config)
    declared_rec = put("measurement", {
        "what": "declared_hardware", "installation_id": declared.INSTALLATION_ID, "mjcf": C_data["mjcf"],
        "document": "Robotiq 2F-85 specification (FACTS.md): stroke 0-85 mm; gripper base to fingertip "
                    "centre about 130 mm fully open, 144 mm closed; coupling plate 6 mm; Franka FR3 DH "
                    "table and joint limits from Franka's specifications",
        "tcp": C_data["tcp"], "cameras": C_data["cameras"]})
    corr = recorder.trajectory(put, put_obs, config, rng, say)
    recon = recorder.survey(put, config, C_data, rng, say)
    return Recorded(ep, C_data, declared_rec.record_id, tuple(obs_ids), tuple(r.record_id for r in corr),
                    tuple(r.record_id for r in recon), counts)


def recorded_of(evidence, body) -> Recorded:
    """The ``Recorded`` of a published B0, read back from its provenance:
    C's declared-hardware record, R's fit record (citing every
    correspondence record) and the fingertip reconstructions of G's pooling
    record's episode, in recording order.
    ``fit(evidence, recorded_of(evidence, body))`` refits B0 from E alone."""
    decl_id = body.C.provenance.source_ids[0]
    corr = tuple(evidence.get(body.R.provenance.source_ids[0]).source_ids)
    ep = evidence.get(body.G.provenance.source_ids[0]).episode_id
    recon = tuple(r.record_id for r in evidence.find(kind="measurement", episode=ep)
                  if r.content.get("what") == "fingertip_reconstruction")
    obs = tuple(r.observation_id for r in evidence.find(kind="observation", episode=ep)
                if r.observation_id.startswith(f"{ep}:o"))
    return Recorded(ep, body.C.data, decl_id, obs, corr, recon, {})


# --------------------------------------------------------------------- fit
@dataclasses.dataclass(frozen=True)
class _Corr:
    xi: np.ndarray
    xi_next: np.ndarray
    depth_next: np.ndarray
    valid: np.ndarray


def fit(evidence, recorded: Recorded, config: InitConfig = InitConfig()) -> Fitted:
    """Step 2 (pure in E): fit R from the correspondence records and pool G
    from the declared-hardware and reconstruction records (module
    docstring). Reads only; the same records give the same R and G."""
    import jax
    import jax.numpy as jnp

    from knowbody_jax.estimators import offsets, response

    corrs, d_ee, rv, groups = [], [], [], []
    for rid in recorded.correspondence_record_ids:
        rec = evidence.get(rid)
        a = {k: np.asarray(evidence.load_array(rec, k)) for k in ("xi", "xi_next", "depth_next", "valid")}
        corrs.append(_Corr(a["xi"], a["xi_next"], a["depth_next"], a["valid"].astype(bool)))
        d_ee.append(np.asarray(rec.content["d_ee"], float))
        rv.append(np.asarray(rec.content["rotvec_ee"], float))
        groups.append(int(rec.content.get("group", 0)))  # one physical episode: one group
    rcfg = response_config_for(config.width, config.height)
    trs = build_transitions(corrs, d_ee, rv, groups, max(config.max_transitions, len(corrs)))
    model_R, masks = response.fit_response_with_masks(trs, rcfg)
    model_R = jax.tree_util.tree_map(np.asarray, model_R)
    stats = {f.name: json_number(getattr(model_R.stats, f.name)) for f in dataclasses.fields(model_R.stats)}
    used = tuple(bool(u) for u in np.asarray(masks.used)[: len(corrs)])

    tcp = evidence.get(recorded.declared_record_id).content["tcp"]
    sources: dict[float, list[dict]] = {}
    for rid in recorded.reconstruction_record_ids:
        c = evidence.get(rid).content
        if c.get("visible"):
            sources.setdefault(float(c["commanded_opening_m"]), []).append(
                {"kind": "independent_measurement", "source": c["source"], "record_id": rid,
                 "opening_m": float(c["opening_m"]), "r_ee": np.asarray(c["r_ee"], float),
                 "err": np.asarray(c["err"], float)})
    openings, r_tab, env_tab, n_src, valid_tab, per_opening = [], [], [], [], [], []
    for g_cmd in config.survey_openings:
        srcs = sources.get(float(g_cmd), [])
        g_meas = float(np.median([s["opening_m"] for s in srcs])) if srcs else float(g_cmd)
        decl = {"kind": "declared_hardware", "source": "datasheet:robotiq_2f85",
                "record_id": recorded.declared_record_id, "opening_m": g_meas,
                "r_ee": declared_fingertip({"tcp": tcp}, g_meas), "err": np.full(3, config.declared_error_m)}
        allsrc = [decl] + srcs
        P = jnp.asarray(np.stack([s["r_ee"] for s in allsrc]))
        E = jnp.asarray(np.stack([s["err"] for s in allsrc]))
        pooled = offsets.pool_offsets(P, E, jnp.ones(len(allsrc), bool))
        ok = int(pooled.status) == 0
        openings.append(g_meas)
        r_tab.append(np.asarray(pooled.point) if ok else np.zeros(3))
        env_tab.append(np.asarray(pooled.envelope) if ok else np.zeros(3))
        n_src.append(int(pooled.n_sources))
        valid_tab.append(ok)
        per_opening.append({"opening_m": g_meas, "status": _status_word(pooled.status),
                            "r_ee": r_tab[-1].tolist(), "envelope": env_tab[-1].tolist(),
                            "sources": [{"kind": s["kind"], "source": s["source"], "record_id": s["record_id"],
                                         "r_ee": np.asarray(s["r_ee"]).tolist(),
                                         "err": np.asarray(s["err"]).tolist()} for s in allsrc]})
    geometry = {"openings": np.asarray(openings), "r_ee": np.stack(r_tab), "envelope": np.stack(env_tab),
                "valid": np.asarray(valid_tab), "n_sources": np.asarray(n_src, np.int64)}
    C_data = evidence.get(recorded.declared_record_id).content
    recon = [(rid, evidence.get(rid).content) for rid in recorded.reconstruction_record_ids]
    axis = estimate_closing_axis(recon, C_data, config)
    rot_flange, rotating = [], []
    for rid in recorded.correspondence_record_ids:
        rec = evidence.get(rid)
        rv_ = np.asarray(rec.content["rotvec_ee"], float)
        rot_flange.append(rv_)
        if np.degrees(np.linalg.norm(rv_)) >= MOUNT_MIN_ROTATION_DEG and "depth_before" in rec.blobs:
            rotating.append({"record_id": rid, "rotvec_ee": rv_, "d_ee": np.asarray(rec.content["d_ee"], float),
                             **{k: np.asarray(evidence.load_array(rec, k))
                                for k in ("xi", "xi_next", "depth_before", "depth_next", "valid")}})
    mount = estimate_wrist_mount(model_R, C_data, axis, rot_flange, config, rotating_moves=rotating)
    return Fitted(model_R, rcfg, stats, used, geometry, tuple(per_opening), axis, mount)


# ----------------------------------------------------------------- publish
def publish(store, recorded: Recorded, fitted: Fitted, config: InitConfig = InitConfig()) -> InitResult:
    """Step 3: the fit / pooling records, B0's components with provenance,
    and the publication (module docstring)."""
    from knowbody_jax.store import Body, BodyComponent, Knowledge, Provenance, config_id_of

    reg, ev, ep = store.registry, store.evidence, recorded.episode_id
    counts = dict(recorded.counts)

    def put(kind, content, **kw):
        counts[kind] = counts.get(kind, 0) + 1
        return ev.append(kind, content, episode_id=ep, **kw)

    model_R, rcfg, stats = fitted.response, fitted.response_config, fitted.stats
    corr_ids = recorded.correspondence_record_ids
    fit_rec = put("measurement", {
        "what": "response_fit", "equation": "eq:method_projection / eq:response_parameterization",
        "status": _status_word(model_R.status), "reason": int(model_R.reason), "stats": stats,
        "config": dataclasses.asdict(rcfg), "n_transitions": len(corr_ids),
        "used_record_ids": [r for r, u in zip(corr_ids, fitted.used) if u]},
        source_ids=list(corr_ids))
    per_opening = fitted.per_opening
    meas_ids = sorted({s["record_id"] for p in per_opening for s in p["sources"]})
    pool_rec = put("measurement", {"what": "fingertip_pooling", "part": declared.FINGERTIP_PART,
                                   "frame": declared.EE_FRAME, "unit": "m",
                                   "estimator": "componentwise median, envelope max(|p - m| + e)",
                                   "per_opening": list(per_opening)}, source_ids=meas_ids)
    G_extra: dict[str, Any] = {}
    extra_ids: list[str] = []
    details: dict[str, Any] = {}
    ax_id = None
    if fitted.closing_axis is not None:
        ca = fitted.closing_axis
        ax_rec = put("measurement", {"what": "closing_axis_pooling", "part": "fingers", "frame": declared.EE_FRAME,
                                     **ca}, source_ids=list(ca["source_ids"]))
        ax_id = ax_rec.record_id
        G_extra["closing_axis"] = {
            "closing_axis_flange": np.asarray(ca["closing_axis_flange"], float),
            "envelope_deg": float(ca["envelope_deg"]), "yaw_from_declared_deg": float(ca["yaw_from_declared_deg"]),
            "n_sources": int(ca["n_sources"]), "record_id": ax_id, "source_ids": [ax_id, *ca["source_ids"]],
            "description": "left pad minus right pad direction (flange frame), from the survey's pad "
                           "reconstructions"}
        extra_ids.append(ax_id)
        details["closing_axis"] = {"n_sources": int(ca["n_sources"]), "envelope_deg": float(ca["envelope_deg"])}
    wm = fitted.wrist_mount
    if wm is not None:
        mount_rec = put("measurement", {"what": "wrist_mount_estimate", **wm},
                        source_ids=[fit_rec.record_id] + ([ax_id] if ax_id else []))
        extra_ids.append(mount_rec.record_id)
        details["wrist_mount"] = {"status": wm["status"]}
        if wm["status"] == "supported":
            G_extra["cameras"] = {"wrist": {
                "R_ee_cam": np.asarray(wm["R_ee_cam"], float), "p_ee_cam": np.asarray(wm["p_ee_cam"], float),
                "rotation_error_deg": float(wm["rotation_error_deg"]), "offset_error_m": float(wm["offset_error_m"]),
                "offset_estimated": bool(wm["offset_estimated"]), "offset_status": wm["offset_status"],
                "offset_error_axes_m": np.asarray(wm["offset_error_axes_m"], float),
                "mount": declared.EE_FRAME, "axes": "opencv",
                "record_id": mount_rec.record_id, "source_ids": [mount_rec.record_id, fit_rec.record_id],
                "description": "wrist camera mount on the flange: rotation from the fitted response (seed "
                               "trajectory), offset from the datasheet turned by the estimated hand yaw"}}
            details["wrist_mount"] |= {"rotation_error_deg": float(wm["rotation_error_deg"]),
                                       "offset_error_m": float(wm["offset_error_m"])}
    C_data = dict(recorded.C_data)
    C = BodyComponent("C", C_data, Provenance("declared_hardware", (recorded.declared_record_id,),
                                              "declared chain, tcp, gripper and camera models (MJCF, datasheets)",
                                              {"mjcf": C_data["mjcf"]}))
    cfg = config_id_of(C)
    geo = fitted.geometry
    n_src = [int(n) for n in geo["n_sources"]]
    openings = [float(o) for o in geo["openings"]]
    G = BodyComponent("G", {
        "ee_frame": declared.EE_FRAME, "unit": "m",
        "parts": {declared.FINGERTIP_PART: dict(geo) | {
            "description": "midpoint of the two finger pads' fingertip points"}},
        "pooling_record_id": pool_rec.record_id,
        **G_extra,
    }, Provenance("independent_measurement", (pool_rec.record_id, *meas_ids, *extra_ids),
                  "pooled from declared hardware and third-person RGB-D reconstructions; closing axis from the "
                  "pad reconstructions; wrist mount from the seed fit",
                  {"per_opening": [{"opening_m": p["opening_m"], "n_sources": n, "sources":
                                    [s["source"] for s in p["sources"]]} for p, n in zip(per_opening, n_src)],
                   **details}))
    R = BodyComponent("R", encode_response(model_R, rcfg), Provenance(
        "seed_trajectory", (fit_rec.record_id,), "robust motion-balanced fit on tau_0 wrist correspondences",
        {"n_transitions": len(corr_ids), "n_used": int(sum(fitted.used))}), bound_config=cfg)
    D = BodyComponent("D", {
        "camera": "wrist", "camera_mode": C_data["cameras"]["wrist"]["mode"],
        "image_box_normalized": np.asarray(model_R.support_box, float),
        "motion_range_m": np.asarray(model_R.motion_range, float),
        "excitation_rank": int(model_R.rank),
        "excited_basis_ee": np.asarray(model_R.U, float),
        "max_rotation_deg": rcfg.max_rotation_deg,
        "fingertip_openings_m": [float(min(openings)), float(max(openings))],
    }, Provenance("seed_trajectory", (fit_rec.record_id, pool_rec.record_id),
                  "support of the seed fit (inlier image box, motion range, excitation) and surveyed openings"),
        bound_config=cfg)
    V = BodyComponent("V", {
        "initialization": "B0 = C(tau_0, H)",
        "response_holdout": {"folds": rcfg.holdout_folds, "residual_px": stats["holdout_residual_px"],
                             "direction_error_deg": stats["holdout_direction_error_deg"],
                             "n_transitions": stats["n_holdout_transitions"]},
        "geometry_sources_per_opening": n_src,
        "independent_validation": "none yet: B0 is the seed; later candidates validate against it",
        "component_sources": {"C": "declared_hardware", "G": "independent_measurement",
                              "R": "seed_trajectory", "D": "seed_trajectory"},
    }, Provenance("seed_trajectory", (fit_rec.record_id, pool_rec.record_id, recorded.declared_record_id),
                  "sources and seed-fit diagnostics of B0"), bound_config=cfg)
    body = Body(C, G, R, D, V)
    bid = reg.publish(body, Knowledge(), note="B0 = C(tau_0, H): off-task trajectory + declared hardware")
    put("publication", {"what": "B0", "body_id": bid, "config_id": body.config_id,
                        "component_versions": body.component_versions},
        source_ids=[fit_rec.record_id, pool_rec.record_id, recorded.declared_record_id])
    fingertip = {f"{p['opening_m']:.4f}": {"r_ee": p["r_ee"], "envelope": p["envelope"], "n_sources": n,
                                          "status": p["status"]} for p, n in zip(per_opening, n_src)}
    return InitResult(bid, reg.head()[1], body, body.provenance, dict(stats), fingertip, counts,
                      recorded.observation_ids, tuple(corr_ids))


def initialize_body(store, config: InitConfig = InitConfig(), *, progress=None, model=None,
                    recorder=None, joint_offsets=None) -> InitResult:
    """record -> fit -> publish (module docstring). ``store``: an open
    ``knowbody_jax.store.Store``; ``model``: the simulator model of the
    default ``SimRecorder`` (a sampled robot's model, ``sim.hardware``: tau_0
    and the survey are recorded on it, C still comes from the datasheet);
    ``joint_offsets``: that robot's encoder offsets (7,) (telemetry q = true
    q + offsets), None for none; ``progress(stage, k, n)`` is called along
    the way."""
    if recorder is None and (model is not None or joint_offsets is not None):
        from knowbody_jax.sim.survey import SimRecorder

        recorder = SimRecorder(model, joint_offsets=joint_offsets)
    rec = record(store, config, recorder, progress=progress)
    fitted = fit(store.evidence, rec, config)
    (progress or (lambda *a: None))("fit", 1, 1)
    return publish(store, rec, fitted, config)


# ------------------------------------------------------------ oracle body
ORACLE_ENVELOPE_M = 1e-4  # the stated half-width of a ground-truth fingertip entry (m)


def oracle_body(body, facts: Mapping):
    """``body`` with G's fingertip table, closing axis and wrist mount
    replaced by ground truth (the oracle planner's body, an upper bound).

    ``facts``: ``sim.hardware.true_body_facts`` format ("fingertip":
    {"openings_m", "r_flange_tip_m"}, "closing_axis_flange", "R_flange_tcp",
    "wrist_camera": {"R_flange_cam" (OpenCV), "p_flange_cam_m"}, ...; frames:
    flange). G's provenance is "oracle_ground_truth" with the facts' sha256
    digest; C, R, D and V are kept (so the configuration and R's binding
    are B0's). What the oracle therefore does not know: the encoder
    (joint-offset) errors of the instance (C stays the datasheet chain) and
    whatever R mis-fits. ``G["hand_mount"]`` records the true
    ``R_flange_tcp`` as a fact; the snapshot's tcp rotation is derived by
    ``codec.body_tcp_rotation``.
    Raises ``ValueError`` on facts that lack a field or carry
    non-finite values / a non-rotation."""
    from knowbody_jax.store import BodyComponent, Provenance
    from knowbody_jax.store.canonical import content_hash

    try:
        tip = facts["fingertip"]
        o = np.asarray(tip["openings_m"], float).reshape(-1)
        r = np.asarray(tip["r_flange_tip_m"], float).reshape(len(o), 3)
        axis = np.asarray(facts["closing_axis_flange"], float).reshape(3)
        R_ft = np.asarray(facts["R_flange_tcp"], float).reshape(3, 3)
        R_fc = np.asarray(facts["wrist_camera"]["R_flange_cam"], float).reshape(3, 3)
        p_fc = np.asarray(facts["wrist_camera"]["p_flange_cam_m"], float).reshape(3)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"oracle facts lack or misshape a field ({e!r}); expected the "
                         "sim.hardware.true_body_facts format") from e
    if not all(np.all(np.isfinite(a)) for a in (o, r, axis, R_ft, R_fc, p_fc)) or o.size == 0:
        raise ValueError("oracle facts carry non-finite values or no fingertip entry")
    for name, R in (("R_flange_tcp", R_ft), ("R_flange_cam", R_fc)):
        if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
            raise ValueError(f"oracle facts' {name} is not a rotation")
    axis = axis / np.linalg.norm(axis)
    digest = content_hash(json.loads(json.dumps(facts, default=lambda v: np.asarray(v).tolist())))
    a0, n = declared_closing_axis(body.C.data)
    yaw = float(np.degrees(np.arctan2(axis @ np.cross(n, a0), axis @ a0)))
    G = dict(body.G.data)
    order = np.argsort(o)
    G["parts"] = dict(G.get("parts", {})) | {declared.FINGERTIP_PART: {
        "openings": o[order], "r_ee": r[order], "envelope": np.full((len(o), 3), ORACLE_ENVELOPE_M),
        "valid": np.ones(len(o), bool), "n_sources": np.ones(len(o), np.int64),
        "description": "midpoint of the two finger pads' fingertip points (ground truth)"}}
    G["closing_axis"] = {"closing_axis_flange": axis, "envelope_deg": 0.0, "yaw_from_declared_deg": yaw,
                         "n_sources": 1, "source_ids": [], "description": "left pad minus right pad (ground truth)"}
    G["cameras"] = dict(G.get("cameras", {})) | {"wrist": {
        "R_ee_cam": R_fc, "p_ee_cam": p_fc, "rotation_error_deg": 0.0, "offset_error_m": 0.0,
        "offset_estimated": True, "offset_status": "oracle", "offset_error_axes_m": np.zeros(3),
        "mount": declared.EE_FRAME, "axes": "opencv", "source_ids": [],
        "description": "wrist camera mount (ground truth)"}}
    G["hand_mount"] = {"R_ee_tcp": R_ft}
    G["oracle_facts_digest"] = digest
    G.pop("pooling_record_id", None)
    newG = BodyComponent("G", G, Provenance("oracle_ground_truth", (), "ground truth of the sampled robot "
                                            "(simulator facts); not a measurement", {"facts_digest": digest}))
    return body.replace(newG)


# ------------------------------------------------------ declared-only body
def declared_body(model=None, width: int = declared.WRIST_MODE[0], height: int = declared.WRIST_MODE[1], *,
                  envelope_m: float = 0.002, support_box=(0.1, 0.1, 0.9, 0.9)):
    """A body from declared hardware H alone (no trajectory): R is the exact
    pinhole response of the declared wrist camera (``[a; b; c] = K_n
    R_cam_ee``, rank 3, negligible covariance, support ``support_box`` in
    normalized coordinates), G the datasheet fingertip at the closed and
    open ends of the stroke with ``envelope_m``. Every component's provenance
    is ``declared_hardware``. For tests, benchmarks and as a reference; B0
    from ``initialize_body`` is what the harness pins."""
    import jax.numpy as jnp

    from knowbody_jax.body.snapshot import float_dtype
    from knowbody_jax.estimators import response as rsp
    from knowbody_jax.sim import control
    from knowbody_jax.sim.survey import SCENE_TASK, declared_configuration
    from knowbody_jax.sim.tasks import TASKS
    from knowbody_jax.store import Body, BodyComponent, Provenance, config_id_of

    model = TASKS[SCENE_TASK].load_model() if model is None else model
    chain = control.chain_for(model)
    C = BodyComponent("C", declared_configuration(model, chain, width, height),
                      Provenance("declared_hardware", (), "declared chain, tcp, gripper and camera models"))
    cfg = config_id_of(C)
    cam = C.data["cameras"]["wrist"]
    intr = cam["intrinsics"]
    dt = float_dtype()
    Kn = rsp.normalized_intrinsics(intr["fx"], intr["fy"], intr["cx"], intr["cy"], width, height, dt)
    a, b, c = rsp.response_from_camera(jnp.asarray(np.asarray(decode_value(cam["R_ee_cam"]), float).T, dt), Kn)
    i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    f = lambda v: jnp.asarray(v, dt)  # noqa: E731
    stats = rsp.ResponseStats(
        singular_values=f([1.0, 1.0, 1.0]), excitation_condition=f(1.0), design_condition=f(1.0), sigma_px=f(0.0),
        inlier_fraction=f(1.0), n_transitions_input=i32(0), n_transitions_used=i32(0), n_groups_used=i32(0),
        n_rotation_excluded=i32(0), n_static_excluded=i32(0), n_nonfinite_motion=i32(0), n_inconsistent=i32(0),
        n_corr_valid=i32(0), n_corr_inliers=i32(0), n_masked_nonfinite=i32(0), n_nonpositive_depth=i32(0),
        holdout_residual_px=f(np.nan), holdout_direction_error_deg=f(np.nan), n_holdout_transitions=i32(0))
    model_R = rsp.ResponseModel(a=a, b=b, c=c, U=jnp.eye(3, dtype=dt), rank=i32(3),
                                cov_abc=1e-12 * jnp.eye(9, dtype=dt),
                                support_box=f(support_box), motion_range=f([0.0, 0.1]), stats=stats, status=i32(0),
                                reason=i32(0))
    rcfg = response_config_for(width, height)
    R = BodyComponent("R", encode_response(model_R, rcfg), Provenance(
        "declared_hardware", (), "pinhole response of the declared wrist camera model"), bound_config=cfg)
    o = np.array([declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M])
    r = np.stack([declared_fingertip(C.data, g) for g in o])
    G = BodyComponent("G", {"ee_frame": declared.EE_FRAME, "unit": "m", "parts": {declared.FINGERTIP_PART: {
        "openings": o, "r_ee": r, "envelope": np.full((2, 3), envelope_m), "valid": np.ones(2, bool),
        "n_sources": np.array([1, 1])}}}, Provenance("declared_hardware", (), "datasheet fingertip"))
    D = BodyComponent("D", {"camera": "wrist", "camera_mode": cam["mode"],
                            "image_box_normalized": np.asarray(support_box, float), "excitation_rank": 3,
                            "fingertip_openings_m": [declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M]},
                      Provenance("declared_hardware", (), "declared support"), bound_config=cfg)
    V = BodyComponent("V", {"initialization": "declared hardware only", "independent_validation": "none"},
                      Provenance("declared_hardware", (), "no measurement"), bound_config=cfg)
    return Body(C, G, R, D, V)


# ------------------------------------------------------------------ CLI
def _print_result(res: InitResult, console) -> None:
    from rich.table import Table

    console.print(f"[bold]B0 published[/bold]: body id [cyan]{res.body_id}[/cyan]  "
                  f"(configuration {res.body.config_id}, knowledge {res.knowledge_id})")
    t = Table(title="components and provenance")
    for col in ("component", "version", "provenance", "sources", "note"):
        t.add_column(col)
    for name, comp in zip("CGRDV", (res.body.C, res.body.G, res.body.R, res.body.D, res.body.V)):
        p = comp.provenance
        t.add_row(name, comp.version, p.kind, str(len(p.source_ids)), p.note)
    console.print(t)
    s = res.response_stats
    rank = int(np.asarray(decode_value(res.body.R.data["rank"])))
    console.print(f"R: {s['n_transitions_used']} transitions used, excitation rank {rank}, "
                  f"holdout residual {s['holdout_residual_px']} px, holdout direction error "
                  f"{s['holdout_direction_error_deg']} deg, inlier fraction {s['inlier_fraction']}")
    for g, v in res.fingertip.items():
        console.print(f"G {declared.FINGERTIP_PART} @ opening {g} m: r_ee {np.round(v['r_ee'], 4).tolist()} "
                      f"+- {np.round(v['envelope'], 4).tolist()} ({v['n_sources']} sources, {v['status']})")
    console.print(f"evidence records: {res.record_counts}")


def main(argv: list[str] | None = None) -> int:
    """``knowbody body init --store DIR``: record tau_0 in the simulator and
    publish B0 into the store at DIR (created if absent). Exit 0 on success,
    1 when the store already holds a body (without --allow-existing) or an
    episode is open, 2 on a store that cannot be opened."""
    import json

    from rich.console import Console

    p = argparse.ArgumentParser(prog="knowbody body init", description=(
        "Record the off-task trajectory (bread into basket) in the simulator, store it as evidence, fit the "
        "local response, pool the fingertip geometry from independent measurements and publish B0 with "
        "per-component provenance."))
    p.add_argument("--store", required=True, help="store directory (created if absent)")
    p.add_argument("--seed", type=int, default=0, help="scene / trajectory seed (default 0)")
    p.add_argument("--width", type=int, default=declared.WRIST_MODE[0],
                   help=f"wrist camera width in px (default {declared.WRIST_MODE[0]})")
    p.add_argument("--height", type=int, default=declared.WRIST_MODE[1],
                   help=f"wrist camera height in px (default {declared.WRIST_MODE[1]})")
    p.add_argument("--episode-id", default="tau0", help="evidence episode id of the seed trajectory")
    p.add_argument("--allow-existing", action="store_true",
                   help="publish even if the registry already has a published body")
    p.add_argument("--no-images", action="store_true", help="do not store wrist images as blobs")
    p.add_argument("--json", metavar="PATH", help="also write the summary as JSON")
    a = p.parse_args(argv)
    console = Console(width=None if sys.stdout.isatty() else 120)
    from knowbody_jax.store import Store

    try:
        store = Store.open(a.store, create=True)
    except Exception as e:  # damaged or foreign directory
        console.print(f"[red]cannot open store {a.store}: {e}[/red]")
        return 2
    cfg = InitConfig(seed=a.seed, width=a.width, height=a.height, episode_id=a.episode_id,
                     allow_existing=a.allow_existing, store_images=not a.no_images)
    try:
        from rich.progress import Progress

        with Progress(console=console, transient=True) as prog:
            tasks: dict[str, Any] = {}

            def cb(stage, k, n):
                if stage not in tasks:
                    tasks[stage] = prog.add_task(stage, total=n)
                prog.update(tasks[stage], completed=k, total=n)

            res = initialize_body(store, cfg, progress=cb)
    except RuntimeError as e:
        console.print(f"[red]{e}[/red]")
        store.close()
        return 1
    _print_result(res, console)
    if a.json:
        Path(a.json).write_text(json.dumps(res.summary(), indent=1, default=str) + "\n")
    store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
