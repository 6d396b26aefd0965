"""Push skill: push the apple across the table onto the white paper region.

Task (b) of the paper's real-robot evaluation ("push an apple onto a
white-paper region", reasoning-round limit 30). The skill is the task half
of the scripted planner (``skills.base``): it reads the simulator's
sensed object estimates and the previous round's execution outcome and verdict,
and emits one ``Round`` per planner decision. All steps move the
``fingertip_center`` (base frame, m), closed fingers, tool axis down; the
apple is never grasped.

Sensed scene (``Feedback.sensed["objects"]``, ``perception.skill_scene``)
    ``objects.apple``: ``p`` (centre), ``radius``; ``objects.paper_region``:
    ``p``, ``R``, ``half_size``. Sensed input: none (``Feedback.sensed`` is
    not read).

Milestones (the verifier's "PASS" / "NEEDS_WORK" / "BLOCKED")
    ``contact``: after a probe push the apple has moved and stays on the
    table; ``placed``: after the final push the apple rests over the paper.

A push round: approach above a point behind the apple (fingers closing),
descend to the push height, push along the straight line from the apple to
the paper's centre (the leading pad's flat face normal to the push, so the
apple moves along the face normal), back off and rise.

Knowledge (continual protocol)
    ``push.overshoot_m``: how far the apple's centre ends up beyond the
    fingertip centre's final position plus the apple's radius, along the
    push. It lumps the pusher face's lead ahead of the fingertip centre
    (pad geometry: body knowledge the skill does not read) and the apple's
    roll-on after the pusher stops (rolling resistance, push speed), so the
    final fingertip target is ``goal - u (radius + overshoot)``. Without it
    the skill first pushes the apple only ``probe_push_m`` (a large unknown
    roll-on then cannot carry it past the paper), measures
    the overshoot from where the apple stopped, and pushes the rest in one
    go. With it the skill pushes once. Measured in this scene (0.15 m/s,
    true offset, 20 seeds): 0.010-0.012 m (once 0.020), i.e. the leading
    pad's 8 mm plus 2-4 mm of roll-on: the apple's rolling resistance stops
    it soon after the pusher, so here the value corrects a ~1 cm error and
    what the knowledge saves is the cautious probe push. ``learned()`` returns the mean
    overshoot measured in this episode's pushes. A push that leaves the
    apple off the paper is followed by another from its current position
    with the re-measured value.

Give up: the apple off the table, apple or paper out of reach,
``max_failures`` failed executions in a row, ``max_pushes`` pushes, or a
"BLOCKED" verdict.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Union

import numpy as np

from knowbody_jax.harness.skills.base import (
    Done, Feedback, GiveUp, Round, SkillBody, StatefulSkill, Step, down_quat, reobserve_if_unknown,
)
from knowbody_jax.harness.skills.duck import execution_ok, grasp_yaw

__all__ = ["PushSkill", "PushConfig", "OVERSHOOT_KEY", "SENSED_KEYS", "MILESTONES"]

OVERSHOOT_KEY = "push.overshoot_m"
SENSED_KEYS: tuple[str, ...] = ()
MILESTONES = ("contact", "placed")


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """Skill constants (m, m/s). ``push_below_centre_m``: fingertip centre
    below the apple's centre during the push (the fingers' pads then face
    the apple around its equator); ``standoff_m``: gap between the apple's
    surface and the fingertip centre before the push; ``probe_push_m``:
    how far the probe push aims to move the apple (short: a large unknown
    roll-on then cannot carry it past the paper);
    ``done_margin_m``: the apple's centre at least this far inside the
    paper's edges counts as placed."""

    push_below_centre_m: float = 0.012
    standoff_m: float = 0.03
    back_off_m: float = 0.03
    clearance_m: float = 0.05
    push_speed_m_s: float = 0.15
    probe_push_m: float = 0.05
    overshoot_prior_m: float = 0.0
    done_margin_m: float = 0.01
    table_clearance_m: float = 0.008
    reach_m: float = 0.82
    max_failures: int = 3
    max_pushes: int = 6


class PushSkill(StatefulSkill):
    """Apple onto the paper region (see the module docstring). ``state_dict()``
    / ``load_state_dict()``: ``skills.base.StatefulSkill`` (phase: the
    milestone of the push in flight)."""

    task = "push_apple"
    STATE_VERSION = 2
    STATE_FIELDS = ("_known", "_pending", "_push", "_measured", "_failures", "_pushes", "history", "_body")
    PHASE_FIELD = "_pending"

    def __init__(self, config: PushConfig = PushConfig()):
        self.config = config
        self._body: SkillBody | None = None
        self.reset({}, {})

    # ----------------------------------------------------------- protocol
    def reset(self, scene: Mapping[str, Any], knowledge: Mapping[str, float], *,
              body: SkillBody | None = None) -> None:
        """Start an episode. ``body``: the planner's body constants (``SkillBody``;
        default the datasheet's): the closing axis sets the pusher's yaw."""
        self._body = body if body is not None else (self._body or SkillBody.datasheet())
        k = (knowledge or {}).get(OVERSHOOT_KEY)
        self._known = None if k is None or not math.isfinite(float(k)) else float(k)
        self._pending: str | None = None
        self._push: dict | None = None  # the push in flight: start apple p, direction u, commanded tip end
        self._measured: list[float] = []
        self._failures = 0
        self._pushes = 0
        self.history: list[dict] = []

    def learned(self) -> dict[str, float]:
        return {} if not self._measured else {OVERSHOOT_KEY: float(np.mean(self._measured))}

    @property
    def overshoot(self) -> float | None:
        """Current estimate: this episode's measurements, else the knowledge."""
        return float(np.mean(self._measured)) if self._measured else self._known

    def next_round(self, feedback: Feedback) -> Union[Round, Done, GiveUp]:
        cfg = self.config
        again = reobserve_if_unknown(feedback, ("apple", "paper_region"))
        if again is not None:
            return again
        objs = feedback.sensed["objects"]
        apple, paper = objs["apple"], objs["paper_region"]
        a = np.asarray(apple["p"], float)
        goal = np.asarray(paper["p"], float)
        if feedback.verdict == "BLOCKED":
            return GiveUp(f"the verifier reports the {self._pending or 'last'} milestone blocked",
                          "a blocked milestone has no scripted recovery")
        if a[2] < -0.02:
            return GiveUp("the apple fell off the table", "the arm cannot reach below the table top")
        for name, p in (("apple", a), ("paper region", goal)):
            if math.hypot(p[0], p[1]) > cfg.reach_m:
                return GiveUp(f"the {name} is {math.hypot(p[0], p[1]):.2f} m from the base, out of reach",
                              f"the tool-down workspace ends near {cfg.reach_m:.2f} m")

        ok = execution_ok(feedback.execution)
        pending, self._pending = self._pending, None
        if pending is not None and ok and self._push is not None:
            self._measure(a, apple)
        if self._on_paper(a, paper) and a[2] < float(apple["radius"]) + 0.01:
            return Done("the apple's centre lies over the paper region, on the table")
        self._failures = 0 if ok else self._failures + 1
        if self._failures >= cfg.max_failures:
            return GiveUp(f"{self._failures} motions in a row failed (last: {feedback.execution})",
                          "replanning from the current poses did not produce an executable motion")
        if self._pushes >= cfg.max_pushes:
            return GiveUp(f"{self._pushes} pushes without getting the apple onto the paper",
                          "the apple does not follow the pushes")
        if self.overshoot is None:
            return self._push_round(apple, paper, cfg.probe_push_m, cfg.overshoot_prior_m, "contact")
        return self._push_round(apple, paper, None, self.overshoot, "placed")

    # ------------------------------------------------------------- logic
    def _measure(self, a, apple) -> None:
        """Overshoot of the push just executed, if the apple moved along it."""
        p = self._push
        self._push = None
        moved = float((a - p["apple"])[:2] @ p["u"])
        if moved < 0.01:  # no (or hardly any) contact: nothing learnt about the overshoot
            return
        over = float((a - p["tip_end"])[:2] @ p["u"]) - float(apple["radius"])
        self._measured.append(over)
        self.history[-1]["measured_overshoot_m"] = over

    def _on_paper(self, a, paper) -> bool:
        local = np.asarray(paper["R"], float).T @ (a - np.asarray(paper["p"], float))
        half = np.asarray(paper["half_size"], float)[:2] - self.config.done_margin_m
        return bool(np.all(np.abs(local[:2]) <= half))

    def _push_round(self, apple, paper, length: float | None, overshoot: float, milestone: str) -> Round:
        """A push that should move the apple's centre ``length`` m toward the
        paper's centre (None: all the way), assuming ``overshoot``."""
        cfg = self.config
        a = np.asarray(apple["p"], float)
        r = float(apple["radius"])
        goal = np.asarray(paper["p"], float)
        d = (goal - a)[:2]
        dist = float(np.linalg.norm(d))
        u = d / max(dist, 1e-9)
        q = down_quat(grasp_yaw(math.atan2(u[1], u[0]), self._body))  # closing axis along u: a pad's face leads
        z_push = max(float(a[2]) - cfg.push_below_centre_m, cfg.table_clearance_m)
        z_safe = float(a[2]) + r + cfg.clearance_m
        start = a[:2] - u * (r + cfg.standoff_m)
        length = dist if length is None else min(float(length), dist)
        target = a[:2] + u * length  # where the apple's centre should stop
        end = target - u * (r + overshoot)
        back = end - u * cfg.back_off_m
        self._push = {"apple": a.copy(), "u": u, "tip_end": np.array([end[0], end[1], z_push])}
        self._pending = milestone
        self._pushes += 1
        steps = (
            Step("approach", (start[0], start[1], z_safe), q, self._body.stroke_closed_m,
                 "closed fingers above a point behind the apple"),
            Step("descend", (start[0], start[1], z_push), q, None, "pads level with the apple's equator, behind it"),
            Step("push", (end[0], end[1], z_push), q, None,
                 f"apple pushed {length:.3f} m toward the paper's centre", speed_m_s=cfg.push_speed_m_s),
            Step("back_off", (back[0], back[1], z_push), q, None, "pads clear of the apple"),
            Step("retreat", (back[0], back[1], z_safe), q, None, "fingers above the table", observe_after=True),
        )
        probing = milestone == "contact"
        why = (f"probe push of {length:.3f} m (of {dist:.3f} m) to find {OVERSHOOT_KEY} (not in knowledge)" if probing
               else f"push onto the paper's centre with overshoot {overshoot:.3f} m"
                    f" ({'measured' if self._measured else 'from knowledge'})")
        self.history.append({"round": "push", "milestone": milestone, "length_m": length,
                             "overshoot_used_m": overshoot, "distance_m": dist})
        return Round("motion", steps, milestone=milestone, rationale=why,
                     expected_observation="the apple moved along the push and at rest")
