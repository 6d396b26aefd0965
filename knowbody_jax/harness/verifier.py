"""The reviewer: a separate context that judges milestones from sensed evidence.

Paper: the online loop (alg:online) and the context table's reviewer
output v = (s, o, q, I, r, m, I_resolved): after a milestone the harness
asks a reviewer, in a context separate from the planner's, for a scoped
verdict; completion is checked after a ``done`` decision. ``s`` is PASS /
NEEDS_WORK / BLOCKED, ``o`` the observation the verdict is about, ``q``
its scope, ``I`` the evidence cited, ``r`` the reason, ``m`` the unmet
requirements (PASS requires m == []), ``I_resolved`` the earlier
objections this review resolves.

``ScriptedVerifier`` sees what a VLM reviewer would: a sensing-only view of
the robot (``perception.SensingRobot``: telemetry and fresh RGB-D views,
never the simulator's privileged state) and the task contract. For every
``verify`` it takes a fresh observation, runs ``harness.perception`` on it
and decides from the estimates (with their errors) and telemetry:

- PASS needs affirmative current evidence for every requirement; an
  estimate that is unknown (not seen, occluded) or too uncertain to decide
  gives NEEDS_WORK ("unclear"), never a pass;
- BLOCKED: the object is seen off the table or out of reach (no admissible
  motion recovers it), or the reviewer has no way to assess the event
  (e.g. no digit to read);
- a NEEDS_WORK raises an objection ``{"id", "text", "source_ids"}`` on its
  requirement key (e.g. ``grasp:duck``); objections stay open until a
  later review of the same key passes (then listed in ``I_resolved``).
  Completion needs a PASS with no open objections: open ones are unmet
  requirements of the completion review.

Events: ``grasp`` (the object is seen at the fingertips and the fingers
stopped short of closed; with ``grasp_requires_lift`` it must also have
risen), ``milestone:lift`` (held and risen ``lift_min_m`` above where it
rested: its estimate moved up with the gripper), ``release`` (fingers open,
the object seen away from the fingertips and resting low), ``contact``
(marker: new ink pixels on the paper; other tasks: the object seen moved
``contact_move_m`` since the previous contact check), ``stroke`` /
``ink`` (``min_new_ink`` new ink pixels), ``write`` (the ink trace's extent
on the paper fits the declared digit's), ``pour`` / ``poured`` (sensed
water in the target >= the task's fraction of the declared amount),
``stagnation`` (the sensed progress measure improved), ``completion``
(the task's success criteria from the estimates).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from knowbody_jax.body import declared
from knowbody_jax.harness.perception import Percept, SensingRobot, perceive
from knowbody_jax.harness.task_contracts import OBJECT_APPEARANCE, TASK_STATE_APPEARANCE
from knowbody_jax.wire import jsonable

__all__ = ["Verdict", "Review", "Verification", "ScriptedVerifier", "EVENTS"]

EVENTS = ("grasp", "release", "milestone:<name>", "stagnation", "completion")
TABLE_X = (-0.20, 1.10)
TABLE_Y = (-0.70, 0.70)
#: FR3 reach (m) with the tool pointing down (horizontal distance from the base).
REACH_M = 0.80
#: Relative error of two estimates of nearby objects from the same views (m):
#: their shared camera biases cancel (used for "inside" / "over" decisions).
RELATIVE_ERROR_M = 0.01
POUR_FRACTION = 0.5
INK_NEW_M = 0.002  # an ink point this far from every ink point seen before is new ink (m)
_MANIPULATED = {"duck_box": "duck", "push_apple": "apple", "marker_write": "marker", "pour": "bottle_src"}
_GOAL = {"duck_box": "paper_box", "push_apple": "paper_region", "marker_write": "paper", "pour": "bottle_dst"}


class Verdict(str, enum.Enum):
    PASS = "PASS"
    NEEDS_WORK = "NEEDS_WORK"
    BLOCKED = "BLOCKED"

    def __str__(self) -> str:
        return self.value


#: The reviewer verdicts s of v.
REVIEW_STATUSES = ("PASS", "NEEDS_WORK", "BLOCKED")


@dataclasses.dataclass(frozen=True)
class Review:
    """Reviewer output v = (s, o, q, I, r, m, I_resolved) (module docstring)
    plus the ``objections`` it raises and the checked quantities
    (``details``; ``privileged`` is always False)."""

    s: str
    o: str
    q: str
    I: tuple[str, ...] = ()  # noqa: E741 (the paper's name)
    r: str = ""
    m: tuple[str, ...] = ()
    I_resolved: tuple[str, ...] = ()
    objections: tuple[Mapping[str, Any], ...] = ()
    details: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    #: who judged: "scripted_from_sensing" (this module) or "model_assessed" (a VLM reviewer)
    assessment: str = "scripted_from_sensing"

    def __post_init__(self):
        if self.s not in REVIEW_STATUSES:
            raise ValueError(f"review status must be PASS, NEEDS_WORK or BLOCKED, got {self.s!r}")
        if self.s == "PASS" and self.m:
            raise ValueError("a PASS review has unmet requirements: " + "; ".join(self.m))
        for f in ("I", "m", "I_resolved", "objections"):
            object.__setattr__(self, f, tuple(getattr(self, f)))

    # compatibility names (wave-1 ``Verification``)
    @property
    def verdict(self) -> Verdict:
        return Verdict(self.s)

    @property
    def scope(self) -> str:
        return self.q

    @property
    def reason(self) -> str:
        return self.r

    @property
    def passed(self) -> bool:
        return self.s == "PASS"

    def to_json(self) -> dict:
        return {"s": self.s, "o": self.o, "q": self.q, "I": list(self.I), "r": self.r, "m": list(self.m),
                "I_resolved": list(self.I_resolved), "objections": [dict(x) for x in self.objections],
                "verdict": self.s, "scope": self.q, "reason": self.r, "details": jsonable(dict(self.details)),
                "assessment": self.assessment}


Verification = Review


def _digit_from_text(text: str) -> str | None:
    m = re.search(r"digit is '?(\w)", text or "") or re.search(r"digit\s+(\d)", text or "")
    return m.group(1) if m else None


class ScriptedVerifier:
    """Reviews from sensed evidence (module docstring).

    ``robot``: any robot; only its sensing view (``SensingRobot``) is kept.
    ``task``: the task name (default: from ``robot.name`` "backend:task");
    ``contract``: the ``TaskContract`` (the digit of the writing task is read
    from its text; ``digit`` overrides). Thresholds: ``lift_min_m``,
    ``contact_move_m``, ``min_new_ink`` (ink pixels), ``reach_m``,
    ``off_table_m``.
    """

    name = "scripted"
    STATE_VERSION = 3  # 3: ink_seen

    def __init__(self, robot, *, task: str | None = None, contract=None, digit: str | None = None,
                 lift_min_m: float = 0.015, reach_m: float = REACH_M, off_table_m: float = 0.05,
                 grasp_requires_lift: bool = False, min_new_ink: int = 3, contact_move_m: float = 0.01):
        self.robot = robot if isinstance(robot, SensingRobot) else SensingRobot(robot)
        name = str(getattr(self.robot, "name", ""))
        self.task = task or (contract.task_id if contract is not None else name.split(":", 1)[-1])
        self.digit = digit or (_digit_from_text(contract.task) if contract is not None else None)
        self.grasp_requires_lift = bool(grasp_requires_lift)
        self.lift_min_m = float(lift_min_m)
        self.reach_m = float(reach_m)
        self.off_table_m = float(off_table_m)
        self.min_new_ink = int(min_new_ink)
        self.contact_move_m = float(contact_move_m)
        self.object = _MANIPULATED.get(self.task)
        self._n = 0
        self._last: Percept | None = None
        self._objections: dict[str, dict] = {}  # requirement key -> open objection
        self._n_obj = 0
        self._rest_z: dict[str, float] = {}
        self._contact_ref: dict[str, list[float]] = {}
        self._ink_ref = 0
        self._progress_ref: float | None = None
        p = self._observe()
        for k, e in p.estimates.items():
            if e.known:
                self._rest_z[k] = float(e.p_base[2])
                if k == self.object:  # the first contact check compares with where it was seen at the start
                    self._contact_ref[k] = [float(x) for x in e.p_base]
        self._ink_ref = int(p.state.get("ink_px") or 0)
        self._ink_seen = np.zeros((0, 2))  # every ink point seen so far (base xy, m): the union over the checks
        self._see_ink(p)
        self._progress_ref = self._progress(p)

    # -------------------------------------------------------------- resume
    def state_dict(self) -> dict:
        """JSON-able references (resting heights, contact reference, ink and
        progress at the last checks, open objections, counters)."""
        return {"verifier": type(self).__name__, "version": self.STATE_VERSION, "task": self.task,
                "n": self._n, "n_obj": self._n_obj, "rest_z": dict(self._rest_z),
                "contact_ref": {k: list(v) for k, v in self._contact_ref.items()}, "ink_ref": int(self._ink_ref),
                "ink_seen": self._ink_seen.tolist(),
                "progress_ref": self._progress_ref, "objections": {k: dict(v) for k, v in self._objections.items()}}

    def load_state_dict(self, d) -> None:
        """Restore ``state_dict()``; another verifier, version or task raises
        ``ValueError`` (nothing is changed then)."""
        want = {"verifier": type(self).__name__, "version": self.STATE_VERSION, "task": self.task}
        bad = [f"{k} {d.get(k)!r} (expected {v!r})" for k, v in want.items() if d.get(k) != v]
        if bad:
            raise ValueError("verifier state does not fit: " + "; ".join(bad))
        self._n, self._n_obj = int(d["n"]), int(d["n_obj"])
        self._rest_z = {str(k): float(v) for k, v in d["rest_z"].items()}
        self._contact_ref = {str(k): [float(x) for x in v] for k, v in d["contact_ref"].items()}
        self._ink_ref = int(d["ink_ref"])
        self._ink_seen = np.asarray(d["ink_seen"], float).reshape(-1, 2)
        self._progress_ref = None if d["progress_ref"] is None else float(d["progress_ref"])
        self._objections = {str(k): dict(v) for k, v in d["objections"].items()}

    @property
    def open_objections(self) -> list[dict]:
        return [dict(v) for v in self._objections.values()]

    # -------------------------------------------------------------- public
    def verify(self, event: str, *, scope: str | None = None, evidence_ids: Sequence[str] = ()) -> Review:
        """Review ``event`` (see ``EVENTS``) within ``scope`` from a fresh
        observation; never raises (a broken check is NEEDS_WORK)."""
        try:
            p = self._observe()
        except Exception as exc:
            return Review("BLOCKED", "", str(scope or event), tuple(evidence_ids),
                          f"no observation could be taken: {type(exc).__name__}: {exc}"[:500],
                          ("a fresh observation",))
        try:
            return self._review(event, scope, p, tuple(evidence_ids))
        except Exception as exc:  # a broken check is not a pass
            return Review("NEEDS_WORK", p.observation_id, str(scope or event), (p.observation_id,),
                          f"reviewer error: {type(exc).__name__}: {exc}"[:500], ("a working check",))

    # ------------------------------------------------------------ helpers
    def _observe(self) -> Percept:
        self._n += 1
        obs = self.robot.observe()
        p = perceive(obs, self.task, f"review.o{self._n:03d}", prev=self._last)
        self._last = p
        return p

    def _tip(self, p: Percept) -> np.ndarray | None:
        tel = self.robot.telemetry()
        R, pf = tel.get("R_t"), tel.get("p_t")
        if R is None or pf is None:
            return None
        back = declared.FINGERTIP_RETRACTION_M * float(np.clip(tel.get("opening", 0.0), 0.0,
                                                                declared.GRIPPER_STROKE_M)) / declared.GRIPPER_STROKE_M
        return np.asarray(pf, float) + np.asarray(R, float) @ np.array([0.0, 0.0, declared.TCP_FROM_FLANGE_M - back])

    def _size(self, obj: str) -> float:
        return 0.5 * float(OBJECT_APPEARANCE[self.task][obj]["max_extent_m"])

    def _finish(self, key: str, status: str, p: Percept, q: str, cited: Sequence[str], r: str,
                m: Sequence[str], details: Mapping) -> Review:
        """Objection bookkeeping: a PASS resolves the key's open objection, a
        NEEDS_WORK opens (or keeps) one."""
        resolved: tuple[str, ...] = ()
        raised: tuple[dict, ...] = ()
        if status == "PASS" and key in self._objections:
            resolved = (self._objections.pop(key)["id"],)
        elif status == "NEEDS_WORK" and key:
            if key not in self._objections:
                self._n_obj += 1
                self._objections[key] = {"id": f"objection-{self._n_obj:03d}", "text": f"{q}: {r}"[:500],
                                         "source_ids": [p.observation_id], "key": key}
                raised = (dict(self._objections[key]),)
        det = dict(details) | {"privileged": False, "perception": p.items(),
                               "open_objections": [v["id"] for v in self._objections.values()]}
        return Review(status, p.observation_id, q, tuple(dict.fromkeys([p.observation_id, *cited])), r[:2000],
                      tuple(m), resolved, raised, det)

    def _blocked(self, p: Percept, obj: str | None) -> str | None:
        e = None if obj is None else p.estimates.get(obj)
        if e is None or not e.known:
            return None
        x, y, z = (float(v) for v in e.p_base)
        if z < -self.off_table_m or not (TABLE_X[0] <= x <= TABLE_X[1] and TABLE_Y[0] <= y <= TABLE_Y[1]):
            return f"the {obj} is seen off the table (at {np.round(e.p_base, 3).tolist()} m)"
        if math.hypot(x, y) > self.reach_m:
            return f"the {obj} is seen out of reach ({math.hypot(x, y):.3f} m from the base > {self.reach_m:.2f} m)"
        return None

    # --------------------------------------------------------------- events
    def _review(self, event: str, scope: str | None, p: Percept, cited: tuple[str, ...]) -> Review:
        obj = scope if (isinstance(scope, str) and scope in OBJECT_APPEARANCE.get(self.task, {})) else self.object
        q = scope if isinstance(scope, str) and scope else (f"{event}:{obj}" if obj else str(event))
        if not isinstance(event, str) or not event:
            return self._finish("", "NEEDS_WORK", p, q, cited, f"unknown event {event!r}", ("a known event",), {})
        if event != "completion":
            why = self._blocked(p, obj)
            if why:
                return self._finish("", "BLOCKED", p, q, cited, why, ("the object within reach on the table",), {})
        name = event.split(":", 1)[1].strip().lower() if event.startswith("milestone:") else event
        if name in ("grasp", "grasped"):
            return self._grasp(p, q, cited, obj, self.grasp_requires_lift)
        if name in ("lift", "lifted"):
            return self._grasp(p, q, cited, obj, True)
        if name in ("place", "placed") and self.task == "push_apple":  # nothing is held: placed = over the goal
            return self._completion(p, q, cited, key=f"placed:{obj}", final=False)
        if name in ("release", "released", "place", "placed"):
            return self._release(p, q, cited, obj)
        if name in ("completion", "success", "done"):
            return self._completion(p, q, cited)
        if name == "stagnation":
            return self._stagnation(p, q, cited)
        if self.task == "marker_write" and name in ("contact", "stroke", "ink", "inked"):
            return self._new_ink(p, q, cited, 1 if name == "contact" else self.min_new_ink)
        if self.task == "marker_write" and name in ("write", "written", "digit"):
            return self._write(p, q, cited, key=f"write:{self.task}")
        if self.task == "pour" and name in ("pour", "poured", "pouring"):
            return self._poured(p, q, cited, key=f"pour:{self.task}")
        if name == "contact" and obj is not None:
            return self._contact(p, q, cited, obj)
        return self._finish("", "BLOCKED", p, q, cited, f"no sensed check for milestone {name!r} in task {self.task!r}",
                            (f"a way to assess {name!r}",), {"checked": False})

    def _grasp(self, p: Percept, q: str, cited, obj: str | None, need_lift: bool) -> Review:
        key = f"{'lift' if need_lift else 'grasp'}:{obj}"
        if obj is None:
            return self._finish("", "BLOCKED", p, q, cited, "no object to grasp in this task", ("an object",), {})
        e = p.estimates.get(obj)
        opening = float(p.telemetry.get("opening_m", math.nan))
        tip = self._tip(p)
        if e is None or not e.known or tip is None:
            return self._finish(key, "NEEDS_WORK", p, q, cited, f"unclear: the {obj} is not seen now "
                                f"({e.reason if e is not None else 'no estimate'})", (f"the {obj} seen",), {})
        d = float(np.linalg.norm(e.p_base - tip))
        near = d <= self._size(obj) + float(e.error_m)
        closed_on_something = math.isfinite(opening) and 0.004 < opening < declared.GRIPPER_STROKE_M - 0.01
        rise = float(e.p_base[2]) - self._rest_z.get(obj, float(e.p_base[2]))
        details = {"object": obj, "object_to_tip_m": d, "near_tip": near, "opening_m": opening,
                   "fingers_stopped_short": closed_on_something, "rise_m": rise, "error_m": e.error_m}
        m = []
        if not near:
            m.append(f"the {obj} at the fingertips (seen {d * 1e3:.0f} mm away)")
        if not closed_on_something:
            m.append("fingers stopped on the object (opening "
                     + ("closed" if opening <= 0.004 else f"{opening * 1e3:.0f} mm") + ")")
        if need_lift and rise < self.lift_min_m:
            m.append(f"the {obj} lifted with the gripper (rose {rise * 1e3:.0f} mm < {self.lift_min_m * 1e3:.0f} mm)")
        if m:
            return self._finish(key, "NEEDS_WORK", p, q, cited, "not held: " + "; ".join(m), m, details)
        return self._finish(key, "PASS", p, q, cited, f"the {obj} is seen at the fingertips ({d * 1e3:.0f} mm), the "
                            f"fingers stopped at {opening * 1e3:.0f} mm" + (f", risen {rise * 1e3:.0f} mm"
                                                                            if need_lift else ""), [], details)

    def _resting(self, obj: str, e) -> bool:
        app = OBJECT_APPEARANCE[self.task][obj]
        rest = self._rest_z.get(obj)
        return rest is None or float(e.p_base[2]) <= rest + 0.08 + (0.0 if app["shape"] != "sphere" else 0.0)

    def _release(self, p: Percept, q: str, cited, obj: str | None) -> Review:
        key = f"release:{obj}"
        if obj is None:
            return self._finish("", "BLOCKED", p, q, cited, "no object in this task", ("an object",), {})
        e = p.estimates.get(obj)
        opening = float(p.telemetry.get("opening_m", math.nan))
        tip = self._tip(p)
        if e is None or not e.known or tip is None:
            return self._finish(key, "NEEDS_WORK", p, q, cited, f"unclear: the {obj} is not seen now",
                                (f"the {obj} seen",), {})
        d = float(np.linalg.norm(e.p_base - tip))
        m = []
        if not (math.isfinite(opening) and opening >= 0.5 * declared.GRIPPER_STROKE_M):
            m.append(f"fingers open (opening {opening * 1e3:.0f} mm)")
        if d <= self._size(obj) * 0.6:
            m.append(f"the {obj} away from the fingertips (seen {d * 1e3:.0f} mm)")
        details = {"object": obj, "object_to_tip_m": d, "opening_m": opening}
        if m:
            return self._finish(key, "NEEDS_WORK", p, q, cited, "not released: " + "; ".join(m), m, details)
        return self._finish(key, "PASS", p, q, cited, f"fingers open, the {obj} seen {d * 1e3:.0f} mm from the "
                            "fingertips", [], details)

    def _contact(self, p: Percept, q: str, cited, obj: str) -> Review:
        key = f"contact:{obj}"
        e = p.estimates.get(obj)
        if e is None or not e.known:
            return self._finish(key, "NEEDS_WORK", p, q, cited, f"unclear: the {obj} is not seen now",
                                (f"the {obj} seen",), {})
        ref = self._contact_ref.get(obj)
        moved = float(np.linalg.norm(e.p_base[:2] - np.asarray(ref[:2], float))) if ref is not None else 0.0
        self._contact_ref[obj] = [float(x) for x in e.p_base]
        details = {"object": obj, "moved_since_last_check_m": moved, "contact_move_m": self.contact_move_m}
        if moved >= self.contact_move_m:
            return self._finish(key, "PASS", p, q, cited, f"the {obj} is seen moved {moved * 1e3:.0f} mm since the "
                                "last check", [], details)
        m = [f"the {obj} moved by the contact (seen {moved * 1e3:.1f} mm < {self.contact_move_m * 1e3:.0f} mm)"]
        return self._finish(key, "NEEDS_WORK", p, q, cited, "no contact effect seen: " + m[0], m, details)

    def _new_ink(self, p: Percept, q: str, cited, need: int) -> Review:
        n = p.state.get("ink_px")
        if n is None:
            return self._finish("ink", "NEEDS_WORK", p, q, cited, f"unclear: {p.state.get('ink_reason')}",
                                ("the paper seen in the top view",), {})
        new_pts = self._see_ink(p)
        new, self._ink_ref = (int(n) - self._ink_ref if new_pts is None else new_pts), int(n)
        d = {"ink_px": int(n), "new_ink_px": new, "min_new_ink": need}
        if new >= need:
            return self._finish("ink", "PASS", p, q, cited, f"{new} new ink pixels on the paper ({n} in all)", [], d)
        m = [f"at least {need} new ink pixels on the paper (seen {new})"]
        return self._finish("ink", "NEEDS_WORK", p, q, cited, m[0], m, d)

    def _see_ink(self, p: Percept) -> int | None:
        """Ink points of this observation (``ink_points_base``) farther than
        ``INK_NEW_M`` from every ink point seen before, added to the seen set
        (None: no ink points sensed). New ink is ink not seen before: the
        hand over the paper hides part of the trace from the wrist view, so
        a drop of the seen count is occlusion, not ink removed."""
        pts = p.state.get("ink_points_base")
        if pts is None:
            return None
        P = np.asarray(pts, float).reshape(-1, 2)
        if len(self._ink_seen) and len(P):
            d2 = np.min(np.sum((P[:, None, :] - self._ink_seen[None, :, :]) ** 2, axis=-1), axis=1)
            P = P[d2 > INK_NEW_M ** 2]
        if len(P):
            self._ink_seen = np.concatenate([self._ink_seen, P])
        return int(len(P))

    def _write(self, p: Percept, q: str, cited, key: str) -> Review:
        if self.digit is None:
            return self._finish("", "BLOCKED", p, q, cited, "no digit to assess (no task contract text)",
                                ("the requested digit",), {})
        ext, n = p.state.get("ink_extent_m"), p.state.get("ink_px")
        if ext is None or n is None:
            return self._finish(key, "NEEDS_WORK", p, q, cited, f"unclear: no ink trace seen on the paper "
                                f"({p.state.get('ink_reason')})", ("an ink trace seen on the paper",), {})
        self._ink_ref = int(n)
        self._see_ink(p)
        H = float(TASK_STATE_APPEARANCE["marker_write"]["ink"]["digit_height_m"])
        width, height = sorted(ext)  # paper-frame extents (the digit's up axis is the longer one)
        m = []
        if height < 0.5 * H:
            m.append(f"a trace about the digit's height ({height * 1e3:.0f} mm < {0.5 * H * 1e3:.0f} mm)")
        if self.digit == "1" and width > 0.5 * height:
            m.append(f"a narrow trace for '1' (width {width * 1e3:.0f} mm > half its height)")
        if self.digit == "7" and width < 0.3 * height:
            m.append(f"a top bar for '7' (width {width * 1e3:.0f} mm < 0.3 x its height)")
        d = {"ink_px": int(n), "extent_m": [width, height], "digit": self.digit}
        if m:
            return self._finish(key, "NEEDS_WORK", p, q, cited, f"the trace does not read as {self.digit!r}: "
                                + "; ".join(m), m, d)
        return self._finish(key, "PASS", p, q, cited, f"the trace's extent ({width * 1e3:.0f} x {height * 1e3:.0f} mm) "
                            f"fits {self.digit!r}", [], d)

    def _poured(self, p: Percept, q: str, cited, key: str) -> Review:
        n, tot = p.state.get("water_in_target"), p.state.get("water_n")
        if n is None or not tot:
            return self._finish(key, "NEEDS_WORK", p, q, cited, "unclear: the target bottle is not seen",
                                ("the target bottle seen",), {})
        need = POUR_FRACTION * tot
        d = {"water_in_target_sensed": n, "water_n": tot, "required": need}
        if n >= need:
            return self._finish(key, "PASS", p, q, cited, f"about {n} of {tot} water spheres seen in the target", [], d)
        m = [f"at least {need:.0f} of {tot} water spheres seen in the target (seen about {n})"]
        return self._finish(key, "NEEDS_WORK", p, q, cited, m[0], m, d)

    def _progress(self, p: Percept) -> float | None:
        t = self.task
        if t == "marker_write":
            n = p.state.get("ink_px")
            return None if n is None else -float(n)
        if t == "pour":
            n = p.state.get("water_in_target")
            return None if n is None else -float(n)
        obj, goal = _MANIPULATED.get(t), _GOAL.get(t)
        a, g = p.estimates.get(obj), p.estimates.get(goal)
        if a is None or g is None or not (a.known and g.known):
            return None
        return float(np.linalg.norm((a.p_base - g.p_base)[:2]))

    def _stagnation(self, p: Percept, q: str, cited) -> Review:
        now, ref = self._progress(p), self._progress_ref
        if now is None or ref is None:
            self._progress_ref = now if now is not None else ref
            return self._finish("", "NEEDS_WORK", p, q, cited, "unclear: the progress measure is not sensed now",
                                ("a sensed progress measure",), {})
        gain = ref - now
        thr = 5.0 if self.task in ("marker_write",) else (1.0 if self.task == "pour" else 0.01)
        self._progress_ref = now
        d = {"progress_before": ref, "progress_now": now, "improvement": gain, "threshold": thr}
        if gain >= thr:
            return self._finish("", "PASS", p, q, cited, f"progress: improved by {gain:.4g}", [], d)
        return self._finish("", "NEEDS_WORK", p, q, cited, f"stagnating: improved by {gain:.4g} < {thr:.4g}",
                            [f"progress of at least {thr:.4g}"], d)

    def _completion(self, p: Percept, q: str, cited, *, key: str | None = None, final: bool = True) -> Review:
        """The task's success criteria from the estimates; ``final``: the
        episode's completion review (open objections are unmet requirements;
        those about the final state - release, placement, ink, write, pour -
        are re-checked here and resolved by a PASS)."""
        key = key or f"completion:{self.task}"
        t = self.task
        obj, goal = _MANIPULATED.get(t), _GOAL.get(t)
        m: list[str] = []
        d: dict[str, Any] = {}
        if t == "marker_write":
            rv = self._write(p, q, cited, key="write:" + t)
            m += list(rv.m)
            d.update(rv.details)
        elif t == "pour":
            rv = self._poured(p, q, cited, key="pour:" + t)
            m += list(rv.m)
            d.update(rv.details)
        else:
            a, g = p.estimates.get(obj), p.estimates.get(goal)
            if a is None or g is None or not (a.known and g.known):
                miss = [n for n, e in ((obj, a), (goal, g)) if e is None or not e.known]
                m.append(f"unclear: {', '.join(miss)} not seen")
            else:
                sc = OBJECT_APPEARANCE[t][goal]
                yaw = g.yaw or 0.0
                c, s = math.cos(yaw), math.sin(yaw)
                loc = np.array([[c, s], [-s, c]]) @ (a.p_base[:2] - g.p_base[:2])
                if t == "duck_box":
                    half = np.asarray(sc["geometry"]["inner_half_size"][:2], float)
                    body_r = OBJECT_APPEARANCE[t][obj]["geometry"]["body_radius"]
                    inside = bool(np.all(np.abs(loc) <= half - RELATIVE_ERROR_M))
                    low = float(a.p_base[2]) <= float(sc["geometry"]["inner_centre_z"]) + 0.035 + body_r
                    d.update(local_xy_m=loc.tolist(), inside=inside, low=low)
                    if not inside:
                        m.append(f"the duck inside the box (seen at {np.round(loc * 1e3).tolist()} mm from its centre, "
                                 f"inner half {half[0] * 1e3:.0f} mm less {RELATIVE_ERROR_M * 1e3:.0f} mm)")
                    if not low:
                        m.append(f"the duck resting in the box (seen {a.p_base[2] * 1e3:.0f} mm high)")
                else:  # push_apple
                    half = np.asarray(sc["half_size_m"], float)
                    over = bool(np.all(np.abs(loc) <= half - RELATIVE_ERROR_M))
                    r = OBJECT_APPEARANCE[t][obj]["radius_m"]
                    on_table = float(a.p_base[2]) <= r + 0.015
                    d.update(local_xy_m=loc.tolist(), over_paper=over, on_table=on_table)
                    if not over:
                        m.append(f"the apple over the paper (seen at {np.round(loc * 1e3).tolist()} mm from its "
                                 "centre)")
                    if not on_table:
                        m.append(f"the apple resting on the table (centre seen {a.p_base[2] * 1e3:.0f} mm high)")
            tip = self._tip(p)
            if a is not None and a.known and tip is not None and t == "duck_box":
                dist = float(np.linalg.norm(a.p_base - tip))
                opening = float(p.telemetry.get("opening_m", math.nan))
                if dist <= 0.6 * self._size(obj) and opening < 0.5 * declared.GRIPPER_STROKE_M:
                    m.append("the gripper no longer holding the duck")
        final_state = ("completion", "release:", "placed:", "ink", "write:", "pour:")
        others = [v for k, v in self._objections.items() if final and not k.startswith(final_state)]
        m_final = list(m) + [f"open objection {v['id']}: {v['text']}" for v in others]
        status = "PASS" if not m_final else "NEEDS_WORK"
        if m and self._blocked(p, obj):
            status = "BLOCKED"
        reason = ("the success criteria are seen to hold" + (" and no objection is open" if final else "")
                  if status == "PASS" else "; ".join(m_final))
        rv = self._finish(key, status, p, q, cited, reason, m_final, d)
        if status == "PASS" and final:  # the final state is seen: objections about it are resolved
            done = tuple(self._objections.pop(k)["id"] for k in list(self._objections) if k.startswith(final_state))
            rv = dataclasses.replace(rv, I_resolved=tuple(rv.I_resolved) + done)
        return rv
