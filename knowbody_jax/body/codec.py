"""Encode and decode the body between the store's JSON and ``BodySnapshot``.

Paper: appendix "Representations and Model-Facing Contracts" (every
component is versioned data with provenance), section "Body Representation
and Initialization" (C: chain and camera models; G: part-offset tables
r_j(g), eq:functional_point; R: the local response J_B(u, v),
eq:response_parameterization; D: its support).

Encoders (pytree / model -> JSON-able component data): ``encode_chain``
(C's kinematics.Chain), ``encode_response`` (R's ResponseModel + config).
Decoders (component data -> arrays): ``chain_from_component``,
``decode_response``, ``response_config_of``, ``decode_body`` (a
``store.Body`` -> ``BodySnapshot``). Round trip: ``encode(decode(x)) ==
x`` (``tests/test_body_codec.py``).

Observation records (the E side of the codec): ``observation_content``
turns ``sim.control.observe``-style telemetry into the JSON content the
queries read (q, opening, ``R_base_flange``, ``p_base_flange``,
``R_base_tcp``, ``p_base_tcp``, ...: keys name the frame pair, see
``OBSERVATION_KEYS``; images are blobs, never content) and
``record_observation`` appends one to E.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax.numpy as jnp

from knowbody_jax.body import declared
from knowbody_jax.body.snapshot import BodySnapshot, SnapshotMeta, float_dtype, pad_table
from knowbody_jax.estimators import response as rsp
from knowbody_jax.store.canonical import decode_array, is_encoded_array

__all__ = [
    "RESPONSE_LEAVES",
    "decode_value",
    "jsonable",
    "json_number",
    "encode_chain",
    "chain_from_component",
    "encode_response",
    "decode_response",
    "response_config_of",
    "response_config_for",
    "decode_body",
    "body_cameras",
    "body_tcp_rotation",
    "observation_content",
    "record_observation",
    "OBSERVATION_KEYS",
]

RESPONSE_LEAVES = ("a", "b", "c", "U", "rank", "cov_abc", "support_box", "motion_range", "status", "reason")
#: Telemetry key (``sim.control.observe``, ``harness.robot``) -> observation-record
#: key: one frame vocabulary (base, flange = panda_link8, tcp = declared tool
#: centre point, cam = the observing camera), the pair named as <to>_<from>.
OBSERVATION_KEYS = {"R_t": "R_base_flange", "p_t": "p_base_flange", "R_ee": "R_base_tcp", "p_ee": "p_base_tcp",
                    "R_cam": "R_base_cam", "p_cam": "p_base_cam"}


def decode_value(v):
    """An encoded array (``store.canonical``) as numpy; anything else as is."""
    return decode_array(v) if is_encoded_array(v) else v


def json_number(x):
    """A numpy scalar / array as JSON numbers (non-finite floats as None)."""
    a = np.asarray(x)
    if a.ndim == 0:
        v = a.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    return [None if (isinstance(v, float) and not math.isfinite(v)) else v for v in a.tolist()]


def jsonable(d: Mapping) -> dict:
    """Telemetry mapping -> JSON-able content (arrays as lists, images dropped)."""
    out = {}
    for k, v in d.items():
        if k in ("rgb", "depth", "views"):
            continue
        if isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif isinstance(v, (np.floating, np.integer, np.bool_)):
            out[k] = v.item()
        else:
            out[k] = v
    return out


# ------------------------------------------------------------------ C
def encode_chain(chain) -> dict:
    """A kinematics.Chain as JSON data (leaves as arrays, static fields as lists)."""
    leaves, static = {}, {}
    for f in dataclasses.fields(chain):
        v = getattr(chain, f.name)
        if f.metadata.get("static", False):
            static[f.name] = [list(x) if isinstance(x, tuple) else x for x in v]
        else:
            leaves[f.name] = np.asarray(v, float)
    return {"leaves": leaves, "static": static}


def chain_from_component(C, dtype=None):
    """The kinematics.Chain stored in a C component (``store.BodyComponent`` or its data)."""
    from knowbody_jax.kinematics import Chain

    data = C.data if hasattr(C, "data") else C
    ch = data["chain"]
    dt = float_dtype() if dtype is None else dtype
    leaves = {k: jnp.asarray(decode_value(v), dt) for k, v in ch["leaves"].items()}
    static = {k: tuple(tuple(x) if isinstance(x, list) else x for x in v) for k, v in ch["static"].items()}
    return Chain(**leaves, **static)


# ------------------------------------------------------------------ R
def response_config_for(width: int, height: int) -> rsp.ResponseConfig:
    """The ResponseConfig of a wrist camera mode (normalization W x H)."""
    return rsp.ResponseConfig(image_size=(int(width), int(height)))


def encode_response(model, config: rsp.ResponseConfig) -> dict:
    """R's data: the ResponseModel leaves, its stats (None for NaN) and config."""
    out: dict[str, Any] = {k: np.asarray(getattr(model, k)) for k in RESPONSE_LEAVES}
    out["stats"] = {f.name: json_number(getattr(model.stats, f.name)) for f in dataclasses.fields(model.stats)}
    out["config"] = dataclasses.asdict(config)
    out["ee_frame"] = declared.EE_FRAME
    out["camera"] = "wrist"
    out["parameterization"] = "J_B(u, v) = [[-a + u c], [-b + v c]], (u, v) = (px / W, py / H)"
    return out


def decode_response(R: Mapping, dtype=None) -> rsp.ResponseModel:
    """R's data -> ResponseModel (stats None -> NaN, counts None -> 0)."""
    dt = float_dtype() if dtype is None else dtype
    st = R["stats"]
    fields = {}
    for f in dataclasses.fields(rsp.ResponseStats):
        v = st.get(f.name)
        if f.name.startswith("n_"):
            fields[f.name] = jnp.asarray(0 if v is None else v, jnp.int32)
        elif isinstance(v, list):
            fields[f.name] = jnp.asarray([np.nan if x is None else x for x in v], dt)
        else:
            fields[f.name] = jnp.asarray(np.nan if v is None else v, dt)
    f = lambda k: jnp.asarray(decode_value(R[k]), dt)  # noqa: E731
    i = lambda k: jnp.asarray(decode_value(R[k]), jnp.int32)  # noqa: E731
    return rsp.ResponseModel(a=f("a"), b=f("b"), c=f("c"), U=f("U"), rank=i("rank"), cov_abc=f("cov_abc"),
                             support_box=f("support_box"), motion_range=f("motion_range"),
                             stats=rsp.ResponseStats(**fields), status=i("status"), reason=i("reason"))


def response_config_of(R: Mapping) -> rsp.ResponseConfig:
    """R's static ResponseConfig (defaults when R stores none)."""
    cfg = dict(R.get("config", {}))
    if "image_size" in cfg:
        cfg["image_size"] = tuple(cfg["image_size"])
    return rsp.ResponseConfig(**cfg) if cfg else rsp.ResponseConfig()


# ---------------------------------------------------------------- body
def body_tcp_rotation(C: Mapping, G: Mapping) -> np.ndarray:
    """The body's tool frame rotation ``R_ee_tcp`` (flange frame): C's
    declared tcp turned about its approach axis (z) so that its closing
    axis (``R_ee_tcp @ declared.FINGER_CLOSING_AXIS_TCP``) points along G's
    estimated ``closing_axis`` when G has one (the hand's yaw on the
    flange), else C's as declared. The approach axis is C's."""
    R = np.asarray(decode_value(C["tcp"]["R_ee_tcp"]), float).reshape(3, 3)
    ca = (G or {}).get("closing_axis")
    if not ca or "closing_axis_flange" not in ca:
        return R
    a = np.asarray(decode_value(ca["closing_axis_flange"]), float).reshape(3)
    n = R[:, 2]
    a0 = R @ np.asarray(declared.FINGER_CLOSING_AXIS_TCP, float)
    ap = a - (a @ n) * n
    if not (np.all(np.isfinite(ap)) and np.linalg.norm(ap) > 1e-9):
        return R
    th = math.atan2(float(ap @ np.cross(n, a0)), float(ap @ a0))
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    return (np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)) @ R


def body_cameras(C: Mapping, G: Mapping) -> dict:
    """The body's camera models: C's, with the wrist camera's mount
    (``R_ee_cam``, ``p_ee_cam``, OpenCV axes, flange frame) replaced by G's
    estimate when G has one (``G["cameras"]["wrist"]``; its error estimates
    and record ids come along, ``"mount_source": "G"``); else C's declared
    mount (``"mount_source": "C"``). Intrinsics and mode are C's."""
    cams = dict(C["cameras"])
    gw = ((G or {}).get("cameras") or {}).get("wrist")
    w = dict(cams["wrist"])
    if gw and "R_ee_cam" in gw and "p_ee_cam" in gw:
        w.update({k: v for k, v in gw.items() if k not in ("mode", "intrinsics", "description")})
        w["mount_source"] = "G"
    else:
        w["mount_source"] = "C"
    cams["wrist"] = w
    return cams


def decode_body(body, dtype=None) -> BodySnapshot:
    """Decode a ``store.Body`` into the snapshot the query cores take: C's
    chain; G's part tables; the wrist mount and the tool frame's yaw from G
    when G estimates them (``body_cameras``, ``body_tcp_rotation``), else
    C's declared ones; R's response; D's support."""
    dt = float_dtype() if dtype is None else dtype
    C, G, R, D = body.C.data, body.G.data, body.R.data, body.D.data
    model = decode_response(R, dt) if "a" in R else None
    rcfg = response_config_of(R)
    cameras = body_cameras(C, G)
    wrist = cameras["wrist"]
    parts, ranges = {}, {}
    for name, p in G.get("parts", {}).items():
        o = np.asarray(decode_value(p["openings"]), float)
        valid = np.asarray(decode_value(p["valid"]), bool)
        parts[name] = pad_table(o, np.asarray(decode_value(p["r_ee"]), float),
                                np.asarray(decode_value(p["envelope"]), float), valid, dt)
        ranges[name] = (float(o[valid].min()), float(o[valid].max())) if valid.any() else (math.nan, math.nan)
    meta = SnapshotMeta(
        body=body, body_id=body.body_id, config_id=body.config_id, versions=body.component_versions,
        response_config=rcfg, image_size=tuple(rcfg.image_size), part_range=ranges, cameras=cameras,
        support=D, response_source_ids=tuple(body.R.provenance.source_ids[:1]),
        geometry_source_ids=tuple(body.G.provenance.source_ids[:1]),
        excitation_rank=int(model.rank) if model is not None else 0, dtype=dt)
    return BodySnapshot(
        chain=chain_from_component(body.C, dt), response=model, parts=parts,
        R_ee_cam=np.asarray(decode_value(wrist["R_ee_cam"]), float),
        p_ee_cam=np.asarray(decode_value(wrist["p_ee_cam"]), float),
        R_ee_tcp=body_tcp_rotation(C, G),
        support_box=np.asarray(model.support_box, float) if model is not None else np.full(4, np.nan),
        motion_range=np.asarray(model.motion_range, float) if model is not None else np.full(2, np.nan),
        meta=meta)


# ------------------------------------------------------- observations (E)
def observation_content(obs: Mapping, *, label: str = "", image_size: tuple[int, int] | None = None) -> dict:
    """The content of an ``observation`` record from ``sim.control.observe``-
    style telemetry (q, opening, poses under ``OBSERVATION_KEYS``' names:
    what the queries read). Idempotent on its own output."""
    c = {OBSERVATION_KEYS.get(k, k): v for k, v in jsonable(obs).items()}
    c |= {"label": label, "flange_frame": declared.EE_FRAME, "depth_unit": "m", "camera_axes_R_base_cam": "mujoco"}
    if image_size is not None:
        c["image_size"] = [int(image_size[0]), int(image_size[1])]
    elif obs.get("rgb") is not None:
        c["image_size"] = [int(obs["rgb"].shape[1]), int(obs["rgb"].shape[0])]
    return c


def record_observation(evidence, episode_id: str, obs: Mapping, observation_id: str, *, label: str = "",
                       store_images: bool = True, source_ids=()):
    """Append one observation (telemetry + wrist RGB PNG + depth .npy) to E."""
    kw = {}
    if store_images and obs.get("rgb") is not None:
        kw = {"images": {"wrist_rgb": obs["rgb"]}, "arrays": {"wrist_depth": np.asarray(obs["depth"], np.float32)}}
    return evidence.append("observation", observation_content(obs, label=label), episode_id=episode_id,
                           observation_id=observation_id, source_ids=list(source_ids), **kw)
