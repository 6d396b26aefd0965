"""Body queries: ``image_direction``, ``active_part_relation``, ``motion_feasibility``, ``visibility``.

Paper: appendix "Representations and Model-Facing Contracts", section "Body
Queries" (listing ``lst:body_query``, the common body-query response);
eq:motion_query, eq:functional_point, eq:relations, eq:functional_inverse;
section "Body-Conditioned Interaction" ("Expose full-arm feasibility").

A query is bound to the current observation and the episode pin. Each
function takes a ``QueryContext`` (one store, one episode) and a request
mapping (the JSON a planner's tool call carries, plus ``observation_id`` and
``body_id``) and returns the common response as a plain JSON dict::

    status            "supported" | "unknown" | "invalid"
    query_type        the query name
    observation_id    as requested (the observation the answer is bound to)
    body_id           as requested (must be the episode's pin)
    bundle_id         the pinned knowledge snapshot id (the bundle of the pin)
    result            object | null   (null unless supported)
    frame, unit       of the numbers in ``result``
    error             object | "unknown"
    component_versions  {C, G, R, D, V: version} of the components used
    source_ids        evidence ids (the observation record, the fit / pooling records)
    support           the recorded domain the answer is valid in
    limitations       strings; the first one is the reason when not supported
    executed: false, safety_checked: false   (read-only; the executor re-checks)

Every response is validated against ``RESPONSE_SCHEMA`` (JSON Schema
2020-12) before it is returned and serialises with ``allow_nan=False``. The
functions never raise on bad input: a malformed request (wrong shape, NaN,
missing field, unknown field, bad id) is ``invalid`` with the schema errors;
an observation id that is not the latest observation of the episode in E is
``invalid`` (``stale_observation``; ``unknown_observation`` when the episode
has none); a body id that is not the episode's pin is ``invalid``
(``body_pin_mismatch``) - the reason starts with the code of
``wire.check_binding``, the one binding check of every path; a well-formed
request outside the recorded support (image point outside the fitted
region, opening outside the measured table, unknown functional part, camera
without a response, unsupported model component) is ``unknown``.

Request contracts (``REQUEST_SCHEMAS``)
--------------------------------------
Defined in ``knowbody_jax.wire`` (re-exported here), with a description on
every field; the planner's tool specs are generated from them.
``image_direction``: ``sense`` "move_content" (default) or "toward";
move_content: ``direction_image`` [du, dv] desired motion of the wrist-image
content at the point, in pixels (u right, v down; only the direction
matters; the camera moves roughly the opposite way); toward: no
direction_image, the camera moves toward what is seen at ``point_image``
(content direction = image centre - point); ``point_image`` [u, v] pixel
(continuous coordinates, pixel centres at index + 0.5; optional for
move_content, default the image centre; required for toward);
``camera_role`` optional (default "wrist"). Result: the ``sense``, the unit base-frame translation direction
``direction_base`` (eq:motion_query with the measured ``R_base_flange`` of the observation), ``direction_flange`` (flange frame), 1-sigma angular uncertainty.

``active_part_relation``: ``functional_part`` (G's parts, e.g.
``fingertip_center``, or the ``functional_part`` of an attached tool in M);
``target`` null or {frame "base" | "camera", camera_role, point_m [3],
error_m [3] optional} or ``target_evidence_id`` (an E record whose content
has point_m / frame / error_m); ``approach_base`` [3] optional (default the
tool axis, tcp z, in the base frame); ``gripper_opening_m`` optional (the
opening g* of the control target; default the measured one). Result: x_j
(eq:functional_point) and, with a target, gap h and lateral offset e_perp
(eq:relations) with intervals, and the control target p* placing the part on
the target at the current orientation (eq:functional_inverse).

``motion_feasibility``: ``segments`` (1..16), the decision contract's segment
(``wire.segment_defs``; here only ``frame`` and ``target`` are required):
``frame`` "base" (the flange origin, base axes), "flange" (relative to the
segment-start flange frame) or "tip" (the functional tip - fingertip centre
at the opening in effect, or the attached tool's tip - whose pose maps to
the flange by eq:functional_inverse); ``target`` {kind "pose", position_m,
orientation} or {kind "displacement", translation_m, rotation}, orientation
{quaternion_wxyz} or {rotation_vector_rad} or null (keep); optional
``gripper`` {opening_m} (acts at the segment's end), phase,
expected_effect, observe_after, functional_contract (checked, not used).
A quaternion within ``wire.QUAT_UNIT_TOL`` of unit norm is normalised. A
segment longer than the feasibility sample cap is split into collinear pieces (the
same straight-line / slerp path), so length alone never makes it invalid.
Result: endpoint reachability apart from path feasibility, the first failed
stage and its segment, errors and clearances (``declared_scene_clearance``
against the context's declared scene; ``scene_clearance`` of undeclared
geometry always unknown), and a summary of the certified joint samples
(``n_samples``, ``q_end``; ``certify_motion`` returns them in full).
``visibility``: ``point_base_m`` [3]; optional proposed flange pose
``p_base_flange`` [3], ``quat_base_flange_wxyz`` [4] (default the measured
one), ``gripper_opening_m`` (default the measured one), ``camera_role``
"wrist". Result: ``visible`` (in front, inside the image, within the depth
range, line of sight clear of the finger capsules and the held tool),
``occluder`` (finger_left | finger_right | held_tool | null), ``pixel_uv``,
``depth_m``, ``reason``; ``unknown`` when the body lacks the wrist mounting,
the tcp frame, or the finger geometry at the opening.

Waypoints beyond the declared workspace box, or a path needing more than
``MAX_PATH_PIECES`` pieces (counted before subdividing), are ``invalid``. Orientations: a base-frame rotation acts about the flange origin
(base axes), a flange-frame one about the flange axes, a tip-frame one about
the tip point.

Observation contract
--------------------
The latest ``observation`` record of the episode carries the measured
telemetry in its content: ``q`` (7,), ``opening`` (m), ``R_base_flange`` (3,
3) and ``p_base_flange`` (3,) (flange pose in the base frame), ``p_base_tcp``
(declared tcp) - what ``sim.control.observe`` returns, under the frame-pair
names of ``body.codec.OBSERVATION_KEYS`` (``observation_content``). A
missing field makes the queries that need it ``unknown``.

Numerical cores
---------------
``image_direction_core``, ``active_part_core`` are module-level jits (static
configs, fixed shapes: part tables padded to ``body.snapshot.PART_TABLE_SIZE`` entries), so
one compile per process and dtype serves every query; motion feasibility is
``feasibility.check_path_arm`` (the single-path latency core, on the body's
arm built once per body and cached) inlined in a module-level jit with the
waypoints padded to ``feasibility.bucket_shape``'s power-of-two buckets (one
compile per bucket). Every core returns its outputs packed into one float
and one int array, the feasibility core into one array (reading many small
result leaves to the host costs ~30 us
each). ``trace_counts`` reports how often the two small cores were traced.

Response checking: every response passes ``_fast_response_errors`` (the
response schema's constraints checked directly, ~20 us); with
``validate_output="jsonschema"`` it is validated by jsonschema against
``RESPONSE_SCHEMA`` instead (~1 ms). Requests pass a conservative fast
structural check or, failing it, jsonschema against ``REQUEST_SCHEMAS``
(which produces the error messages). The tests check both agree.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from knowbody_jax._host import mat_to_quat as _mat_to_quat, quat_to_mat as _quat_to_mat, slerp as _slerp
from knowbody_jax import wire
from knowbody_jax.wire import QUERY_TYPES, REQUEST_SCHEMAS

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
from jsonschema import Draft202012Validator

from knowbody_jax import feasibility as feas
from knowbody_jax.body import cameras, declared
from knowbody_jax.body.codec import decode_body, decode_value
from knowbody_jax.body.snapshot import BodySnapshot, float_dtype, pad_table
from knowbody_jax.estimators import functional as fn
from knowbody_jax.estimators import response as rsp
from knowbody_jax.status import Status, describe

__all__ = [
    "QUERY_TYPES",
    "RESPONSE_SCHEMA",
    "REQUEST_SCHEMAS",
    "QueryContext",
    "image_direction",
    "active_part_relation",
    "motion_feasibility",
    "visibility",
    "certify_motion",
    "CertifiedPath",
    "query",
    "response",
    "validate_response",
    "image_direction_core",
    "active_part_core",
    "unpack_direction",
    "unpack_active_part",
    "trace_counts",
]

STATUSES = ("supported", "unknown", "invalid")
_TRACES = {"image_direction": 0, "active_part": 0}
READ_ONLY = ("read-only: nothing was executed; the executor re-checks IK, joint limits, workspace, "
             "modeled self-collision and retiming against fresh telemetry before any dispatch")


def trace_counts() -> dict[str, int]:
    """How many times each jitted core was traced (compiled) in this process."""
    return dict(_TRACES)


# ------------------------------------------------------------------ schemas
# The request schemas are the wire's (``wire.REQUEST_SCHEMAS``, re-exported
# here): the planner's tool specs are generated from the same objects.
_vec = wire.vec


_STR_MAP = {"type": "object", "additionalProperties": {"type": "string"}}

_RESULT_SCHEMAS = {
    "image_direction": {
        "type": "object",
        "required": ["direction_base", "direction_flange", "uncertainty_deg", "point_image_px", "direction_image_px"],
        "properties": {"direction_base": _vec(3), "direction_flange": _vec(3), "uncertainty_deg": {"type": "number"},
                       "sense": {"enum": list(wire.IMAGE_DIRECTION_SENSES)}, "meaning": {"type": "string"},
                       "point_image_px": _vec(2), "direction_image_px": _vec(2)},
    },
    "active_part_relation": {
        "type": "object",
        "required": ["functional_part", "functional_point_base", "opening_m", "offset_flange"],
        "properties": {"functional_point_base": _vec(3), "offset_flange": _vec(3), "opening_m": {"type": "number"},
                       "gap_m": {"type": ["number", "null"]},
                       "lateral_offset_m": {"type": ["number", "null"]},
                       "control_target_base": {"oneOf": [_vec(3), {"type": "null"}]}},
    },
    "visibility": {
        "type": "object",
        "required": ["visible", "camera_role", "reason", "occluder", "pixel_uv", "depth_m"],
        "properties": {"visible": {"type": "boolean"}, "camera_role": {"const": "wrist"},
                       "reason": {"type": "string"}, "occluder": {"type": ["string", "null"]},
                       "pixel_uv": {"oneOf": [_vec(2), {"type": "null"}]}, "depth_m": {"type": ["number", "null"]}},
    },
    "motion_feasibility": {
        "type": "object",
        "required": ["endpoint_reachable", "path_feasible", "first_failed_stage", "scene_clearance"],
        "properties": {"endpoint_reachable": {"type": "boolean"}, "path_feasible": {"type": "boolean"},
                       "first_failed_stage": {"type": "string"}, "scene_clearance": {"const": "unknown"}},
    },
}

RESPONSE_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "knowbody:body_query_response",
    "title": "Common body-query response (paper listing lst:body_query)",
    "type": "object",
    "additionalProperties": False,
    "required": ["status", "query_type", "observation_id", "body_id", "bundle_id", "result", "frame", "unit",
                 "error", "component_versions", "source_ids", "support", "limitations", "executed",
                 "safety_checked"],
    "properties": {
        "status": {"enum": list(STATUSES)},
        "query_type": {"type": "string", "minLength": 1},
        "observation_id": {"type": "string"},
        "body_id": {"type": "string"},
        "bundle_id": {"type": "string"},
        "result": {"type": ["object", "null"]},
        "frame": {"type": "string"},
        "unit": {"type": "string"},
        "error": {"oneOf": [{"type": "object"}, {"const": "unknown"}]},
        "component_versions": _STR_MAP,
        "source_ids": {"type": "array", "items": {"type": "string"}},
        "support": {"type": "object"},
        "limitations": {"type": "array", "items": {"type": "string"}},
        "executed": {"const": False},
        "safety_checked": {"const": False},
    },
    "allOf": [
        # not supported: no numbers, and a reason first
        {"if": {"properties": {"status": {"enum": ["unknown", "invalid"]}}},
         "then": {"properties": {"result": {"type": "null"}, "limitations": {"minItems": 1}}}},
    ] + [
        {"if": {"properties": {"status": {"const": "supported"}, "query_type": {"const": q}}},
         "then": {"properties": {"result": _RESULT_SCHEMAS[q]}}}
        for q in QUERY_TYPES
    ],
}

for _s in (RESPONSE_SCHEMA, *REQUEST_SCHEMAS.values()):
    Draft202012Validator.check_schema(_s)
_RESPONSE_VALIDATOR = Draft202012Validator(RESPONSE_SCHEMA)
_REQUEST_VALIDATORS = {k: Draft202012Validator(v) for k, v in REQUEST_SCHEMAS.items()}


def validate_response(resp: Any) -> list[str]:
    """Schema errors of a response (empty when valid), plus a JSON check."""
    errs = [f"{'/'.join(map(str, e.absolute_path)) or '$'}: {e.message}"
            for e in _RESPONSE_VALIDATOR.iter_errors(resp)]
    try:
        json.dumps(resp, allow_nan=False)
    except (TypeError, ValueError) as e:
        errs.append(f"not strict JSON: {e}")
    return errs


_ID_RE = wire.ID_RE
_TOP_KEYS = frozenset(RESPONSE_SCHEMA["required"])


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _vecn(x, n: int) -> bool:
    return type(x) is list and len(x) == n and all(_num(v) for v in x)


def _sid(x) -> bool:
    return isinstance(x, str) and _ID_RE.search(x) is not None


def _short(x, hi: int) -> bool:
    return isinstance(x, str) and 1 <= len(x) <= hi


def _fast_request_ok(qtype: str, r: Mapping) -> bool:
    """A conservative structural check: True only for requests the JSON
    Schema accepts (anything else goes to jsonschema for the verdict and the
    error messages)."""
    if not (_sid(r.get("observation_id")) and _sid(r.get("body_id"))):
        return False
    keys = set(r)
    if qtype == "image_direction":
        return (keys <= {"observation_id", "body_id", "direction_image", "point_image", "camera_role"}
                and _vecn(r.get("direction_image"), 2)
                and ("point_image" not in r or _vecn(r["point_image"], 2))
                and ("camera_role" not in r or _short(r["camera_role"], 64)))
    if qtype == "active_part_relation":
        if not (keys <= {"observation_id", "body_id", "functional_part", "target", "target_evidence_id",
                         "approach_base", "gripper_opening_m"} and _short(r.get("functional_part"), 128)):
            return False
        t = r.get("target")
        if t is not None:
            if not (type(t) is dict and set(t) <= {"frame", "camera_role", "point_m", "error_m"}
                    and t.get("frame") in ("base", "camera") and _vecn(t.get("point_m"), 3)
                    and ("camera_role" not in t or _short(t["camera_role"], 64))
                    and ("error_m" not in t or _vecn(t["error_m"], 3))):
                return False
        e = r.get("target_evidence_id")
        if e is not None and not _sid(e):
            return False
        if "approach_base" in r and not _vecn(r["approach_base"], 3):
            return False
        g = r.get("gripper_opening_m", 0.0)
        return _num(g) and g >= 0
    if qtype == "visibility":
        g = r.get("gripper_opening_m", 0.0)
        return (keys <= {"observation_id", "body_id", "point_base_m", "p_base_flange", "quat_base_flange_wxyz",
                         "gripper_opening_m", "camera_role"} and _vecn(r.get("point_base_m"), 3)
                and ("p_base_flange" not in r or _vecn(r["p_base_flange"], 3))
                and ("quat_base_flange_wxyz" not in r or _vecn(r["quat_base_flange_wxyz"], 4))
                and r.get("camera_role", "wrist") == "wrist" and _num(g) and g >= 0)
    if qtype == "motion_feasibility":
        segs = r.get("segments")
        return (keys <= {"observation_id", "body_id", "segments"} and type(segs) is list
                and 1 <= len(segs) <= 16 and all(_fast_segment_ok(x) for x in segs))
    return False


_SEG_DEFS = REQUEST_SCHEMAS["motion_feasibility"]["$defs"]
_SEG_KEYS = frozenset(_SEG_DEFS["segment"]["properties"])
_FC_KEYS = frozenset(_SEG_DEFS["functional_contract"]["properties"])


def _fast_orientation_ok(o) -> bool:
    if o is None:
        return True
    if type(o) is not dict or len(o) != 1:
        return False
    if "quaternion_wxyz" in o:
        return _vecn(o["quaternion_wxyz"], 4)
    return "rotation_vector_rad" in o and _vecn(o["rotation_vector_rad"], 3)


def _fast_segment_ok(x) -> bool:
    if type(x) is not dict or not set(x) <= _SEG_KEYS or x.get("frame") not in wire.FRAMES:
        return False
    t = x.get("target")
    if type(t) is not dict:
        return False
    if t.get("kind") == "pose":
        ok = set(t) <= {"kind", "position_m", "orientation"} and _vecn(t.get("position_m"), 3) \
            and _fast_orientation_ok(t.get("orientation"))
    elif t.get("kind") == "displacement":
        ok = set(t) <= {"kind", "translation_m", "rotation"} and _vecn(t.get("translation_m"), 3) \
            and _fast_orientation_ok(t.get("rotation"))
    else:
        return False
    g = x.get("gripper")
    if g is not None and not (type(g) is dict and set(g) == {"opening_m"} and _num(g["opening_m"])
                              and g["opening_m"] >= 0):
        return False
    for k, hi in (("phase", 64), ("expected_effect", wire.MAX_TEXT)):
        if k in x and not _short(x[k], hi):
            return False
    if "observe_after" in x and not isinstance(x["observe_after"], bool):
        return False
    return ok and _fast_functional_contract_ok(x.get("functional_contract"))


def _fast_functional_contract_ok(fc) -> bool:
    if fc is None:
        return True
    if type(fc) is not dict or set(fc) != _FC_KEYS:
        return False
    ids = fc["source_ids"]
    return (fc["relation"] in wire.FUNCTIONAL_RELATIONS and _short(fc["functional_part"], wire.MAX_SHORT)
            and _short(fc["target_ref"], wire.MAX_SHORT) and (fc["clearance_m"] is None or _num(fc["clearance_m"]))
            and type(ids) is list and len(ids) <= 64 and all(_sid(i) for i in ids) and len(set(ids)) == len(ids))


_RESULT_REQUIRED = {q: (s["required"], s["properties"]) for q, s in _RESULT_SCHEMAS.items()}
# ``json.dumps(x, allow_nan=False)`` builds an encoder per call; one built once
# encodes the same text (no circular-reference bookkeeping: responses are trees)
_STRICT_JSON = json.JSONEncoder(allow_nan=False, check_circular=False)


def _fast_response_errors(resp: Any) -> list[str]:
    """The response schema's constraints checked directly (the same ones
    ``RESPONSE_SCHEMA`` states; the tests check both agree), plus strict JSON."""
    if type(resp) is not dict or set(resp) != _TOP_KEYS:
        return ["response keys differ from the common body-query response"]
    errs = []
    st = resp["status"]
    if st not in STATUSES:
        errs.append(f"status {st!r}")
    for k in ("query_type",):
        if not _short(resp[k], 10 ** 9):
            errs.append(f"{k} must be a non-empty string")
    for k in ("observation_id", "body_id", "bundle_id", "frame", "unit"):
        if not isinstance(resp[k], str):
            errs.append(f"{k} must be a string")
    if resp["executed"] is not False or resp["safety_checked"] is not False:
        errs.append("executed and safety_checked must be false")
    e = resp["error"]
    if not (type(e) is dict or e == "unknown"):
        errs.append("error must be an object or 'unknown'")
    cv = resp["component_versions"]
    if type(cv) is not dict or not all(isinstance(v, str) for v in cv.values()):
        errs.append("component_versions must map to strings")
    for k in ("source_ids", "limitations"):
        if type(resp[k]) is not list or not all(isinstance(v, str) for v in resp[k]):
            errs.append(f"{k} must be a list of strings")
    if type(resp["support"]) is not dict:
        errs.append("support must be an object")
    res = resp["result"]
    if st != "supported":
        if res is not None:
            errs.append("an unsupported answer carries no result")
        if not resp["limitations"]:
            errs.append("an unsupported answer states its reason")
    else:
        if type(res) is not dict:
            errs.append("a supported answer has a result object")
        elif resp["query_type"] in _RESULT_REQUIRED:
            req, props = _RESULT_REQUIRED[resp["query_type"]]
            if not all(k in res for k in req):
                errs.append(f"result lacks {[k for k in req if k not in res]}")
            for k, sch in props.items():
                if k in res and sch.get("type") == "array" and not _vecn(res[k], sch["minItems"]):
                    errs.append(f"result.{k} must be {sch['minItems']} finite numbers")
    try:
        _STRICT_JSON.encode(resp)
    except (TypeError, ValueError) as exc:
        errs.append(f"not strict JSON: {exc}")
    return errs


def response(query_type: str, status: str, *, observation_id: str = "", body_id: str = "", bundle_id: str = "",
             result: Mapping | None = None, frame: str = "", unit: str = "", error: Any = "unknown",
             component_versions: Mapping[str, str] | None = None, source_ids: Sequence[str] = (),
             support: Mapping | None = None, limitations: Sequence[str] = ()) -> dict:
    """The common body-query response (listing lst:body_query)."""
    if status not in STATUSES:
        raise ValueError(f"status must be one of {STATUSES}")
    return {"status": status, "query_type": query_type, "observation_id": observation_id, "body_id": body_id,
            "bundle_id": bundle_id, "result": None if status != "supported" else dict(result or {}),
            "frame": frame, "unit": unit, "error": error if status == "supported" else "unknown",
            "component_versions": dict(component_versions or {}), "source_ids": list(source_ids),
            "support": dict(support or {}), "limitations": list(limitations), "executed": False,
            "safety_checked": False}


# ------------------------------------------------------------------- cores
@functools.partial(jax.jit, static_argnames=("config",))
def image_direction_core(model, point_px, direction_px, R_t, config: rsp.ResponseConfig):
    """eq:motion_query at a pixel point: (W, H)-normalize the point and the
    desired pixel direction, then ``response.direction_query``. Shapes:
    point_px (2,), direction_px (2,), R_t (3, 3) base_from_ee. Returns
    packed (floats (8,), ints (3,)); ``unpack_direction`` names them."""
    _TRACES["image_direction"] += 1
    dtype = model.a.dtype
    scale = jnp.asarray(config.image_size, dtype)
    xi = jnp.asarray(point_px, dtype) / scale
    s = jnp.asarray(direction_px, dtype) / scale
    r = rsp.direction_query(model, xi, s, jnp.asarray(R_t, dtype), config)
    # packed so the host reads two arrays, not seven (each read costs ~30 us)
    return (jnp.concatenate([r.d_base, r.d_ee, r.uncertainty_deg[None], r.reach_error_deg[None]]),
            jnp.stack([r.status, r.reason, r.image_rank]))


def unpack_direction(packed) -> dict:
    """``image_direction_core``'s packed output as numpy fields."""
    f, i = (np.asarray(x) for x in packed)
    return {"d_base": f[0:3], "d_ee": f[3:6], "uncertainty_deg": f[6], "reach_error_deg": f[7],
            "status": int(i[0]), "reason": int(i[1]), "image_rank": int(i[2])}


@functools.partial(jax.jit, static_argnames=("config",))
def active_part_core(table: fn.PartOffsetTable, g, g_star, p_t, R_t, x_o, x_o_err, n, p_err, rot_err,
                     config: fn.FunctionalConfig = fn.FunctionalConfig()):
    """eq:functional_point, eq:relations, eq:functional_inverse in one call.

    table: padded PartOffsetTable; g, g_star: measured / target opening (m);
    p_t (3,), R_t (3, 3): measured flange pose; x_o (3,), x_o_err (3,):
    target and half-widths (base frame); n (3,): approach direction; p_err
    (3,), rot_err: pose error bounds. Returns packed (floats (23,), ints
    (8,)) of r_j(g), x_j, p* at (x_o, R_t, g_star) and the relations;
    ``unpack_active_part`` names them.
    """
    _TRACES["active_part"] += 1
    dtype = table.r_ee.dtype
    c = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    off = fn.offset_at(table, c(g), config)
    pt = fn.functional_point(c(p_t), c(R_t), table, c(g), c(p_err), c(rot_err), config)
    rel = fn.relations(c(x_o), c(x_o_err), pt.x, pt.err, c(n))
    inv = fn.functional_inverse(c(x_o), c(R_t), table, c(g_star), c(x_o_err), c(rot_err), config)
    floats = jnp.concatenate([off.r_ee, off.envelope, pt.x, pt.err, inv.x, inv.err,
                              jnp.stack([rel.h, rel.h_err, rel.e_perp, rel.e_perp_lo, rel.e_perp_hi])])
    ints = jnp.stack([off.status, off.reason, pt.status, pt.reason, rel.status, rel.reason, inv.status, inv.reason])
    return floats, ints


def unpack_active_part(packed) -> dict:
    """``active_part_core``'s packed output as numpy fields."""
    f, i = (np.asarray(x) for x in packed)
    names = ("r_ee", "envelope", "x", "err", "p_star", "p_star_err")
    out = {k: f[3 * j:3 * j + 3] for j, k in enumerate(names)}
    out.update(h=f[18], h_err=f[19], e_perp=f[20], e_perp_lo=f[21], e_perp_hi=f[22])
    for j, k in enumerate(("offset", "point", "relations", "inverse")):
        out[f"{k}_status"], out[f"{k}_reason"] = int(i[2 * j]), int(i[2 * j + 1])
    return out


# ------------------------------------------------------------ small helpers
def _all_finite(x) -> bool:
    """True when ``_finite_tree`` finds nothing (the common case, without
    building the path strings)."""
    t = type(x)
    if t is str or t is bool or x is None or t is int:
        return True
    if t is float:
        return math.isfinite(x)
    if t is dict:
        for k, v in x.items():
            if type(k) is not str or not _all_finite(v):
                return False
        return True
    if t is list:
        for v in x:
            if not _all_finite(v):
                return False
        return True
    return False  # anything else: ``_finite_tree`` names it


def _finite_tree(x, path: str = "$") -> list[str]:
    """Paths of non-finite numbers (and non-JSON leaves) in a request."""
    bad = []
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return bad
    if isinstance(x, (int, float)):
        if isinstance(x, float) and not math.isfinite(x):
            bad.append(path)
        return bad
    if isinstance(x, Mapping):
        for k, v in x.items():
            bad += _finite_tree(v, f"{path}.{k}")
        return bad
    if isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            bad += _finite_tree(v, f"{path}[{i}]")
        return bad
    bad.append(f"{path} ({type(x).__name__})")
    return bad


def _lst(a, nd: int = 6) -> list:
    """A flat list of rounded floats for a response (``wire.jsonable``; a
    non-finite number in a response is a bug: it raises, and the guard
    answers invalid)."""
    return wire.jsonable(np.asarray(a, float).reshape(-1), nan="raise", digits=nd)


def _f(x, nd: int = 6) -> float:
    x = float(x)
    if math.isfinite(x):  # ``wire.jsonable``'s own fast path, without its argument checks
        return round(x, nd)
    return wire.jsonable(x, nan="raise", digits=nd)  # raises NonFiniteError




def _rotvec_to_mat(r) -> np.ndarray:
    r = np.asarray(r, float)
    th = float(np.linalg.norm(r))
    if th < 1e-12:
        return np.eye(3)
    k = r / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)


_QUAT_TOL = wire.QUAT_UNIT_TOL  # the decision contract's tolerance (a quaternion within it is normalised)


def _orientation(o) -> tuple[np.ndarray | None, str | None]:
    """Rotation matrix of an orientation object (None = keep), or an error."""
    if o is None:
        return None, None
    if "quaternion_wxyz" in o:
        q = np.asarray(o["quaternion_wxyz"], float)
        if abs(float(np.linalg.norm(q)) - 1.0) > _QUAT_TOL:
            return None, f"quaternion {q.tolist()} is not unit (|q| = {np.linalg.norm(q):.6f})"
        return _quat_to_mat(q), None
    return _rotvec_to_mat(o["rotation_vector_rad"]), None


# ------------------------------------------------------------------ context
class QueryContext:
    """Queries bound to one episode of a store (its pin, its latest observation).

    ``store``: an open ``knowbody_jax.store.Store``; ``episode_id``: an
    episode begun in its registry (``Registry.begin_episode``); ``state``:
    the episode's working state M (attachments), optional. The pinned body is
    decoded once (cached per body id for the process). The latest observation
    is found by an indexed scan of E for new ``observation`` records of the
    episode since the previous call.

    Also a harness ``ToolBox`` (``has_evidence`` / ``call``), so a planner's
    read-only tool calls can be served directly.

    ``validate_output``: True checks every response against the response
    schema's constraints with a direct structural check (fast);
    ``"jsonschema"`` validates with ``jsonschema`` against
    ``RESPONSE_SCHEMA`` (about a millisecond per response); False skips it.
    A response that fails becomes ``invalid``.
    """

    def __init__(self, store, episode_id: str, state=None, *,
                 feasibility_config: feas.FeasibilityConfig = feas.FeasibilityConfig(),
                 functional_config: fn.FunctionalConfig = fn.FunctionalConfig(),
                 validate_output: bool | str = True, scene: feas.DeclaredScene | None = None):
        self.store = store
        # the declared scene geometry gates S check (default: the table top
        # z = 0 of the project's scenes); feas.declared_scene() declares none
        self.scene = feas.table_scene() if scene is None else scene
        self.episode_id = episode_id
        self.pin = store.registry.pin(episode_id)
        self.view = _cached_view(store.registry, self.pin.body_id)
        self.state = state
        self.feasibility_config = feasibility_config
        self.functional_config = functional_config
        self.validate_output = validate_output
        self._seq = 0
        self._latest = None

    @property
    def body_id(self) -> str:
        return self.pin.body_id

    @property
    def bundle_id(self) -> str:
        return self.pin.knowledge_id

    def set_state(self, state) -> None:
        """Replace the working state M (e.g. after an attachment revision)."""
        self.state = state

    def latest_observation(self):
        """The episode's latest ``observation`` record in E, or None."""
        new = self.store.evidence.find(kind="observation", episode=self.episode_id, after_seq=self._seq)
        if new:
            self._latest = new[-1]
            self._seq = new[-1].seq
        return self._latest

    # -- harness ToolBox protocol ------------------------------------------
    def has_evidence(self, evidence_id: str) -> bool:
        return isinstance(evidence_id, str) and evidence_id in self.store.evidence

    def call(self, name: str, arguments: Mapping[str, Any], *, observation_id: str, body_id: str) -> dict:
        """A planner's read-only tool call: the body queries, plus
        ``read_evidence`` (one E record by id) and ``measure_depth`` (the
        camera- and base-frame point, with its error, of a pixel of the
        latest depth image of the wrist, left or right camera; a
        measurement, not a body component). Never raises."""
        req = dict(arguments) if isinstance(arguments, Mapping) else {"_": arguments}
        req["observation_id"], req["body_id"] = observation_id, body_id
        if name == "read_evidence":
            return _read_evidence(self, req)
        if name == "measure_depth":
            return _measure_depth(self, req)
        return query(self, name, req)

    # -- queries -----------------------------------------------------------
    def image_direction(self, request) -> dict:
        return image_direction(self, request)

    def active_part_relation(self, request) -> dict:
        return active_part_relation(self, request)

    def motion_feasibility(self, request) -> dict:
        return motion_feasibility(self, request)

    def visibility(self, request) -> dict:
        return visibility(self, request)


_VIEWS: dict[tuple[str, str], BodySnapshot] = {}


def _cached_view(registry, body_id: str) -> BodySnapshot:
    key = (body_id, str(np.dtype(float_dtype())))
    v = _VIEWS.get(key)
    if v is None:
        v = decode_body(registry.get_body(body_id))
        if len(_VIEWS) > 32:
            _VIEWS.clear()
        _VIEWS[key] = v
    return v


@dataclasses.dataclass
class _Bound:
    """A request that passed the binding checks."""

    qtype: str
    req: dict
    obs: Any  # evidence Record
    view: BodySnapshot
    ctx: QueryContext

    def out(self, status: str, **kw) -> dict:
        kw.setdefault("component_versions", {})
        srcs = [self.obs.record_id] + list(kw.pop("source_ids", ()))
        return response(self.qtype, status, observation_id=self.req["observation_id"], body_id=self.req["body_id"],
                        bundle_id=self.ctx.bundle_id, source_ids=srcs, **kw)

    def telemetry(self, *names) -> tuple[dict | None, str | None]:
        c = self.obs.content if isinstance(self.obs.content, Mapping) else {}
        missing = [n for n in names if c.get(n) is None]
        if missing:
            return None, (f"observation {self.obs.observation_id} carries no measured {', '.join(missing)}: the "
                          "relation needs the measured state")
        try:
            vals = {n: np.asarray(c[n], float) for n in names}
        except (TypeError, ValueError):
            return None, f"observation {self.obs.observation_id} telemetry is malformed"
        shapes = {"q": (7,), "R_base_flange": (3, 3), "p_base_flange": (3,), "opening": ()}
        for n, v in vals.items():
            if n in shapes and v.shape != shapes[n] or not np.all(np.isfinite(v)):
                return None, f"observation {self.obs.observation_id} telemetry {n} is malformed or non-finite"
        return vals, None


def _invalid(ctx: QueryContext | None, qtype: str, req: Any, reason: str) -> dict:
    def sid(k):
        v = req.get(k) if isinstance(req, Mapping) else None
        return v if isinstance(v, str) else ""

    return response(qtype, "invalid", observation_id=sid("observation_id"), body_id=sid("body_id"),
                    bundle_id="" if ctx is None else ctx.bundle_id, limitations=[reason])


def _bind(ctx: QueryContext, qtype: str, request: Any) -> tuple[_Bound | None, dict | None]:
    if not isinstance(request, Mapping):
        return None, _invalid(ctx, qtype, request, f"malformed request: a JSON object is required, got "
                              f"{type(request).__name__}")
    if not all(isinstance(k, str) for k in request):
        return None, _invalid(ctx, qtype, request, "malformed request: keys must be strings")
    bad = [] if _all_finite(dict(request)) else _finite_tree(dict(request))
    if bad:
        return None, _invalid(ctx, qtype, request, "non-finite or non-JSON values at " + ", ".join(bad[:6]))
    errs = [] if _fast_request_ok(qtype, request) else sorted(
        _REQUEST_VALIDATORS[qtype].iter_errors(dict(request)), key=lambda e: list(e.absolute_path))
    if errs:
        msgs = [f"{'/'.join(map(str, e.absolute_path)) or '$'}: {e.message[:200]}" for e in errs[:4]]
        return None, _invalid(ctx, qtype, request, "malformed request: " + "; ".join(msgs))
    req = dict(request)
    latest = ctx.latest_observation()
    unbound = wire.check_binding(req["observation_id"], req["body_id"],
                                 None if latest is None else latest.observation_id, ctx.pin.body_id)
    if unbound is not None:
        return None, _invalid(ctx, qtype, req, f"{unbound} (episode {ctx.episode_id!r})")
    return _Bound(qtype, req, latest, ctx.view, ctx), None


def _guard(qtype: str):
    """Bind, run, validate; never raise (an internal failure is invalid)."""

    def deco(handler):
        @functools.wraps(handler)
        def run(ctx: QueryContext, request: Any) -> dict:
            try:
                b, err = _bind(ctx, qtype, request)
                out = err if err is not None else handler(b)
            except Exception as exc:  # never raise at the boundary
                out = _invalid(ctx, qtype, request, f"internal error: {type(exc).__name__}: {exc}"[:500])
            if ctx.validate_output:
                errs = validate_response(out) if ctx.validate_output == "jsonschema" else _fast_response_errors(out)
                if errs:
                    out = _invalid(ctx, qtype, request, "internal error: response failed its schema: "
                                   + "; ".join(errs[:3]))
            return out

        return run

    return deco


def query(ctx: QueryContext, query_type: str, request: Any) -> dict:
    """Dispatch by name; an unknown name is invalid."""
    h = _HANDLERS.get(query_type) if isinstance(query_type, str) else None
    if h is None:
        return _invalid(ctx, query_type if isinstance(query_type, str) and query_type else "unknown_query",
                        request, f"no body query named {query_type!r}; queries: {', '.join(QUERY_TYPES)}")
    return h(ctx, request)


# ------------------------------------------------------------ image_direction
_SENSE_MEANING = {
    "move_content": "direction_base moves the flange so that the image content at point_image_px moves along "
                    "direction_image_px; the camera moves roughly the opposite way",
    "toward": "direction_base moves the flange toward what is seen at point_image_px: that content moves along "
              "direction_image_px, toward the image centre (it comes under the camera)",
}


@_guard("image_direction")
def image_direction(b: _Bound) -> dict:
    """eq:motion_query in one of two senses (``sense``, ``wire.IMAGE_DIRECTION_SENSES``):

    - ``move_content`` (default): the unit base-frame translation that moves
      the wrist image content at ``point_image`` along ``direction_image``
      (the camera moves roughly the opposite way);
    - ``toward``: the unit base-frame translation that moves the camera
      toward what is seen at ``point_image``: eq:motion_query with the
      content direction s = c - p, c the image centre (W/2, H/2), so the
      point's pixel distance to the centre decreases (it comes under the
      camera). A point at the centre (|c - p| < 0.5 px) is invalid.

    The response states the sense and the image direction the content moves
    (``direction_image_px``)."""
    v, req = b.view, b.req
    cv = {k: v.versions[k] for k in ("C", "R", "D")}
    W, H = v.image_size
    cam = req.get("camera_role", "wrist")
    common = dict(component_versions=cv, source_ids=v.response_source_ids, frame="base", unit="1")
    if cam != "wrist":
        return b.out("unknown", limitations=[f"no supported response for camera {cam!r}: the pinned R relates "
                                             "wrist-image motion only"], **common)
    sense = req.get("sense", "move_content")
    centre = np.array([0.5 * W, 0.5 * H])
    if sense == "toward":
        if "direction_image" in req:
            return _invalid(b.ctx, b.qtype, req, "sense toward takes point_image only: direction_image is not "
                                                 "used (the content direction is from point_image to the centre)")
        if "point_image" not in req:
            return _invalid(b.ctx, b.qtype, req, "sense toward requires point_image (the pixel to move toward)")
    elif "direction_image" not in req:
        return _invalid(b.ctx, b.qtype, req, "sense move_content requires direction_image (or use sense toward "
                                             "with point_image)")
    px = np.asarray(req.get("point_image", centre.tolist()), float)
    if not (0.0 <= px[0] <= W and 0.0 <= px[1] <= H):
        return _invalid(b.ctx, b.qtype, req, f"point_image {px.tolist()} is outside the {W}x{H} wrist image")
    if sense == "toward":
        s = centre - px
        if not float(np.hypot(*s)) >= 0.5:
            return _invalid(b.ctx, b.qtype, req, f"point_image {px.tolist()} is at the image centre "
                                                 f"{centre.tolist()}: the camera is already over it")
    else:
        s = np.asarray(req["direction_image"], float)
    if not float(np.hypot(*s)) > 0:
        return _invalid(b.ctx, b.qtype, req, "direction_image must be a non-zero direction")
    size = b.obs.content.get("image_size") if isinstance(b.obs.content, Mapping) else None
    if size is not None and tuple(size) != (W, H):
        return b.out("unknown", limitations=[f"camera mode mismatch: observation image {tuple(size)} vs the pinned "
                                             f"response's {W}x{H} (a new camera mode is a new configuration)"],
                     **common)
    tel, why = b.telemetry("R_base_flange")
    if why:
        return b.out("unknown", limitations=[why], **common)
    if v.response is None:
        return b.out("unknown", limitations=["the pinned body has no response component R"], **common)
    res = unpack_direction(image_direction_core(v.response, px, s, tel["R_base_flange"], v.response_config))
    st, rs = res["status"], res["reason"]
    box = v.support_box
    support = {"camera": "wrist", "image_size_px": [W, H],
               "image_box_px": _lst(box * np.array([W, H, W, H], float), 2),
               "excitation_rank": v.excitation_rank,
               "motion_range_m": _lst(v.motion_range, 4),
               "image_rank": res["image_rank"], "reach_error_deg": _f(res["reach_error_deg"], 3)}
    if st != Status.SUPPORTED:
        word = Status(st).word
        lim = [f"{describe(rsp.Reason, rs)} (response reason {rs})"]
        if rs == rsp.Reason.OUTSIDE_SUPPORT:
            lim[0] += f": point {px.tolist()} px is outside the fitted image region {support['image_box_px']} px"
        if word == "invalid":
            return _invalid(b.ctx, b.qtype, req, lim[0])
        return b.out("unknown", support=support, limitations=lim, **common)
    result = {"direction_base": _lst(res["d_base"]), "direction_flange": _lst(res["d_ee"]),
              "flange_frame": "panda_link8", "uncertainty_deg": _f(res["uncertainty_deg"], 4),
              "sense": sense, "meaning": _SENSE_MEANING[sense],
              "point_image_px": _lst(px, 3), "direction_image_px": _lst(s / np.linalg.norm(s)),
              "reach_error_deg": _f(res["reach_error_deg"], 4), "image_rank": res["image_rank"]}
    return b.out("supported", result=result, error={"angular_1sigma_deg": _f(res["uncertainty_deg"], 4)},
                 support=support, limitations=[
                     "a direction only: travel distance and orientation are chosen by the planner",
                     "pure translation within the excited subspace; rotation is not modelled", READ_ONLY],
                 **common)


# ------------------------------------------------------- active_part_relation
def _part_table(b: _Bound, part: str, g: float):
    """(table, description, component versions, error or None) of a part."""
    st = b.ctx.state
    if st is not None:
        for a in getattr(st, "attachments", ()):
            if a.functional_part != part:
                continue
            status = getattr(a.status, "value", a.status)
            if status == "released":
                continue
            if status != "attached":
                return None, None, f"attachment {a.revision_id} of {part!r} is {status}: re-observe the grasp"
            if a.r_tip_ee is None:
                return None, None, f"attachment {a.revision_id}: the grip-to-tip offset of {part!r} is not measured"
            env = a.envelope if a.envelope is not None else (0.0, 0.0, 0.0)
            t = pad_table([g], [list(a.r_tip_ee)], [list(env)], [True], b.view.dtype)
            return t, {"source": "attachment", "attachment": a.revision_id,
                       "envelope_stated": a.envelope is not None}, None
    if part in b.view.parts:
        return b.view.parts[part], {"source": "G", "part": part}, None
    known = sorted(b.view.parts) + sorted({a.functional_part for a in getattr(st, "attachments", ())
                                           if getattr(a.status, "value", a.status) == "attached"})
    return None, None, f"no supported geometry for functional part {part!r} (known: {', '.join(known) or 'none'})"


def _target(b: _Bound, tel: dict) -> tuple[np.ndarray | None, np.ndarray | None, str | None, list[str], list[str]]:
    """(x_o, x_o_err, error message, limitations, source ids) in the base frame."""
    req, v = b.req, b.view
    lim, srcs = [], []
    t = req.get("target")
    if req.get("target_evidence_id"):
        eid = req["target_evidence_id"]
        try:
            rec = b.ctx.store.evidence.get(eid)
        except Exception:
            return None, None, f"unknown evidence id {eid!r}: no such record in E", lim, srcs
        c = rec.content if isinstance(rec.content, Mapping) else {}
        t = {k: c[k] for k in ("frame", "camera_role", "point_m", "error_m") if k in c}
        errs = list(_REQUEST_VALIDATORS["active_part_relation"].iter_errors(
            {"observation_id": "x", "body_id": "x", "functional_part": "x", "target": t}))
        if errs or _finite_tree(t):
            return None, None, f"evidence {eid} does not hold a target measurement (point_m, frame)", lim, srcs
        if rec.observation_id not in (None, b.obs.observation_id) and t["frame"] == "camera":
            return None, None, (f"evidence {eid} is a camera-frame point of observation {rec.observation_id}, not "
                                f"the current {b.obs.observation_id}: re-measure"), lim, srcs
        srcs.append(eid)
    if t is None:
        return None, None, None, lim, srcs
    p = np.asarray(t["point_m"], float)
    e = np.asarray(t.get("error_m", [0.0, 0.0, 0.0]), float)
    if "error_m" not in t:
        lim.append("target error not stated: treated as exact")
    if np.any(e < 0):
        return None, None, "target error_m must be >= 0", lim, srcs
    if t["frame"] == "base":
        return p, e, None, lim, srcs
    cam = t.get("camera_role", "wrist")
    cams = v.cameras
    if cam not in cams:
        return None, None, f"no camera {cam!r} in the pinned configuration", lim, srcs
    if cam == "wrist":
        R_bc = tel["R_base_flange"] @ v.R_ee_cam
        p_bc = tel["p_base_flange"] + tel["R_base_flange"] @ v.p_ee_cam
    else:
        R_bc = np.asarray(decode_value(cams[cam]["R_base_cam"]), float)
        p_bc = np.asarray(decode_value(cams[cam]["p_base_cam"]), float)
    lim.append(f"camera-frame target ({cam}, OpenCV axes) mapped to the base frame with the pinned mounting")
    return p_bc + R_bc @ p, np.abs(R_bc) @ e, None, lim, srcs


@_guard("active_part_relation")
def active_part_relation(b: _Bound) -> dict:
    """eq:functional_point, eq:relations, eq:functional_inverse for the
    functional part through the current attachment."""
    v, req = b.view, b.req
    part = req["functional_part"]
    tel, why = b.telemetry("R_base_flange", "p_base_flange", "opening")
    cv = {k: v.versions[k] for k in ("C", "G", "D")}
    common = dict(frame="base", unit="m", source_ids=v.geometry_source_ids)
    if why:
        return b.out("unknown", component_versions=cv, limitations=[why], **common)
    g = float(tel["opening"])
    table, desc, why = _part_table(b, part, g)
    if why:
        return b.out("unknown", component_versions=cv, limitations=[why], **common)
    if desc["source"] == "attachment":
        cv = {"C": v.versions["C"]}
    x_o, x_err, why, lim, tsrc = _target(b, tel)
    if why:
        return _invalid(b.ctx, b.qtype, req, why)
    n = np.asarray(req["approach_base"], float) if "approach_base" in req else tel["R_base_flange"] @ v.R_ee_tcp[:, 2]
    if not float(np.linalg.norm(n)) > 0:
        return _invalid(b.ctx, b.qtype, req, "approach_base must be non-zero")
    g_star = float(req.get("gripper_opening_m", g))
    has_t = x_o is not None
    xo = x_o if has_t else tel["p_base_flange"]
    xe = x_err if has_t else np.zeros(3)
    r = unpack_active_part(active_part_core(table, g, g_star, tel["p_base_flange"], tel["R_base_flange"], xo, xe, n,
                                            np.zeros(3), 0.0, b.ctx.functional_config))
    rng = v.part_range.get(part) if desc["source"] == "G" else (g, g)
    support = {"functional_part": part, "offset_source": desc, "opening_m": _f(g, 5),
               "measured_openings_m": [_f(rng[0], 5), _f(rng[1], 5)] if rng and math.isfinite(rng[0]) else None,
               "opening_tolerance_m": b.ctx.functional_config.opening_tol, "flange_frame": "panda_link8"}
    if r["point_status"] != Status.SUPPORTED:
        reason = describe(fn.Reason, r["point_reason"])
        if r["point_status"] == Status.INVALID:
            return _invalid(b.ctx, b.qtype, req, f"{reason}")
        return b.out("unknown", component_versions=cv, support=support,
                     limitations=[f"{reason}: opening {g:.4f} m outside the measured openings "
                                  f"{support['measured_openings_m']} m of {part!r}"], **common)
    result = {"functional_part": part, "opening_m": _f(g, 5), "offset_flange": _lst(r["r_ee"]),
              "offset_envelope_flange": _lst(r["envelope"]), "functional_point_base": _lst(r["x"]),
              "approach_base": _lst(n / np.linalg.norm(n)), "target_base": None, "gap_m": None,
              "lateral_offset_m": None, "control_target_base": None}
    error = {"functional_point_half_width_m": _lst(r["err"])}
    if has_t:
        if r["relations_status"] != Status.SUPPORTED:
            return _invalid(b.ctx, b.qtype, req, describe(fn.Reason, r["relations_reason"]))
        result.update(target_base=_lst(x_o), gap_m=_f(r["h"]), lateral_offset_m=_f(r["e_perp"]))
        error.update(gap_half_width_m=_f(r["h_err"]), lateral_offset_interval_m=[_f(r["e_perp_lo"]),
                                                                                _f(r["e_perp_hi"])],
                     target_half_width_m=_lst(x_err))
        if r["inverse_status"] == Status.SUPPORTED:
            result.update(control_target_base=_lst(r["p_star"]), control_target_opening_m=_f(g_star, 5))
            error["control_target_half_width_m"] = _lst(r["p_star_err"])
        else:
            lim.append(f"control target unknown: {describe(fn.Reason, r['inverse_reason'])} at opening "
                       f"{g_star:.4f} m")
    else:
        lim.append("no target: only the functional point is reported")
    lim += ["unmeasured scene or attachment clearance is not part of this relation", READ_ONLY]
    return b.out("supported", result=result, error=error, component_versions=cv, support=support,
                 limitations=lim, **{**common, "source_ids": list(v.geometry_source_ids) + tsrc})


# --------------------------------------------------------- motion_feasibility
def _waypoints(b: _Bound, tel: dict) -> tuple[np.ndarray | None, np.ndarray | None, str | None, bool, list[str]]:
    """Flange waypoints (W, 3), (W, 4) wxyz from the segments, or an error.
    Returns (p, quat, error, uses_tip, limitations)."""
    v = b.view
    R, p = tel["R_base_flange"].copy(), tel["p_base_flange"].copy()
    g = float(tel["opening"])
    ps, qs, lim = [], [], []
    uses_tip = False
    R_q, q_R = R, tel.get("quat_t")  # the quaternion of R_q (computed once while R is unchanged)
    for k, seg in enumerate(b.req["segments"]):
        tgt = seg["target"]
        rot_key = "orientation" if tgt["kind"] == "pose" else "rotation"
        Rq, err = _orientation(tgt.get(rot_key))
        if err:
            return None, None, f"segments[{k}]: {err}", uses_tip, lim
        frame = seg["frame"]
        if frame == "base":
            if tgt["kind"] == "pose":
                p = np.asarray(tgt["position_m"], float)
                R = R if Rq is None else Rq
            else:
                p = p + np.asarray(tgt["translation_m"], float)
                R = R if Rq is None else Rq @ R
        elif frame == "flange":
            t = np.asarray(tgt["position_m" if tgt["kind"] == "pose" else "translation_m"], float)
            p = p + R @ t
            R = R if Rq is None else R @ Rq
        else:  # tip: eq:functional_inverse
            uses_tip = True
            table, desc, why = _part_table(b, _tip_part(b), g)
            if why:
                return None, None, f"segments[{k}] uses the tip frame: {why}", uses_tip, lim
            off = np.asarray(fn.offset_at(table, jnp.asarray(g, v.dtype), b.ctx.functional_config).r_ee, float)
            lim.append(f"segments[{k}]: tip offset {_lst(off, 4)} m ({desc['source']}) at opening {g:.4f} m")
            if not np.all(np.isfinite(off)):
                return None, None, (f"segments[{k}] uses the tip frame but the tip offset is unknown at opening "
                                    f"{g:.4f} m"), uses_tip, lim
            x = p + R @ off
            if tgt["kind"] == "pose":
                x = np.asarray(tgt["position_m"], float)
                R = R if Rq is None else Rq
            else:
                x = x + np.asarray(tgt["translation_m"], float)
                R = R if Rq is None else Rq @ R
            p = x - R @ off
        ps.append(p.copy())
        if R is not R_q or q_R is None:
            R_q, q_R = R, _mat_to_quat(R)
        qs.append(q_R)
        if seg.get("gripper") is not None:
            g = float(seg["gripper"]["opening_m"])
    return np.stack(ps), np.stack(qs), None, uses_tip, lim


def _piece_counts(p0, q0, P, Q, config: feas.FeasibilityConfig) -> tuple[list[int], int]:
    """Pieces per segment and the total sample count, counted analytically
    from each segment's length and angle (no subdivision): a segment needs
    ceil(max(dist / (0.95 S max_translation), angle / (0.95 S max_rotation)))
    pieces and ceil(max(dist / max_translation, angle / max_rotation))
    samples (the sampling of ``feasibility``), so a request's cost is known
    before any work."""
    max_t = 0.95 * config.max_samples * config.max_translation
    max_r = 0.95 * config.max_samples * config.max_rotation
    Pl, Ql = np.asarray(P, float).tolist(), np.asarray(Q, float).tolist()
    pa, qa = [float(x) for x in p0], [float(x) for x in q0]
    counts, samples = [], 0
    for pb, qb in zip(Pl, Ql):
        dist = math.sqrt(sum((x - y) ** 2 for x, y in zip(pb, pa)))
        c = min(1.0, abs(sum(x * y for x, y in zip(qa, qb))))
        ang = 2.0 * math.atan2(math.sqrt(max(0.0, 1.0 - c * c)), c)
        counts.append(max(1, int(math.ceil(dist / max_t)), int(math.ceil(ang / max_r))))
        samples += max(1, int(math.ceil(max(dist / config.max_translation, ang / config.max_rotation))))
        pa, qa = pb, qb
    return counts, samples


def _subdivide(p0, q0, P, Q, config: feas.FeasibilityConfig, counts: list[int] | None = None):
    """Split segments longer than the sample cap into collinear pieces (linear
    position, slerp orientation: the same path), so a long segment is
    checked, never rejected for its length; the last piece of a segment ends
    exactly on its waypoint. ``counts``: ``_piece_counts``' pieces (counted
    here when None; callers bound them first). Returns (P', Q', segment index
    of each piece); P', Q' are P, Q themselves when no segment is split."""
    if counts is None:
        counts, _ = _piece_counts(p0, q0, P, Q, config)
    if all(n == 1 for n in counts):
        return np.asarray(P, float), np.asarray(Q, float), list(range(len(counts)))
    ps, qs, owner = [], [], []
    pa, qa = np.asarray(p0, float), np.asarray(q0, float)
    for k, (pb, qb, n) in enumerate(zip(np.asarray(P, float), np.asarray(Q, float), counts)):
        for j in range(1, n):
            t = j / n
            ps.append(pa + t * (pb - pa))
            qs.append(_slerp(qa, qb, t))
            owner.append(k)
        ps.append(pb)
        qs.append(qb)
        owner.append(k)
        pa, qa = pb, qb
    return np.stack(ps), np.stack(qs), owner


MAX_PATH_PIECES = 64


_ARMS: dict[tuple, tuple] = {}


def query_arm(v: BodySnapshot, config: feas.FeasibilityConfig):
    """The solver arm of the view's chain (no attachment: the flange is the
    tip), built once per body, dtype and site (``feasibility.prepare_arm``)."""
    key = (v.body_id, v.dtype, config.site)
    arm = _ARMS.get(key)
    if arm is None:
        dt = np.dtype(v.dtype)
        arm = feas.prepare_arm(v.chain, np.eye(3, dtype=dt), np.zeros(3, dt), site=config.site)
        if len(_ARMS) > 32:
            _ARMS.clear()
        _ARMS[key] = arm
    return arm


def check_one_path(v: BodySnapshot, q0, P, Q, attachment_known: bool, config: feas.FeasibilityConfig, scene=None,
                    with_path: bool = False):
    """``feasibility.check_path`` (one path, jitted) on the view's cached arm
    with the waypoint count padded to ``feasibility.bucket_shape``'s
    power-of-two bucket, so each bucket compiles once; ``scene`` the
    declared scene (``feasibility.DeclaredScene``, padded: no recompile per
    scene; device arrays are used as they are). ``with_path``: also the
    certified joint samples (q_path (N, nq) in path order, N = the checked
    samples), else None. The per-call inputs (q0, waypoints, mask, the
    attachment flag) travel to the device as one packed array, and the
    verdict comes back as one (``_pack``)."""
    dt = np.dtype(v.dtype)
    arm = query_arm(v, config)
    scene = feas.declared_scene(dtype=dt) if scene is None else scene
    if not config.escalate:
        return _run_path(v, arm, q0, P, Q, attachment_known, config, scene, with_path, dt)
    # escalate only the failures, from the host: the first call runs the
    # plain core (its program stays small and fast); a failed path whose
    # endpoint is not certainly out of reach is tracked again with the
    # escalated settings, and that result is taken only where the path then
    # passes (``feasibility.rerun_config``)
    first = _run_path(v, arm, q0, P, Q, attachment_known, _plain_config(config), scene, with_path, dt)
    r = first[0]
    if r.status != Status.SUPPORTED or r.path_feasible or bool(feas.beyond_reach_quat(
            arm[0], np.asarray(Q[-1], dt), np.asarray(P[-1], dt), config)):
        return first
    again = _run_path(v, arm, q0, P, Q, attachment_known, _rerun_config(config), scene, with_path, dt)
    return again if again[0].path_feasible else first


def _run_path(v: BodySnapshot, arm, q0, P, Q, attachment_known: bool, config: feas.FeasibilityConfig, scene,
              with_path: bool, dt):
    """One run of the path core (``config`` not escalated): the verdicts read
    from the one packed result array, and with ``with_path`` the certified
    samples."""
    Wb = feas.bucket_shape(1, len(P))[1]
    arm, att_fin, att_ok = arm
    nq = v.chain.nq
    if not with_path:
        out = feasibility_flat(arm, att_fin, att_ok, pack_flat(q0, P, Q, attachment_known, Wb, dt), scene,
                               config=config)
        return _FeasibilityOut(np.asarray(out), nq), None
    pp, qq, mm = pad_waypoints(P, Q, Wb, dt)
    out, qp, pm = _feasibility_path(arm, att_fin, att_ok, np.asarray(q0, dt), bool(attachment_known), pp, qq, mm,
                                    scene, config=config)
    idx = np.flatnonzero(np.asarray(pm))
    return _FeasibilityOut(np.asarray(out), nq), (np.asarray(qp, float)[idx], idx // config.max_samples)


def pack_flat(q0, P, Q, attachment_known: bool, Wb: int, dt) -> np.ndarray:
    """``feasibility_flat``'s packed input x = [q0 (nq), p_base (Wb*3),
    quat_base (Wb*4), mask (Wb), attachment_known (1)]: the W waypoints
    first, the padding identity quaternions with mask 0."""
    q0 = np.asarray(q0, dt)
    nq, W = len(q0), len(P)
    x = np.zeros(nq + 8 * Wb + 1, dt)
    x[:nq] = q0
    x[nq:nq + 3 * W] = np.ravel(P)
    o = nq + 3 * Wb
    qq = x[o:o + 4 * Wb].reshape(Wb, 4)
    qq[:, 0] = 1.0
    qq[:W] = Q
    x[o + 4 * Wb:o + 4 * Wb + W] = 1.0
    x[-1] = 1.0 if attachment_known else 0.0
    return x


def pad_waypoints(P, Q, Wb: int, dt):
    """(p_base (Wb, 3), quat_base (Wb, 4), mask (Wb,)): the W waypoints
    padded to the bucket (identity quaternions, mask False)."""
    W = len(P)
    if Wb == W:
        return np.asarray(P, dt), np.asarray(Q, dt), np.ones(W, bool)
    pp = np.zeros((Wb, 3), dt)
    qq = np.zeros((Wb, 4), dt)
    qq[:, 0] = 1.0
    mm = np.zeros(Wb, bool)
    pp[:W], qq[:W], mm[:W] = P, Q, True
    return pp, qq, mm


def gate_configs(config: feas.FeasibilityConfig) -> tuple[feas.FeasibilityConfig, ...]:
    """The static configs ``check_one_path`` compiles its programs with: the
    plain first call and, where ``config.escalate``, the host-level rerun of
    a failed path (``feasibility.rerun_config``); ``harness.warmup`` compiles
    each of them."""
    return (_plain_config(config), _rerun_config(config)) if config.escalate else (config,)


@functools.lru_cache(maxsize=32)
def _rerun_config(config: feas.FeasibilityConfig) -> feas.FeasibilityConfig:
    """``feasibility.rerun_config(config)``, built once per config (a failed
    path's rerun then hashes a cached static argument)."""
    return feas.rerun_config(config)


@functools.lru_cache(maxsize=32)
def _plain_config(config: feas.FeasibilityConfig) -> feas.FeasibilityConfig:
    """``config`` without the escalation (built once per config)."""
    return dataclasses.replace(config, escalate=False)


_FEAS_INTS = ("status", "reason", "endpoint_reachable", "path_feasible", "stage", "fail_segment", "fail_sample",
              "n_samples", "scene_clearance_status", "attachment_clearance_status")
_FEAS_FLOATS = ("end_pos_err", "end_rot_err", "worst_pos_err", "worst_rot_err", "min_collision_distance",
                "max_joint_step")


class _FeasibilityOut:
    """Named view of ``feasibility_packed``'s one packed array (``_pack``;
    FeasibilityResult names), as Python ints / floats."""

    def __init__(self, out: np.ndarray, nq: int):
        vals = out.tolist()
        nf = len(_FEAS_FLOATS)
        for k, name in enumerate(_FEAS_FLOATS):
            setattr(self, name, vals[k])
        self.q_end = out[nf:nf + nq]
        for k, name in enumerate(_FEAS_INTS):
            setattr(self, name, int(vals[nf + nq + k]))


@functools.partial(jax.jit, static_argnames=("config",))
def feasibility_packed(arm, att_fin, att_ok, q0, attachment_known, p_base, quat_base, mask, scene,
                        config: feas.FeasibilityConfig):
    """``feasibility.check_path_arm`` (one path, no q_path) with the verdict
    packed into one array (``_pack``): reading 19 result leaves to the host
    costs about a millisecond, one a few us."""
    r = feas.check_path_arm(arm, att_fin, att_ok, q0, attachment_known, p_base, quat_base, mask, config=config,
                            with_path=False, scene=scene)
    return _pack(r)


@functools.partial(jax.jit, static_argnames=("config",))
def feasibility_flat(arm, att_fin, att_ok, x, scene, config: feas.FeasibilityConfig):
    """``feasibility_packed`` with the per-call inputs packed into one array
    x = [q0 (nq), p_base (Wb*3), quat_base (Wb*4), mask (Wb; 1 = valid),
    attachment_known (1)] (one host-to-device transfer instead of five):
    the same core, the same verdicts."""
    nq = arm.nq
    Wb = (x.shape[0] - nq - 1) // 8
    o = nq + 3 * Wb
    r = feas.check_path_arm(arm, att_fin, att_ok, x[:nq], x[-1] > 0.5, x[nq:o].reshape(Wb, 3),
                            x[o:o + 4 * Wb].reshape(Wb, 4), x[o + 4 * Wb:o + 5 * Wb] > 0.5, config=config,
                            with_path=False, scene=scene)
    return _pack(r)


@functools.partial(jax.jit, static_argnames=("config",))
def _feasibility_path(arm, att_fin, att_ok, q0, attachment_known, p_base, quat_base, mask, scene,
                      config: feas.FeasibilityConfig):
    """``feasibility_packed`` plus the joint samples: (packed verdict,
    q_path, path_mask), the same verdict (the same core), for the executor."""
    r = feas.check_path_arm(arm, att_fin, att_ok, q0, attachment_known, p_base, quat_base, mask, config=config,
                            with_path=True, scene=scene)
    return _pack(r), r.q_path, r.path_mask


feasibility_path = _feasibility_path  # public name of the executor's gate program (harness.warmup)


def _pack(r):
    """The verdict as one array (one device-to-host read): [the
    ``_FEAS_FLOATS`` (6), q_end (nq), the ``_FEAS_INTS`` (10)], the ints
    (codes, booleans, sample indices and counts, all far below 2**24) stored
    exactly as floats of the result dtype."""
    dt = r.end_pos_err.dtype
    ints = jnp.stack([jnp.asarray(getattr(r, k), jnp.int32) for k in _FEAS_INTS])
    return jnp.concatenate([jnp.stack([jnp.asarray(getattr(r, k), dt) for k in _FEAS_FLOATS]),
                            jnp.asarray(r.q_end, dt), ints.astype(dt)])


def _tip_part(b: _Bound) -> str:
    st = b.ctx.state
    for a in getattr(st, "attachments", ()) if st is not None else ():
        if getattr(a.status, "value", a.status) == "attached":
            return a.functional_part
    return "fingertip_center"


@dataclasses.dataclass(frozen=True)
class CertifiedPath:
    """The joint path gates S certified (sec:interaction, "Expose full-arm
    feasibility"): what the executor retimes and executes, never re-solved.

    q_start (nq,): the measured joints the path starts from; q (N, nq): the
    joint solution of every checked sample, in path order (sample spacing
    ``max_translation`` m / ``max_rotation`` rad of the feasibility config);
    segment (N,): the request segment each sample belongs to; q_end (nq,):
    the last sample; n_pieces: collinear pieces the segments were split
    into; observation_id / body_id: the binding; joint_names: C's joints.
    """

    q_start: np.ndarray
    q: np.ndarray
    segment: np.ndarray
    q_end: np.ndarray
    n_pieces: int
    observation_id: str
    body_id: str
    joint_names: tuple

    def segment_samples(self, k: int) -> np.ndarray:
        """Samples (n_k, nq) of segment k."""
        return self.q[self.segment == k]


_SCENES: dict[tuple, tuple] = {}


def _scene_entry(b: _Bound) -> tuple:
    """(scene on the device, declared planes, declared boxes) of the
    context's declared scene (``QueryContext.scene``) in the view's dtype,
    converted once per scene object (a ``DeclaredScene`` is immutable)."""
    sc = getattr(b.ctx, "scene", None)
    dt = np.dtype(b.view.dtype)
    key = (id(sc), dt)
    e = _SCENES.get(key)
    if e is None or e[0] is not sc:
        src = feas.declared_scene(dtype=dt) if sc is None else sc
        dev = jax.device_put(jax.tree_util.tree_map(lambda x: x if x.dtype == np.bool_ else np.asarray(x, dt), src))
        e = (sc, dev, int(np.sum(np.asarray(src.plane_mask))), int(np.sum(np.asarray(src.box_mask))))
        if len(_SCENES) > 32:
            _SCENES.clear()
        _SCENES[key] = e
    return e[1:]


def _scene_of(b: _Bound):
    """The declared scene of the context (``QueryContext.scene``) in the
    view's dtype."""
    return _scene_entry(b)[0]


def _outside_workspace(P: np.ndarray, config: feas.FeasibilityConfig) -> str | None:
    lo, hi = config.workspace_lo, config.workspace_hi
    for k, p in enumerate(np.asarray(P, float).tolist()):
        if not all(a <= x <= b for a, x, b in zip(lo, p, hi)):
            return (f"segments[{k}]: flange waypoint {_lst(p, 4)} m is beyond the declared workspace "
                    f"{[list(config.workspace_lo), list(config.workspace_hi)]} m")
    return None


_TELEMETRY: dict[str, dict] = {}


def _feasibility_telemetry(b: _Bound) -> tuple[dict | None, str | None]:
    """The measured state the relation needs (``_Bound.telemetry`` of q, the
    flange pose and the opening, plus the flange quaternion ``quat_t``),
    parsed once per observation record (E's records are immutable); callers
    get their own copy of the dict."""
    rid = b.obs.record_id
    tel = _TELEMETRY.get(rid)
    if tel is None:
        tel, why = b.telemetry("q", "R_base_flange", "p_base_flange", "opening")
        if why:
            return None, why
        tel["quat_t"] = _mat_to_quat(tel["R_base_flange"])
        if len(_TELEMETRY) > 64:
            _TELEMETRY.clear()
        _TELEMETRY[rid] = tel
    return dict(tel), None


def _motion_feasibility(b: _Bound, with_path: bool) -> tuple[dict, CertifiedPath | None]:
    """``motion_feasibility`` and, with ``with_path``, the certified path."""
    v = b.view
    cv = {k: v.versions[k] for k in ("C", "D")}
    common = dict(frame="base", unit="m, rad")
    tel, why = _feasibility_telemetry(b)
    if why:
        return b.out("unknown", component_versions=cv, limitations=[why], **common), None
    P, Q, why, uses_tip, lim = _waypoints(b, tel)
    if why:
        if "quaternion" in why:
            return _invalid(b.ctx, b.qtype, b.req, why), None
        return b.out("unknown", component_versions=cv, limitations=[why], **common), None
    if uses_tip:
        cv["G"] = v.versions["G"]
    cfg = b.ctx.feasibility_config
    # request bounds before any work (#16): the declared workspace, then the
    # counted pieces and samples, before subdividing or compiling anything
    why = _outside_workspace(P, cfg)
    if why:
        return _invalid(b.ctx, b.qtype, b.req, why), None
    counts, n_samples = _piece_counts(tel["p_base_flange"], tel["quat_t"], P, Q, cfg)
    if sum(counts) > MAX_PATH_PIECES:
        return _invalid(b.ctx, b.qtype, b.req, f"the path needs {sum(counts)} sampled pieces ({n_samples} samples; "
                        f"> {MAX_PATH_PIECES} pieces): propose shorter segments"), None
    st = b.ctx.state
    attached = [a for a in (getattr(st, "attachments", ()) if st is not None else ())
                if getattr(a.status, "value", a.status) != "released"]
    P2, Q2, owner = _subdivide(tel["p_base_flange"], tel["quat_t"], P, Q, cfg, counts)
    scene, n_planes, n_boxes = _scene_entry(b)
    n_declared = n_planes + n_boxes
    res, path = check_one_path(v, tel["q"], P2, Q2, not attached, cfg, scene, with_path)
    status, reason = res.status, res.reason
    support = {"chain": v.versions["C"], "joint_state_observation": b.obs.observation_id,
               "attachment_revisions": [a.revision_id for a in attached],
               "workspace_box_m": [list(cfg.workspace_lo), list(cfg.workspace_hi)],
               "sample_spacing": {"translation_m": cfg.max_translation, "rotation_rad": cfg.max_rotation},
               "declared_scene": {"planes": n_planes, "boxes": n_boxes, "margin_m": cfg.scene_margin}}
    if status == Status.INVALID:
        return _invalid(b.ctx, b.qtype, b.req, f"{describe(feas.Reason, reason)} (feasibility reason {reason})"), None
    if status != Status.SUPPORTED:
        return b.out("unknown", component_versions=cv, support=support,
                     limitations=[describe(feas.Reason, reason)], **common), None
    fin = lambda x: _f(x) if math.isfinite(x) else None  # noqa: E731
    rnd = lambda row: [_f(x) for x in row]  # noqa: E731  (as _lst: rounded, non-finite raises)
    feasible = bool(res.path_feasible)
    fseg = res.fail_segment
    result = {"endpoint_reachable": bool(res.endpoint_reachable), "path_feasible": feasible,
              "first_failed_stage": describe(feas.Stage, res.stage),
              "fail_segment": owner[fseg] if fseg >= 0 else -1,
              "fail_piece": fseg, "fail_sample": res.fail_sample,
              "n_pieces": len(owner), "n_samples": res.n_samples,
              "scene_clearance": "unknown",
              "declared_scene_clearance": Status(res.scene_clearance_status).word,
              "attachment_clearance": Status(res.attachment_clearance_status).word,
              "min_collision_distance_m": fin(res.min_collision_distance),
              "max_joint_step_rad": fin(res.max_joint_step), "q_end": rnd(res.q_end.tolist()),
              "waypoints_flange_base": [{"position_m": rnd(pp), "quaternion_wxyz": rnd(qq)}
                                        for pp, qq in zip(np.asarray(P, float).tolist(),
                                                          np.asarray(Q, float).tolist())]}
    error = {"end_position_error_m": fin(res.end_pos_err), "end_rotation_error_rad": fin(res.end_rot_err),
             "worst_position_error_m": fin(res.worst_pos_err), "worst_rotation_error_rad": fin(res.worst_rot_err)}
    if n_declared:
        lim += [f"scene clearance: checked against the {n_declared} declared scene surface(s) with a "
                f"{cfg.scene_margin * 1000:.0f} mm margin; undeclared geometry (objects) is not measured (unknown)"]
    else:
        lim += ["scene clearance is not measured (unknown): the scene declares no surface"]
    if attached:
        lim.append("attachment clearance unknown: the held tool is not covered by the chain's capsules")
    lim.append(READ_ONLY)
    out = b.out("supported", result=result, error=error, component_versions=cv, support=support,
                limitations=lim, **common)
    cert = None
    if with_path and feasible and path is not None:
        qs, piece = path
        seg_of = np.asarray(owner, np.int64)[piece]
        cert = CertifiedPath(q_start=np.array(tel["q"], float), q=qs, segment=seg_of, q_end=qs[-1].copy(),
                             n_pieces=len(owner), observation_id=b.obs.observation_id, body_id=b.req["body_id"],
                             joint_names=tuple(v.chain.joint_names))
    return out, cert


@_guard("motion_feasibility")
def motion_feasibility(b: _Bound) -> dict:
    """Endpoint reachability and sampled-path feasibility of the segments
    with the pinned chain, the measured joints, the attachment revision and
    the declared scene (``QueryContext.scene``). Requests beyond the declared
    workspace or over ``MAX_PATH_PIECES`` pieces are ``invalid`` before any
    work. The response carries a summary of the certified samples
    (``n_samples``, ``q_end``); ``certify_motion`` returns them in full."""
    return _motion_feasibility(b, with_path=False)[0]


def certify_motion(ctx: QueryContext, request: Any) -> tuple[dict, CertifiedPath | None]:
    """``motion_feasibility`` for the executor: the same gates S and
    response, plus the certified joint path (``CertifiedPath``) when the
    path is feasible (else None). Never raises."""
    box: dict = {}

    @_guard("motion_feasibility")
    def run(b: _Bound) -> dict:
        out, box["path"] = _motion_feasibility(b, with_path=True)
        return out

    out = run(ctx, request)
    ok = out.get("status") == "supported" and (out.get("result") or {}).get("path_feasible")
    return out, (box.get("path") if ok else None)


def _read_evidence(ctx: QueryContext, req: dict) -> dict:
    eid = req.get("evidence_id")
    base = dict(observation_id=req["observation_id"], body_id=req["body_id"], bundle_id=ctx.bundle_id)
    try:
        rec = ctx.store.evidence.get(eid) if isinstance(eid, str) else None
    except Exception:
        rec = None
    if rec is None:
        return response("read_evidence", "invalid", limitations=[f"unknown evidence id {eid!r}: no such record in E"],
                        **base)
    return response("read_evidence", "supported", result=rec.to_json(), error={}, source_ids=[rec.record_id],
                    limitations=["a stored record: historical context, not the current observation"], **base)


def _measure_depth(ctx: QueryContext, req: dict) -> dict:
    """Camera-frame (OpenCV axes) and base-frame point of a pixel of any
    camera with known extrinsics (``body.cameras.camera_view``: the wrist
    through C's mounting and the observation's flange pose, the table
    cameras through their declared calibration), with an error estimate
    (``body.cameras.point_error``: depth noise along the ray, pixel
    quantisation, extrinsic uncertainty). ``unknown`` for a camera without
    a depth image or extrinsics, a pixel outside the image, or no reliable
    depth there (missing, out of range, a depth discontinuity)."""
    qt = "measure_depth"
    base = dict(observation_id=req["observation_id"], body_id=req["body_id"], bundle_id=ctx.bundle_id)
    try:
        latest = ctx.latest_observation()
        unbound = wire.check_binding(req["observation_id"], req["body_id"],
                                     None if latest is None else latest.observation_id, ctx.body_id)
        if unbound is not None:
            return response(qt, "invalid", limitations=[str(unbound)], **base)
        cam_name, uv = req.get("camera_role", "wrist"), req.get("pixel_uv")
        if not isinstance(cam_name, str) or not _vecn(uv, 2):
            return response(qt, "invalid", limitations=["camera_role must be a string and pixel_uv two finite "
                                                        "numbers"], **base)
        blob = f"{cam_name}_depth"
        if blob not in (latest.blobs or {}):
            return response(qt, "unknown", limitations=[f"no depth image from camera {cam_name!r} in the current "
                                                       "observation"], **base)
        depth = ctx.store.evidence.load_blob(latest, blob)
        H, W = depth.shape
        R_f, p_f = cameras.flange_pose_of(latest.content)
        cam, why = cameras.camera_view(ctx.view, cam_name, R_f, p_f, W, H)
        if cam is None:
            return response(qt, "unknown", limitations=[why], **base)
        u, v = float(uv[0]), float(uv[1])
        c, r = int(math.floor(u)), int(math.floor(v))
        if not (0 <= c < W and 0 <= r < H):
            return response(qt, "unknown", limitations=[f"pixel {uv} is outside the {W}x{H} {cam_name} image"],
                            **base)
        Z = float(depth[r, c])
        nb = np.asarray(depth[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2], float)
        lo, hi = declared.DEPTH_RANGE_M.get(cam_name, (0.0, math.inf))
        if not (math.isfinite(Z) and lo <= Z <= hi) or _depth_break(nb) > 0.01 * Z + 0.003:
            return response(qt, "unknown", limitations=[f"no reliable depth at this pixel (missing, outside "
                                                       f"[{lo:g}, {hi:g}] m, or a depth discontinuity)"], **base)
        p_cam, p_base = cam.back_project([u, v], Z)
        err = cameras.point_error(cam, p_cam) | {"depth_span_3x3_m": _f(float(np.ptp(nb))),
                                                 "depth_break_3x3_m": _f(_depth_break(nb))}
        return response(qt, "supported", result={"point_camera_m": _lst(p_cam), "point_base_m": _lst(p_base),
                                                 "camera_role": cam_name, "axes": "opencv", "pixel_uv": [u, v],
                                                 "depth_m": _f(Z), "extrinsics": cam.source},
                        frame="camera", unit="m", error=err,
                        component_versions={"C": ctx.view.versions["C"]}, source_ids=[latest.record_id],
                        limitations=["a measurement from the current depth image; not a body component",
                                     f"error: {err['model']}"], **base)
    except Exception as exc:  # never raise at the boundary
        return response(qt, "invalid", limitations=[f"internal error: {type(exc).__name__}: {exc}"[:400]], **base)


def _depth_break(nb: np.ndarray) -> float:
    """How far the centre of a 3x3 depth patch is off the line through each
    pair of opposite neighbours (m): ~0 on any smooth surface, however
    slanted; a depth discontinuity makes it large. A clipped patch (image
    border) or a non-finite value gives its span instead."""
    if nb.shape != (3, 3) or not np.all(np.isfinite(nb)):
        return float(np.ptp(nb)) if np.all(np.isfinite(nb)) else math.inf
    z = nb[1, 1]
    pairs = ((nb[0, 1], nb[2, 1]), (nb[1, 0], nb[1, 2]), (nb[0, 0], nb[2, 2]), (nb[0, 2], nb[2, 0]))
    return float(max(abs(z - 0.5 * (a + b)) for a, b in pairs))


def _fingertip_ee(v: BodySnapshot, g: float) -> np.ndarray | None:
    """G's fingertip centre (flange frame) at opening g, linear in the
    table's valid entries (clamped to them), or None without one."""
    t = v.part(declared.FINGERTIP_PART)
    if t is None:
        return None
    valid = np.asarray(t.valid, bool)
    if not valid.any():
        return None
    o, r = np.asarray(t.openings, float)[valid], np.asarray(t.r_ee, float)[valid]
    k = np.argsort(o)
    return np.array([np.interp(g, o[k], r[k, i]) for i in range(3)])


@_guard("visibility")
def visibility(b: _Bound) -> dict:
    """Predicted visibility of a base-frame point from the wrist camera at a
    proposed flange pose (default the measured one): projected with C's
    wrist mounting, checked against the image bounds and the depth range,
    and for occlusion by the fingers (declared finger capsules on C's tcp
    frame at the opening) and the held tool (M's attachment: a segment
    from the grip, G's fingertip centre, to the recorded tip)
    (``body.cameras.wrist_visibility``). ``unknown`` when the body lacks a
    needed component."""
    v, req = b.view, b.req
    c = b.obs.content if isinstance(b.obs.content, Mapping) else {}
    R_m, p_m = cameras.flange_pose_of(c)
    p_f = np.asarray(req["p_base_flange"], float) if "p_base_flange" in req else p_m
    if "quat_base_flange_wxyz" in req:
        q = np.asarray(req["quat_base_flange_wxyz"], float)
        if abs(float(np.linalg.norm(q)) - 1.0) > _QUAT_TOL:
            return _invalid(b.ctx, b.qtype, req, f"quat_base_flange_wxyz {req['quat_base_flange_wxyz']} is not a "
                            f"unit quaternion (| |q| - 1 | > {_QUAT_TOL})")
        R_f = _quat_to_mat(q / np.linalg.norm(q))
    else:
        R_f = R_m
    cv = {"C": v.versions["C"]}
    if R_f is None or p_f is None:
        return b.out("unknown", component_versions=cv, limitations=[
            f"observation {b.obs.observation_id} carries no measured flange pose and the request proposes none"])
    g = req.get("gripper_opening_m", c.get("opening"))
    if g is None:
        return b.out("unknown", component_versions=cv, limitations=[
            f"observation {b.obs.observation_id} carries no measured opening and the request gives none"])
    st = b.ctx.state
    attached = [a for a in (getattr(st, "attachments", ()) if st is not None else ())
                if getattr(a.status, "value", a.status) != "released"]
    held, srcs = None, []
    if attached:
        a = attached[-1]
        grip = _fingertip_ee(v, float(g))
        if grip is None:
            return b.out("unknown", component_versions=cv | {"G": v.versions["G"]}, limitations=[
                "a tool is held but the pinned geometry G has no fingertip centre: the held tool's grip is unknown"])
        held, srcs = (grip, np.asarray(a.r_tip_ee, float)), list(a.source_ids)
        cv["G"] = v.versions["G"]
    res = cameras.wrist_visibility(v, req["point_base_m"], R_f, p_f, float(g), held)
    if res["status"] != "supported":
        return b.out("unknown", component_versions=cv, limitations=[res["reason"]])
    result = {"visible": bool(res["visible"]), "camera_role": "wrist", "reason": res["reason"],
              "occluder": res["occluder"], "pixel_uv": None if res["pixel_uv"] is None else _lst(res["pixel_uv"], 3),
              "depth_m": None if res["depth_m"] is None else _f(res["depth_m"]),
              "p_base_flange": _lst(p_f), "gripper_opening_m": _f(float(g))}
    lim = ["a prediction from the body's camera and gripper models; scene objects other than the held tool are "
           "not modelled as occluders", READ_ONLY]
    return b.out("supported", result=result, error={}, frame="base", unit="m, px", component_versions=cv,
                 source_ids=[s for s in srcs if isinstance(s, str)],
                 support={"camera": "wrist", "depth_range_m": list(declared.DEPTH_RANGE_M["wrist"]),
                          "occluders": ["finger_left", "finger_right"] + (["held_tool"] if held is not None else [])},
                 limitations=lim)


_HANDLERS = {"image_direction": image_direction, "active_part_relation": active_part_relation,
             "motion_feasibility": motion_feasibility, "visibility": visibility}
