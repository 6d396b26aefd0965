"""Model-facing contracts: task contract, evidence record, evidence request and
the planner's decision (paper appendix "Representations and Model-Facing
Contracts": listing ``lst:task_evidence``, table ``tab:choice_contract``,
eq. ``eq:evidence_request``).

The decision is a strict discriminated union on ``kind``:

- ``motion``: rationale, a motion plan (plan id, source observation, short
  strategy, 1..N segments), a nullable evidence request, the predicted
  observation (``expected_observation``, non-null here) and the
  re-observation condition;
- ``observe``: rationale and a non-null evidence request for a later
  stationary view (optional ``wait_s``);
- ``done``: rationale; completion is checked afterwards by the verifier;
- ``give_up``: a concrete blocker and why admissible observation or recovery
  cannot resolve it.

Every kind shares: ``observation_id`` and ``body_id`` (the call's frozen
observation and episode pin), ``rationale``, ``cited_evidence_ids``,
``previous_outcome`` (assessment of the previous physical outcome),
``state_updates`` (proposed current-state updates: proposals only, M is
written by the harness after source checks), ``release_assessment`` and
``expected_observation`` (the expected observable effect). All fields are
required (nullable where the paper makes them optional) and no other field
is allowed (``additionalProperties: false`` everywhere).

A motion segment declares ``frame`` (``base`` | ``flange`` | ``tip``), a
``target`` that is either a pose (``kind: "pose"``, ``position_m`` and an
optional orientation) or a displacement (``kind: "displacement"``,
``translation_m`` and an optional rotation). Frames (the same semantics as
``knowbody_jax.queries.motion_feasibility`` and the executor): ``base`` =
the flange origin, position and orientation in base coordinates; ``flange`` =
relative to the segment-start flange frame; ``tip`` = the functional part
(fingertip centre at the opening in effect, or the attached tool's part),
its position in base coordinates and the flange orientation in base axes,
mapped to the flange by the pinned body (eq:functional_inverse). An orientation or rotation is
``{"quaternion_wxyz": [w, x, y, z]}`` or ``{"rotation_vector_rad": [rx, ry,
rz]}``. Units: metres and radians. It also declares an optional gripper
command (``{"opening_m": ...}``), the phase, the expected effect,
``observe_after`` and a nullable functional contract (grasp or descent, the
paper's "functional-grasp and descent contracts").

The segment schema is ``knowbody_jax.wire.segment_defs`` (the one the
``motion_feasibility`` request uses, there with only frame and target
required).

``parse_decision`` never raises: it returns ``(decision, [])`` or ``(None,
errors)``; each error is ``"<code>: <where>: <reason>"`` with code one of
``ERROR_CODES``. With a ``DecisionBinding`` it also checks the decision
against the call: stale observation id, body pin mismatch
(``wire.binding_errors``, the codes every binding path reports), evidence
ids not in E (nor returned by the call's tools) and the task contract's
declared motion limits.

Plain Python (no jax): the harness is the I/O layer.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any, Union

import jsonschema
from jsonschema import Draft202012Validator

from knowbody_jax import wire
from knowbody_jax.wire import (  # FRAMES, FUNCTIONAL_RELATIONS, ID_PATTERN, ID_RE: re-exported (they lived here)
    FRAMES,
    FUNCTIONAL_RELATIONS,
    ID_PATTERN,
    ID_RE,
    MAX_SHORT,
    MAX_TEXT,
    QUAT_UNIT_TOL,
    SCHEMA_DIALECT,
    SKIP,
    binding_errors,
    jsonable,
    segment_defs,
    strip_annotations,
)
from knowbody_jax.wire import id_schema as _id, ids_schema as _ids, nullable as _nullable, obj_schema as _obj
from knowbody_jax.wire import text_schema as _text, vec as _vec

__all__ = [
    "DECISION_KINDS",
    "FRAMES",
    "ERROR_CODES",
    "EPISTEMIC_STATUSES",
    "ContractError",
    "MotionLimits",
    "TaskContract",
    "EvidenceRecord",
    "EvidenceRequest",
    "Orientation",
    "PoseTarget",
    "Displacement",
    "GripperCommand",
    "FunctionalContract",
    "Segment",
    "MotionPlan",
    "StateUpdateProposal",
    "MotionDecision",
    "ObserveDecision",
    "DoneDecision",
    "GiveUpDecision",
    "Decision",
    "DecisionBinding",
    "decision_schema",
    "task_contract_schema",
    "evidence_record_schema",
    "evidence_request_schema",
    "parse_decision",
    "parse_task_contract",
    "parse_evidence_record",
    "load_json_strict",
    "rotation_angle",
]

DECISION_KINDS = ("motion", "observe", "done", "give_up")
EPISTEMIC_STATUSES = ("model_assessed", "hypothesis", "unknown")
#: Error codes of ``parse_decision`` (the first word of every error string); the
#: binding codes are ``wire.BINDING_CODES``, the same on every path.
ERROR_CODES = ("json", "non_finite", "schema", wire.STALE_OBSERVATION, wire.BODY_PIN_MISMATCH,
               wire.UNKNOWN_OBSERVATION, "unknown_evidence", "limit", "geometry")

MAX_DECISION_CHARS = 100_000
_MAX_ERROR = 400  # characters per error message


class ContractError(ValueError):
    """A contract object failed validation; ``errors`` lists the reasons."""

    def __init__(self, what: str, errors: Sequence[str]):
        self.errors = tuple(errors)
        super().__init__(f"invalid {what}: " + "; ".join(self.errors))


# ---------------------------------------------------------------- schema parts
# The segment and its parts are the wire's (``wire.segment_defs``), the same
# definition the motion_feasibility request uses.
_DEFS: dict[str, dict] = {
    **segment_defs(complete=True),
    "motion_plan": _obj({
        "plan_id": _id(),
        "source_observation_id": _id(),
        "strategy": _text(500),
        "segments": {"type": "array", "items": {"$ref": "#/$defs/segment"}, "minItems": 1,
                     "maxItems": wire.MAX_SEGMENTS},
    }),
    "evidence_request": _obj({
        "question": _text(),
        "alternatives": {"type": "array", "items": _text(), "minItems": 2, "maxItems": 8},
        "expected_observation": _text(),
        "stopping_condition": _text(),
    }, description="q_ev = (q, {a_j}, o*, s): question, competing alternatives, expected "
                   "discriminating observation, stopping condition (eq:evidence_request)."),
    "state_update": _obj({
        "subject_refs": {"type": "array", "items": _text(MAX_SHORT), "minItems": 1, "maxItems": 16},
        "relation": _text(MAX_SHORT),
        "value": _text(),
        "epistemic_status": {"enum": list(EPISTEMIC_STATUSES)},
        "source_ids": _ids(),
    }, description="A proposed current-state update (M is written by the harness, not the planner)."),
}


def _shared() -> dict:
    return {
        "observation_id": _id(),
        "body_id": _id(),
        "rationale": _text(),
        "cited_evidence_ids": _ids(),
        "previous_outcome": _nullable(_text()),
        "state_updates": {"type": "array", "items": {"$ref": "#/$defs/state_update"}, "maxItems": 16},
        "release_assessment": _nullable(_text()),
        "expected_observation": _nullable(_text()),
    }


def _variant(kind: str, extra: dict) -> dict:
    props = {"kind": {"const": kind}, **_shared(), **extra}
    return _obj(props)


_DEFS["motion_decision"] = _variant("motion", {
    "expected_observation": _text(),  # the predicted observation: required, non-null
    "plan": {"$ref": "#/$defs/motion_plan"},
    "evidence_request": _nullable({"$ref": "#/$defs/evidence_request"}),
    "reobserve_condition": _text(),
})
_DEFS["observe_decision"] = _variant("observe", {
    "evidence_request": {"$ref": "#/$defs/evidence_request"},
    # at most robot.MAX_WAIT_S: one stationary observation (the executor checks it again)
    "wait_s": _nullable({"type": "number", "minimum": 0, "maximum": 10}),
})
_DEFS["done_decision"] = _variant("done", {})
_DEFS["give_up_decision"] = _variant("give_up", {
    "blocker": _text(),
    "why_unresolvable": _text(),
})

_DECISION_SCHEMA: dict = {
    "$schema": SCHEMA_DIALECT,
    "$id": "https://knowbody.invalid/schemas/decision.json",
    "title": "KnowBody planner decision",
    "oneOf": [{"$ref": f"#/$defs/{k}_decision"} for k in DECISION_KINDS],
    "x-discriminator": {"property": "kind", "mapping": {k: j for j, k in enumerate(DECISION_KINDS)}},
    "$defs": _DEFS,
}

_MOTION_LIMITS_SCHEMA = _obj({
    "max_translation_m": _nullable({"type": "number", "exclusiveMinimum": 0}),
    "max_rotation_rad": _nullable({"type": "number", "exclusiveMinimum": 0}),
    "max_segments": _nullable({"type": "integer", "minimum": 1}),
    "gripper_opening_m": _nullable({"type": "array", "items": {"type": "number", "minimum": 0},
                                    "minItems": 2, "maxItems": 2}),
    "workspace_base_m": _nullable(_obj({"x": _vec(2), "y": _vec(2), "z": _vec(2)})),
}, required=[])

_TASK_SCHEMA: dict = {
    "$schema": SCHEMA_DIALECT,
    "$id": "https://knowbody.invalid/schemas/task_contract.json",
    "title": "KnowBody task contract (listing lst:task_evidence)",
    **_obj({
        "task_id": _id(),
        "task": _text(4000),
        "success_criteria": {"type": "array", "items": _text(), "minItems": 1, "maxItems": 32},
        "diagnostic_scope": {"type": "string", "maxLength": MAX_TEXT},
        "max_diagnostic_actions": _nullable({"type": "integer", "minimum": 0}),
        "max_analysis_calls": _nullable({"type": "integer", "minimum": 0}),
        "max_model_calls": _nullable({"type": "integer", "minimum": 0}),
        "stagnation_window": {"type": "integer", "minimum": 1},
        # extensions (not in the paper's compact listing): the task's reasoning-round
        # limit (section "Tasks and metrics") and the declared planner-facing motion limits
        "max_reasoning_rounds": _nullable({"type": "integer", "minimum": 0}),
        "motion_limits": _nullable({"$ref": "#/$defs/motion_limits"}),
    }, required=["task_id", "task", "success_criteria", "diagnostic_scope", "max_diagnostic_actions",
                 "max_analysis_calls", "max_model_calls", "stagnation_window"]),
    "$defs": {"motion_limits": _MOTION_LIMITS_SCHEMA},
}

_EVIDENCE_SCHEMA: dict = {
    "$schema": SCHEMA_DIALECT,
    "$id": "https://knowbody.invalid/schemas/evidence_record.json",
    "title": "KnowBody model-facing evidence record (listing lst:task_evidence)",
    **_obj({
        "evidence_id": _id(),
        "kind": {"type": "string", "pattern": r"^[a-z][a-z0-9_]{0,63}$"},
        "value": {"type": "object"},
        "observation_id": _nullable(_id()),
        "source_ids": _ids(256),
        "applicability": {"type": "string", "maxLength": MAX_TEXT},
    }),
}

_EVIDENCE_REQUEST_SCHEMA: dict = {
    "$schema": SCHEMA_DIALECT,
    "$id": "https://knowbody.invalid/schemas/evidence_request.json",
    **_DEFS["evidence_request"],
}

for _s in (_DECISION_SCHEMA, _TASK_SCHEMA, _EVIDENCE_SCHEMA, _EVIDENCE_REQUEST_SCHEMA):
    Draft202012Validator.check_schema(_s)
_DECISION_VALIDATOR = Draft202012Validator(_DECISION_SCHEMA)
_TASK_VALIDATOR = Draft202012Validator(_TASK_SCHEMA)
_EVIDENCE_VALIDATOR = Draft202012Validator(_EVIDENCE_SCHEMA)
_EVIDENCE_REQUEST_VALIDATOR = Draft202012Validator(_EVIDENCE_REQUEST_SCHEMA)


def decision_schema(for_model: bool = False) -> dict:
    """The decision contract as a JSON Schema (draft 2020-12), a fresh copy.

    ``for_model=True`` drops the ``x-`` annotations the local error explainer
    uses (for sending as a structured-output schema).
    """
    return strip_annotations(_DECISION_SCHEMA) if for_model else copy.deepcopy(_DECISION_SCHEMA)


def task_contract_schema() -> dict:
    return copy.deepcopy(_TASK_SCHEMA)


def evidence_record_schema() -> dict:
    return copy.deepcopy(_EVIDENCE_SCHEMA)


def evidence_request_schema() -> dict:
    return copy.deepcopy(_EVIDENCE_REQUEST_SCHEMA)


# ------------------------------------------------------------ strict JSON text
class _NonFinite:
    __slots__ = ("text",)

    def __init__(self, text: str):
        self.text = text


def _parse_float(s: str):
    v = float(s)
    return v if math.isfinite(v) else _NonFinite(s)


def _pairs(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def load_json_strict(text: str | bytes) -> Any:
    """``json.loads`` that rejects duplicate keys; ``NaN``, ``Infinity`` and
    overflowing numbers come back as markers that ``non_finite_paths`` finds."""
    if isinstance(text, bytes):
        text = text.decode("utf-8")
    return json.loads(text, parse_constant=_NonFinite, parse_float=_parse_float, object_pairs_hook=_pairs)


def _path(parts) -> str:
    out = "$"
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else f".{p}"
    return out


def non_finite_paths(obj: Any, parts=()) -> list[str]:
    if isinstance(obj, _NonFinite):
        return [f"{_path(parts)} is {obj.text}"]
    if isinstance(obj, float) and not math.isfinite(obj):
        return [f"{_path(parts)} is {obj!r}"]
    if isinstance(obj, Mapping):
        out = []
        for k, v in obj.items():
            if not isinstance(k, str):
                out.append(f"{_path(parts)} has a non-string key {k!r}")
                continue
            out += non_finite_paths(v, (*parts, k))
        return out
    if isinstance(obj, (list, tuple)):
        out = []
        for j, v in enumerate(obj):
            out += non_finite_paths(v, (*parts, j))
        return out
    return []


def _load(text_or_obj: Any) -> tuple[Any, list[str]]:
    if isinstance(text_or_obj, (str, bytes, bytearray)):
        if len(text_or_obj) > MAX_DECISION_CHARS:
            return None, [f"json: $: text of {len(text_or_obj)} characters exceeds {MAX_DECISION_CHARS}"]
        try:
            obj = load_json_strict(bytes(text_or_obj) if isinstance(text_or_obj, bytearray) else text_or_obj)
        except UnicodeDecodeError as exc:
            return None, [f"json: $: not UTF-8 ({exc.reason})"]
        except json.JSONDecodeError as exc:
            return None, [f"json: $: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"]
        except (ValueError, RecursionError) as exc:
            return None, [f"json: $: malformed JSON: {exc}"]
    elif isinstance(text_or_obj, Mapping):
        obj = text_or_obj
    else:
        return None, [f"json: $: expected a JSON object (text or mapping), got {type(text_or_obj).__name__}"]
    bad = non_finite_paths(obj)
    if bad:
        return None, [f"non_finite: {b}; numbers must be finite (state an unknown value in words)"
                      for b in bad]
    if not isinstance(obj, Mapping):
        return None, [f"json: $: the top level must be a JSON object, got {type(obj).__name__}"]
    try:  # JSON types only, so jsonschema sees what a model could have sent
        return jsonable(obj, nan="raise", unknown="raise"), []
    except (TypeError, ValueError) as exc:
        return None, [f"json: {exc}"]


# ------------------------------------------------------------ schema errors
def _pick_branch(schema: Mapping, instance: Any) -> int | None:
    if schema.get("x-nullable"):
        return 1 if instance is None else 0
    disc = schema.get("x-discriminator")
    if not disc or not isinstance(instance, Mapping):
        return None
    if "property" in disc:
        return disc["mapping"].get(instance.get(disc["property"])) if isinstance(
            instance.get(disc["property"]), str) else None
    present = [j for key, j in disc["keys"].items() if key in instance]
    return present[0] if len(present) == 1 else None


def _explain(err: jsonschema.ValidationError) -> list[str]:
    where = _path(err.absolute_path)
    if err.validator in ("oneOf", "anyOf"):
        branch = _pick_branch(err.schema, err.instance)
        if branch is None:
            disc = err.schema.get("x-discriminator") or {}
            if "property" in disc:
                got = err.instance.get(disc["property"]) if isinstance(err.instance, Mapping) else None
                return [f"schema: {_path((*err.absolute_path, disc['property']))}: must be one of "
                        f"{sorted(disc['mapping'])}, got {got!r}"]
            if "keys" in disc:
                return [f"schema: {where}: must be an object with exactly one of {sorted(disc['keys'])}"]
            return [f"schema: {where}: {err.message}"]
        subs = [e for e in (err.context or ()) if e.relative_schema_path and e.relative_schema_path[0] == branch]
        if not subs:  # the chosen branch passed, so another branch also matched (oneOf ambiguity)
            return [f"schema: {where}: {err.message}"]
        out: list[str] = []
        for s in sorted(subs, key=lambda e: (list(map(str, e.absolute_path)), e.message)):
            out += _explain(s)
        return out
    return [f"schema: {where}: {err.message}"]


def schema_errors(validator: Draft202012Validator, obj: Any) -> list[str]:
    out: list[str] = []
    for err in sorted(validator.iter_errors(obj), key=lambda e: (list(map(str, e.absolute_path)), e.message)):
        out += _explain(err)
    # keep the order, drop duplicates; cap each message (jsonschema quotes the offending value)
    return [e if len(e) <= _MAX_ERROR else e[: _MAX_ERROR - 3] + "..." for e in dict.fromkeys(out)]


# ---------------------------------------------------------------- dataclasses
def _t(x) -> tuple:
    return tuple(x)


@dataclasses.dataclass(frozen=True)
class MotionLimits:
    """Declared planner-facing motion limits of a task contract (an extension
    of the paper's compact listing). ``None`` = not declared.

    ``max_translation_m`` bounds each segment's displacement (and each ee/tip
    frame pose offset); ``max_rotation_rad`` each segment's rotation angle;
    ``gripper_opening_m`` = (min, max); ``workspace_base_m`` = ((x0, x1),
    (y0, y1), (z0, z1)) bounds base-frame pose targets. These are declared
    limits checked when a decision is parsed; the executor's fixed gates S
    are checked again against fresh telemetry before anything moves.
    """

    max_translation_m: float | None = None
    max_rotation_rad: float | None = None
    max_segments: int | None = None
    gripper_opening_m: tuple[float, float] | None = None
    workspace_base_m: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None

    def to_json(self) -> dict:
        ws = self.workspace_base_m
        return {
            "max_translation_m": self.max_translation_m,
            "max_rotation_rad": self.max_rotation_rad,
            "max_segments": self.max_segments,
            "gripper_opening_m": None if self.gripper_opening_m is None else list(self.gripper_opening_m),
            "workspace_base_m": None if ws is None else {"x": list(ws[0]), "y": list(ws[1]), "z": list(ws[2])},
        }

    @classmethod
    def from_json(cls, d: Mapping) -> MotionLimits:
        ws = d.get("workspace_base_m")
        g = d.get("gripper_opening_m")
        return cls(
            max_translation_m=d.get("max_translation_m"),
            max_rotation_rad=d.get("max_rotation_rad"),
            max_segments=d.get("max_segments"),
            gripper_opening_m=None if g is None else (float(g[0]), float(g[1])),
            workspace_base_m=None if ws is None else tuple((float(ws[a][0]), float(ws[a][1])) for a in "xyz"),
        )


@dataclasses.dataclass(frozen=True)
class TaskContract:
    """The durable task contract (listing ``lst:task_evidence``); count limits
    may be ``None`` (explicitly unlimited while accounting stays active)."""

    task_id: str
    task: str
    success_criteria: tuple[str, ...]
    diagnostic_scope: str = ""
    max_diagnostic_actions: int | None = None
    max_analysis_calls: int | None = None
    max_model_calls: int | None = None
    stagnation_window: int = 5
    max_reasoning_rounds: int | None = None
    motion_limits: MotionLimits | None = None

    def __post_init__(self):
        object.__setattr__(self, "success_criteria", _t(self.success_criteria))
        errors = schema_errors(_TASK_VALIDATOR, self._raw())
        if errors:
            raise ContractError("task contract", errors)

    def _raw(self) -> dict:
        return {
            "task_id": self.task_id, "task": self.task, "success_criteria": list(self.success_criteria),
            "diagnostic_scope": self.diagnostic_scope, "max_diagnostic_actions": self.max_diagnostic_actions,
            "max_analysis_calls": self.max_analysis_calls, "max_model_calls": self.max_model_calls,
            "stagnation_window": self.stagnation_window, "max_reasoning_rounds": self.max_reasoning_rounds,
            "motion_limits": None if self.motion_limits is None else self.motion_limits.to_json(),
        }

    def to_json(self) -> dict:
        return self._raw()

    @classmethod
    def from_json(cls, d: Any) -> TaskContract:
        tc, errors = parse_task_contract(d)
        if tc is None:
            raise ContractError("task contract", errors)
        return tc


def parse_task_contract(text_or_obj: Any) -> tuple[TaskContract | None, list[str]]:
    obj, errors = _load(text_or_obj)
    if errors:
        return None, errors
    errors = schema_errors(_TASK_VALIDATOR, obj)
    if errors:
        return None, errors
    ml = obj.get("motion_limits")
    return TaskContract(
        task_id=obj["task_id"], task=obj["task"], success_criteria=tuple(obj["success_criteria"]),
        diagnostic_scope=obj["diagnostic_scope"], max_diagnostic_actions=obj["max_diagnostic_actions"],
        max_analysis_calls=obj["max_analysis_calls"], max_model_calls=obj["max_model_calls"],
        stagnation_window=obj["stagnation_window"], max_reasoning_rounds=obj.get("max_reasoning_rounds"),
        motion_limits=None if ml is None else MotionLimits.from_json(ml),
    ), []


@dataclasses.dataclass(frozen=True)
class EvidenceRecord:
    """The model-facing evidence record (listing ``lst:task_evidence``)."""

    evidence_id: str
    kind: str
    value: Mapping[str, Any]
    observation_id: str | None = None
    source_ids: tuple[str, ...] = ()
    applicability: str = ""

    def __post_init__(self):
        object.__setattr__(self, "source_ids", _t(self.source_ids))
        errors = [f"non_finite: {b}" for b in non_finite_paths(self.value)]
        if not errors:
            try:
                errors = schema_errors(_EVIDENCE_VALIDATOR, jsonable(self.to_json(), nan="raise", unknown="raise"))
            except (TypeError, ValueError) as exc:
                errors = [f"json: {exc}"]
        if errors:
            raise ContractError("evidence record", errors)

    def to_json(self) -> dict:
        return {"evidence_id": self.evidence_id, "kind": self.kind, "value": self.value,
                "observation_id": self.observation_id, "source_ids": list(self.source_ids),
                "applicability": self.applicability}

    @classmethod
    def from_store(cls, record: Any, applicability: str = "") -> EvidenceRecord:
        """From a ``knowbody_jax.store.Record``; a non-object content is
        wrapped as ``{"content": ...}``; blob hashes are listed under
        ``value["blobs"]`` when the content has no such key."""
        content = record.content
        value = dict(content) if isinstance(content, Mapping) else {"content": content}
        if record.blobs and "blobs" not in value:
            value["blobs"] = {k: {"sha256": v.sha256, "media_type": v.media_type}
                              for k, v in sorted(record.blobs.items())}
        return cls(evidence_id=record.record_id, kind=record.kind, value=value,
                   observation_id=record.observation_id, source_ids=tuple(record.source_ids),
                   applicability=applicability)


def parse_evidence_record(text_or_obj: Any) -> tuple[EvidenceRecord | None, list[str]]:
    obj, errors = _load(text_or_obj)
    if errors:
        return None, errors
    errors = schema_errors(_EVIDENCE_VALIDATOR, obj)
    if errors:
        return None, errors
    return EvidenceRecord(**{**obj, "source_ids": tuple(obj["source_ids"])}), []


@dataclasses.dataclass(frozen=True)
class EvidenceRequest:
    """q_ev = (q, {a_j}, o*, s) (eq. ``eq:evidence_request``)."""

    question: str
    alternatives: tuple[str, ...]
    expected_observation: str
    stopping_condition: str

    def to_json(self) -> dict:
        return {"question": self.question, "alternatives": list(self.alternatives),
                "expected_observation": self.expected_observation, "stopping_condition": self.stopping_condition}

    @classmethod
    def _from(cls, d: Mapping) -> EvidenceRequest:
        return cls(d["question"], tuple(d["alternatives"]), d["expected_observation"], d["stopping_condition"])


@dataclasses.dataclass(frozen=True)
class Orientation:
    """Exactly one of ``quaternion_wxyz`` (4,) or ``rotation_vector_rad`` (3,)."""

    quaternion_wxyz: tuple[float, float, float, float] | None = None
    rotation_vector_rad: tuple[float, float, float] | None = None

    def as_quaternion_wxyz(self) -> tuple[float, float, float, float]:
        """Unit quaternion (w >= 0 not enforced for a given quaternion; it is normalised)."""
        if self.quaternion_wxyz is not None:
            w, x, y, z = self.quaternion_wxyz
            n = math.sqrt(w * w + x * x + y * y + z * z)
            return (w / n, x / n, y / n, z / n)
        rx, ry, rz = self.rotation_vector_rad
        angle = math.sqrt(rx * rx + ry * ry + rz * rz)
        if angle == 0.0:
            return (1.0, 0.0, 0.0, 0.0)
        s = math.sin(0.5 * angle) / angle
        return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)

    def angle_rad(self) -> float:
        """Rotation angle in [0, pi], by atan2(|v|, |w|)."""
        return rotation_angle(self.as_quaternion_wxyz())

    def to_json(self) -> dict:
        if self.quaternion_wxyz is not None:
            return {"quaternion_wxyz": list(self.quaternion_wxyz)}
        return {"rotation_vector_rad": list(self.rotation_vector_rad)}

    @classmethod
    def _from(cls, d: Mapping | None) -> Orientation | None:
        if d is None:
            return None
        if "quaternion_wxyz" in d:
            return cls(quaternion_wxyz=tuple(float(v) for v in d["quaternion_wxyz"]))
        return cls(rotation_vector_rad=tuple(float(v) for v in d["rotation_vector_rad"]))


def rotation_angle(q_wxyz: Sequence[float]) -> float:
    """Angle (rad, [0, pi]) of the rotation of a unit quaternion: 2 atan2(|v|, |w|)."""
    w, x, y, z = q_wxyz
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))


@dataclasses.dataclass(frozen=True)
class PoseTarget:
    position_m: tuple[float, float, float]
    orientation: Orientation | None = None
    kind: str = dataclasses.field(default="pose", init=False)

    def to_json(self) -> dict:
        return {"kind": "pose", "position_m": list(self.position_m),
                "orientation": None if self.orientation is None else self.orientation.to_json()}


@dataclasses.dataclass(frozen=True)
class Displacement:
    translation_m: tuple[float, float, float]
    rotation: Orientation | None = None
    kind: str = dataclasses.field(default="displacement", init=False)

    def to_json(self) -> dict:
        return {"kind": "displacement", "translation_m": list(self.translation_m),
                "rotation": None if self.rotation is None else self.rotation.to_json()}


@dataclasses.dataclass(frozen=True)
class GripperCommand:
    opening_m: float

    def to_json(self) -> dict:
        return {"opening_m": self.opening_m}


@dataclasses.dataclass(frozen=True)
class FunctionalContract:
    relation: str  # "grasp" | "descent"
    functional_part: str
    target_ref: str
    clearance_m: float | None
    source_ids: tuple[str, ...]

    def to_json(self) -> dict:
        return {"relation": self.relation, "functional_part": self.functional_part, "target_ref": self.target_ref,
                "clearance_m": self.clearance_m, "source_ids": list(self.source_ids)}


@dataclasses.dataclass(frozen=True)
class Segment:
    frame: str  # "base" | "flange" | "tip"
    target: PoseTarget | Displacement
    gripper: GripperCommand | None
    phase: str
    expected_effect: str
    observe_after: bool
    functional_contract: FunctionalContract | None = None

    def to_json(self) -> dict:
        return {"frame": self.frame, "target": self.target.to_json(),
                "gripper": None if self.gripper is None else self.gripper.to_json(), "phase": self.phase,
                "expected_effect": self.expected_effect, "observe_after": self.observe_after,
                "functional_contract": None if self.functional_contract is None
                else self.functional_contract.to_json()}

    @classmethod
    def _from(cls, d: Mapping) -> Segment:
        t = d["target"]
        if t["kind"] == "pose":
            target = PoseTarget(tuple(float(v) for v in t["position_m"]), Orientation._from(t["orientation"]))
        else:
            target = Displacement(tuple(float(v) for v in t["translation_m"]), Orientation._from(t["rotation"]))
        g = d["gripper"]
        fc = d["functional_contract"]
        return cls(
            frame=d["frame"], target=target, gripper=None if g is None else GripperCommand(float(g["opening_m"])),
            phase=d["phase"], expected_effect=d["expected_effect"], observe_after=d["observe_after"],
            functional_contract=None if fc is None else FunctionalContract(
                fc["relation"], fc["functional_part"], fc["target_ref"],
                None if fc["clearance_m"] is None else float(fc["clearance_m"]), tuple(fc["source_ids"])),
        )


@dataclasses.dataclass(frozen=True)
class MotionPlan:
    plan_id: str
    source_observation_id: str
    strategy: str
    segments: tuple[Segment, ...]

    def to_json(self) -> dict:
        return {"plan_id": self.plan_id, "source_observation_id": self.source_observation_id,
                "strategy": self.strategy, "segments": [s.to_json() for s in self.segments]}


@dataclasses.dataclass(frozen=True)
class StateUpdateProposal:
    subject_refs: tuple[str, ...]
    relation: str
    value: str
    epistemic_status: str
    source_ids: tuple[str, ...]

    def to_json(self) -> dict:
        return {"subject_refs": list(self.subject_refs), "relation": self.relation, "value": self.value,
                "epistemic_status": self.epistemic_status, "source_ids": list(self.source_ids)}


@dataclasses.dataclass(frozen=True, kw_only=True)
class _DecisionBase:
    observation_id: str
    body_id: str
    rationale: str
    cited_evidence_ids: tuple[str, ...]
    previous_outcome: str | None
    state_updates: tuple[StateUpdateProposal, ...]
    release_assessment: str | None
    expected_observation: str | None

    kind = ""  # class attribute, set per variant

    def _shared_json(self) -> dict:
        return {"kind": self.kind, "observation_id": self.observation_id, "body_id": self.body_id,
                "rationale": self.rationale, "cited_evidence_ids": list(self.cited_evidence_ids),
                "previous_outcome": self.previous_outcome,
                "state_updates": [u.to_json() for u in self.state_updates],
                "release_assessment": self.release_assessment, "expected_observation": self.expected_observation}


@dataclasses.dataclass(frozen=True, kw_only=True)
class MotionDecision(_DecisionBase):
    plan: MotionPlan
    evidence_request: EvidenceRequest | None
    reobserve_condition: str
    kind = "motion"

    @property
    def is_diagnostic(self) -> bool:
        """A motion that states an ambiguity to resolve (non-null evidence request)."""
        return self.evidence_request is not None

    def to_json(self) -> dict:
        return {**self._shared_json(), "plan": self.plan.to_json(),
                "evidence_request": None if self.evidence_request is None else self.evidence_request.to_json(),
                "reobserve_condition": self.reobserve_condition}


@dataclasses.dataclass(frozen=True, kw_only=True)
class ObserveDecision(_DecisionBase):
    evidence_request: EvidenceRequest
    wait_s: float | None = None
    kind = "observe"

    def to_json(self) -> dict:
        return {**self._shared_json(), "evidence_request": self.evidence_request.to_json(), "wait_s": self.wait_s}


@dataclasses.dataclass(frozen=True, kw_only=True)
class DoneDecision(_DecisionBase):
    kind = "done"

    def to_json(self) -> dict:
        return self._shared_json()


@dataclasses.dataclass(frozen=True, kw_only=True)
class GiveUpDecision(_DecisionBase):
    blocker: str
    why_unresolvable: str
    kind = "give_up"

    def to_json(self) -> dict:
        return {**self._shared_json(), "blocker": self.blocker, "why_unresolvable": self.why_unresolvable}


Decision = Union[MotionDecision, ObserveDecision, DoneDecision, GiveUpDecision]


def _build(obj: Mapping) -> Decision:
    shared = dict(
        observation_id=obj["observation_id"], body_id=obj["body_id"], rationale=obj["rationale"],
        cited_evidence_ids=tuple(obj["cited_evidence_ids"]), previous_outcome=obj["previous_outcome"],
        state_updates=tuple(StateUpdateProposal(tuple(u["subject_refs"]), u["relation"], u["value"],
                                                u["epistemic_status"], tuple(u["source_ids"]))
                            for u in obj["state_updates"]),
        release_assessment=obj["release_assessment"], expected_observation=obj["expected_observation"],
    )
    kind = obj["kind"]
    if kind == "motion":
        p = obj["plan"]
        er = obj["evidence_request"]
        return MotionDecision(
            **shared,
            plan=MotionPlan(p["plan_id"], p["source_observation_id"], p["strategy"],
                            tuple(Segment._from(s) for s in p["segments"])),
            evidence_request=None if er is None else EvidenceRequest._from(er),
            reobserve_condition=obj["reobserve_condition"])
    if kind == "observe":
        w = obj["wait_s"]
        return ObserveDecision(**shared, evidence_request=EvidenceRequest._from(obj["evidence_request"]),
                               wait_s=None if w is None else float(w))
    if kind == "done":
        return DoneDecision(**shared)
    return GiveUpDecision(**shared, blocker=obj["blocker"], why_unresolvable=obj["why_unresolvable"])


# ------------------------------------------------------------ binding checks
@dataclasses.dataclass(frozen=True)
class DecisionBinding:
    """What a decision is checked against besides the schema.

    ``observation_id`` / ``body_id``: the call's frozen observation and body
    pin (None = unchecked). ``known_evidence``: a collection of ids or a
    predicate ``id -> bool`` (None = unchecked). ``limits``: the task
    contract's declared motion limits (None = none declared).
    """

    observation_id: str | None = None
    body_id: str | None = None
    known_evidence: Collection[str] | Callable[[str], bool] | None = None
    limits: MotionLimits | None = None

    def knows(self, evidence_id: str) -> bool:
        k = self.known_evidence
        if k is None:
            return True
        try:
            return bool(k(evidence_id)) if callable(k) else evidence_id in k
        except Exception:  # a failing lookup is an unknown id, never an exception
            return False


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def _check_geometry(d: Decision) -> list[str]:
    out = []
    if isinstance(d, MotionDecision):
        for j, s in enumerate(d.plan.segments):
            ori = s.target.orientation if isinstance(s.target, PoseTarget) else s.target.rotation
            if ori is not None and ori.quaternion_wxyz is not None:
                n = math.sqrt(sum(v * v for v in ori.quaternion_wxyz))
                if abs(n - 1.0) > QUAT_UNIT_TOL:
                    key = "orientation" if isinstance(s.target, PoseTarget) else "rotation"
                    out.append(f"geometry: $.plan.segments[{j}].target.{key}.quaternion_wxyz: norm {_fmt(n)} is "
                               f"not a unit quaternion (tolerance {QUAT_UNIT_TOL})")
    return out


def _check_limits(d: Decision, lim: MotionLimits) -> list[str]:
    if not isinstance(d, MotionDecision):
        return []
    out = []
    segs = d.plan.segments
    if lim.max_segments is not None and len(segs) > lim.max_segments:
        out.append(f"limit: $.plan.segments: {len(segs)} segments exceed the declared max {lim.max_segments}")
    for j, s in enumerate(segs):
        where = f"$.plan.segments[{j}]"
        t = s.target
        if isinstance(t, Displacement):
            dist = math.sqrt(sum(v * v for v in t.translation_m))
            if lim.max_translation_m is not None and dist > lim.max_translation_m:
                out.append(f"limit: {where}.target.translation_m: displacement {_fmt(dist)} m exceeds the "
                           f"declared max {_fmt(lim.max_translation_m)} m per segment")
            ori = t.rotation
        else:
            # base: the flange origin in base coordinates; tip: the functional part in base
            # coordinates (both absolute); flange: an offset in the segment-start flange frame
            if s.frame in ("base", "tip") and lim.workspace_base_m is not None:
                for axis, v, (lo, hi) in zip("xyz", t.position_m, lim.workspace_base_m):
                    if not lo <= v <= hi:
                        out.append(f"limit: {where}.target.position_m: {axis} = {_fmt(v)} m is outside the declared "
                                   f"base-frame workspace [{_fmt(lo)}, {_fmt(hi)}] m")
            if s.frame == "flange" and lim.max_translation_m is not None:
                dist = math.sqrt(sum(v * v for v in t.position_m))
                if dist > lim.max_translation_m:
                    out.append(f"limit: {where}.target.position_m: a {s.frame}-frame pose {_fmt(dist)} m away "
                               f"exceeds the declared max {_fmt(lim.max_translation_m)} m per segment")
            ori = t.orientation if s.frame == "flange" else None  # base / tip orientations are absolute
        if ori is not None and lim.max_rotation_rad is not None:
            ang = ori.angle_rad()
            if ang > lim.max_rotation_rad:
                out.append(f"limit: {where}.target: rotation {_fmt(ang)} rad exceeds the declared max "
                           f"{_fmt(lim.max_rotation_rad)} rad per segment")
        if s.gripper is not None and lim.gripper_opening_m is not None:
            lo, hi = lim.gripper_opening_m
            if not lo <= s.gripper.opening_m <= hi:
                out.append(f"limit: {where}.gripper.opening_m: {_fmt(s.gripper.opening_m)} m is outside the "
                           f"declared range [{_fmt(lo)}, {_fmt(hi)}] m")
    return out


def _check_binding(d: Decision, b: DecisionBinding) -> list[str]:
    latest = SKIP if b.observation_id is None else b.observation_id
    pin = SKIP if b.body_id is None else b.body_id
    errs = [("$." + e.field, e) for e in binding_errors(d.observation_id, d.body_id, latest, pin)]
    if isinstance(d, MotionDecision):
        errs += [("$.plan.source_observation_id", e)
                 for e in binding_errors(d.plan.source_observation_id, None, latest, SKIP)]
    out = [f"{e.code}: {where}: {e.detail}" for where, e in errs]
    if b.known_evidence is not None:
        cited: list[tuple[str, str]] = [(f"$.cited_evidence_ids[{j}]", e) for j, e in enumerate(d.cited_evidence_ids)]
        for j, u in enumerate(d.state_updates):
            cited += [(f"$.state_updates[{j}].source_ids[{k}]", e) for k, e in enumerate(u.source_ids)]
        if isinstance(d, MotionDecision):
            for j, s in enumerate(d.plan.segments):
                if s.functional_contract is not None:
                    cited += [(f"$.plan.segments[{j}].functional_contract.source_ids[{k}]", e)
                              for k, e in enumerate(s.functional_contract.source_ids)]
        for where, e in cited:
            if not b.knows(e):
                out.append(f"unknown_evidence: {where}: {e!r} is not an evidence id in E nor returned by this "
                           "call's tools")
    if b.limits is not None:
        out += _check_limits(d, b.limits)
    return out


def parse_decision(text_or_obj: Any, binding: DecisionBinding | None = None) -> tuple[Decision | None, list[str]]:
    """Validate a planner output and build the ``Decision``.

    ``text_or_obj``: JSON text (str / bytes) or a mapping. Returns
    ``(decision, [])`` when valid, else ``(None, errors)`` with every error
    as ``"<code>: <json path>: <reason>"`` (codes in ``ERROR_CODES``).
    Nothing raises: malformed JSON, duplicate keys, NaN / infinities, schema
    violations, non-unit quaternions, stale ids, unknown evidence ids and
    declared-limit violations all come back as errors.
    """
    try:
        obj, errors = _load(text_or_obj)
        if errors:
            return None, errors
        errors = schema_errors(_DECISION_VALIDATOR, obj)
        if errors:
            return None, errors
        decision = _build(obj)
        errors = _check_geometry(decision)
        if binding is not None:
            errors += _check_binding(decision, binding)
        if errors:
            return None, errors
        return decision, []
    except Exception as exc:  # defensive: a bug here must still not escape as an exception
        return None, [f"schema: $: could not validate the decision ({type(exc).__name__}: {exc})"]


