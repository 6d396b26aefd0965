"""The wire contracts shared by the body queries and the harness: one request
schema per query, one motion-segment schema, one binding check and one
JSON-ifier (paper appendix "Representations and Model-Facing Contracts",
sections "Body Queries" and "Decision Contract", listing ``lst:body_query``).

Everything a model or a tool sends or receives passes through here once:

- ``REQUEST_SCHEMAS`` (JSON Schema 2020-12): the requests of the three body
  queries (``knowbody_jax.queries`` validates against them; the planner's
  function-tool definitions are generated from them, so a tool call accepts
  exactly what the query accepts). ``READ_REQUEST_SCHEMAS``: the two reads a
  planner may call besides (``read_evidence``, ``measure_depth``). Every
  property carries a ``description`` (what the generated tool specs show).
- ``segment_defs``: the motion segment (frame, pose / displacement target,
  orientation, gripper command, functional contract), the same definition in
  the decision contract (``complete=True``: every field stated, nullable
  where optional) and in the ``motion_feasibility`` request
  (``complete=False``: only ``frame`` and ``target`` required).
- ``check_binding`` / ``binding_errors``: a request or decision is bound to
  the latest observation of the episode and to the episode's body pin; a
  violation has one reason code (``BINDING_CODES``) on every path (planner
  tool call, decision parse, query, executor).
- ``jsonable``: the one JSON-able copy with an explicit policy for
  non-finite numbers.

Plain Python + NumPy (no jax): the harness imports this without jax, and the
queries import it without the harness.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "SCHEMA_DIALECT",
    "ID_PATTERN",
    "ID_RE",
    "QUAT_UNIT_TOL",
    "FRAMES",
    "FUNCTIONAL_RELATIONS",
    "QUERY_TYPES",
    "IMAGE_DIRECTION_SENSES",
    "MAX_SEGMENTS",
    "vec",
    "id_schema",
    "ids_schema",
    "text_schema",
    "nullable",
    "obj_schema",
    "strip_annotations",
    "segment_defs",
    "REQUEST_SCHEMAS",
    "READ_REQUEST_SCHEMAS",
    "STALE_OBSERVATION",
    "BODY_PIN_MISMATCH",
    "UNKNOWN_OBSERVATION",
    "BINDING_CODES",
    "SKIP",
    "BindingError",
    "binding_errors",
    "check_binding",
    "NAN_POLICIES",
    "NonFiniteError",
    "jsonable",
]

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
#: Stable ids (observations, bodies, evidence records).
ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,128}$"
ID_RE = re.compile(ID_PATTERN)
#: | |q| - 1 | above this is not a unit quaternion (the decision parse and the queries; a
#: quaternion within it is normalised).
QUAT_UNIT_TOL = 1e-2
FRAMES = ("base", "flange", "tip")
FUNCTIONAL_RELATIONS = ("grasp", "descent")
QUERY_TYPES = ("image_direction", "active_part_relation", "motion_feasibility", "visibility")
#: The two questions ``image_direction`` answers (its ``sense`` field): move the
#: image content at a point along a direction, or move the camera toward a point.
IMAGE_DIRECTION_SENSES = ("move_content", "toward")
MAX_SEGMENTS = 16
MAX_TEXT = 2000
MAX_SHORT = 200


# ------------------------------------------------------------ schema vocabulary
def vec(n: int, description: str | None = None) -> dict:
    """``n`` numbers (finiteness is checked before the schema)."""
    out = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
    return out if description is None else {**out, "description": description}


def id_schema(description: str | None = None) -> dict:
    out = {"type": "string", "pattern": ID_PATTERN}
    return out if description is None else {**out, "description": description}


def ids_schema(max_items: int = 64) -> dict:
    return {"type": "array", "items": id_schema(), "maxItems": max_items, "uniqueItems": True}


def text_schema(max_len: int = MAX_TEXT, description: str | None = None) -> dict:
    out = {"type": "string", "minLength": 1, "maxLength": max_len}
    return out if description is None else {**out, "description": description}


def nullable(schema: dict, description: str | None = None) -> dict:
    """``schema`` or null; ``x-nullable`` lets the decision error explainer
    pick the non-null branch (``x-`` keys are annotations, ignored by
    validators and dropped by ``strip_annotations``)."""
    out = {"oneOf": [schema, {"type": "null"}], "x-nullable": True}
    return out if description is None else {**out, "description": description}


def obj_schema(properties: dict, required: Sequence[str] | None = None, **extra) -> dict:
    """A closed object; ``required=None`` requires every property."""
    return {"type": "object", "properties": properties,
            "required": list(properties if required is None else required),
            "additionalProperties": False, **extra}


def strip_annotations(schema: Any) -> Any:
    """A copy without the ``x-`` annotation keys (for sending to a model)."""
    if isinstance(schema, dict):
        return {k: strip_annotations(v) for k, v in schema.items() if not k.startswith("x-")}
    if isinstance(schema, list):
        return [strip_annotations(v) for v in schema]
    return schema


# ------------------------------------------------------------------- segment
_FRAME_DOC = ("base: the flange origin, base axes; flange: relative to the segment-start flange frame; tip: the "
              "functional tip (fingertip centre at the opening in effect, or the attached tool's tip), mapped to "
              "the flange by the pinned body (eq:functional_inverse)")


def segment_defs(complete: bool) -> dict:
    """The motion segment as JSON Schema ``$defs`` (refer to
    ``#/$defs/segment``): one definition for the decision contract
    (``complete=True``: every property required, nullable where optional)
    and the ``motion_feasibility`` request (``complete=False``: ``frame``
    and ``target`` required; a missing orientation / rotation keeps the
    current one, a missing gripper commands nothing). Units m, rad;
    orientations are unit quaternions wxyz or rotation vectors."""
    req = (lambda *keys: None) if complete else (lambda *keys: list(keys))  # noqa: E731
    orient = {"$ref": "#/$defs/orientation"}
    return {
        "orientation": {
            "oneOf": [obj_schema({"quaternion_wxyz": vec(4, "Unit quaternion [w, x, y, z].")}),
                      obj_schema({"rotation_vector_rad": vec(3, "Rotation vector: axis * angle (rad).")})],
            "x-discriminator": {"keys": {"quaternion_wxyz": 0, "rotation_vector_rad": 1}},
            "description": "Unit quaternion [w, x, y, z] or rotation vector (axis * angle, rad).",
        },
        "pose_target": obj_schema({
            "kind": {"const": "pose"},
            "position_m": vec(3, "Position (m): base coordinates for frame base / tip, the offset in the "
                                 "segment-start flange frame for frame flange."),
            "orientation": nullable(orient, "Flange orientation (base axes for base / tip, relative for flange); "
                                            "null keeps the current one."),
        }, required=req("kind", "position_m"),
            description="Pose target (m): frame base = flange origin in base coordinates; tip = the functional "
                        "part in base coordinates (flange orientation in base axes); flange = relative to the "
                        "segment-start flange frame. Orientation null keeps the current one."),
        "displacement": obj_schema({
            "kind": {"const": "displacement"},
            "translation_m": vec(3, "Translation (m) expressed in `frame`."),
            "rotation": nullable(orient, "Rotation expressed in `frame` (base: about the flange origin in base "
                                         "axes; flange: about the flange axes; tip: about the tip point); null = "
                                         "none."),
        }, required=req("kind", "translation_m"),
            description="Relative motion expressed in `frame` (m, rad); rotation null = none."),
        "target": {
            "oneOf": [{"$ref": "#/$defs/pose_target"}, {"$ref": "#/$defs/displacement"}],
            "x-discriminator": {"property": "kind", "mapping": {"pose": 0, "displacement": 1}},
            "description": "A pose (kind pose) or a displacement (kind displacement) in `frame`.",
        },
        "gripper_command": obj_schema({"opening_m": {"type": "number", "minimum": 0,
                                                     "description": "Finger opening (m)."}},
                                      description="Commanded finger opening (m)."),
        "functional_contract": obj_schema({
            "relation": {"enum": list(FUNCTIONAL_RELATIONS)},
            "functional_part": text_schema(MAX_SHORT),
            "target_ref": text_schema(MAX_SHORT),
            "clearance_m": nullable({"type": "number"}),
            "source_ids": ids_schema(),
        }, description="Functional-grasp or descent contract: the functional part, its target and the "
                       "supporting query / evidence ids."),
        "segment": obj_schema({
            "frame": {"enum": list(FRAMES), "description": _FRAME_DOC + "."},
            "target": {"$ref": "#/$defs/target"},
            "gripper": nullable({"$ref": "#/$defs/gripper_command"},
                                "Gripper command, acting at the segment's end; null = none."),
            "phase": text_schema(64, "Short phase name (approach, descent, ...)."),
            "expected_effect": text_schema(description="The observable effect this segment should have."),
            "observe_after": {"type": "boolean", "description": "Observe (stationary) after this segment."},
            "functional_contract": nullable({"$ref": "#/$defs/functional_contract"},
                                            "The functional-grasp / descent contract, or null."),
        }, required=req("frame", "target"), description="One motion segment (m, rad)."),
    }


# ---------------------------------------------------------- request schemas
_BIND = {
    "observation_id": id_schema("The observation the request is bound to: the episode's latest observation."),
    "body_id": id_schema("The episode's body pin."),
}
_CAMERA_ROLE = {"type": "string", "minLength": 1, "maxLength": 64}


def _request(props: dict, required: Sequence[str], defs: dict | None = None) -> dict:
    out = {"$schema": SCHEMA_DIALECT, "type": "object", "properties": {**_BIND, **props},
           "required": ["observation_id", "body_id", *required], "additionalProperties": False}
    return out if defs is None else {**out, "$defs": defs}


#: Request contracts of the body queries (``knowbody_jax.queries`` documents
#: the semantics); ``observation_id`` and ``body_id`` bind every request.
REQUEST_SCHEMAS: dict[str, dict] = {
    "image_direction": _request({
        "sense": {"enum": list(IMAGE_DIRECTION_SENSES),
                  "description": "Which question is asked (default move_content). move_content: the flange "
                                 "translation that makes the image content at point_image move along "
                                 "direction_image (the camera itself moves roughly the OPPOSITE way: to see "
                                 "what lies right of the image, content must move left). toward: the flange "
                                 "translation that moves the camera toward what is seen at point_image, i.e. "
                                 "brings that point toward the image centre (under the camera); give "
                                 "point_image and no direction_image."},
        "direction_image": vec(2, "sense move_content only (required there): desired motion [du, dv] of the "
                                  "image content at point_image, in pixels (u right, v down); only the direction "
                                  "matters."),
        "point_image": vec(2, "Pixel [u, v] (continuous coordinates, pixel centres at index + 0.5). "
                              "move_content: the pixel whose content should move (default the image centre); "
                              "toward: required, the pixel to move the camera toward."),
        "camera_role": {**_CAMERA_ROLE, "description": "Camera whose image the direction is in (default wrist)."},
    }, []),
    "active_part_relation": _request({
        "functional_part": {"type": "string", "minLength": 1, "maxLength": 128,
                            "description": "A functional part of the pinned geometry (e.g. fingertip_center) or "
                                           "the functional_part of an attached tool."},
        "target": {"oneOf": [{"type": "null"}, {
            "type": "object", "required": ["frame", "point_m"], "additionalProperties": False,
            "properties": {
                "frame": {"enum": ["base", "camera"], "description": "Frame of point_m: base, or the camera "
                                                                     "frame (OpenCV axes) of camera_role."},
                "camera_role": {**_CAMERA_ROLE, "description": "Camera of a camera-frame point (default wrist)."},
                "point_m": vec(3, "Target point (m)."),
                "error_m": vec(3, "Half-widths (m, >= 0) of the target point per axis; default exact."),
            }}],
            "description": "Null (only the functional point), or a measured target point."},
        "target_evidence_id": {"oneOf": [{"type": "null"}, id_schema()],
                               "description": "Or an evidence id whose content holds point_m and frame (and "
                                              "optionally camera_role, error_m)."},
        "approach_base": vec(3, "Approach direction in the base frame (default the tool axis, tcp z)."),
        "gripper_opening_m": {"type": "number", "minimum": 0,
                              "description": "Finger opening g* (m) of the control target (default the measured "
                                             "opening)."},
    }, ["functional_part"]),
    "motion_feasibility": _request({
        "segments": {"type": "array", "items": {"$ref": "#/$defs/segment"}, "minItems": 1,
                     "maxItems": MAX_SEGMENTS,
                     "description": "The proposed segments, in the decision contract's segment shape."},
    }, ["segments"], defs=segment_defs(complete=False)),
    "visibility": _request({
        "point_base_m": vec(3, "Base-frame point (m) whose visibility from the wrist camera is predicted."),
        "p_base_flange": vec(3, "Proposed flange position (m, base frame); default the measured one."),
        "quat_base_flange_wxyz": vec(4, "Proposed flange orientation, unit quaternion [w, x, y, z] (base "
                                        "frame); default the measured one."),
        "gripper_opening_m": {"type": "number", "minimum": 0,
                              "description": "Finger opening (m) at the proposed pose (default the measured "
                                             "one); the fingers are modelled at this opening."},
        "camera_role": {"enum": ["wrist"], "description": "Camera whose view is predicted (wrist: the only one "
                                                          "that moves with the flange)."},
    }, ["point_base_m"]),
}

#: The reads a planner may call besides the body queries (served by
#: ``queries.QueryContext.call``).
READ_REQUEST_SCHEMAS: dict[str, dict] = {
    "read_evidence": _request({"evidence_id": id_schema("The stable id of a record of E.")}, ["evidence_id"]),
    "measure_depth": _request({
        "camera_role": {**_CAMERA_ROLE, "description": "Camera with a depth image and known extrinsics: wrist, "
                                                       "left or right."},
        "pixel_uv": vec(2, "Pixel [u, v] (continuous coordinates, pixel centres at index + 0.5) of that "
                           "camera's image."),
    }, ["camera_role", "pixel_uv"]),
}


# ------------------------------------------------------------------ binding
STALE_OBSERVATION = "stale_observation"
BODY_PIN_MISMATCH = "body_pin_mismatch"
UNKNOWN_OBSERVATION = "unknown_observation"
#: The reason codes of a binding failure, the same on every path.
BINDING_CODES = (STALE_OBSERVATION, BODY_PIN_MISMATCH, UNKNOWN_OBSERVATION)


class _Skip:
    def __repr__(self) -> str:
        return "SKIP"


#: Pass as an expected value to leave that check out.
SKIP: Any = _Skip()


class BindingError(NamedTuple):
    """One binding failure: ``code`` (``BINDING_CODES``), ``field``
    (``"observation_id"`` or ``"body_id"``) and the words. ``str()`` is
    ``"<code>: <detail>"``, the reason every path reports."""

    code: str
    field: str
    detail: str

    def __str__(self) -> str:
        return f"{self.code}: {self.detail}"


def binding_errors(observation_id: Any, body_id: Any, latest_observation_id: Any,
                   pinned_body_id: Any) -> list[BindingError]:
    """Every binding failure of (observation id, body id) against the
    episode's latest observation and body pin.

    ``latest_observation_id`` None: the episode has no observation, so
    nothing can be bound (``unknown_observation``); another id than the
    latest is ``stale_observation``; a body id other than the pin is
    ``body_pin_mismatch``. ``SKIP`` as an expected value leaves that check
    out."""
    out = []
    if latest_observation_id is not SKIP:
        if latest_observation_id is None:
            out.append(BindingError(UNKNOWN_OBSERVATION, "observation_id",
                                    f"observation id {observation_id!r} cannot be bound: the episode has no "
                                    "observation in E"))
        elif observation_id != latest_observation_id:
            out.append(BindingError(STALE_OBSERVATION, "observation_id",
                                    f"stale observation id {observation_id!r}: the latest observation is "
                                    f"{latest_observation_id!r}"))
    if pinned_body_id is not SKIP and body_id != pinned_body_id:
        out.append(BindingError(BODY_PIN_MISMATCH, "body_id",
                                f"body id {body_id!r} is not the pin {pinned_body_id!r} (the episode's body pin)"))
    return out


def check_binding(observation_id: Any, body_id: Any, latest_observation_id: Any,
                  pinned_body_id: Any) -> BindingError | None:
    """The first of ``binding_errors`` (observation before body), or None
    when the request is bound to the latest observation and the pin."""
    errs = binding_errors(observation_id, body_id, latest_observation_id, pinned_body_id)
    return errs[0] if errs else None


# ----------------------------------------------------------------- jsonable
NAN_POLICIES = ("null", "raise", "string")
_UNKNOWN_POLICIES = ("repr", "str", "raise")
_NON_FINITE_WORDS = {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}


class NonFiniteError(ValueError):
    """A non-finite number met under ``nan="raise"`` (the path says where)."""


def _where(path: tuple) -> str:
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)


def jsonable(x: Any, *, nan: str = "null", unknown: str = "repr", digits: int | None = None) -> Any:
    """A JSON-able copy of ``x`` (``json.dumps(..., allow_nan=False)`` holds).

    Containers: mappings -> dicts with ``str`` keys, lists / tuples -> lists;
    NumPy arrays (and anything with ``__array__``, e.g. jax arrays) -> nested
    lists; NumPy scalars -> Python scalars; enums -> their value; objects
    with a ``to_json()`` method -> its result, converted in turn; bools,
    ints, strings and None as they are.

    Floats: rounded to ``digits`` decimals when given. Non-finite floats
    (NaN, +-inf, wherever they occur, NumPy included) follow ``nan``:

    - ``"null"`` (default): None - an absent value is null (stored records,
      summaries, telemetry);
    - ``"raise"``: ``NonFiniteError`` (a ``ValueError``) naming the path -
      where a non-finite number is a bug (query responses, model-facing
      context);
    - ``"string"``: ``"NaN"``, ``"Infinity"`` or ``"-Infinity"`` (human
      reports that must keep the distinction).

    Other objects follow ``unknown``: ``"repr"`` (default), ``"str"`` or
    ``"raise"`` (``TypeError`` naming the path).
    """
    if nan not in NAN_POLICIES:
        raise ValueError(f"nan must be one of {NAN_POLICIES}, got {nan!r}")
    if unknown not in _UNKNOWN_POLICIES:
        raise ValueError(f"unknown must be one of {_UNKNOWN_POLICIES}, got {unknown!r}")
    if type(x) is float and math.isfinite(x):  # fast path: a response's scalars
        return x if digits is None else round(x, digits)
    return _jsonable(x, nan, unknown, digits, ())


def _float(v: float, nan: str, digits: int | None, path: tuple) -> Any:
    if math.isfinite(v):
        return v if digits is None else round(v, digits)
    if nan == "null":
        return None
    if nan == "string":
        return _NON_FINITE_WORDS[repr(v)]
    raise NonFiniteError(f"{_where(path)}: non-finite number {v!r}")


def _array(a: np.ndarray, nan: str, unknown: str, digits: int | None, path: tuple) -> Any:
    # fast paths (responses convert many small arrays): finite floats, bools, ints
    if a.dtype.kind == "f":
        lst = a.tolist()
        if all(map(math.isfinite, lst)) if a.ndim == 1 else bool(np.isfinite(a).all()):
            return lst if digits is None else _rounded(lst, a.ndim, digits)
        return _jsonable(lst, nan, unknown, digits, path)
    if a.dtype.kind in "biu":
        return a.tolist()
    return _jsonable(a.tolist(), nan, unknown, digits, path)


def _rounded(x: Any, ndim: int, digits: int) -> Any:
    if ndim == 0:
        return round(x, digits)
    if ndim == 1:
        return [round(v, digits) for v in x]
    return [_rounded(v, ndim - 1, digits) for v in x]


def _jsonable(x: Any, nan: str, unknown: str, digits: int | None, path: tuple) -> Any:
    if x is None:
        return None
    if isinstance(x, enum.Enum):
        return _jsonable(x.value, nan, unknown, digits, path)
    if isinstance(x, str):
        return x
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _float(float(x), nan, digits, path)
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v, nan, unknown, digits, (*path, str(k))) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v, nan, unknown, digits, (*path, j)) for j, v in enumerate(x)]
    if isinstance(x, np.ndarray):
        return _array(x, nan, unknown, digits, path)
    if isinstance(x, np.generic):
        return _jsonable(x.item(), nan, unknown, digits, path)
    to_json = getattr(x, "to_json", None)
    if callable(to_json) and not isinstance(x, type):
        return _jsonable(to_json(), nan, unknown, digits, path)
    if hasattr(x, "__array__") and hasattr(x, "shape") and hasattr(x, "dtype"):  # jax arrays
        return _array(np.asarray(x), nan, unknown, digits, path)
    if unknown == "raise":
        raise TypeError(f"{_where(path)}: {type(x).__name__} is not JSON-serialisable")
    return str(x) if unknown == "str" else repr(x)
