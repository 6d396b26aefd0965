"""Duck skill: grasp the yellow duck and put it into the open paper box.

Task (a) of the paper's real-robot evaluation ("place a yellow duck into a
paper box", reasoning-round limit 30). The skill is the task half of the
scripted planner (``skills.base``): it reads the sensed object estimates
(``harness.perception``), the previous round's execution outcome and verdict and one sensed
value, and emits one ``Round`` per planner decision. All steps move the
``fingertip_center`` (base frame, m) with the tool axis pointing down.

Sensed scene (``Feedback.sensed["objects"]``, ``perception.skill_scene``)
    ``objects.duck``: ``body_centre`` / ``body_radius`` (the body sphere),
    ``head_centre`` / ``head_radius``, ``yaw``; ``objects.paper_box.inner``:
    the inner volume's ``p``, ``R``, ``half_size``. The skill never reads
    the robot's pad geometry: where along the fingers the fingertip centre
    lies relative to the pads' gripping surface is body knowledge, so the
    depth at which a grasp holds is found by trial (below).

Sensed input (``Feedback.sensed``)
    ``held``: the duck is between both pads (bool, or the held object's
    name as the harness's robot reports it). Optional: without it the skill
    uses the verdict, and failing that the duck's sensed height.

Milestones (the verifier's "PASS" / "NEEDS_WORK" / "BLOCKED")
    ``grasp``: after approach, descend, close and lift, the duck touches
    both pads and is lifted; ``release``: after transport, lowering into
    the box, opening and retreat, the pads no longer touch the duck.

Rounds: grasp (approach over the duck, descend, close, lift above the box
walls) -> release (transport over the box, lower, open, retreat) -> Done
when the duck's body centre lies inside the box's inner volume. A typical
episode takes 3 decisions (grasp, release, Done) with the grasp depth known
and 4 without it (one failed shallow probe); each regrasp adds a grasp and
a release round.

Knowledge (continual protocol)
    ``duck.grasp_depth_m``: how far below the duck's highest point the
    fingertip centre must be commanded (fingers open) for the closed pads
    to hold the duck through the lift and the carry. Too shallow, the pads
    close over the head and miss (measured with the true offset: below
    ~0.028 m); at ~0.04 m they pinch the head, which holds a lift but with
    a 3 mm lateral error of the fingertip estimate slips out during the
    carry in ~1 of 8 episodes; from ~0.05 m down to the table they close on
    the neck or the body and hold. Without it the skill probes the ladder
    ``probe_depths_m`` from shallow to deep (shallow first: a too-deep
    guess drives the pads into the table), one grasp round each, going
    deeper after a grasp that does not hold the lift or loses the duck on
    the way; ``learned()`` returns the depth whose grasp put the duck into
    the box. With it the skill grasps there once; if that fails it resumes
    the ladder below the failing depth (the value is revised, never trusted
    blindly).

Recovery: a failed or rejected execution is replanned from the current
poses (the next grasp round starts by opening and rising); the duck found
outside the box after a release is grasped again. Give up: the duck off the
table or out of reach, ``max_failures`` failed executions in a row, the
probe ladder exhausted, or a "BLOCKED" verdict.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Union

import numpy as np

from knowbody_jax.body import declared
from knowbody_jax.harness.skills.base import (
    Done, Feedback, GiveUp, Round, StatefulSkill, Step, down_quat, reobserve_if_unknown,
)

__all__ = ["DuckSkill", "DuckConfig", "GRASP_DEPTH_KEY", "SENSED_KEYS", "MILESTONES"]

GRASP_DEPTH_KEY = "duck.grasp_depth_m"
SENSED_KEYS = ("held",)
MILESTONES = ("grasp", "release")
GRIPPER_OPEN = declared.GRIPPER_STROKE_M
GRIPPER_CLOSED = declared.GRIPPER_CLOSED_M
# At down_quat(0) the fingers close along base (1, -1, 0)/sqrt(2) (the
# gripper sits at -45 deg about the flange axis); the FR3 ready pose closes
# them along base y, i.e. down_quat(-pi/4).
_CLOSING_AXIS_AT_YAW0 = -0.25 * math.pi
_READY_YAW = -0.25 * math.pi


def grasp_yaw(closing_axis_angle: float) -> float:
    """``down_quat`` yaw that closes the fingers along the base-frame
    direction at angle ``closing_axis_angle`` (rad, mod pi), chosen within
    pi/2 of the ready pose's yaw (least wrist rotation)."""
    y = closing_axis_angle - _CLOSING_AXIS_AT_YAW0
    return _READY_YAW + ((y - _READY_YAW + 0.5 * math.pi) % math.pi) - 0.5 * math.pi


def execution_ok(execution: str | None) -> bool:
    """Whether the previous round's execution outcome is a success (None
    before the first round; "ok" from the oracle, "executed" / "observed"
    from the harness)."""
    return execution is None or execution in ("ok", "executed") or execution.startswith("observed")


def sensed_held(sensed: Mapping[str, Any], name: str) -> bool | None:
    """``sensed["held"]`` as a bool for object ``name`` (the harness reports
    the held object's name, tests a bool); None when absent."""
    if "held" not in sensed:
        return None
    h = sensed["held"]
    if isinstance(h, str):
        return h == name
    return bool(h)


@dataclasses.dataclass(frozen=True)
class DuckConfig:
    """Skill constants (m, m/s). ``probe_depths_m``: grasp depths below the
    duck's top tried in order when the depth is unknown (shallow first: a
    too-deep guess would drive the pads into the table); ``approach_clearance_m``:
    fingertip height above the duck's top before descending; ``wall_clearance_m``:
    the carried duck's lowest point above the box walls; ``drop_m``: the
    duck's lowest point above the box floor when the gripper opens;
    ``table_clearance_m``: lowest commanded fingertip height."""

    probe_depths_m: tuple[float, ...] = (0.02, 0.05, 0.08)
    approach_clearance_m: float = 0.05
    wall_clearance_m: float = 0.04
    drop_m: float = 0.012
    table_clearance_m: float = 0.004
    reach_m: float = 0.82  # horizontal distance from the base the arm reaches with the tool down
    max_failures: int = 3
    max_grasps: int = 8
    carry_speed_m_s: float = 0.12


class DuckSkill(StatefulSkill):
    """Duck into the paper box (see the module docstring). ``state_dict()`` /
    ``load_state_dict()``: ``skills.base.StatefulSkill`` (phase: the
    milestone of the round in flight)."""

    task = "duck_box"
    STATE_VERSION = 1
    STATE_FIELDS = ("_known", "_depth", "_probe", "_found", "_pending", "_last_depth", "_hang", "_rest_z",
                    "_failures", "_grasps", "history")
    PHASE_FIELD = "_pending"

    def __init__(self, config: DuckConfig = DuckConfig()):
        self.config = config
        self.reset({}, {})

    # ----------------------------------------------------------- protocol
    def reset(self, scene: Mapping[str, Any], knowledge: Mapping[str, float]) -> None:
        k = (knowledge or {}).get(GRASP_DEPTH_KEY)
        self._known = None if k is None or not math.isfinite(float(k)) else float(k)
        self._depth = self._known  # depth to use next; None: probe (set below)
        self._probe = 0  # next index into probe_depths_m
        if self._depth is None:
            self._next_depth_after(None)
        self._found: float | None = None  # depth that held in this episode
        self._pending: str | None = None  # milestone of the round in flight
        self._last_depth: float | None = None
        self._hang: float | None = None  # fingertip height above the duck's lowest point while held
        self._rest_z: float | None = None  # body-centre height when the last grasp began
        self._failures = 0
        self._grasps = 0
        self.history: list[dict] = []

    def learned(self) -> dict[str, float]:
        return {} if self._found is None else {GRASP_DEPTH_KEY: float(self._found)}

    def next_round(self, feedback: Feedback) -> Union[Round, Done, GiveUp]:
        cfg = self.config
        again = reobserve_if_unknown(feedback, ("duck", "paper_box"))
        if again is not None:
            return again
        objs = feedback.sensed["objects"]
        duck, box = objs["duck"], objs["paper_box"]
        body = np.asarray(duck["body_centre"], float)
        if feedback.verdict == "BLOCKED":
            return GiveUp(f"the verifier reports the {self._pending or 'last'} milestone blocked",
                          "a blocked milestone has no scripted recovery")
        if body[2] < -0.02:
            return GiveUp("the duck fell off the table", "the arm cannot reach below the table top")
        if math.hypot(body[0], body[1]) > cfg.reach_m:
            return GiveUp(f"the duck is {math.hypot(body[0], body[1]):.2f} m from the base, out of reach",
                          f"the tool-down workspace ends near {cfg.reach_m:.2f} m")

        ok = execution_ok(feedback.execution)
        pending, self._pending = self._pending, None
        sensed = sensed_held(feedback.sensed or {}, "duck")
        if pending != "release" and self._in_box(body, box) and not sensed:
            return Done("the duck is inside the paper box and not held")
        self._failures = 0 if ok else self._failures + 1
        if self._failures >= cfg.max_failures:
            return GiveUp(f"{self._failures} motions in a row failed (last: {feedback.execution})",
                          "replanning from the current poses did not produce an executable motion")
        if pending == "grasp" and ok:
            if feedback.verdict is not None:
                holds = feedback.verdict == "PASS"
            else:  # no verifier: touching (if sensed) and lifted
                holds = sensed is not False and self._rest_z is not None and body[2] > self._rest_z + 0.02
            if holds:
                self._depth = self._last_depth
                return self._release_round(duck, box)
            self._next_depth_after(self._last_depth)  # executed, but the pads did not hold it: deeper
        elif pending == "release":
            released = (feedback.verdict == "PASS") if (ok and feedback.verdict is not None) else not sensed
            if self._in_box(body, box):
                if not released:  # still touching: open and retreat again
                    return self._release_round(duck, box, reopen_only=True)
                self._found = self._depth  # this depth held through the carry
                return Done("the duck's body centre is inside the paper box and the gripper has let go")
            if not released and sensed:  # still held outside the box: carry it again
                return self._release_round(duck, box)
            # lost on the way (the grasp held the lift but not the carry): deeper, if the ladder allows
            deeper = [x for x in cfg.probe_depths_m if x > (self._depth or 0.0) + 1e-9]
            if deeper:
                self._next_depth_after(self._depth)
        if self._depth is None:
            return GiveUp("no probed grasp depth held the duck",
                          f"tried depths {list(cfg.probe_depths_m)} m below its top")
        if self._grasps >= cfg.max_grasps:
            return GiveUp(f"{self._grasps} grasp attempts without placing the duck",
                          "the grasp keeps failing from the current poses")
        return self._grasp_round(duck, box, self._depth)

    # ------------------------------------------------------------- logic
    def _next_depth_after(self, failed: float | None) -> None:
        """Move down the probe ladder past the depth that did not hold."""
        ladder = self.config.probe_depths_m
        failed = -math.inf if failed is None else failed
        while self._probe < len(ladder) and ladder[self._probe] <= failed + 1e-9:
            self._probe += 1
        self._depth = ladder[self._probe] if self._probe < len(ladder) else None
        if self._depth is not None:
            self._probe += 1

    @staticmethod
    def _top(duck) -> float:
        return max(duck["head_centre"][2] + duck["head_radius"], duck["body_centre"][2] + duck["body_radius"])

    @staticmethod
    def _bottom(duck) -> float:
        return duck["body_centre"][2] - duck["body_radius"] - 0.004  # the flat base under the body sphere

    @staticmethod
    def _box_frame(box):
        inner = box["inner"]
        return np.asarray(inner["p"], float), np.asarray(inner["R"], float), np.asarray(inner["half_size"], float)

    def _in_box(self, point, box, margin: float = 0.0) -> bool:
        c, R, half = self._box_frame(box)
        local = R.T @ (np.asarray(point, float) - c)
        return bool(np.all(np.abs(local) <= half - margin))

    def _travel_z(self, box, hang: float) -> float:
        """Fingertip height that carries the duck's lowest point
        ``wall_clearance_m`` above the box walls."""
        c, _, half = self._box_frame(box)
        return c[2] + half[2] + self.config.wall_clearance_m + hang

    def _grasp_round(self, duck, box, depth: float) -> Round:
        cfg = self.config
        body = np.asarray(duck["body_centre"], float)
        head = np.asarray(duck["head_centre"], float)
        v = (head - body)[:2]
        if np.linalg.norm(v) > 1e-3:  # close across the body, perpendicular to body -> head
            phi = math.atan2(v[1], v[0]) + 0.5 * math.pi
        else:
            phi = float(duck.get("yaw", 0.0)) + 0.5 * math.pi
        q = down_quat(grasp_yaw(phi))
        top = self._top(duck)
        z_grasp = max(top - depth, cfg.table_clearance_m)
        z_above = top + cfg.approach_clearance_m
        self._hang = z_grasp - self._bottom(duck)
        self._rest_z = float(body[2])
        z_lift = max(z_above, self._travel_z(box, self._hang))
        x, y = float(body[0]), float(body[1])
        self._last_depth = depth
        self._grasps += 1
        self._pending = "grasp"
        steps = (
            Step("approach", (x, y, z_above), q, GRIPPER_OPEN, "fingers open above the duck, closing across its body"),
            Step("descend", (x, y, z_grasp), q, None, f"fingertip centre {depth:.3f} m below the duck's top"),
            Step("grasp", (x, y, z_grasp), q, GRIPPER_CLOSED, "pads close on the duck"),
            Step("lift", (x, y, z_lift), q, None, "duck lifted clear of the table and the box walls",
                 observe_after=True),
        )
        probing = self._known is None or depth != self._known
        why = (f"probe grasp depth {depth:.3f} m below the duck's top (no validated {GRASP_DEPTH_KEY})"
               if probing else f"grasp at the known depth {depth:.3f} m ({GRASP_DEPTH_KEY})")
        self.history.append({"round": "grasp", "depth_m": depth, "probing": probing})
        return Round("motion", steps, milestone="grasp", rationale=why,
                     expected_observation="the duck between both pads, lifted off the table")

    def _release_round(self, duck, box, reopen_only: bool = False) -> Round:
        cfg = self.config
        c, _, half = self._box_frame(box)
        hang = self._hang if self._hang is not None else 0.07
        z_travel = self._travel_z(box, hang)
        z_release = c[2] - half[2] + cfg.drop_m + hang
        q = None  # keep the grasp orientation: the open pads (< 0.06 m from the centre) fit the box
        self._pending = "release"
        if reopen_only:
            tip = self._tip_guess(duck, hang)
            steps = (
                Step("release", tuple(tip), q, GRIPPER_OPEN, "pads open"),
                Step("retreat", (tip[0], tip[1], z_travel), q, None, "fingers clear of the duck", observe_after=True),
            )
        else:
            x, y = float(c[0]), float(c[1])
            steps = (
                Step("transport", (x, y, z_travel), q, None, "duck carried over the box centre",
                     speed_m_s=cfg.carry_speed_m_s),
                Step("lower", (x, y, z_release), q, None, "duck just above the box floor"),
                Step("release", (x, y, z_release), q, GRIPPER_OPEN, "pads open, the duck settles on the floor"),
                Step("retreat", (x, y, z_travel), q, None, "fingers clear of the box", observe_after=True),
            )
        self.history.append({"round": "release", "reopen_only": reopen_only})
        return Round("motion", steps, milestone="release", rationale="carry the held duck into the box and let go",
                     expected_observation="the duck resting inside the box, not touching the pads")

    def _tip_guess(self, duck, hang: float) -> np.ndarray:
        """Where the fingertip centre is while holding the duck (m)."""
        b = np.asarray(duck["body_centre"], float)
        return np.array([b[0], b[1], self._bottom(duck) + hang])
