"""Scripted planners: the offline stand-ins for the frozen VLM.

All modes implement the ``Planner`` protocol (``decide(context, tools, *,
budget)``) and answer through exactly the same machinery a VLM answer goes
through: read-only tool calls go through ``planners.run_tool`` (schema
checks, binding to the call's observation and body pin, analysis-call
accounting), the decision is built as contract JSON and accepted only if
``parse_decision`` passes it with the call's binding, and each decision
charges one reasoning round. The modes are on equal footing (issue 15):
the same sensing (``harness.perception``), the same task skills
(``harness.skills``), the same budgets and gates; they differ only in the
body they hold and whether they ask the body queries. Every body constant a
skill uses comes from that body (``skills.base.SkillBody``, handed over by
the episode runner: ``planner.skill_body(view, attachments)``).

``ScriptedPlanner(skill, mode="knowbody")``
    The pinned B (B0 from the off-task trajectory: estimated G, R, wrist
    mount). Body relations come only from the body queries: the skill's
    acting-part targets are sent in the ``tip`` frame (the harness maps the
    functional part to the flange with the pinned body,
    eq:functional_inverse), ``active_part_relation`` supplies the cited
    acting-part estimate, ``motion_feasibility`` is asked before a motion is
    proposed (an infeasible plan goes back to the skill, up to
    ``max_replans`` times within the same round), and a wrist-image-guided
    step (``Round.image_goal``) takes its flange direction from
    ``image_direction`` (eq:motion_query, sense ``move_content``: the
    object's content at its wrist pixel moves toward the pixel below the
    fingertips) with the length from the depth and the camera model.

``ScriptedPlanner(skill, mode="oracle")``
    Exactly the knowbody code path on the true sampled body (the run pins
    ``body.init.oracle_body(B0, facts)`` before the oracle's episodes): an
    upper bound on what a better G buys (true fingertip, closing axis,
    wrist mount; the encoder offsets and C stay as B0 has them).

``ScriptedPlanner(skill, mode="native")``
    The datasheet body (``SkillBody.datasheet()``: declared TCP and
    fingertip vs opening, declared hand mount, nominal wrist mount), no body
    queries (its calls offer none: ``planners.offered_tools("native")``). It
    computes the flange targets itself from that body (eq:functional_inverse
    on the datasheet: flange = part - R r(g), with the opening in effect at
    each segment and the orientation carried along) and sends them in the
    ``base`` frame; a wrist-guided step converts the pixel error with the
    datasheet mount (``SkillBody.image_correction``). Retries are
    feedback-driven (the skill re-observes and replans after a failed or
    ineffective step, within the budget); an infeasible plan is found by the
    gates, not by a query.

The episode runner hands the planner its feedback (the perceived scene,
previous execution and verdict, sensed task state) through
``set_feedback`` before each call; no privileged simulator state reaches
the planner or its skill (the judge, ``harness.judge``, alone reads it).

``state_dict()`` / ``load_state_dict(d)``: the planner's mode and its
skill's whole state machine (``skills.base.StatefulSkill``), versioned
(``STATE_VERSION``); the episode checkpoint saves it, and a resume with a
state of another planner mode, skill or version is refused
(``SkillStateError``), never silently restarted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from knowbody_jax.harness.clocks import Budget, Resource
from knowbody_jax.harness.context import CompiledContext
from knowbody_jax.harness.contracts import parse_decision
from knowbody_jax.harness.planners import (
    CallState, PlannerResult, Rejection, ToolBox, ToolCallRecord, offered_tools, run_tool,
)
from knowbody_jax.harness.skills.base import (
    Done, Feedback, GiveUp, Round, Skill, SkillBody, SkillStateError, check_state_header, decode_state,
    encode_state, quat_to_mat,
)

__all__ = ["ScriptedPlanner", "SENSED_NOTE", "PRIVILEGED_NOTE", "milestone_phase", "MODES", "QUERY_MODES"]

MODES = ("knowbody", "native", "oracle")
#: The modes that ask the body queries (the same code path; oracle on the true body).
QUERY_MODES = ("knowbody", "oracle")
SENSED_NOTE = ("scripted planner: object positions estimated from the RGB-D views (perception), "
               "no privileged simulator state")
PRIVILEGED_NOTE = SENSED_NOTE  # the wave-1 name
_GRASP_PHASES = ("grasp",)


def milestone_phase(milestone: str | None) -> str | None:
    """The segment phase that marks a round's milestone for the runner:
    ``grasp`` and ``release`` as is, anything else as ``milestone:<name>``."""
    if milestone is None:
        return None
    return milestone if milestone in ("grasp", "release") else f"milestone:{milestone}"


class ScriptedPlanner:
    """A scripted planner over a task skill (see the module docstring)."""

    STATE_VERSION = 2

    def __init__(self, skill: Skill, *, mode: str = "knowbody", max_replans: int = 3):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.skill = skill
        self.mode = mode
        self.max_replans = int(max_replans)
        self.model = f"scripted-{mode}"
        #: the context variant (``PlannerInputs.variant``): native gets the declared facts, no B-derived blocks
        self.variant = "native" if mode == "native" else "knowbody"
        self.body: SkillBody | None = None
        self._feedback = Feedback()
        self.last_round: Round | Done | GiveUp | None = None

    @property
    def queries(self) -> bool:
        """Whether this planner asks the body queries (knowbody, oracle)."""
        return self.mode in QUERY_MODES

    # -- runner interface ---------------------------------------------------
    def skill_body(self, view=None, attachments=()) -> SkillBody:
        """The body constants this planner holds: native the datasheet's;
        knowbody / oracle the pinned body's (``view``: its ``BodySnapshot``)
        with M's attached tools (``attachments``)."""
        if not self.queries or view is None:
            return SkillBody.datasheet()
        return SkillBody.from_snapshot(view, attachments=attachments)

    def set_body(self, body: SkillBody) -> None:
        """The body the runner built for this planner (``skill_body``)."""
        self.body = body

    def set_feedback(self, feedback: Feedback) -> None:
        self._feedback = feedback

    def _header(self) -> dict:
        return {"planner": type(self).__name__, "version": self.STATE_VERSION, "mode": self.mode,
                "max_replans": self.max_replans}

    def state_dict(self) -> dict:
        """JSON-able planner state: mode, the skill's ``state_dict()`` and the
        last skill output (``last_round``, informational). The feedback is not
        saved: the runner sets it before every decision."""
        sd = getattr(self.skill, "state_dict", None)
        if not callable(sd):
            raise SkillStateError(f"skill {type(self.skill).__name__} has no state_dict(); its episode cannot "
                                  "be checkpointed for resume")
        return self._header() | {"skill": sd(), "last_round": encode_state(self.last_round, "$.last_round")}

    def load_state_dict(self, d) -> None:
        """Restore ``state_dict()``'s output; raises ``SkillStateError`` for a
        state of another planner, mode, version or skill (nothing is changed
        then)."""
        check_state_header(d, what=type(self).__name__, expect=self._header())
        last = decode_state(d.get("last_round"), "$.last_round")
        load = getattr(self.skill, "load_state_dict", None)
        if not callable(load):
            raise SkillStateError(f"skill {type(self.skill).__name__} has no load_state_dict()")
        load(d.get("skill"))
        self.last_round = last

    # -- planner protocol ---------------------------------------------------
    def decide(self, context: CompiledContext, tools: ToolBox, *, budget: Budget | None = None) -> PlannerResult:
        t0 = time.perf_counter()
        obs, body = context.observation_id, context.body_id
        base = dict(model=self.model, observation_id=obs, body_id=body, usage={}, http_requests=0, retries=0)
        if budget is not None:
            spent, why = budget.exhausted
            if spent:
                return PlannerResult("exhausted", None, why, (), (), 0, content=None, **base)
        state = CallState(context, tools, budget, allowed=offered_tools(self.variant))
        fb = self._feedback
        cited: list[str] = []
        obj: dict | None = None
        for _ in range(self.max_replans + 1):
            out = self.skill.next_round(fb)
            self.last_round = out
            obj, why_not = self._decision(out, state, obs, body, cited)
            if obj is not None:
                break
            fb = dataclasses.replace(fb, execution=f"rejected: {why_not}", verdict=None)
        if obj is None:  # every replan was infeasible: say so as a give-up with the last reason
            obj = self._shared(obs, body, cited, f"{SENSED_NOTE}; no feasible plan after "
                               f"{self.max_replans + 1} tries")
            obj.update(kind="give_up", blocker=f"no feasible motion: {why_not}",
                       why_unresolvable="the body queries report every candidate plan infeasible from the current "
                                        "configuration")
        call_index = 0
        if budget is not None:
            ch = budget.charge(Resource.REASONING_ROUND)
            if not ch.ok:
                return PlannerResult("exhausted", None, ch.reason, (), tuple(state.records), 0, content=None,
                                     elapsed_s=time.perf_counter() - t0, **base)
            call_index = budget.clocks.i
        content = json.dumps(obj, allow_nan=False)
        decision, errors = parse_decision(content, context.binding(known_evidence=state.knows))
        if decision is None:
            rej = Rejection(1, call_index, content, tuple(errors))
            return PlannerResult("invalid", None, "; ".join(errors), (rej,), tuple(state.records), 1,
                                 content=content, elapsed_s=time.perf_counter() - t0, **base)
        return PlannerResult("valid", decision, None, (), tuple(state.records), 1, content=content,
                             elapsed_s=time.perf_counter() - t0, **base)

    # -- building decisions ---------------------------------------------------
    def _shared(self, obs: str, body: str, cited: list[str], rationale: str) -> dict:
        fb = self._feedback
        prev = None
        if fb.execution is not None or fb.verdict is not None:
            prev = f"execution: {fb.execution or 'none'}; verifier: {fb.verdict or 'not called'}"[:2000]
        return {"observation_id": obs, "body_id": body, "rationale": rationale[:2000],
                "cited_evidence_ids": sorted(set(cited))[:64], "previous_outcome": prev, "state_updates": [],
                "release_assessment": None, "expected_observation": None}

    def _segments(self, rnd: Round, fc_sources: list[str]) -> tuple[list[dict] | None, str]:
        """The round's segments in the mode's frame: ``tip`` (the harness maps
        the part with the pinned body) for the query modes, ``base`` flange
        targets computed with the datasheet body for native."""
        frame = "tip" if self.queries else "base"
        flange = None
        if not self.queries:
            flange, why = self.flange_targets(rnd)
            if flange is None:
                return None, why
        segs = []
        ms = milestone_phase(rnd.milestone)
        for k, st in enumerate(rnd.steps):
            last = k == len(rnd.steps) - 1
            phase = ms if (last and ms is not None) else st.phase
            orient = None if st.quaternion_wxyz is None else {"quaternion_wxyz": list(st.quaternion_wxyz)}
            fc = None
            if self.queries and st.phase in _GRASP_PHASES + ("descend", "contact", "write", "push"):
                fc = {"relation": "grasp" if st.phase in _GRASP_PHASES else "descent",
                      "functional_part": st.functional_part, "target_ref": st.phase,
                      "clearance_m": None, "source_ids": sorted(set(fc_sources))[:64]}
            pos = list(st.position_m) if flange is None else [float(x) for x in flange[k]]
            segs.append({
                "frame": frame,
                "target": {"kind": "pose", "position_m": pos, "orientation": orient},
                "gripper": None if st.gripper_opening_m is None else {"opening_m": float(st.gripper_opening_m)},
                "phase": phase[:64],
                "expected_effect": (st.expected_effect or f"{st.phase} of the {st.functional_part}")[:2000],
                "observe_after": bool(st.observe_after or last),
                "functional_contract": fc,
            })
        return segs, ""

    def _telemetry(self) -> tuple[np.ndarray | None, float | None]:
        """The measured flange orientation and opening of this observation
        (``Feedback.sensed["flange"]``, telemetry)."""
        fl = (self._feedback.sensed or {}).get("flange") or {}
        R = fl.get("R_base_flange")
        g = fl.get("opening_m")
        R = None if R is None else np.asarray(R, float).reshape(3, 3)
        g = None if g is None or not math.isfinite(float(g)) else float(g)
        return R, g

    def flange_targets(self, rnd: Round) -> tuple[list[np.ndarray] | None, str]:
        """Native: flange positions that put each step's part at its target
        with the planner's (datasheet) body: p = x - R r(g), the opening g in
        effect at the segment (the measured one, then each segment's gripper
        command: it acts at the segment's end) and R the step's orientation
        or the one carried from before (eq:functional_inverse on the
        datasheet body, as the harness does with B for the tip frame)."""
        body = self.body or SkillBody.datasheet()
        R, g = self._telemetry()
        if R is None or g is None:
            return None, "no measured flange pose / opening in the sensed telemetry"
        tools = dict(getattr(self.skill, "tool_offsets", dict)() or {})
        out = []
        for st in rnd.steps:
            if st.quaternion_wxyz is not None:
                R = quat_to_mat(st.quaternion_wxyz)
            r = body.part_offset(st.functional_part, g)
            if r is None and st.functional_part in tools:
                r = np.asarray(tools[st.functional_part], float)
            if r is None:
                return None, f"the datasheet body does not know the {st.functional_part!r} offset"
            out.append(np.asarray(st.position_m, float) - R @ r)
            if st.gripper_opening_m is not None:
                g = float(st.gripper_opening_m)
        return out, ""

    def _image_guided(self, rnd: Round, state: CallState) -> tuple[Round | None, str, list[str]]:
        """Knowbody / oracle: the wrist-guided step's flange direction from
        ``image_direction`` (sense move_content: the content at the object's
        wrist pixel moves toward the pixel below the fingertips), its
        horizontal part, times the step length from the depth and camera
        model; the step's other coordinates are kept. Returns (round,
        reason, source ids); None when the query does not support it."""
        goal = rnd.image_goal
        if goal is None:
            return rnd, "", []
        s = np.asarray(goal.target_px, float) - np.asarray(goal.point_px, float)
        if float(np.hypot(*s)) < 0.5 or goal.length_m <= 0.0:
            return rnd, "", []
        res = _tool(state, "image_direction", {"sense": "move_content", "camera_role": goal.camera,
                                               "point_image": [float(x) for x in goal.point_px],
                                               "direction_image": [float(x) for x in s]})
        if res.get("status") != "supported":
            return None, f"image_direction {res.get('status')}: {_first(res)}", []
        d = np.asarray((res.get("result") or {}).get("direction_base") or [0.0, 0.0, 0.0], float)
        h = float(np.hypot(d[0], d[1]))
        if h < 0.3:
            return None, f"image_direction: the direction {np.round(d, 3).tolist()} is mostly vertical", []
        step = rnd.steps[0]
        o = np.asarray(goal.origin_m, float)
        x = o + goal.length_m * np.array([d[0] / h, d[1] / h, 0.0])
        shift = np.array([x[0] - step.position_m[0], x[1] - step.position_m[1], 0.0])
        steps = tuple(dataclasses.replace(st, position_m=tuple(float(v) for v in np.asarray(st.position_m) + shift))
                      for st in rnd.steps)  # the later steps start from where the guided one ends
        new = steps[0]
        srcs = [i for i in res.get("source_ids") or () if state.knows(i)]
        return dataclasses.replace(rnd, steps=(new,) + steps[1:]), "", srcs

    def _decision(self, out, state: CallState, obs: str, body: str, cited: list[str]) -> tuple[dict | None, str]:
        if isinstance(out, Done):
            d = self._shared(obs, body, cited, f"{SENSED_NOTE}; {out.rationale}")
            d.update(kind="done")
            return d, ""
        if isinstance(out, GiveUp):
            d = self._shared(obs, body, cited, f"{SENSED_NOTE}; giving up")
            d.update(kind="give_up", blocker=out.blocker[:2000] or "blocked",
                     why_unresolvable=(out.why_unresolvable or "the skill has no recovery for this state")[:2000])
            return d, ""
        if not isinstance(out, Round):
            return None, f"skill returned {type(out).__name__}"
        if out.kind == "observe":
            d = self._shared(obs, body, cited, f"{SENSED_NOTE}; {out.rationale or 'observe'}")
            d.update(kind="observe", wait_s=None, evidence_request={
                "question": (out.question or "what changed after the last motion?")[:2000],
                "alternatives": ["the expected effect happened", "it did not happen"],
                "expected_observation": (out.expected_observation or "a stationary view of the scene")[:2000],
                "stopping_condition": "one stationary observation"})
            return d, ""
        fc_sources: list[str] = []
        if self.queries and out.image_goal is not None:
            out, why_img, img_src = self._image_guided(out, state)
            if out is None:
                return None, why_img
            fc_sources += img_src
        if self.queries:
            part = out.steps[0].functional_part
            rel = _tool(state, "active_part_relation", {"functional_part": part, "target": None})
            if rel.get("status") != "supported":
                return None, f"active_part_relation({part}) {rel.get('status')}: {_first(rel)}"
            fc_sources += [s for s in rel.get("source_ids") or () if state.knows(s)]
        segs, why_seg = self._segments(out, fc_sources)
        if segs is None:
            return None, why_seg
        if self.queries:
            feas = _tool(state, "motion_feasibility", {"segments": segs})
            if feas.get("status") != "supported":
                return None, f"motion_feasibility {feas.get('status')}: {_first(feas)}"
            r = feas.get("result") or {}
            if not (r.get("endpoint_reachable") and r.get("path_feasible")):
                return None, (f"motion_feasibility: {r.get('first_failed_stage')} at segment "
                              f"{r.get('fail_segment')}")
            fc_sources += [s for s in feas.get("source_ids") or () if state.knows(s)]
        cited.extend(fc_sources)
        rationale = f"{SENSED_NOTE}; {out.rationale or 'next phase'}"
        if self.queries:
            rationale += "; acting-part targets in the tip frame (body queries), feasibility checked"
            if out.image_goal is not None:
                rationale += "; wrist-guided step: direction from image_direction"
        else:
            rationale += ("; native: flange targets from the datasheet body in the base frame (no body queries)"
                          + ("; wrist-guided step converted with the datasheet mount" if out.image_goal else ""))
        d = self._shared(obs, body, cited, rationale)
        d.update(kind="motion", expected_observation=(out.expected_observation or "the motion's expected effect")[:2000],
                 evidence_request=None, reobserve_condition="after the last segment",
                 plan={"plan_id": f"plan-{obs}"[:128], "source_observation_id": obs,
                       "strategy": (out.rationale or out.steps[0].phase)[:500], "segments": segs})
        return d, ""


def _tool(state: CallState, name: str, arguments: dict) -> dict:
    """``run_tool`` plus the call's ``ToolCallRecord`` (as a VLM call records it)."""
    text = json.dumps(arguments, allow_nan=False)
    res = run_tool(state, name, text)
    state.records.append(ToolCallRecord(1, f"scripted-{len(state.records)}", name, text, res))
    return res


def _first(resp: Mapping[str, Any]) -> str:
    lim = resp.get("limitations") or ["no reason given"]
    return str(lim[0])[:300]
