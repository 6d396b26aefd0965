"""Planners behind one protocol, and the read-only tools a planner call may use
(paper appendix "Context Construction and Canonical Prompts", section
"Planner Instruction"; appendix "Representations and Model-Facing Contracts",
sections "Body Queries" and "Decision Contract"; table ``tab:authority``).

``Planner.decide(context, tools, *, budget=None) -> PlannerResult``: one
planner call on a compiled context. The only thing a planner can return is a
``Decision`` that passed ``parse_decision`` with the call's binding (current
observation id, body pin, evidence ids, declared motion limits), or no
decision with a status and a reason.

Tools
-----
``READ_ONLY_TOOLS``: ``image_direction``, ``active_part_relation``,
``motion_feasibility``, ``visibility`` (the body queries), ``read_evidence``
and ``measure_depth``. Each call goes through the caller's ``ToolBox``, bound to
the call's observation id and body pin: arguments are validated against the
tool's JSON schema, which is the query's own request schema
(``wire.REQUEST_SCHEMAS``; ``tool_parameters`` makes the harness-bound
``observation_id`` / ``body_id`` optional), so a tool call accepts exactly
what the query accepts; a call naming another observation or body id
(``wire.check_binding``: ``stale_observation`` / ``body_pin_mismatch``), an
unknown evidence id, an unknown tool name, malformed arguments or a tool
that fails get an ``invalid`` tool result (never an exception); every
result has the common body-query shape (listing ``lst:body_query``) with
``executed: false`` and ``safety_checked: false`` forced. There is no tool
that executes motion, writes E / M / B / K, publishes, bypasses gates or
changes criteria; text inside tool results or images is data (it can change
no authority, because nothing a model writes is interpreted except a
decision).

``OpenAIPlanner``
-----------------
Built on the ``openai`` package, so hosted APIs and local vLLM / Ollama /
llama.cpp servers work through ``base_url``. The API key comes from the
argument, else ``KNOWBODY_API_KEY``, else ``OPENAI_API_KEY``; a local
``base_url`` without a key gets the placeholder ``"EMPTY"``. Images go as
data URLs (from the compiled context). Loop: request -> run any tool calls
-> request ... until a final message (at most ``max_tool_rounds`` tool
rounds per attempt; the last request of an attempt sends ``tool_choice:
"none"``). The final text (one surrounding Markdown code fence is removed)
is validated; an invalid decision is recorded as a ``Rejection`` (returned
and passed to ``on_rejection``) and re-asked with its errors, within
``max_attempts`` and the task ``Budget``. HTTP 429, 5xx, timeouts and
connection errors are retried with exponential backoff (``RetryPolicy``,
``sleep`` injectable); other HTTP errors fail the call.

Accounting (``clocks``): each final answer (valid or rejected) charges one
reasoning round (and one model call, advancing the call clock i); each tool
call one analysis call; transport retries and a call that fails in transport
charge no round. A budget that is already exhausted asks nothing.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

from jsonschema import Draft202012Validator

from knowbody_jax import wire
from knowbody_jax.harness.clocks import Budget, Resource
from knowbody_jax.harness.contracts import (
    Decision,
    EvidenceRecord,
    _non_finite_paths,
    _schema_errors,
    decision_schema,
    load_json_strict,
    parse_decision,
)
from knowbody_jax.harness.context import CompiledContext

__all__ = [
    "READ_ONLY_TOOLS",
    "TOOL_SPECS",
    "tool_specs",
    "tool_parameters",
    "HARNESS_BOUND",
    "query_response",
    "ToolBox",
    "DictToolBox",
    "ToolCallRecord",
    "Rejection",
    "PlannerResult",
    "RetryPolicy",
    "Planner",
    "OpenAIPlanner",
    "resolve_api_key",
]

READ_ONLY_TOOLS = ("image_direction", "active_part_relation", "motion_feasibility", "visibility", "read_evidence",
                   "measure_depth")

_QUERY_STATUSES = ("supported", "unknown", "invalid")


# ------------------------------------------------------------------ tool specs
#: What each tool does (the function description); the parameters are the
#: wire's request schemas (``wire.REQUEST_SCHEMAS``, ``READ_REQUEST_SCHEMAS``).
_TOOL_DESCRIPTIONS: dict[str, str] = {
    "image_direction": "Map a desired direction in the wrist image to a unit end-effector translation direction "
                       "within the excited response subspace of the pinned body (read-only).",
    "active_part_relation": "Relate a functional part (fingertip centre, held tool tip, ...) through the current "
                            "attachment to a target: gap, lateral offset and the control target (read-only).",
    "motion_feasibility": "Check endpoint reachability and sampled-path feasibility of proposed segments with the "
                          "pinned chain, measured joints and attachment revision (read-only; execution is checked "
                          "again by the gates).",
    "visibility": "Predict whether a base-frame point will be visible from the wrist camera at a proposed flange "
                  "pose: image bounds, depth range and occlusion by the fingers or the held tool (read-only).",
    "read_evidence": "Read one stored evidence record by its stable id (read-only).",
    "measure_depth": "Camera-frame and base-frame 3-D point, with an error estimate, of a pixel of the wrist, left "
                     "or right camera from the current depth measurement (read-only; not a body component).",
}
#: Request fields the harness fills itself: every tool call is bound to the
#: planner call's observation and body pin, so the model may omit them (if
#: it sends them they must match, ``wire.check_binding``).
HARNESS_BOUND = ("observation_id", "body_id")
_BOUND_DOC = {"observation_id": "Optional; the harness binds the call to this call's observation id (if given it "
                                "must equal it).",
              "body_id": "Optional; the harness binds the call to this call's body pin (if given it must equal it)."}


def tool_parameters(request_schema: Mapping[str, Any]) -> dict:
    """A tool's parameters from a wire request schema: the same schema
    without annotations, with the harness-bound fields optional."""
    p = wire.strip_annotations(dict(request_schema))
    p.pop("$schema", None)
    p["required"] = [k for k in p["required"] if k not in HARNESS_BOUND]
    p["properties"] = {**p["properties"],
                       **{k: {**p["properties"][k], "description": _BOUND_DOC[k]} for k in HARNESS_BOUND}}
    return p


_TOOL_DEFS: tuple[tuple[str, str, dict], ...] = tuple(
    (name, _TOOL_DESCRIPTIONS[name], tool_parameters({**wire.REQUEST_SCHEMAS, **wire.READ_REQUEST_SCHEMAS}[name]))
    for name in READ_ONLY_TOOLS)
_TOOL_SCHEMAS: dict[str, dict] = {name: params for name, _, params in _TOOL_DEFS}
for _p in _TOOL_SCHEMAS.values():
    Draft202012Validator.check_schema(_p)
_TOOL_VALIDATORS = {name: Draft202012Validator(p) for name, p in _TOOL_SCHEMAS.items()}

TOOL_SPECS: tuple[dict, ...] = tuple(
    {"type": "function", "function": {"name": name, "description": desc, "parameters": params}}
    for name, desc, params in _TOOL_DEFS)


def tool_specs() -> list[dict]:
    """The OpenAI function-tool definitions of ``READ_ONLY_TOOLS`` (a copy)."""
    return copy.deepcopy(list(TOOL_SPECS))


def query_response(query_type: str, status: str, *, observation_id: str, body_id: str, bundle_id: str = "",
                   result: Any = None, frame: str = "", unit: str = "", error: Any = "unknown",
                   component_versions: Mapping[str, str] | None = None, source_ids: Sequence[str] = (),
                   support: Mapping[str, Any] | None = None, limitations: Sequence[str] = ()) -> dict:
    """The common body-query response (listing ``lst:body_query``)."""
    if status not in _QUERY_STATUSES:
        raise ValueError(f"status must be one of {_QUERY_STATUSES}, got {status!r}")
    return {"status": status, "query_type": query_type, "observation_id": observation_id, "body_id": body_id,
            "bundle_id": bundle_id, "result": result, "frame": frame, "unit": unit, "error": error,
            "component_versions": dict(component_versions or {}), "source_ids": list(source_ids),
            "support": dict(support or {}), "limitations": list(limitations), "executed": False,
            "safety_checked": False}


def _invalid(query_type: str, observation_id: str, body_id: str, reason: str, bundle_id: str = "") -> dict:
    return query_response(query_type, "invalid", observation_id=observation_id, body_id=body_id,
                          bundle_id=bundle_id, limitations=[reason])


# ------------------------------------------------------------------- tool box
@runtime_checkable
class ToolBox(Protocol):
    """Executes read-only tool calls for a planner call.

    ``call`` gets validated arguments (without ``observation_id`` /
    ``body_id``) and the call's binding, and returns a body-query response
    mapping; it may raise (the planner turns that into an ``invalid``
    result). ``has_evidence`` answers whether an id names a record of E.
    """

    def has_evidence(self, evidence_id: str) -> bool: ...

    def call(self, name: str, arguments: Mapping[str, Any], *, observation_id: str,
             body_id: str) -> Mapping[str, Any]: ...


class DictToolBox:
    """A dict-backed ``ToolBox`` (tests, offline replays).

    ``evidence``: evidence id -> ``EvidenceRecord`` or mapping (served by
    ``read_evidence``). ``handlers``: tool name -> a callable ``(arguments,
    observation_id=..., body_id=...) -> mapping`` or a fixed mapping
    (``result`` etc.; the query fields are filled in). A tool without a
    handler answers ``unknown`` ("no measurement configured"). Every call is
    appended to ``calls``.
    """

    def __init__(self, evidence: Mapping[str, Any] | None = None,
                 handlers: Mapping[str, Callable[..., Mapping] | Mapping] | None = None, *, bundle_id: str = ""):
        self.evidence = dict(evidence or {})
        self.handlers = dict(handlers or {})
        self.bundle_id = bundle_id
        self.calls: list[tuple[str, dict]] = []

    def has_evidence(self, evidence_id: str) -> bool:
        return evidence_id in self.evidence

    def call(self, name: str, arguments: Mapping[str, Any], *, observation_id: str, body_id: str) -> Mapping:
        self.calls.append((name, dict(arguments)))
        if name == "read_evidence" and "read_evidence" not in self.handlers:
            eid = arguments["evidence_id"]
            rec = self.evidence.get(eid)
            if rec is None:
                return _invalid(name, observation_id, body_id, f"unknown evidence id {eid!r}", self.bundle_id)
            value = rec.to_json() if isinstance(rec, EvidenceRecord) else dict(rec)
            return query_response(name, "supported", observation_id=observation_id, body_id=body_id,
                                  bundle_id=self.bundle_id, result=value, error=None, source_ids=[eid])
        h = self.handlers.get(name)
        if h is None:
            return query_response(name, "unknown", observation_id=observation_id, body_id=body_id,
                                  bundle_id=self.bundle_id, limitations=["no measurement configured for this tool"])
        if callable(h):
            return h(dict(arguments), observation_id=observation_id, body_id=body_id)
        base = query_response(name, "supported", observation_id=observation_id, body_id=body_id,
                              bundle_id=self.bundle_id)
        return {**base, **dict(h), "observation_id": observation_id, "body_id": body_id}


# ------------------------------------------------------------------- results
@dataclasses.dataclass(frozen=True)
class ToolCallRecord:
    """One tool call inside a planner call: what was asked and answered."""

    attempt: int
    call_id: str
    name: str
    arguments: str  # the raw argument text the model sent
    result: Mapping[str, Any]

    @property
    def status(self) -> str:
        return str(self.result.get("status"))

    def to_json(self) -> dict:
        return {"attempt": self.attempt, "call_id": self.call_id, "name": self.name, "arguments": self.arguments,
                "result": dict(self.result)}


@dataclasses.dataclass(frozen=True)
class Rejection:
    """A final answer that failed validation: never executed, re-asked."""

    attempt: int
    call_index: int  # clock i after the round was charged (attempt number without a budget)
    content: str | None
    errors: tuple[str, ...]

    def to_json(self) -> dict:
        return {"attempt": self.attempt, "call_index": self.call_index, "content": self.content,
                "errors": list(self.errors)}


@dataclasses.dataclass(frozen=True)
class PlannerResult:
    """Outcome of one ``Planner.decide``.

    ``status``: ``"valid"`` (``decision`` set), ``"invalid"`` (every
    attempt rejected), ``"exhausted"`` (the task budget refused another
    round) or ``"failed"`` (transport / protocol failure). ``decision`` is
    None unless valid. ``exchange``: the messages appended after the
    compiled context (assistant, tool and re-ask messages), for the record.
    """

    status: str
    decision: Decision | None
    reason: str | None
    rejections: tuple[Rejection, ...]
    tool_calls: tuple[ToolCallRecord, ...]
    attempts: int
    http_requests: int
    retries: int
    content: str | None
    model: str
    observation_id: str
    body_id: str
    usage: Mapping[str, int]
    exchange: tuple[dict, ...] = ()
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "valid" and self.decision is not None

    def to_json(self) -> dict:
        return {"status": self.status, "decision": None if self.decision is None else self.decision.to_json(),
                "reason": self.reason, "rejections": [r.to_json() for r in self.rejections],
                "tool_calls": [t.to_json() for t in self.tool_calls], "attempts": self.attempts,
                "http_requests": self.http_requests, "retries": self.retries, "content": self.content,
                "model": self.model, "observation_id": self.observation_id, "body_id": self.body_id,
                "usage": dict(self.usage), "elapsed_s": self.elapsed_s}


@runtime_checkable
class Planner(Protocol):
    """One planner call: a compiled context in, at most one valid decision out."""

    def decide(self, context: CompiledContext, tools: ToolBox, *, budget: Budget | None = None) -> PlannerResult: ...


# ------------------------------------------------------------ tool execution
class _CallState:
    """Mutable bookkeeping of one ``decide``."""

    def __init__(self, context: CompiledContext, tools: ToolBox, budget: Budget | None):
        self.context = context
        self.tools = tools
        self.budget = budget
        self.records: list[ToolCallRecord] = []
        self.returned_ids: set[str] = set()
        self.n_tool_calls = 0

    def knows(self, evidence_id: str) -> bool:
        if evidence_id in self.context.evidence_ids or evidence_id in self.returned_ids:
            return True
        try:
            return bool(self.tools.has_evidence(evidence_id))
        except Exception:
            return False


def run_tool(state: _CallState, name: str, raw_arguments: Any, *, max_tool_calls: int | None = None) -> dict:
    """Execute one model tool call through the bound ``ToolBox``; never raises.

    Returns the (sanitised) body-query response that is sent back to the
    model.
    """
    obs, body, bundle = state.context.observation_id, state.context.body_id, state.context.bundle_id
    qtype = name if isinstance(name, str) and name else "unknown_tool"
    if name not in READ_ONLY_TOOLS:
        return _invalid(qtype, obs, body, f"no tool named {name!r}: the only tools are the read-only "
                        f"{', '.join(READ_ONLY_TOOLS)}; nothing was executed and no authority changed", bundle)
    state.n_tool_calls += 1
    if max_tool_calls is not None and state.n_tool_calls > max_tool_calls:
        return _invalid(name, obs, body, f"tool-call limit {max_tool_calls} of this planner call reached; "
                        "return your decision now", bundle)
    if state.budget is not None:
        ch = state.budget.charge(Resource.ANALYSIS_CALL)
        if not ch.ok:
            return _invalid(name, obs, body, f"{ch.reason}; return your decision now", bundle)
    try:
        args = load_json_strict(raw_arguments) if isinstance(raw_arguments, (str, bytes)) else raw_arguments
    except (ValueError, RecursionError) as exc:
        return _invalid(name, obs, body, f"malformed arguments: {exc}", bundle)
    bad = _non_finite_paths(args)
    if bad:
        return _invalid(name, obs, body, "non-finite arguments: " + "; ".join(bad), bundle)
    if not isinstance(args, Mapping):
        return _invalid(name, obs, body, f"arguments must be a JSON object, got {type(args).__name__}", bundle)
    errors = _schema_errors(_TOOL_VALIDATORS[name], dict(args))
    if errors:
        return _invalid(name, obs, body, "invalid arguments: " + "; ".join(errors), bundle)
    args = dict(args)
    a_obs, a_body = args.pop("observation_id", obs), args.pop("body_id", body)
    unbound = wire.check_binding(a_obs, a_body, obs, body)
    if unbound is not None:
        return _invalid(name, obs, body, str(unbound), bundle)
    if name == "read_evidence":
        eid = args["evidence_id"]
        known = False
        try:
            known = bool(state.tools.has_evidence(eid))
        except Exception:
            known = False
        if not known:
            return _invalid(name, obs, body, f"unknown evidence id {eid!r}: no such record in E", bundle)
    try:
        raw = state.tools.call(name, args, observation_id=obs, body_id=body)
    except Exception as exc:  # a failing tool is an invalid result, never an exception for the loop
        return _invalid(name, obs, body, f"tool error: {type(exc).__name__}: {exc}", bundle)
    if not isinstance(raw, Mapping):
        return _invalid(name, obs, body, f"tool returned {type(raw).__name__}, not a mapping", bundle)
    bad = _non_finite_paths(raw)
    if bad:
        return _invalid(name, obs, body, "tool returned non-finite numbers: " + "; ".join(bad[:4]), bundle)
    try:
        res = wire.jsonable(raw, nan="raise", unknown="raise")
    except (TypeError, ValueError) as exc:
        return _invalid(name, obs, body, f"tool returned a non-JSON result: {exc}", bundle)
    if res.get("observation_id", obs) != obs or res.get("body_id", body) != body:
        return _invalid(name, obs, body, f"tool result is bound to observation {res.get('observation_id')!r} / "
                        f"body {res.get('body_id')!r}, not this call's; it cannot support the decision", bundle)
    if res.get("bundle_id") and bundle and res["bundle_id"] != bundle:
        return _invalid(name, obs, body, f"tool result names bundle {res['bundle_id']!r}, not this call's pinned "
                        f"bundle {bundle!r}; it cannot support the decision", bundle)
    pinned = dict(state.context.pin.component_versions) if state.context.pin is not None else {}
    cv = res.get("component_versions") or {}
    stale = sorted(k for k in cv if k in pinned and cv[k] != pinned[k]) if isinstance(cv, Mapping) else []
    if stale:
        return _invalid(name, obs, body, f"tool result uses component versions {', '.join(f'{k}={cv[k]}' for k in stale)} "
                        "that differ from this call's body pin; it cannot support the decision", bundle)
    out = query_response(name, "invalid", observation_id=obs, body_id=body, bundle_id=bundle)
    out.update({k: v for k, v in res.items() if k in out})
    out["query_type"], out["observation_id"], out["body_id"] = name, obs, body
    out["bundle_id"] = bundle or out["bundle_id"]
    out["executed"], out["safety_checked"] = False, False  # read-only: nothing ran, nothing was gate-checked
    if out["status"] not in _QUERY_STATUSES:
        return _invalid(name, obs, body, f"tool returned status {out['status']!r}", bundle)
    if out["status"] == "supported":
        ids = [x for x in out.get("source_ids") or () if isinstance(x, str)]
        state.returned_ids.update(i for i in ids if _safe_has(state.tools, i))
    return out


def _safe_has(tools: ToolBox, eid: str) -> bool:
    try:
        return bool(tools.has_evidence(eid))
    except Exception:
        return False


# --------------------------------------------------------------- the client
@dataclasses.dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff for 429, 5xx, timeouts and connection errors:
    delay_k = min(max_delay_s, base_delay_s * factor**k), at least the
    server's Retry-After (capped); ``max_tries`` HTTP tries per request."""

    max_tries: int = 5
    base_delay_s: float = 0.5
    factor: float = 2.0
    max_delay_s: float = 20.0

    def delay(self, k: int, retry_after: float | None = None) -> float:
        d = min(self.max_delay_s, self.base_delay_s * self.factor ** k)
        if retry_after is not None and math.isfinite(retry_after) and retry_after > 0:
            d = max(d, min(retry_after, self.max_delay_s))
        return d


class _TransportFailure(Exception):
    pass


def resolve_api_key(api_key: str | None, base_url: str | None) -> str:
    """Explicit key, else ``KNOWBODY_API_KEY``, else ``OPENAI_API_KEY``; with a
    ``base_url`` (a local server) and no key, the placeholder ``"EMPTY"``."""
    key = api_key or os.environ.get("KNOWBODY_API_KEY") or os.environ.get("OPENAI_API_KEY")
    if key:
        return key
    if base_url:
        return "EMPTY"
    raise ValueError("no API key: pass api_key or set KNOWBODY_API_KEY or OPENAI_API_KEY "
                     "(a local server needs base_url)")


_FENCE = re.compile(r"^\s*```(?:json|JSON)?\s*\n(.*?)\n?\s*```\s*$", re.DOTALL)


def _strip_fence(text: str) -> str:
    m = _FENCE.match(text)
    return m.group(1) if m else text


def _retry_after(exc: Exception) -> float | None:
    resp = getattr(exc, "response", None)
    headers = getattr(resp, "headers", None)
    if headers is None:
        return None
    v = headers.get("retry-after")
    try:
        return float(v) if v is not None else None
    except ValueError:
        return None


class OpenAIPlanner:
    """A frozen VLM planner over any OpenAI-compatible chat-completions endpoint.

    ``model``: the model name; ``base_url``: None = the ``openai`` package's
    default (OpenAI, or ``OPENAI_BASE_URL``), or e.g.
    ``http://localhost:8000/v1`` for vLLM. ``response_format``:
    ``"json_object"`` (default), ``"json_schema"`` (the decision schema as a
    non-strict structured-output schema) or None. ``max_attempts``: final
    answers per ``decide`` (1 + re-asks); ``max_tool_rounds``: tool-call
    rounds per attempt; ``max_tool_calls``: tool calls per ``decide``.
    ``sleep`` is called with each backoff delay; ``on_rejection`` with each
    ``Rejection`` as it happens. ``client`` replaces the ``openai.OpenAI``
    instance (tests).
    """

    name = "openai"

    def __init__(self, model: str, *, base_url: str | None = None, api_key: str | None = None,
                 timeout_s: float = 120.0, retry: RetryPolicy = RetryPolicy(), max_attempts: int = 3,
                 max_tool_rounds: int = 8, max_tool_calls: int = 24, response_format: str | None = "json_object",
                 temperature: float | None = None, extra_body: Mapping[str, Any] | None = None,
                 sleep: Callable[[float], None] = time.sleep,
                 on_rejection: Callable[[Rejection], None] | None = None, client: Any = None):
        if response_format not in ("json_object", "json_schema", None):
            raise ValueError(f"response_format must be 'json_object', 'json_schema' or None, got {response_format!r}")
        if max_attempts < 1 or max_tool_rounds < 0 or max_tool_calls < 0:
            raise ValueError("max_attempts >= 1, max_tool_rounds >= 0 and max_tool_calls >= 0 are required")
        self.model = model
        self.base_url = base_url
        self.timeout_s = float(timeout_s)
        self.retry = retry
        self.max_attempts = int(max_attempts)
        self.max_tool_rounds = int(max_tool_rounds)
        self.max_tool_calls = int(max_tool_calls)
        self.response_format = response_format
        self.temperature = temperature
        self.extra_body = dict(extra_body) if extra_body else None
        self.sleep = sleep
        self.on_rejection = on_rejection
        if client is None:
            import openai

            client = openai.OpenAI(api_key=resolve_api_key(api_key, base_url), base_url=base_url,
                                   timeout=self.timeout_s, max_retries=0)
        self.client = client

    @classmethod
    def from_env(cls, model: str | None = None, base_url: str | None = None, **kwargs) -> OpenAIPlanner:
        """``model`` / ``base_url`` from the arguments, else ``KNOWBODY_MODEL`` /
        ``KNOWBODY_BASE_URL``."""
        model = model or os.environ.get("KNOWBODY_MODEL")
        if not model:
            raise ValueError("no model: pass model or set KNOWBODY_MODEL")
        return cls(model, base_url=base_url or os.environ.get("KNOWBODY_BASE_URL") or None, **kwargs)

    # -- one HTTP request with retries -----------------------------------------
    def _request(self, messages: list[dict], *, final_only: bool, counters: dict) -> Any:
        import openai

        kwargs: dict[str, Any] = {"model": self.model, "messages": messages, "tools": list(TOOL_SPECS)}
        if final_only:
            kwargs["tool_choice"] = "none"
        if self.response_format == "json_object":
            kwargs["response_format"] = {"type": "json_object"}
        elif self.response_format == "json_schema":
            kwargs["response_format"] = {"type": "json_schema", "json_schema": {
                "name": "knowbody_decision", "schema": decision_schema(for_model=True), "strict": False}}
        if self.temperature is not None:
            kwargs["temperature"] = self.temperature
        if self.extra_body:
            kwargs["extra_body"] = self.extra_body
        last = ""
        for k in range(self.retry.max_tries):
            counters["http_requests"] += 1
            try:
                return self.client.chat.completions.create(**kwargs)
            except (openai.RateLimitError, openai.InternalServerError, openai.APIConnectionError) as exc:
                last = self._describe(exc)
                wait = _retry_after(exc)
            except openai.APIStatusError as exc:
                if exc.status_code == 429 or exc.status_code >= 500:
                    last = self._describe(exc)
                    wait = _retry_after(exc)
                else:
                    raise _TransportFailure(self._describe(exc)) from None
            except openai.OpenAIError as exc:
                raise _TransportFailure(self._describe(exc)) from None
            if k + 1 < self.retry.max_tries:
                counters["retries"] += 1
                self.sleep(self.retry.delay(k, wait))
        raise _TransportFailure(f"gave up after {self.retry.max_tries} tries: {last}")

    @staticmethod
    def _describe(exc: Exception) -> str:
        import openai

        if isinstance(exc, openai.APITimeoutError):
            return "request timed out"
        if isinstance(exc, openai.APIConnectionError):
            return f"connection error: {exc}"
        if isinstance(exc, openai.APIStatusError):
            return f"HTTP {exc.status_code}: {getattr(exc, 'message', exc)}"
        return f"{type(exc).__name__}: {exc}"

    # -- the call ------------------------------------------------------------
    def decide(self, context: CompiledContext, tools: ToolBox, *, budget: Budget | None = None) -> PlannerResult:
        t0 = time.monotonic()
        state = _CallState(context, tools, budget)
        messages: list[dict] = [copy.deepcopy(m) for m in context.messages]
        n_context = len(messages)
        rejections: list[Rejection] = []
        counters = {"http_requests": 0, "retries": 0}
        usage = {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0}
        attempts = 0

        def result(status: str, reason: str | None, decision: Decision | None = None,
                   content: str | None = None) -> PlannerResult:
            return PlannerResult(
                status=status, decision=decision, reason=reason, rejections=tuple(rejections),
                tool_calls=tuple(state.records), attempts=attempts, http_requests=counters["http_requests"],
                retries=counters["retries"], content=content, model=self.model,
                observation_id=context.observation_id, body_id=context.body_id, usage=dict(usage),
                exchange=tuple(_strip_images(m) for m in messages[n_context:]), elapsed_s=time.monotonic() - t0)

        while True:
            if attempts >= self.max_attempts:
                return result("invalid", f"all {attempts} decisions of this call were rejected "
                                         f"(attempt limit {self.max_attempts}); nothing is executed")
            if budget is not None:
                spent, why = budget.exhausted
                if spent:
                    return result("exhausted", why)
            attempts += 1
            text: str | None = None
            problem: str | None = None
            for rnd in range(self.max_tool_rounds + 1):
                try:
                    resp = self._request(messages, final_only=rnd == self.max_tool_rounds, counters=counters)
                except _TransportFailure as exc:
                    return result("failed", str(exc))
                _add_usage(usage, getattr(resp, "usage", None))
                choices = getattr(resp, "choices", None) or []
                if not choices:
                    problem = "protocol: $: the response has no choices"
                    break
                choice = choices[0]
                msg = choice.message
                tcs = list(getattr(msg, "tool_calls", None) or [])
                if tcs:
                    if rnd == self.max_tool_rounds:
                        problem = (f"protocol: $: tool calls after the tool-round limit {self.max_tool_rounds}; "
                                   "a final decision was required")
                        break
                    messages.append(_assistant_with_tools(msg, tcs, attempts, rnd))
                    for j, tc in enumerate(messages[-1]["tool_calls"]):
                        fn = tc["function"]
                        if tc.get("type", "function") != "function":
                            res = _invalid(str(fn.get("name")), context.observation_id, context.body_id,
                                           f"unsupported tool-call type {tc.get('type')!r}", context.bundle_id)
                        else:
                            res = run_tool(state, fn["name"], fn["arguments"], max_tool_calls=self.max_tool_calls)
                        state.records.append(ToolCallRecord(attempts, tc["id"], str(fn["name"]),
                                                            str(fn["arguments"]), res))
                        messages.append({"role": "tool", "tool_call_id": tc["id"],
                                         "content": json.dumps(res, sort_keys=True)})
                    continue
                text = getattr(msg, "content", None)
                refusal = getattr(msg, "refusal", None)
                if refusal and not text:
                    problem = f"protocol: $: the model refused: {refusal}"
                elif getattr(choice, "finish_reason", None) == "length":
                    problem = "protocol: $: output truncated (finish_reason length)"
                elif not text:
                    problem = "protocol: $: empty final message (no decision)"
                break

            # the model answered: that is one reasoning round (charged before the answer is looked at)
            if budget is not None:
                ch = budget.charge(Resource.REASONING_ROUND)
                if not ch.ok:
                    return result("exhausted", ch.reason)
            call_index = budget.clocks.i if budget is not None else attempts
            errors: list[str]
            decision = None
            if problem is not None:
                errors = [problem]
            else:
                decision, errors = parse_decision(_strip_fence(text), context.binding(state.knows))
            if decision is not None:
                messages.append({"role": "assistant", "content": text})
                return result("valid", None, decision, text)
            rej = Rejection(attempts, call_index, text, tuple(errors))
            rejections.append(rej)
            if self.on_rejection is not None:
                try:
                    self.on_rejection(rej)
                except Exception:  # a recording callback failure must not turn a rejection into a decision
                    pass
            messages.append({"role": "assistant", "content": text or ""})
            messages.append({"role": "user", "content": _reask(errors, context)})


def _add_usage(total: dict, usage: Any) -> None:
    if usage is None:
        return
    for k in total:
        v = getattr(usage, k, None)
        if isinstance(v, int):
            total[k] += v


def _assistant_with_tools(msg: Any, tcs: list, attempt: int, rnd: int) -> dict:
    calls = []
    for j, tc in enumerate(tcs):
        fn = getattr(tc, "function", None)
        calls.append({
            "id": getattr(tc, "id", None) or f"call_a{attempt}_r{rnd}_{j}",
            "type": getattr(tc, "type", "function") or "function",
            "function": {"name": getattr(fn, "name", None) or "", "arguments": getattr(fn, "arguments", None) or ""},
        })
    return {"role": "assistant", "content": getattr(msg, "content", None), "tool_calls": calls}


def _reask(errors: Sequence[str], context: CompiledContext) -> str:
    lines = "\n".join(f"- {e}" for e in errors[:20])
    more = f"\n- ... and {len(errors) - 20} more" if len(errors) > 20 else ""
    return ("Your previous output was rejected; it will not be executed. Reasons:\n" + lines + more +
            f"\nReturn one corrected JSON decision for observation_id=\"{context.observation_id}\" and "
            f"body_id=\"{context.body_id}\" that follows DECISION REQUIREMENTS.")


def _strip_images(m: dict) -> dict:
    if isinstance(m.get("content"), list):
        parts = [p if p.get("type") != "image_url" else {"type": "image_url", "image_url": {"url": "<omitted>"}}
                 for p in m["content"]]
        return {**m, "content": parts}
    return m
