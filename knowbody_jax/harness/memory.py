"""Episode memory and the planner-input assembly (paper appendix "Context
Construction and Canonical Prompts", table ``tab:context_blocks``;
algorithm ``alg:online_loop``, line Compile(T, o_t, M_t, B_e, K_e, E)).

``EpisodeMemory`` accumulates, per episode, what the planner's next call
must see and a stateless planner call would otherwise lose: its recent
decisions (rationale, assessment of the previous outcome, expected
observation, requested segments, the harness's execution outcome, digests
of its tool results, the state updates accepted into M or refused with
their reason), the reviewer's verdicts with reasons, unmet requirements and
objections, the wrist-direction answers (``image_direction``) of this
episode, and stagnation / contradiction notices. It is JSON (``to_json`` /
``from_json``) and travels in the ``progress`` checkpoint
(``harness.checkpoint``), so a resumed episode sees the same memory.

``build_planner_inputs`` assembles ``PlannerInputs`` for one call, every
block from its source:

- 2 WRIST DIRECTION MEMORY: the memory's ``image_direction`` answers;
- 3 RIG FACTS (``embodiment_facts``): frames glossary, functional parts a
  query can name (G's parts and M's attached tools) with their current
  relation, the fingers' closing axis in the flange frame, the stroke and
  how the fingertip moves with the opening, the hand mount and every
  camera's role, intrinsics and extrinsics - all read from the pinned body
  B (``body.snapshot.BodySnapshot`` decoded from the store; C's camera
  models hold the wrist mount estimate and the fixed cameras' declared
  calibration) and the current observation record;
- 4 CONTROLLER FACTS and 5 SCALE FACTS: B's chain limits, the controller's
  gates, units, the wrist camera's pixel scale;
- 6 RUNTIME LIMITS: the task Budget's limits and the planner's per-call tool
  budget, and that a rejected answer costs a round;
- 7 COVERAGE: D (excited subspace, motion range, image box, surveyed
  openings) and whether the current opening lies inside it;
- 8 / 14 / 18: reviewer outputs (``reviews``) rendered by the compiler;
- 11 CURRENT BODY STATE: the observation record's flange / tcp pose,
  opening, joint-limit headroom, attachments;
- 12 RETRIEVED EMBODIMENT EVIDENCE: ``knowledge`` (rendered by the
  compiler) and retrieved experience;
- 13 RECENT CAUSAL MEMORY: M's projection (claims with epistemic status and
  staleness, refused updates, attachments) then the recent decisions,
  newest first;
- 14 CONTRADICTIONS: M's unresolved counterevidence and the notices;
- 15 EFFICIENCY TARGET: rounds used / remaining, calls, tool calls;
- 16 MODE: recovery after a NEEDS_WORK / BLOCKED verdict, a rejected or
  failed execution or stagnation.

Frames (one vocabulary): ``flange`` (panda_link8), ``tcp`` (declared tool
centre point), ``tip`` (the functional part a query names); positions are
``p_<to>_<of>``: ``p_base_flange``, ``p_base_tcp``, ``p_base_tip``,
``r_flange_tip`` (an offset in the flange frame).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from knowbody_jax.harness.context import BodyPin, ImageInput, PlannerInputs
from knowbody_jax.harness.contracts import TaskContract

__all__ = [
    "MAX_DECISIONS",
    "MAX_DIRECTIONS",
    "MAX_REVIEWS",
    "FRAME_GLOSSARY",
    "EpisodeMemory",
    "review_json",
    "tool_digest",
    "embodiment_facts",
    "controller_facts",
    "scale_facts",
    "coverage_facts",
    "body_state",
    "build_planner_inputs",
    "touched_objects",
]

MAX_DECISIONS = 8  # recent decisions kept (and shown, newest first)
MAX_DIRECTIONS = 6
MAX_REVIEWS = 12
MAX_NOTICES = 8
_RATIONALE_CHARS = 260
_DIGEST_KEYS = 6
_DIGEST_SKIP = ("flange_frame", "direction_image_px", "point_image_px", "fail_piece", "fail_sample")

#: The frames a decision, a tool and a record name (WAVE2 interface 2).
FRAME_GLOSSARY = {
    "base": "robot base, z up",
    "flange": "panda_link8; segment frame flange = relative to the start flange",
    "tcp": "declared tool centre point (closed fingertip centre)",
    "tip": "the part named: p_base_tip = p_base_flange + R_base_flange r_flange_tip",
    "camera": "OpenCV: x right, y down, z forward",
}


def _r(x, n: int = 4):
    """Rounded JSON numbers (lists keep their shape; non-finite -> None)."""
    a = np.asarray(x, float)
    if a.ndim == 0:
        v = float(a)
        return round(v, n) if math.isfinite(v) else None
    return [_r(v, n) for v in a]


def _short(text: Any, n: int) -> Any:
    if isinstance(text, str) and len(text) > n:
        return text[: n - 3] + "..."
    return text


# ------------------------------------------------------------------ reviews
def review_json(v: Any, *, event: str, observation_id: str | None = None, evidence_id: str | None = None,
                source_ids: Sequence[str] = (), round_index: int | None = None) -> dict:
    """A reviewer output as v = (s, o, q, I, r, m, I_resolved) + objections.

    Takes a ``harness.verifier.Review`` (or its ``to_json``) as is, and the
    older ``Verification`` (``verdict``, ``scope``, ``reason``) by mapping its
    fields (a non-PASS verdict's reason is its one unmet requirement)."""
    d = v.to_json() if hasattr(v, "to_json") else dict(v)
    if "s" not in d:
        s = d.get("verdict")
        d = {"s": s, "o": observation_id, "q": d.get("scope") or event, "I": list(source_ids),
             "r": d.get("reason", ""), "m": [] if s == "PASS" else [d.get("reason", "") or "not met"],
             "I_resolved": [], "objections": []}
    d = {k: d.get(k) for k in ("s", "o", "q", "I", "r", "m", "I_resolved", "objections")}
    d["o"] = d["o"] or observation_id
    d["I"] = list(dict.fromkeys(list(d["I"] or ()) + list(source_ids)))
    d["m"], d["I_resolved"], d["objections"] = list(d["m"] or ()), list(d["I_resolved"] or ()), list(
        d["objections"] or ())
    d["r"] = _short(d["r"], 600)
    d.update(event=event, evidence_id=evidence_id, round=round_index)
    return d


# ------------------------------------------------------------------ tool digests
def _digest_value(v: Any):
    if isinstance(v, (bool, int, str)) or v is None:
        return _short(v, 160) if isinstance(v, str) else v
    if isinstance(v, float):
        return _r(v)
    if isinstance(v, (list, tuple)) and len(v) <= 4 and all(isinstance(x, (int, float)) for x in v):
        return _r(v)
    return None


def tool_digest(call: Any) -> dict:
    """A compact digest of one tool call (``planners.ToolCallRecord``): the
    tool, its arguments, status, the scalar / short-vector results and the
    first limitation; the full result stays in the decision record."""
    d = call.to_json() if hasattr(call, "to_json") else dict(call)
    res = d.get("result") or {}
    try:
        args = json.loads(d.get("arguments") or "{}")
    except (TypeError, ValueError):
        args = d.get("arguments")
    if isinstance(args, Mapping):
        args = {k: v for k, v in args.items() if k not in ("observation_id", "body_id")}
    if d.get("name") == "motion_feasibility" and isinstance(args, Mapping):  # the segments are in "requested"
        args = {"segments": len(args.get("segments") or ())}
    out = {"tool": d.get("name"), "arguments": _short(json.dumps(args, sort_keys=True, separators=(",", ":"))
                                                      if not isinstance(args, str) else args, 120),
           "status": res.get("status")}
    body = res.get("result")
    if isinstance(body, Mapping):
        kept = {}
        for k, v in body.items():
            if k in _DIGEST_SKIP:
                continue
            dv = _digest_value(v)
            if dv is not None:
                kept[k] = dv
            if len(kept) >= _DIGEST_KEYS:
                break
        out["result"] = kept
    lim = res.get("limitations") or []
    if lim and res.get("status") != "supported":
        out["limitation"] = _short(lim[0], 240)
    if res.get("source_ids"):
        out["source_ids"] = list(res["source_ids"])[:4]
    return out


def _direction(call: Any, round_index: int, observation_id: str) -> dict | None:
    d = call.to_json() if hasattr(call, "to_json") else dict(call)
    if d.get("name") != "image_direction":
        return None
    res = d.get("result") or {}
    body = res.get("result") if isinstance(res.get("result"), Mapping) else {}
    try:
        args = json.loads(d.get("arguments") or "{}")
    except (TypeError, ValueError):
        args = {}
    args = args if isinstance(args, Mapping) else {}
    out = {"round": round_index, "observation_id": observation_id, "status": res.get("status"),
           "direction_image_px": args.get("direction_image"), "point_image_px": args.get("point_image"),
           "camera_role": args.get("camera_role", "wrist")}
    for k in ("direction_base", "direction_flange", "uncertainty_deg"):
        if k in body:
            out[k] = _r(body[k], 3)
    if res.get("status") != "supported":
        out["withheld_because"] = _short((res.get("limitations") or ["unknown"])[0], 200)
    out["note"] = "direction_base at that observation's flange orientation"
    return out


def _segment_summary(seg: Mapping) -> dict:
    t = seg.get("target") or {}
    v = t.get("position_m", t.get("translation_m"))
    out = {"frame": seg.get("frame"), t.get("kind", "target"): _r(v, 3) if v is not None else None,
           "phase": seg.get("phase")}
    if seg.get("gripper"):
        out["opening_m"] = _r(seg["gripper"].get("opening_m"))
    return out


# ------------------------------------------------------------------ memory
@dataclasses.dataclass
class EpisodeMemory:
    """What earlier rounds of this episode left for the next planner call
    (module docstring). Lists are oldest first; the builder shows them
    newest first."""

    episode_id: str
    decisions: list = dataclasses.field(default_factory=list)
    reviews: list = dataclasses.field(default_factory=list)
    directions: list = dataclasses.field(default_factory=list)
    notices: list = dataclasses.field(default_factory=list)
    continuation: dict | None = None

    # -- recording --------------------------------------------------------
    def note_decision(self, out: Any, *, round_index: int, observation_id: str, decision_id: str) -> dict:
        """One planner call (``planners.PlannerResult``): its decision (or its
        failure), rejected answers and tool calls."""
        d = out.decision.to_json() if getattr(out, "decision", None) is not None else None
        entry = {"round": round_index, "observation_id": observation_id, "evidence_id": decision_id,
                 "status": out.status}
        if d is not None:
            entry.update(kind=d["kind"], rationale=_short(d.get("rationale"), _RATIONALE_CHARS),
                         previous_outcome=_short(d.get("previous_outcome"), 300),
                         expected_observation=_short(d.get("expected_observation"), 300))
            if d["kind"] == "motion":
                entry["strategy"] = _short(d["plan"].get("strategy"), 200)
                entry["requested"] = [_segment_summary(s) for s in d["plan"]["segments"]][:6]
            if d["kind"] == "observe":
                entry["evidence_request"] = _short(d["evidence_request"].get("question"), 200)
            if d["kind"] == "give_up":
                entry["blocker"] = _short(d.get("blocker"), 200)
        else:
            entry["reason"] = _short(getattr(out, "reason", None), 300)
        rej = list(getattr(out, "rejections", ()) or ())
        if rej:
            entry["rejected_answers"] = [{"errors": [_short(e, 200) for e in r.errors[:3]]} for r in rej[-3:]]
        calls = list(getattr(out, "tool_calls", ()) or ())
        if calls:
            entry["tool_results"] = [tool_digest(c) for c in calls[-6:]]
            entry["n_tool_calls"] = len(calls)
        for c in calls:
            dr = _direction(c, round_index, observation_id)
            if dr is not None:
                self.directions = (self.directions + [dr])[-MAX_DIRECTIONS:]
        self.decisions = (self.decisions + [entry])[-MAX_DECISIONS:]
        return entry

    def _last(self) -> dict | None:
        return self.decisions[-1] if self.decisions else None

    def note_outcome(self, outcome: Mapping[str, Any]) -> None:
        """The harness's outcome of the last decision (execution record id,
        status, reason, achieved motion; or "no motion" for observe / done)."""
        last = self._last()
        if last is not None:
            last["outcome"] = {k: (_short(v, 300) if isinstance(v, str) else v) for k, v in outcome.items()}

    def note_updates(self, accepted: Sequence[str], refused: Sequence[Any]) -> None:
        last = self._last()
        if last is None:
            return
        if accepted:
            last["accepted_state_updates"] = list(accepted)
        if refused:
            last["refused_state_updates"] = [
                f"{(r.update or {}).get('relation') if isinstance(r.update, Mapping) else '?'}: "
                f"{_short(r.reason, 60)}" for r in refused]

    def note_review(self, v: Any, *, event: str, observation_id: str | None = None, evidence_id: str | None = None,
                    source_ids: Sequence[str] = (), round_index: int | None = None) -> dict:
        r = review_json(v, event=event, observation_id=observation_id, evidence_id=evidence_id,
                        source_ids=source_ids, round_index=round_index)
        self.reviews = (self.reviews + [r])[-MAX_REVIEWS:]
        last = self._last()
        if last is not None and last.get("observation_id") == observation_id:
            last.setdefault("verdicts", []).append({"event": event, "verdict": r["s"], "evidence_id": evidence_id})
        return r

    def note_notice(self, kind: str, text: str, *, source_ids: Sequence[str] = (), round_index: int | None = None):
        self.notices = (self.notices + [{"notice": kind, "text": _short(text, 400), "round": round_index,
                                         "source_ids": list(source_ids)}])[-MAX_NOTICES:]

    # -- reading ------------------------------------------------------------
    @property
    def last_verdict(self) -> str | None:
        return self.reviews[-1]["s"] if self.reviews else None

    def reviews_newest_first(self) -> list[dict]:
        return list(reversed(self.reviews))

    # -- persistence --------------------------------------------------------
    def to_json(self) -> dict:
        return {"episode_id": self.episode_id, "decisions": list(self.decisions), "reviews": list(self.reviews),
                "directions": list(self.directions), "notices": list(self.notices),
                "continuation": self.continuation}

    @classmethod
    def from_json(cls, d: Mapping) -> EpisodeMemory:
        return cls(d["episode_id"], list(d.get("decisions") or ()), list(d.get("reviews") or ()),
                   list(d.get("directions") or ()), list(d.get("notices") or ()), d.get("continuation"))


# ------------------------------------------------------------------ body facts
def _tel(content: Mapping, key: str, shape) -> np.ndarray | None:
    v = content.get(key)
    if v is None:
        return None
    try:
        a = np.asarray(v, float).reshape(shape)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _part_offset(view, name: str, g: float) -> tuple[np.ndarray | None, tuple[float, float]]:
    """G's offset r_flange_tip of part ``name`` at opening ``g`` (linear in
    the valid table entries, clipped to them), and the valid opening range."""
    t = view.parts.get(name)
    if t is None:
        return None, (math.nan, math.nan)
    valid = np.asarray(t.valid, bool)
    o = np.asarray(t.openings, float)[valid]
    r = np.asarray(t.r_ee, float)[valid]
    if o.size == 0:
        return None, (math.nan, math.nan)
    order = np.argsort(o)
    o, r = o[order], r[order]
    gg = float(np.clip(g, o[0], o[-1]))
    return np.array([np.interp(gg, o, r[:, k]) for k in range(3)]), (float(o[0]), float(o[-1]))


def _gripper(view) -> Mapping:
    C = view.meta.body.C.data if getattr(view.meta, "body", None) is not None else {}
    return C.get("gripper") or {}


def embodiment_facts(view, content: Mapping, M=None, *, depth_cameras: Iterable[str] = ()) -> dict:
    """RIG FACTS from the pinned body ``view`` (a ``BodySnapshot``) and the
    current observation record's ``content`` (see the module docstring)."""
    from knowbody_jax.body import declared

    R_bf = _tel(content, "R_base_flange", (3, 3))
    p_bf = _tel(content, "p_base_flange", (3,))
    g = content.get("opening")
    g = float(g) if isinstance(g, (int, float)) and math.isfinite(g) else None
    R_ft = np.asarray(view.R_ee_tcp, float)
    C = view.meta.body.C.data if getattr(view.meta, "body", None) is not None else {}
    tcp = C.get("tcp") or {}
    from knowbody_jax.body.codec import decode_value

    p_ft = np.asarray(decode_value(tcp["p_ee_tcp"]), float) if "p_ee_tcp" in tcp else None
    grip = _gripper(view)
    axis_tcp = np.asarray(grip.get("closing_axis_tcp", declared.FINGER_CLOSING_AXIS_TCP), float)
    closing = R_ft @ axis_tcp
    stroke = grip.get("stroke_m")
    parts = []
    fingertip = {}
    for name in sorted(view.parts):
        lo_hi = view.meta.part_range.get(name, (math.nan, math.nan))
        r_now, rng = _part_offset(view, name, g if g is not None else lo_hi[0])
        item = {"name": name, "source": "G", "openings_m": _r(rng)}
        if r_now is not None:
            item["r_flange_tip_m_now"] = _r(r_now)
            if R_bf is not None and p_bf is not None:
                item["p_base_tip_m_now"] = _r(p_bf + R_bf @ r_now)
        parts.append(item)
        r_lo, _ = _part_offset(view, name, rng[0])
        r_hi, _ = _part_offset(view, name, rng[1])
        if r_lo is not None and r_hi is not None and rng[1] > rng[0]:
            dz = float((r_hi - r_lo) @ R_ft[:, 2])
            fingertip[name] = {"r_flange_tip_m_closed": _r(r_lo), "r_flange_tip_m_open": _r(r_hi),
                               "moves_along_approach_m": _r(dz),
                               "note": (f"opening {rng[0]:.3f} -> {rng[1]:.3f} m moves it {abs(dz) * 1e3:.1f} mm "
                                        f"{'toward' if dz < 0 else 'away from'} the flange; tip-frame targets "
                                        "account for it")}
    for a in getattr(M, "attachments", ()) if M is not None else ():
        if a.status.value != "attached":
            continue
        item = {"name": a.functional_part, "source": f"attachment {a.revision_id} (tool {a.tool})",
                "r_flange_tip_m": _r(a.r_tip_ee) if a.r_tip_ee is not None else None,
                "envelope_m": _r(a.envelope) if a.envelope is not None else None}
        if a.r_tip_ee is not None and R_bf is not None and p_bf is not None:
            item["p_base_tip_m_now"] = _r(p_bf + R_bf @ np.asarray(a.r_tip_ee))
        parts.append(item)
    yaw = math.degrees(math.atan2(R_ft[1, 0], R_ft[0, 0]))
    cams = {}
    depth = set(depth_cameras)
    for name, cam in sorted((view.cameras or {}).items()):
        intr = cam.get("intrinsics") or {}
        c = {"depth": name in depth,
             "K_px": [_r(intr[k], 1) for k in ("width", "height", "fx", "fy", "cx", "cy") if k in intr]}
        if "R_ee_cam" in cam:
            c.update(role="on the hand, moves with the flange (image_direction's image)",
                     R_flange_cam=_r(np.asarray(decode_value(cam["R_ee_cam"]), float), 3),
                     p_flange_cam_m=_r(np.asarray(decode_value(cam["p_ee_cam"]), float), 3))
        else:
            c.update(role="fixed view of the table",
                     R_base_cam=_r(np.asarray(decode_value(cam["R_base_cam"]), float), 3)
                     if "R_base_cam" in cam else None,
                     p_base_cam_m=_r(np.asarray(decode_value(cam["p_base_cam"]), float), 3)
                     if "p_base_cam" in cam else None)
        cams[name] = c
    out = {
        "frames": FRAME_GLOSSARY,
        "functional_parts": parts,
        "part_names": "exactly as listed (" + ", ".join(p["name"] for p in parts[:3]) + "); other spellings are "
                      "unknown to the queries",
        "fingers": {
            "closing_axis_flange": _r(closing, 4),
            "closing_axis_base_now": _r(R_bf @ closing, 4) if R_bf is not None else None,
            "stroke_m": _r(stroke) if stroke is not None else None,
            "opening_now_m": _r(g) if g is not None else None,
            "fingertip_vs_opening": fingertip,
        },
        "hand_mount": {"tcp_yaw_about_flange_z_deg": _r(yaw, 2), "approach_axis_flange": _r(R_ft[:, 2], 4),
                       "p_flange_tcp_m": _r(p_ft) if p_ft is not None else None,
                       "gripper_model": grip.get("model")},
        "cameras": cams,
        "cameras_note": "K_px [W,H,fx,fy,cx,cy]; wrist: B's mount estimate; fixed views: declared calibration",
    }
    return out


def declared_rig_facts(view, content: Mapping, M=None, *, depth_cameras: Iterable[str] = ()) -> dict:
    """RIG FACTS for the native variant: declared hardware only (the
    configuration C with its declared TCP, the 2F-85 datasheet stroke and
    fingertip, declared camera intrinsics and table-camera calibration); no
    estimated G, R or wrist mount, and no body query is named."""
    from knowbody_jax.body import declared

    R_bf = _tel(content, "R_base_flange", (3, 3))
    p_bf = _tel(content, "p_base_flange", (3,))
    g = content.get("opening")
    g = float(g) if isinstance(g, (int, float)) and math.isfinite(g) else declared.GRIPPER_CLOSED_M
    R_ft = np.asarray(view.R_ee_tcp, float)
    C = view.meta.body.C.data if getattr(view.meta, "body", None) is not None else {}
    tcp = C.get("tcp") or {}
    from knowbody_jax.body.codec import decode_value

    p_ft = (np.asarray(decode_value(tcp["p_ee_tcp"]), float) if "p_ee_tcp" in tcp
            else R_ft @ np.array([0.0, 0.0, declared.TCP_FROM_FLANGE_M]))
    tip = lambda o: declared.fingertip_from_tcp(R_ft, p_ft, o)  # noqa: E731
    closing = R_ft @ np.asarray(declared.FINGER_CLOSING_AXIS_TCP, float)
    parts = [{"name": declared.FINGERTIP_PART, "source": "datasheet (declared TCP, 2F-85 fingertip retraction)",
              "r_flange_tip_m_now": _r(tip(g)),
              "p_base_tip_m_now": _r(p_bf + R_bf @ tip(g)) if R_bf is not None and p_bf is not None else None}]
    for a in getattr(M, "attachments", ()) if M is not None else ():
        if a.status.value == "attached":
            parts.append({"name": a.functional_part, "source": f"attachment {a.revision_id} (tool {a.tool})",
                          "r_flange_tip_m": _r(a.r_tip_ee) if a.r_tip_ee is not None else None})
    depth = set(depth_cameras)
    cams = {"wrist": {"role": "on the hand, moves with the flange (mount: not declared)", "depth": "wrist" in depth,
                      "K_px": [_r(v, 1) for v in _intrinsics_list("wrist", *declared.WRIST_MODE)]}}
    for name in declared.TABLE_CAMERAS:
        R_bc, p_bc = declared.table_camera_extrinsics(name)
        cams[name] = {"role": "fixed view of the table (declared calibration)", "depth": name in depth,
                      "R_base_cam": _r(np.asarray(R_bc, float), 3), "p_base_cam_m": _r(np.asarray(p_bc, float), 3)}
    return {
        "frames": FRAME_GLOSSARY,
        "functional_parts": parts,
        "fingers": {"closing_axis_flange": _r(closing, 4),
                    "closing_axis_base_now": _r(R_bf @ closing, 4) if R_bf is not None else None,
                    "stroke_m": [declared.GRIPPER_CLOSED_M, declared.GRIPPER_STROKE_M], "opening_now_m": _r(g),
                    "fingertip_vs_opening": {"closed": _r(tip(declared.GRIPPER_CLOSED_M)),
                                             "open": _r(tip(declared.GRIPPER_STROKE_M))}},
        "hand_mount": {"tcp_yaw_about_flange_z_deg": _r(math.degrees(math.atan2(R_ft[1, 0], R_ft[0, 0])), 2),
                       "p_flange_tcp_m": _r(p_ft), "gripper_model": declared.GRIPPER_MODEL},
        "cameras": cams,
        "cameras_note": "K_px [W,H,fx,fy,cx,cy], declared; camera frames: OpenCV (x right, y down, z forward)",
    }


def _intrinsics_list(camera: str, width: int, height: int) -> list:
    from knowbody_jax.body import declared

    k = declared.pinhole_intrinsics(camera, width, height)
    return [k.get(n) for n in ("width", "height", "fx", "fy", "cx", "cy")]


def controller_facts(view) -> dict:
    """CONTROLLER FACTS: B's chain limits and what the local controller does."""
    ch = view.chain
    return {
        "controller": "joint position control on a certified path (straight / slerp segments, retimed)",
        "gates": "IK, joint limits, workspace, self-collision, declared scene clearance; a rejected request "
                 "moves nothing",
        "gripper": "an opening acts at its segment's end",
        "q_min_rad": _r(ch.q_min, 3), "q_max_rad": _r(ch.q_max, 3), "v_max_rad_s": _r(ch.v_max, 2),
    }


def scale_facts(view) -> dict:
    """SCALE FACTS: units and the wrist camera's pixel scale."""
    out = {"units": {"length": "m", "angle": "rad", "image": "px (u right, v down, pixel centres at index + 0.5)"}}
    w = (view.cameras or {}).get("wrist") or {}
    intr = w.get("intrinsics") or {}
    if intr.get("fx"):
        fx = float(intr["fx"])
        out["wrist_image_px"] = [intr.get("width"), intr.get("height")]
        out["wrist_m_per_px_at_0.3m"] = _r(0.3 / fx, 5)
    return out


def coverage_facts(view, content: Mapping) -> dict:
    """COVERAGE: the response model's support D (excited subspace, motion
    range, image box, surveyed openings) and the current opening's place."""
    D = dict(view.support or {})
    out = {"excitation_rank": int(view.excitation_rank),
           "image_box_normalized": _r(view.support_box, 3), "motion_range_m": _r(view.motion_range, 3)}
    if "excited_basis_ee" in D:
        from knowbody_jax.body.codec import decode_value

        out["excited_basis_flange"] = _r(np.asarray(decode_value(D["excited_basis_ee"]), float), 3)
    if D.get("fingertip_openings_m") is not None:
        lo, hi = D["fingertip_openings_m"]
        out["surveyed_openings_m"] = _r([lo, hi])
        g = content.get("opening")
        if isinstance(g, (int, float)):
            out["opening_now_in_support"] = bool(lo - 1e-6 <= g <= hi + 1e-6)
    if D.get("max_rotation_deg") is not None:
        out["max_rotation_deg"] = _r(D["max_rotation_deg"], 2)
    out["outside"] = "a query outside D answers unknown: move or observe into the support"
    return out


def body_state(view, content: Mapping, M=None, *, last_execution: Mapping | None = None) -> dict:
    """CURRENT BODY STATE: the observation record's flange and tcp poses,
    opening, joints and their headroom to B's limits, attachments."""
    out: dict[str, Any] = {}
    for k, shape in (("p_base_flange", (3,)), ("R_base_flange", (3, 3)), ("p_base_tcp", (3,))):
        v = _tel(content, k, shape)
        out[k + ("_m" if k.startswith("p") else "")] = None if v is None else _r(v, 4)
    g = content.get("opening")
    out["opening_m"] = _r(g) if isinstance(g, (int, float)) else None
    q = _tel(content, "q", (7,))
    if q is not None:
        qmin, qmax = np.asarray(view.chain.q_min, float), np.asarray(view.chain.q_max, float)
        head = np.minimum(q - qmin, qmax - q)
        out["joint_limit_headroom_rad"] = _r(head, 3)
        out["nearest_limit"] = {"joint": int(np.argmin(head)) + 1, "headroom_rad": _r(head.min(), 3)}
    out["attachments"] = [a.to_json() for a in getattr(M, "attachments", ())] if M is not None else []
    if last_execution:
        out["last_execution"] = dict(last_execution)
    return out


# ------------------------------------------------------------------ staleness
def touched_objects(decision: Any, *, held_before: str | None, held_after: str | None,
                    known: Iterable[str] = ()) -> list[str]:
    """Objects an executed motion touched: what the fingers held before or
    after it, and functional-contract targets naming a known object."""
    out = {h for h in (held_before, held_after) if isinstance(h, str)}
    known = set(known)
    plan = getattr(decision, "plan", None)
    for s in getattr(plan, "segments", ()) or ():
        fc = getattr(s, "functional_contract", None)
        if fc is not None and fc.target_ref in known:
            out.add(fc.target_ref)
    return sorted(out)


# ------------------------------------------------------------------ assembly
def _m_projection(M) -> dict:
    claims = []
    for c in M.claims:
        claims.append({"claim_id": c.claim_id, "subjects": list(c.subject_refs), "relation": c.relation,
                       "value": c.value, "epistemic": c.epistemic_status.value, "origin": c.origin,
                       "status": "stale" if M.is_stale(c.claim_id) else "current",
                       "stale_reason": M.stale_reason(c.claim_id) or None, "source_ids": list(c.source_ids)})
    claims.sort(key=lambda c: c["status"] != "current")
    m = {"t": M.t, "claims": claims[:12],
         "refused_updates": [{"relation": r.update.get("relation") if isinstance(r.update, Mapping) else None,
                              "subjects": r.update.get("subject_refs") if isinstance(r.update, Mapping) else None,
                              "reason": r.reason, "decision_id": r.decision_id} for r in M.refused[-2:]][::-1],
         "attachments": [{"id": a.revision_id, "tool": a.tool, "part": a.functional_part, "status": a.status.value}
                         for a in M.attachments],
         "progress": [p.to_json() for p in M.progress]}
    return {"working_state_M": {k: v for k, v in m.items() if v or k == "claims"}}


def _contradiction_notices(memory: EpisodeMemory, M) -> list[dict]:
    out = [{"counterevidence": c.counter_id, "target": c.target_id, "text": c.description,
            "source_ids": list(c.source_ids)} for c in M.unresolved_counterevidence()]
    out += list(reversed(memory.notices))
    return out


def _mode(memory: EpisodeMemory, budget) -> tuple[str, str]:
    last = memory.decisions[-1] if memory.decisions else None
    if memory.reviews and memory.reviews[-1]["s"] in ("NEEDS_WORK", "BLOCKED") and (
            last is None or memory.reviews[-1].get("round") == last.get("round")):
        r = memory.reviews[-1]
        return "recovery", f"the reviewer said {r['s']} on {r['event']}: {r['r']}"
    if last is not None:
        oc = last.get("outcome") or {}
        if oc.get("status") in ("rejected", "failed"):
            return "recovery", f"the last request was {oc['status']}: {oc.get('reason')}"
        if last.get("status") != "valid":
            return "recovery", f"the last planner call returned no valid decision ({last.get('status')})"
    if budget is not None and budget.stagnant:
        return "recovery", f"no verified progress for {budget.since_progress} interactions"
    return "nominal", ""


def build_planner_inputs(*, contract: TaskContract, observation_id: str, captured_at: str, pin: BodyPin,
                         view, obs_record, M, memory: EpisodeMemory, budget=None, planner=None,
                         images: Sequence[ImageInput] = (), retrieved: Sequence[Any] = (),
                         visibility: Sequence[Mapping] = (), reviews: Sequence[Mapping] | None = None,
                         knowledge: Mapping | None = None, clocks: Mapping | None = None,
                         perception: Sequence[Mapping] = (), continuation: Mapping | None = None,
                         variant: str = "knowbody") -> PlannerInputs:
    """``PlannerInputs`` for one planner call, every block from its source
    (module docstring). ``view``: the pinned ``BodySnapshot``;
    ``obs_record``: the current ``observation`` record of E; ``M``: the
    working state; ``planner``: read for its per-call tool budget
    (``max_tool_calls``, ``max_attempts``, ``max_tool_rounds``);
    ``reviews``: reviewer outputs, newest first (default the memory's);
    ``visibility`` / ``knowledge`` / ``clocks`` / ``perception``: filled by
    other parts of the harness (WAVE2 interface 1)."""
    content = obs_record.content if isinstance(obs_record.content, Mapping) else {}
    blobs = getattr(obs_record, "blobs", {}) or {}
    depth_cams = [k[: -len("_depth")] for k in blobs if k.endswith("_depth")]
    last = memory.decisions[-1] if memory.decisions else None
    limits: dict[str, Any] = {}
    if budget is not None:
        limits = {"reasoning_rounds": budget.limits.get(_res("REASONING_ROUND")),
                  "model_calls": budget.limits.get(_res("MODEL_CALL")),
                  "analysis_calls": budget.limits.get(_res("ANALYSIS_CALL")),
                  "diagnostic_actions": budget.limits.get(_res("DIAGNOSTIC_ACTION")),
                  "stagnation_window_interactions": budget.stagnation_window}
    for key, attr in (("tool_calls_per_planner_call", "max_tool_calls"), ("answers_per_planner_call", "max_attempts"),
                      ("tool_rounds_per_answer", "max_tool_rounds")):
        v = getattr(planner, attr, None)
        if isinstance(v, int):
            limits[key] = v
    limits = {k: v for k, v in limits.items() if v is not None}
    limits["accounting"] = ("each final answer, valid or rejected, costs a reasoning round; each tool call an "
                            "analysis call")
    eff: dict[str, Any] = {}
    if budget is not None:
        rr = _res("REASONING_ROUND")
        eff = {"rounds_used": budget.used[rr], "rounds_remaining": budget.remaining(rr),
               "model_calls_used": budget.used[_res("MODEL_CALL")],
               "analysis_calls_used": budget.used[_res("ANALYSIS_CALL")],
               "interactions_since_progress": budget.since_progress}
    if last is not None:
        eff["tool_calls_last_call"] = last.get("n_tool_calls", 0)
    eff["target"] = ("reach the next verified milestone in as few rounds as the evidence allows; query a relation "
                     "only when it decides the next motion")
    recent = list(reversed(memory.decisions))  # the newest in full, older ones compact (full records in E)
    causal = [_m_projection(M)] + [_older(e) if j else e for j, e in enumerate(recent)]
    mode, why = _mode(memory, budget)
    return PlannerInputs(
        task=contract, observation_id=observation_id, captured_at=captured_at, pin=pin, images=tuple(images),
        scene={"observation_record": obs_record.record_id, "depth_cameras": sorted(depth_cams),
               "measured_state": "CURRENT BODY STATE (from this observation record)"},
        body_state=body_state(view, content, M, last_execution=(last or {}).get("outcome")),
        direction_memory=list(reversed(memory.directions)),
        rig_facts=(declared_rig_facts if variant == "native" else embodiment_facts)(view, content, M,
                                                                                   depth_cameras=depth_cams),
        controller_facts=controller_facts(view), scale_facts=scale_facts(view), runtime_limits=limits,
        coverage=coverage_facts(view, content) if variant != "native" else {}, retrieved_evidence=list(retrieved), causal_memory=causal,
        contradictions=_contradiction_notices(memory, M), efficiency=eff, mode=mode, mode_reason=why,
        remaining=_remaining(budget),
        continuation=dict(continuation) if continuation is not None else memory.continuation,
        visibility=tuple(visibility), reviews=tuple(memory.reviews_newest_first() if reviews is None else reviews),
        knowledge=dict(knowledge or {}), clocks=dict(clocks or {}), perception=tuple(perception), variant=variant)


def _older(entry: Mapping) -> dict:
    """An older decision's projection: its tool results as tool: status only."""
    e = dict(entry)
    if e.get("tool_results"):
        e["tool_results"] = [f"{t.get('tool')}: {t.get('status')}" for t in e["tool_results"]]
    if (e.get("outcome") or {}).get("status") == "executed":  # what was achieved is in the later state
        e.pop("requested", None)
    return e


def _remaining(budget) -> dict:
    """Remaining accounting (limited resources only) and the clocks."""
    if budget is None:
        return {}
    sm = budget.summary()
    out = {r: {"used": sm["used"][r], "remaining": sm["remaining"][r]} for r in sm["remaining"]
           if sm["remaining"][r] is not None}
    out["clocks"] = sm["clocks"]
    out["since_progress"] = sm["since_progress"]
    return out


def _res(name: str):
    from knowbody_jax.harness.clocks import Resource

    return Resource[name]
