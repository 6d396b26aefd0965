"""Writing skill: grasp the marker from its holder and write the target digit.

Task (c) of the paper's real-robot evaluation ("grasp a marker and write a
digit", reasoning-round limit 80). The skill is the task half of the
scripted planner (``skills.base``): it reads the sensed
poses (marker, holder, paper and the target digit), the previous round's
execution outcome and verdict, and two sensed values, and emits one
``Round`` per planner decision.

Sensed scene (``perception.skill_scene``) plus the target digit
    ``objects.marker.p`` / ``top`` (m, base frame), ``objects.paper.p``,
    ``top_z``, ``digit_right``, ``digit_up``, ``half_size``; the digit as
    ``scene["digit"]`` (the harness parses it from the task contract's
    text) or, failing that, parsed from ``scene["description"]``. The skill never reads the
    marker tip's true position: where the tip meets the paper it finds by
    contact (ink), as a real planner must.

Sensed input (``Feedback.sensed``)
    ``held``: bool, the marker is between both finger pads;
    ``ink_points``: int, ink points on the paper so far (the wrist view's
    visible trace; in simulation ``len(InkTracker.points)``). Without
    ``ink_points`` the ``contact`` / ``stroke`` verdicts decide alone.

Milestones (the verifier's "PASS" / "NEEDS_WORK" / "BLOCKED")
    ``grasp``: the pads closed on the marker; ``lift``: marker held and its
    tip above the holder; ``contact``: new ink after a descent toward the
    paper (a probe step or the knowledge descent); ``stroke``: the chunk of
    strokes left ink along its path; ``write``: the trace reads as the
    target digit (after the final lift).

Phases: approach -> grasp (descend, close) -> lift (fingertip_center) ->
transfer over the first stroke (``marker_tip`` from here on: the harness
registers the held marker's tip as an attachment after the grasp) ->
contact (probe or knowledge descent) -> write (template strokes, <= 16
segments a round, pen lifts inside a round) -> retreat -> Done.

Recovery: a round the planner rejects as infeasible (execution
"rejected: ...") is replanned from the same state with the fingers turned a
quarter turn (the marker is round); a grasp that does not hold the marker is
retried once where the marker now stands; a write chunk that leaves too
little ink is redone from its start 1.5 mm deeper (twice at most). On the
paper, ink decides, not tracking (pressing into the table may track badly).

Knowledge (continual protocol)
    ``marker.press_depth_m``: how far below the paper's top face the tip
    must be *commanded* so that it inks reliably, given the grasp compliance
    and the error of the tip estimate (a constant bias of the estimate along
    the marker axis shifts it one to one). Without it the skill probes:
    from ``probe_start_m`` above the paper it descends ``probe_step_m`` a
    round until new ink appears at commanded height ``z_c``, and sets
    ``press = top_z - z_c + press_margin_m``. With it the skill descends
    once; if that leaves no ink it continues probing from there (the value
    is revised, never trusted blindly). ``learned()`` returns the value that
    produced ink in this episode. Without it, a published ``press_ink`` rule
    (``rule.press_ink.gap_threshold_m``: ink below this fingertip-centre
    height above the paper) sets it: ``length - grasp_below_top_m - thr +
    press_margin_m`` (the tip sits ``length - grasp_below_top_m`` below the
    fingertip centre).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any, Union

import numpy as np

from knowbody_jax.harness.skills.base import Done, Feedback, GiveUp, Round, SkillBody, StatefulSkill, Step, down_quat

__all__ = ["MarkerSkill", "MarkerConfig", "PRESS_DEPTH_KEY", "PRESS_RULE_KEY", "SENSED_KEYS", "MILESTONES"]

PRESS_DEPTH_KEY = "marker.press_depth_m"
PRESS_RULE_KEY = "rule.press_ink.gap_threshold_m"  # harness.learning.task_params_from_knowledge
SENSED_KEYS = ("held", "ink_points")
MILESTONES = ("grasp", "lift", "contact", "stroke", "write")
# wrist yaws tried in turn when a plan is rejected as infeasible (the marker
# is round, so the fingers' closing axis is free)
YAWS = (0.0, 0.5 * math.pi, -0.5 * math.pi)
_PAPER_STATES = ("contact", "write")


@dataclasses.dataclass(frozen=True)
class MarkerConfig:
    """Skill constants (m, m/s). ``grasp_below_top_m``: the open fingertip
    centre's height below the marker's top end when the pads close (the
    pads then span ~4-6 cm below the top, low enough for a stiff grip and
    above the holder walls); ``lift_m``: straight lift out of the holder;
    ``digit_height_m``: written digit height, centred on the sheet;
    ``segment_m``: stroke segment length (one ``Step`` each)."""

    approach_clearance_m: float = 0.05
    grasp_below_top_m: float = 0.055
    lift_m: float = 0.12
    travel_height_m: float = 0.06  # tip height above the paper while moving over it
    hover_m: float = 0.012  # tip height above the paper before the first contact
    pen_lift_m: float = 0.008  # tip lift between strokes
    digit_height_m: float = 0.05
    segment_m: float = 0.008
    max_segments_per_round: int = 16
    probe_start_m: float = 0.007
    probe_step_m: float = 0.002
    probe_floor_m: float = 0.014  # deepest probe below the paper's top face
    press_margin_m: float = 0.002
    restroke_deepen_m: float = 0.0015
    max_restrokes: int = 2
    max_failures: int = 3
    max_grasp_tries: int = 2
    upright_tolerance_m: float = 0.01  # marker top this much lower: it fell or tilted
    stopped_above_closed_m: float = 0.004  # pads this far from the body's closed stroke: they stopped on something
    stopped_below_open_m: float = 0.01  # ... and this far inside its open stroke
    write_speed_m_s: float = 0.06
    min_ink_fraction: float = 0.25  # of the points a fully inked chunk would leave (0.5 mm spacing)


def _digit_from(scene: Mapping[str, Any]) -> str | None:
    d = scene.get("digit")
    if d is not None:
        return str(d)
    text = str(scene.get("description", ""))
    m = re.search(r"digit is '?(\w)", text) or re.search(r"digit\s+(\S)", text)
    return m.group(1) if m else None


class MarkerSkill(StatefulSkill):
    """Scripted writer for ``marker_write`` (see the module docstring).

    ``reset(scene, knowledge)`` then ``next_round(feedback)`` until
    ``Done`` / ``GiveUp``; ``learned()`` -> ``{"marker.press_depth_m": m}``
    once contact was established in the episode. ``stats`` counts rounds per
    phase, probes and re-strokes. ``state_dict()`` / ``load_state_dict()``
    save and restore the whole state machine (``skills.base.StatefulSkill``;
    ``_state`` is the phase)."""

    task = "marker_write"
    STATE_VERSION = 3  # 3: _marker_top_err
    STATE_FIELDS = ("_body", "_marker_len",
                    "digit", "_marker_xy", "_marker_top_z", "_marker_top_err", "_paper_p", "_top_z", "_right", "_up",
                    "_known",
                    "_press", "_strokes", "_chunks", "_chunk", "_restrokes", "_failures", "_probe_z",
                    "_ink_before", "_expected_ink", "_yaw_index", "_grasp_tries", "_rejections", "_snapshot",
                    "_state", "stats")
    PHASE_FIELD = "_state"

    def __init__(self, config: MarkerConfig = MarkerConfig()):
        self.config = config
        self._state = "idle"

    # ------------------------------------------------------------ protocol
    def reset(self, scene: Mapping[str, Any], knowledge: Mapping[str, float], *,
              body: SkillBody | None = None) -> None:
        """Start an episode. ``body``: the planner's body constants
        (``SkillBody``; default the datasheet's): the gripper stroke, and the
        fingertip offset a planner without the body queries uses for the
        held marker's tip (``tool_offsets``)."""
        from knowbody_jax.digits import DIGIT_TEMPLATES, template_points

        self._body = body if body is not None else (getattr(self, "_body", None) or SkillBody.datasheet())
        c = self.config
        objs = scene["objects"]
        self.digit = _digit_from(scene)
        self._marker_xy = np.asarray(objs["marker"]["p"], float)[:2]
        self._marker_top_z = float(np.asarray(objs["marker"]["top"], float)[2])
        self._marker_top_err = float(objs["marker"].get("error_m") or 0.0)  # the estimate's error bound (m)
        tip = objs["marker"].get("tip")  # the declared marker's writing end (None: not sensed)
        self._marker_len = None if tip is None else float(self._marker_top_z - np.asarray(tip, float)[2])
        paper = objs["paper"]
        self._paper_p = np.asarray(paper["p"], float)
        self._top_z = float(paper["top_z"])
        self._right = np.asarray(paper["digit_right"], float)
        self._up = np.asarray(paper["digit_up"], float)
        known = knowledge.get(PRESS_DEPTH_KEY) if knowledge else None
        thr = knowledge.get(PRESS_RULE_KEY) if knowledge else None
        if known is None and thr is not None and "length" in objs["marker"]:
            # a published press_ink rule: ink below fingertip-centre gap thr; the tip is (length - grasp depth)
            # below the fingertip centre, so commanding it press_margin_m deeper than that inks
            known = float(objs["marker"]["length"]) - c.grasp_below_top_m - float(thr) + c.press_margin_m
        self._known = None if known is None or not math.isfinite(float(known)) else float(known)
        self._press: float | None = None  # validated in this episode (ink seen)
        self._strokes: list[np.ndarray] = []
        if self.digit in DIGIT_TEMPLATES:
            self._strokes = [s for s in template_points(self.digit, c.digit_height_m, (0.0, 0.0), c.segment_m)]
        self._chunks: list[list[tuple[int, int]]] = []  # [(stroke, point index)] per write round
        self._chunk = 0
        self._restrokes = 0
        self._failures = 0
        self._probe_z: float | None = None  # last commanded contact height (tip, base z)
        self._ink_before = 0
        self._expected_ink = 0
        self._yaw_index = 0
        self._grasp_tries = 0
        self._rejections = 0
        self._snapshot: tuple[dict, Feedback] | None = None
        self._state = "approach"
        self.stats = {"probes": 0, "restrokes": 0, "rounds": {}, "used_knowledge": self._known is not None}

    def learned(self) -> dict[str, float]:
        return {} if self._press is None else {PRESS_DEPTH_KEY: float(self._press)}

    def tool_offsets(self) -> dict[str, tuple[float, float, float]]:
        """The held marker's tip in the flange frame as this skill's grasp
        puts it, from the body's open fingertip (the opening in effect when
        the grasp is commanded) and the declared marker
        (its tip ``length - grasp_below_top_m`` beyond the fingertip centre
        along the tool axis): what a planner without the body queries (and
        without M's measured attachment) uses for ``marker_tip`` steps."""
        if self._marker_len is None:
            return {}
        # the grasp is commanded with the fingertip centre (at the opening in effect: open) grasp_below_top_m
        # below the marker's top; the flange stays while the pads close, so the tip hangs this far beyond it
        r = self._body.fingertip(self._body.stroke_open_m) + np.array(
            [0.0, 0.0, self._marker_len - self.config.grasp_below_top_m])
        return {"marker_tip": (float(r[0]), float(r[1]), float(r[2]))}

    def next_round(self, feedback: Feedback) -> Union[Round, Done, GiveUp]:
        """The next decision. ``feedback.execution`` "rejected: ..." means
        the previous round was not executed (the planner found it
        infeasible): the skill returns to the state before it and replans
        with the next wrist yaw (``YAWS``), up to ``len(YAWS) - 1`` times."""
        if feedback.execution is not None and feedback.execution.startswith("rejected") and self._snapshot:
            self._rejections += 1
            if self._rejections >= len(YAWS):
                return GiveUp(f"no feasible plan for {self._state}: {feedback.execution}",
                              f"rejected with every wrist yaw in {YAWS}")
            state, feedback = self._snapshot
            keep = self._rejections
            self.__dict__.update(copy.deepcopy(state))  # back to before the rejected round
            self._rejections, self._yaw_index = keep, (state["_yaw_index"] + keep) % len(YAWS)
        else:
            self._rejections = 0
        state = {k: v for k, v in self.__dict__.items() if k not in ("_snapshot", "config")}
        self._snapshot = (copy.deepcopy(state), feedback)
        out = self._next(feedback)
        if isinstance(out, Round):
            ph = out.steps[0].phase if out.steps else out.kind
            self.stats["rounds"][ph] = self.stats["rounds"].get(ph, 0) + 1
            self._ink_before = int(feedback.sensed.get("ink_points", 0) or 0)
        return out

    def _stopped_on_something(self, fb: Feedback) -> bool:
        """The pads stopped short of closed and of open (sensed opening,
        ``flange.opening_m``; unknown counts as stopped: the lift checks)."""
        op = (fb.sensed.get("flange") or {}).get("opening_m")
        if op is None or not math.isfinite(float(op)):
            return True
        cfg = self.config
        return (self._body.stroke_closed_m + cfg.stopped_above_closed_m < float(op)
                < self._body.stroke_open_m - cfg.stopped_below_open_m)

    # ------------------------------------------------------------ geometry
    def _paper_xyz(self, xy, height: float) -> tuple[float, float, float]:
        """Paper-frame (x right, y up, m) point -> base frame at ``height``
        above the paper's top face (negative: commanded below it)."""
        p = self._paper_p + self._right * float(xy[0]) + self._up * float(xy[1])
        return (float(p[0]), float(p[1]), self._top_z + float(height))

    @property
    def _quat(self) -> tuple[float, float, float, float]:
        """Flange orientation: tool axis down, fingers at the current yaw."""
        return down_quat(YAWS[self._yaw_index])

    def _tip(self, phase: str, p, effect: str = "", speed=None, observe=False) -> Step:
        return Step(phase, p, self._quat, None, effect, observe, "marker_tip", speed)

    # ------------------------------------------------------------ rounds
    def _next(self, fb: Feedback) -> Union[Round, Done, GiveUp]:
        c = self.config
        if self._state == "idle":
            raise RuntimeError("MarkerSkill.next_round before reset")
        if self.digit is None or not self._strokes:
            return GiveUp(f"no template for the target digit {self.digit!r}",
                          "the skill writes only digits with a template stroke")
        if fb.verdict == "BLOCKED":
            return GiveUp(f"verifier says BLOCKED after {self._state}", "the verifier reports no way forward")
        ink = int(fb.sensed.get("ink_points", 0) or 0)
        failed = fb.execution is not None and fb.execution != "ok"
        if failed and self._state not in _PAPER_STATES:  # on the paper ink decides (pressing may track badly)
            self._failures += 1
            if self._failures > c.max_failures:
                return GiveUp(f"execution failed {self._failures} times (last: {fb.execution})",
                              "motions keep failing; the acting-part relation or the scene is not as assumed")
        st = self._state

        if st == "approach":
            self._state = "grasp"
            self._grasp_tries += 1
            p = (*self._marker_xy, self._marker_top_z + c.approach_clearance_m)
            return Round("motion", (Step("approach", p, self._quat, self._body.stroke_open_m,
                                         "fingers open above the marker",
                                         functional_part="fingertip_center"),),
                         rationale="approach above the marker in its holder (sensed marker estimate)",
                         expected_observation="gripper open, centred above the marker")
        if st == "grasp":
            if failed:
                return GiveUp(f"approach failed: {fb.execution}", "cannot reach above the marker")
            self._state = "lift"
            z = self._marker_top_z - c.grasp_below_top_m
            p = (*self._marker_xy, z)
            return Round("motion", (
                Step("descend", p, self._quat, None, "fingers around the marker's upper half",
                     functional_part="fingertip_center"),
                Step("grasp", p, self._quat, self._body.stroke_closed_m, "pads closed on the marker",
                     functional_part="fingertip_center"),
            ), milestone="grasp", rationale="descend around the marker and close the gripper",
                expected_observation="fingers stopped on the marker (blocked short of closed)")
        if st == "lift":
            marker = (fb.sensed.get("objects") or {}).get("marker") or {}
            # the closed gripper can hide the marker from every view (its visible band between the holder
            # walls and the pads is ~1 cm): an unseen marker is unknown, not fallen; with the pads stopped on
            # something the lift round checks the grasp (the grasp milestone again, the marker now in view)
            occluded = (not failed and "top" not in marker and fb.sensed.get("held") is not False
                        and self._stopped_on_something(fb))
            if not occluded and (failed or fb.verdict == "NEEDS_WORK" or fb.sensed.get("held") is False):
                # lower by more than the tolerance plus both estimates' error bounds: fallen or tilted (two
                # estimates closer than their errors say nothing about a drop)
                drop = c.upright_tolerance_m + self._marker_top_err + float(marker.get("error_m") or 0.0)
                upright = "top" in marker and float(marker["top"][2]) > self._marker_top_z - drop
                if upright and self._marker_len is not None:  # a lying marker's top is about its radius high
                    upright = float(marker["top"][2]) > 0.5 * self._marker_len
                if self._grasp_tries < c.max_grasp_tries and upright:  # open, back up, grasp where it is now
                    self._marker_xy = np.asarray(marker["p"], float)[:2]
                    self._state = "approach"
                    return self._next(dataclasses.replace(fb, execution="ok", verdict=None))
                return GiveUp(f"grasp failed ({fb.execution}, verdict {fb.verdict})",
                              "the marker is not between the pads" + ("" if upright else " and no longer upright"))
            self._state = "transfer"
            p = (*self._marker_xy, self._marker_top_z - c.grasp_below_top_m + c.lift_m)
            # hidden: the grasp is re-checked once the marker hangs below the pads in view (a PASS there also
            # records the held marker's tip in M, which the harness does for a verified grasp only)
            why = ("the marker is hidden by the closed gripper and the pads stopped on something: lift it "
                   "straight out of its holder and check the grasp" if occluded
                   else "lift the marker straight out of its holder")
            return Round("motion", (Step("lift", p, self._quat, None, "marker lifted clear of the holder",
                                         functional_part="fingertip_center"),),
                         milestone="grasp" if occluded else "lift", rationale=why,
                         expected_observation="marker held, its tip above the holder")
        if st == "transfer":
            if failed or fb.verdict == "NEEDS_WORK" or fb.sensed.get("held") is False:
                return GiveUp(f"lift failed ({fb.execution}, verdict {fb.verdict})", "the marker is not held")
            self._state = "contact"
            first = self._strokes[0][0]
            hover = c.probe_start_m if self._known is None else c.hover_m
            return Round("motion", (
                self._tip("transfer", self._paper_xyz(first, c.travel_height_m), "tip above the first stroke"),
                self._tip("hover", self._paper_xyz(first, hover), "tip just above the paper, no ink yet"),
            ), rationale="carry the marker over the start of the first stroke",
                expected_observation="tip just above the paper, no ink")
        if st == "contact":
            return self._contact(fb, ink, failed)
        if st == "write":
            return self._write(fb, ink, failed)
        if st == "retreat":
            self._state = "final"
            last = self._strokes[-1][-1]
            return Round("motion", (self._tip("retreat", self._paper_xyz(last, c.travel_height_m),
                                              "tip lifted off the paper"),),
                         milestone="write", rationale="lift the marker off the paper; check the written digit",
                         expected_observation=f"the digit {self.digit} on the paper")
        if st == "final":
            if fb.verdict == "NEEDS_WORK":
                return GiveUp(f"the trace does not read as {self.digit}",
                              "rewriting would add strokes to the same trace")
            return Done(f"digit {self.digit} written ({ink} ink points, press depth {self._press:.4f} m)")
        raise RuntimeError(f"unknown state {st!r}")

    def _contact(self, fb: Feedback, ink: int, failed: bool):
        c = self.config
        if failed and self._probe_z is None and ink == 0:
            return GiveUp(f"carrying the marker over the paper failed: {fb.execution}",
                          "the tip is not above the first stroke")
        first = self._strokes[0][0]
        if self._probe_z is None and ink > 0:  # the tip inked already while hovering: contact is no lower
            self._probe_z = self._top_z + (c.probe_start_m if self._known is None else c.hover_m)
            self._known = None  # the knowledge descent was not what inked: press a margin deeper
            self.stats["probes"] += 1
            return self._found_contact(fb, ink)
        inked = ink > self._ink_before if self._probe_z is not None else False
        if self._probe_z is not None and (inked or fb.verdict == "PASS"):
            return self._found_contact(fb, ink)
        if self._probe_z is None:  # first contact move
            z = self._top_z - self._known if self._known is not None else self._top_z + c.probe_start_m - c.probe_step_m
        else:
            z = self._probe_z - c.probe_step_m
        if z < self._top_z - c.probe_floor_m:
            return GiveUp(f"no ink down to {c.probe_floor_m * 1000:.0f} mm below the paper",
                          "the marker does not ink where the tip estimate says the paper is")
        self._probe_z = z
        self.stats["probes"] += 1
        use_k = self._known is not None and self.stats["probes"] == 1
        return Round("motion", (self._tip("contact", self._paper_xyz(first, z - self._top_z),
                                          "tip touches the paper: a dot of ink", speed=0.03, observe=True),),
                     milestone="contact",
                     rationale=("descend to the known press depth" if use_k else
                                f"probe: descend {c.probe_step_m * 1000:.0f} mm and look for ink"),
                     expected_observation="a dot of ink under the tip")

    def _found_contact(self, fb: Feedback, ink: int):
        self._press = self._top_z - self._probe_z
        if not (self._known is not None and self.stats["probes"] == 1):
            self._press += self.config.press_margin_m  # found by probing: press a margin deeper
        self._state = "write"
        self._plan_chunks()
        return self._write(fb, ink, False)

    def _plan_chunks(self) -> None:
        """Split the strokes into rounds of <= max_segments_per_round steps;
        a pen lift (up, over, down) costs 3 steps."""
        c = self.config
        chunks, cur, n = [], [], 0
        for s, pts in enumerate(self._strokes):
            for k in range(len(pts)):
                if s == 0 and k == 0:
                    continue  # the contact point
                cost = 3 if k == 0 else 1  # a stroke start: up, over, down
                if n + cost > c.max_segments_per_round or (k == 0 and n + 4 > c.max_segments_per_round):
                    chunks.append(cur)
                    cur, n = [], 0
                cur.append((s, k))
                n += cost
        if cur:
            chunks.append(cur)
        self._chunks = chunks
        self._chunk = 0

    def _chunk_end(self, idx: int) -> np.ndarray:
        s, k = self._chunks[idx][-1]
        return self._strokes[s][k]

    def _chunk_round(self, idx: int) -> tuple[Round, int]:
        c = self.config
        z = -self._press
        steps, length = [], 0.0
        for s, k in self._chunks[idx]:
            pts = self._strokes[s]
            if k == 0:
                prev = self._strokes[s - 1][-1]
                steps.append(self._tip("pen_up", self._paper_xyz(prev, c.pen_lift_m), "pen lifted"))
                steps.append(self._tip("pen_over", self._paper_xyz(pts[0], c.pen_lift_m), "over the next stroke"))
                steps.append(self._tip("write", self._paper_xyz(pts[0], z), "pen down: ink dot", speed=0.03))
            else:
                steps.append(self._tip("write", self._paper_xyz(pts[k], z), "ink along the stroke",
                                       speed=c.write_speed_m_s))
                length += float(np.linalg.norm(pts[k] - pts[k - 1]))
        return Round("motion", tuple(steps), milestone="stroke",
                     rationale=f"write part {idx + 1}/{len(self._chunks)} of the digit {self.digit} "
                               f"(tip {self._press * 1000:.1f} mm below the paper)",
                     expected_observation="ink along the commanded strokes"), int(length / 0.0005)

    def _write(self, fb: Feedback, ink: int, failed: bool):
        c = self.config
        if self._expected_ink:  # a chunk was just written: check it left ink
            new = ink - self._ink_before
            sensed_short = "ink_points" in fb.sensed and new < c.min_ink_fraction * self._expected_ink
            bad = fb.verdict == "NEEDS_WORK" or sensed_short  # without sensed ink the verdict decides
            if bad and self._restrokes < c.max_restrokes:
                self._restrokes += 1
                self.stats["restrokes"] += 1
                self._press += c.restroke_deepen_m
                self._chunk -= 1  # redo the chunk a little deeper, from its start
                self._expected_ink = 0
                s, k = self._chunks[self._chunk][0]
                start = self._strokes[s][k - 1] if k > 0 else self._strokes[s - 1][-1]
                return Round("motion", (
                    self._tip("pen_up", self._paper_xyz(self._chunk_end(self._chunk), c.pen_lift_m), "pen lifted"),
                    self._tip("pen_over", self._paper_xyz(start, c.pen_lift_m), "over the chunk's start"),
                    self._tip("write", self._paper_xyz(start, -self._press), "pen down, deeper", speed=0.03),
                ), milestone="contact", rationale="the last strokes left too little ink: go back to their start "
                                                  f"and press {c.restroke_deepen_m * 1000:.1f} mm deeper",
                    expected_observation="a dot of ink at the chunk's start")
            elif bad:
                return GiveUp(f"stroke {self._chunk}/{len(self._chunks)} left too little ink ({new} points)",
                              "re-stroking deeper did not restore contact")
        if self._chunk >= len(self._chunks):
            self._state = "retreat"
            self._expected_ink = 0
            return self._next(dataclasses.replace(fb, execution="ok", verdict=None))
        rnd, self._expected_ink = self._chunk_round(self._chunk)
        self._chunk += 1
        return rnd
